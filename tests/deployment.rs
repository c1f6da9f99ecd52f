//! The rig as deployed: a real systemd (PID 1 of a container booted over a copy-on-write
//! view of this machine's root), tribo installed from its Debian package with real `apt`
//! and `dpkg` (the steps of `docs/operations.md`), the shipped units started with the
//! shipped rig configs; then the package's upgrade to a newer version of the same code,
//! its removal and its purge. `cargo xtask test` builds the two packages from the test
//! build (`target/debian-test`).
//!
//! Where this machine cannot grant a setting the rig config asks for, only that setting
//! is overridden, by a drop-in, after the shipped config has been seen to be refused for
//! it by name: a non-root user gets neither SCHED_FIFO nor mlockall here (no
//! CAP_SYS_RESOURCE, a hard RLIMIT_RTPRIO of 0), which a rig PC's `LimitRTPRIO=` and
//! `LimitMEMLOCK=` grant. Everything else, `cpu_dma_latency` included, runs as shipped.
//!
//! Needs root (CI runs as root), `systemd-nspawn` (`cargo xtask test` installs
//! `systemd-container`) and overlayfs; elsewhere it says why and passes nothing off as
//! tested.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tribo_tests::*;

/// A booted systemd container; powered off, unmounted and removed when dropped.
struct Container {
    dir: PathBuf,
    root: PathBuf,
    nspawn: Child,
    leader: u32,
}

impl Container {
    /// Boots one over an overlay of `/` in `dir` (off `/tmp`: the container mounts its
    /// own), with the host's `/dev/cpu_dma_latency` bound in.
    fn boot(dir: PathBuf) -> Self {
        for d in ["upper", "work", "root"] {
            std::fs::create_dir_all(dir.join(d)).unwrap();
        }
        let root = dir.join("root");
        let options = format!(
            "lowerdir=/,upperdir={},workdir={}",
            dir.join("upper").display(),
            dir.join("work").display()
        );
        sh(&format!(
            "mount -t overlay overlay -o {options} {}",
            root.display()
        ));
        // A machine id of its own, else systemd says host and machine ids are equal.
        let id = sh("systemd-id128 new");
        std::fs::write(root.join("etc/machine-id"), id).unwrap();
        let nspawn = Command::new("systemd-nspawn")
            .arg("-D")
            .arg(&root)
            .args([
                "-b",
                "--register=no",
                "--keep-unit",
                "--link-journal=no",
                "--console=pipe",
                "--private-network",
                "--bind=/dev/cpu_dma_latency",
                // nspawn's own seccomp filter lacks Landlock's calls, which a rig's
                // systemd gives the unit (the model host and the pre-flight use them).
                "--system-call-filter=landlock_create_ruleset landlock_add_rule landlock_restrict_self",
                "-M",
                "tribo-deploy",
            ])
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(dir.join("console.log")).unwrap())
            .stderr(std::fs::File::create(dir.join("nspawn.log")).unwrap())
            .spawn()
            .expect("systemd-nspawn runs");
        let mut container = Self {
            dir,
            root,
            leader: 0,
            nspawn,
        };
        let pid = container.nspawn.id();
        let last = std::cell::RefCell::new(String::new());
        let dir = container.dir.clone();
        eventually_else(
            "systemd booted",
            Duration::from_secs(120),
            || {
                // nspawn's child that runs systemd (it forks helpers before it, and they go).
                container.leader = sh_status(&format!("pgrep -P {pid} -x systemd"))
                    .1
                    .lines()
                    .find_map(|l| l.trim().parse().ok())
                    .unwrap_or(0);
                let state = if container.leader == 0 {
                    "no PID 1 yet".to_owned()
                } else {
                    container.run_status("systemctl is-system-running").1
                };
                let booted = matches!(state.trim(), "running" | "degraded");
                *last.borrow_mut() = format!("PID 1 is {}: {state}", container.leader);
                booted
            },
            || {
                let log = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
                format!(
                    "{}\n{}\n{}",
                    last.borrow(),
                    log("nspawn.log"),
                    log("console.log")
                )
            },
        );
        container
    }

    /// `command` run by `sh -c` inside the container, as root: its success and output.
    fn run_status(&self, command: &str) -> (bool, String) {
        let out = Command::new("nsenter")
            .args(["-t", &self.leader.to_string(), "-a", "sh", "-c", command])
            .output()
            .expect("nsenter runs");
        let mut text = String::from_utf8_lossy(&out.stdout).into_owned();
        text.push_str(&String::from_utf8_lossy(&out.stderr));
        (out.status.success(), text)
    }

    /// `command` inside the container; panics with its output when it fails.
    fn run(&self, command: &str) -> String {
        let (ok, text) = self.run_status(command);
        assert!(ok, "in the container: {command}\n{text}");
        text
    }

    /// The unit's main pid (0 when it has none).
    fn main_pid(&self, unit: &str) -> u32 {
        self.run(&format!("systemctl show -P MainPID {unit}"))
            .trim()
            .parse()
            .unwrap()
    }

    /// The unit's journal since boot.
    fn journal(&self, unit: &str) -> String {
        self.run(&format!("journalctl -u {unit} --no-pager -o cat"))
    }

    /// Waits until `unit` is active with a main pid other than `old`.
    fn restarted(&self, unit: &str, old: u32, what: &str) -> u32 {
        let mut pid = 0;
        eventually(what, Duration::from_secs(120), || {
            pid = self.main_pid(unit);
            pid != 0 && pid != old && self.run_status(&format!("systemctl is-active {unit}")).0
        });
        pid
    }
}

impl Drop for Container {
    fn drop(&mut self) {
        if self.leader != 0 {
            let _ = self.run_status("systemctl poweroff");
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline && matches!(self.nspawn.try_wait(), Ok(None)) {
            std::thread::sleep(Duration::from_millis(200));
        }
        let _ = self.nspawn.kill();
        let _ = self.nspawn.wait();
        let _ = sh_status(&format!("umount {}", self.root.display()));
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn sh_status(command: &str) -> (bool, String) {
    let out = Command::new("sh")
        .args(["-c", command])
        .output()
        .expect("sh runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
    )
}

fn sh(command: &str) -> String {
    let (ok, text) = sh_status(command);
    assert!(ok, "{command}: {text}");
    text
}

/// True where a systemd container can boot: root, systemd-nspawn, the device.
fn container_possible() -> bool {
    let root = tribo_rt::realtime::effective_uid() == 0;
    let nspawn = sh_status("command -v systemd-nspawn").0;
    let device = Path::new("/dev/cpu_dma_latency").exists();
    if !(root && nspawn && device) {
        eprintln!(
            "deployment: skipped: needs root ({root}), systemd-nspawn ({nspawn}) and /dev/cpu_dma_latency ({device}); CI has all three"
        );
    }
    root && nspawn && device
}

/// The packages `cargo xtask test` built from this build: this version's and the same
/// code's under a newer version, for the upgrade.
fn packages() -> [PathBuf; 2] {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/debian-test");
    let version = env!("CARGO_PKG_VERSION");
    let arch = sh("dpkg --print-architecture");
    let deb = |v: &str| {
        let path = dir.join(format!("tribo_{v}_{}.deb", arch.trim()));
        assert!(
            path.is_file(),
            "{} is missing: `cargo xtask test` builds it (or `cargo xtask deb --bin-dir target/debug --out target/debian-test`, twice: --version {version} and {version}+1)",
            path.display()
        );
        path
    };
    [deb(version), deb(&format!("{version}+1"))]
}

/// The packages, copied where the container sees them (its `/opt/tribo-debs`), with the
/// C plugin's source, which a plugin author builds against the installed header.
fn stage_packages(root: &Path) -> [String; 2] {
    let dir = root.join("opt/tribo-debs");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../plugins/c-coulomb/coulomb.c"),
        dir.join("coulomb.c"),
    )
    .unwrap();
    packages().map(|deb| {
        let name = deb.file_name().unwrap();
        std::fs::copy(&deb, dir.join(name)).unwrap();
        format!("/opt/tribo-debs/{}", name.to_string_lossy())
    })
}

#[test]
fn the_shipped_units_run_the_rig_under_a_real_systemd() {
    if !container_possible() {
        return;
    }
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../target/deployment")
        .join(std::process::id().to_string());
    let _ = std::fs::remove_dir_all(&dir);
    let c = Container::boot(dir);
    let [deb, newer] = stage_packages(&c.root);

    install(&c, &deb);
    c.run("systemctl enable --now tribo-plant");

    // As shipped: refused, naming exactly what this machine cannot grant.
    let (started, _) = c.run_status("systemctl start tribod");
    assert!(!started, "the shipped config cannot get FIFO here");
    let journal = c.journal("tribod");
    assert!(
        journal.contains("real-time settings not granted and require_rt = true"),
        "{journal}"
    );
    let refused = journal
        .lines()
        .find(|l| l.contains("not granted and require_rt"))
        .unwrap();
    assert!(refused.contains("scheduling Fifo priority 80"), "{refused}");
    assert!(refused.contains("memory lock"), "{refused}");
    assert!(!refused.contains("cpu_dma_latency"), "{refused}");
    assert!(!refused.contains("cpu affinity"), "{refused}");
    let exit = c.run("systemctl show -P ExecMainStatus tribod");
    assert_eq!(
        exit.trim(),
        (ExitCode::NotGranted as u8).to_string(),
        "{journal}"
    );
    // The refusal at the journal's error priority.
    let errors = c.run("journalctl -u tribod -p err --no-pager -o cat");
    assert!(errors.contains("not granted and require_rt"), "{errors}");

    // The drop-in: the same config, those two settings alone changed.
    c.run(
        "sed -e 's/^policy = \"fifo\"/policy = \"other\"/' -e 's/^lock_memory = true/lock_memory = false/' \
           /etc/tribo/tribod.toml > /etc/tribo/tribod-container.toml \
         && mkdir -p /etc/systemd/system/tribod.service.d \
         && printf '[Service]\\nExecStart=\\nExecStart=/usr/bin/tribod /etc/tribo/tribod-container.toml\\n' \
           > /etc/systemd/system/tribod.service.d/container.conf \
         && systemctl daemon-reload && systemctl reset-failed tribod",
    );
    let changed = c.run("diff /etc/tribo/tribod.toml /etc/tribo/tribod-container.toml || true");
    assert_eq!(
        changed.lines().filter(|l| l.starts_with('>')).count(),
        2,
        "{changed}"
    );

    // READY: a Type=notify unit is active only once tribod sent READY=1.
    c.run("systemctl start tribod");
    let pid = c.main_pid("tribod");
    normal_start_warns_only_as_documented(&c);
    let journal = c.journal("tribod");
    assert!(
        journal.contains("real-time setting granted setting=\"cpu_dma_latency\""),
        "{journal}"
    );
    // The journal's own fields: the instance on every line, an event's fields by name.
    let granted = c.run(
        "journalctl -u tribod TRIBO_INSTANCE=rig1 TRIBO_SETTING=cpu_dma_latency --no-pager -o cat",
    );
    assert!(granted.contains("real-time setting granted"), "{granted}");
    let plant = c.run("journalctl -u tribo-plant TRIBO_INSTANCE=rig1 --no-pager -o cat");
    assert!(plant.contains("plant starting"), "{plant}");
    assert!(plant.contains("apply=OnArrival"), "{plant}");
    // It holds the device open while it runs, and the doctor, in the unit's own mount
    // namespace as its user, says it is granted.
    let fds = c.run(&format!("ls -l /proc/{pid}/fd"));
    assert!(fds.contains("/dev/cpu_dma_latency"), "{fds}");
    let doctor = c.run(&format!(
        "nsenter -t {pid} -m setpriv --reuid tribo --regid tribo --clear-groups \
           /usr/bin/tribod --doctor /etc/tribo/tribod-container.toml"
    ));
    let dma = doctor
        .lines()
        .find(|l| l.contains("cpu_dma_latency"))
        .unwrap_or_else(|| panic!("{doctor}"));
    assert!(!dma.to_lowercase().contains("refused"), "{doctor}");

    // status as user tribo.
    let ctl = "runuser -u tribo -- /usr/bin/triboctl --instance rig1 --json";
    eventually_else(
        "stats under the unit",
        Duration::from_secs(60),
        || {
            c.run_status(&format!("{ctl} stats"))
                .1
                .contains("\"ticks\"")
        },
        || format!("{}\n{}", c.journal("tribo-plant"), c.journal("tribod")),
    );
    let status = c.run(&format!("{ctl} status"));
    let status: serde_json::Value = serde_json::from_str(&status).unwrap();
    assert_eq!(status["model"]["name"], "neuro-fuzzy", "{status}");
    // As shipped, each tick is released by the plant's sample, which acts on arrival.
    let starting = c.journal("tribod");
    assert!(
        starting.contains("control loop starting") && starting.contains("release=Sample"),
        "{starting}"
    );
    let stats = |c: &Container| -> serde_json::Value {
        serde_json::from_str(&c.run(&format!("{ctl} stats"))).unwrap()
    };
    let before = stats(&c)["ticks"].as_u64().unwrap();
    eventually("1000 more ticks under the unit", WATCHDOG, || {
        stats(&c)["ticks"].as_u64().unwrap() > before + 1000
    });

    // reload.
    c.run("systemctl reload tribod");
    eventually("the reload in the journal", Duration::from_secs(60), || {
        c.journal("tribod").contains("SIGHUP")
    });
    assert_eq!(c.main_pid("tribod"), pid);

    // A SIGSTOPped daemon: the watchdog kills it, systemd starts it again.
    c.run(&format!("kill -STOP {pid}"));
    let pid = c.restarted("tribod", pid, "a watchdog restart");
    assert!(
        c.journal("tribod").contains("Watchdog timeout"),
        "{}",
        c.journal("tribod")
    );

    // A crash (an operator's kill -SEGV): restarted, and nothing quarantined for it.
    c.run(&format!("kill -SEGV {pid}"));
    let pid = c.restarted("tribod", pid, "a restart after a crash");
    eventually("status after the crash", Duration::from_secs(60), || {
        c.run_status(&format!("{ctl} status")).0
    });
    let status: serde_json::Value = serde_json::from_str(&c.run(&format!("{ctl} status"))).unwrap();
    assert_eq!(status["quarantined"], 0, "{status}");
    assert_eq!(status["model"]["name"], "neuro-fuzzy", "{status}");
    let cause = status["previous_crash"]["cause"]
        .as_str()
        .unwrap_or_default();
    assert!(cause.contains("SIGSEGV sent by process"), "{status}");

    // The bridge, as shipped, serving a logged-in remote status: the lab's users file
    // with the bridge's own user and an engineer's, her role, the bridge's password.
    c.run(
        "printf 'rig1:bridge-secret\nalice:alice-secret\n' > /etc/tribo/zenoh-users \
         && sed -i 's/^viewer = \\[\\]/viewer = [\"alice\"]/' /etc/tribo/zenoh-roles.toml \
         && printf 'bridge-secret\n' > /etc/tribo/zenoh-password \
         && printf 'alice-secret\n' > /root/alice.password && chmod 0600 /root/alice.password \
         && systemctl enable --now tribo-bridge",
    );
    let remote = "/usr/bin/triboctl --remote tcp/127.0.0.1:7447 --rig rig1 --instance rig1 --json";
    let answer = eventually_else(
        "a remote status",
        Duration::from_secs(60),
        || {
            let (ok, text) = c.run_status(&format!(
                "{remote} --user alice --password-file /root/alice.password status"
            ));
            ok.then_some(text)
        },
        || c.journal("tribo-bridge"),
    );
    let status: serde_json::Value = serde_json::from_str(&answer).unwrap();
    assert_eq!(status["model"]["name"], "neuro-fuzzy", "{status}");
    let bridge = c.journal("tribo-bridge");
    assert!(
        !bridge.contains("cannot keep off the loop's CPU"),
        "{bridge}"
    );
    // The live view, as shipped: on loopback, the Foxglove protocol's handshake answered,
    // its serverInfo (read-only parameters) and the rig's channels with their schemas.
    let handshake = "curl -s -i -N --max-time 3 --http1.1 \
         -H 'Connection: Upgrade' -H 'Upgrade: websocket' -H 'Sec-WebSocket-Version: 13' \
         -H 'Sec-WebSocket-Key: dHJpYm8gbGl2ZSB2aWV3IQ==' \
         -H 'Sec-WebSocket-Protocol: foxglove.sdk.v1' http://127.0.0.1:8765/ | tr -d '\\000' || true";
    let mut live = String::new();
    let since = Instant::now();
    while !live.contains("/tribo/rig1/telemetry") {
        assert!(
            since.elapsed() < Duration::from_secs(60),
            "no live view on 127.0.0.1:8765: {live}\n{}",
            c.journal("tribo-bridge")
        );
        live = c.run(handshake);
    }
    for needle in [
        "101 Switching Protocols",
        "foxglove.sdk.v1",
        "\"op\":\"serverInfo\"",
        "\"parameters\":\"read-only\"",
        "tribo.Telemetry",
        "/tribo/rig1/log",
    ] {
        assert!(live.contains(needle), "{needle} in {live}");
    }

    // Without a login the session never opens; a viewer's command is never answered.
    let (anonymous, text) = c.run_status(&format!("{remote} status"));
    assert!(!anonymous, "{text}");
    let (rolled, text) = c.run_status(&format!(
        "{remote} --user alice --password-file /root/alice.password --timeout-ms 3000 rollback 2>&1"
    ));
    assert!(!rolled && text.contains("no answer"), "{text}");

    no_model_reaches_the_secrets(&c, ctl);
    a_live_crash_costs_fallback_ticks_not_tribod(&c, ctl);

    // A clean stop, its summary in the journal.
    c.run("systemctl stop tribod");
    let journal = c.journal("tribod");
    assert!(
        journal.contains("ticks") && journal.contains("deadline misses"),
        "{journal}"
    );
    assert_eq!(
        c.run("systemctl show -P ExecMainStatus tribod").trim(),
        (ExitCode::Ok as u8).to_string()
    );
    let _ = pid;

    refused_plugin_is_an_error(&c);
    let pid = quarantine_by_two_kills(&c, ctl);
    upgrade_keeps_the_rig_running(&c, &newer, pid, ctl);
    remove_then_purge(&c);
}

/// `apt install ./tribo_*.deb`, as docs/operations.md says: it starts and enables
/// nothing; its man pages render and its completions load.
fn install(c: &Container, deb: &str) {
    // A rig PC has no policy-rc.d; a machine image may have one that refuses every start
    // and stop that maintainer scripts ask for (this one's does). The container's copy goes.
    c.run("rm -f /usr/sbin/policy-rc.d");
    c.run(&format!(
        "DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends {deb}"
    ));
    for unit in ["tribod", "tribo-plant", "tribo-bridge"] {
        let (active, state) = c.run_status(&format!("systemctl is-active {unit}"));
        assert!(!active && state.trim() == "inactive", "{unit}: {state}");
        let (_, enabled) = c.run_status(&format!("systemctl is-enabled {unit}"));
        assert_eq!(enabled.trim(), "disabled", "{unit}");
    }
    let user = c.run("getent passwd tribo");
    assert!(user.contains("/usr/sbin/nologin"), "{user}");
    for file in ["zenoh-users", "zenoh-password"] {
        let mode = c.run(&format!("stat -c '%a %U' /etc/tribo/{file}"));
        assert_eq!(mode.trim(), "600 root", "{file}");
    }
    let tmp = c.run("stat -c '%U' /tmp/iceoryx2");
    assert_eq!(tmp.trim(), "tribo");
    for (page, name) in [
        ("man8/tribod.8", "tribod"),
        ("man8/tribo-bridge.8", "tribo-bridge"),
        ("man1/tribo-plant.1", "tribo-plant"),
        ("man1/triboctl.1", "triboctl"),
        ("man1/tribo-measure.1", "tribo-measure"),
        ("man1/tribo-mine.1", "tribo-mine"),
    ] {
        let text = c.run(&format!(
            "MANWIDTH=80 man --warnings -P cat -l /usr/share/man/{page}.gz 2>&1"
        ));
        assert!(
            text.contains("NAME") && text.contains(name),
            "{page}: {text}"
        );
        assert!(!text.contains("troff:"), "{page}: {text}");
        let bash = c.run(&format!(
            "bash -c '. /usr/share/bash-completion/completions/{name} && complete -p {name}'"
        ));
        assert!(
            bash.contains("-F _") && bash.trim().ends_with(&format!(" {name}")),
            "{bash}"
        );
        c.run(&format!("zsh -n /usr/share/zsh/vendor-completions/_{name}"));
        c.run(&format!(
            "fish --no-execute /usr/share/fish/vendor_completions.d/{name}.fish"
        ));
    }
    // A plugin author's build against the installed header, found by pkg-config.
    let plugins = c.run("pkg-config --variable=plugindir tribo-plugin");
    assert_eq!(plugins.trim(), "/usr/lib/tribo/plugins");
    let exported = c.run(
        "cd /opt/tribo-debs && cc $(pkg-config --cflags tribo-plugin) -shared -fPIC -O2 \
           -o /root/libc_coulomb.so coulomb.c -lm && nm -D --defined-only /root/libc_coulomb.so",
    );
    assert!(exported.contains("tribo_plugin_entry"), "{exported}");
    // Completions complete: triboctl's subcommands, as fish offers them.
    let offered = c.run("fish -c 'complete -C\"triboctl sta\"'");
    assert!(
        offered.contains("status") && offered.contains("stats"),
        "{offered}"
    );
}

/// The lab's secrets against a model gone live under the unit, which reads them and copies
/// them where it may write (`misbehave`'s `steal`): the users file and the bridge's
/// password (made tribo's for the trial, as an earlier version installed them, so that
/// only the unit's sandbox stands between), the bridge's credentials as systemd hands them
/// over, and the bridge's environment and memory. It gets none of them, while it does read
/// the plant's, a process of its user that holds no secret. The positive control: the same
/// model, in a pair run by hand as tribo outside any unit, reads the users file.
fn no_model_reaches_the_secrets(c: &Container, ctl: &str) {
    let pid = c.main_pid("tribod");
    let secrets = ["bridge-secret", "alice-secret"];
    // The plugin copied where the container sees it (its /tmp is its own).
    std::fs::create_dir_all(c.root.join("opt/tribo-steal")).unwrap();
    std::fs::copy(
        plugin("test_misbehave"),
        c.root
            .join("opt/tribo-steal/libtribo_plugin_test_misbehave.so"),
    )
    .unwrap();
    c.run(
        "chmod 0755 /opt/tribo-steal \
         && install -m 0644 /opt/tribo-steal/libtribo_plugin_test_misbehave.so /usr/lib/tribo/plugins/ \
         && chown tribo:tribo /etc/tribo/zenoh-users /etc/tribo/zenoh-password",
    );
    // misbehave's parameters, each key under `prefix`.
    let params = |prefix: &str, after: i64, into: &str| {
        let key = |k: &str| format!("{prefix}{k}");
        Toml::new()
            .set(&key("steal_after_calls"), after)
            .set(
                &key("steal"),
                [
                    "/etc/tribo/zenoh-users",
                    "/etc/tribo/zenoh-password",
                    "/run/credentials/tribo-bridge.service",
                ],
            )
            .set(&key("steal_from"), ["tribo-bridge", "tribo-plant"])
            .set(&key("steal_into"), into)
    };
    // Once live: past its 2 s probation at 1 kHz.
    std::fs::write(
        c.root.join("opt/tribo-steal/unit.toml"),
        params("", 3000, "/var/lib/tribod/stolen").text(),
    )
    .unwrap();
    let plugin = "/usr/lib/tribo/plugins/libtribo_plugin_test_misbehave.so";
    let swap = || -> u64 {
        let answer = c.run(&format!(
            "{ctl} swap {plugin} --params /opt/tribo-steal/unit.toml"
        ));
        let answer: serde_json::Value = serde_json::from_str(&answer).unwrap();
        answer["generation"].as_u64().unwrap()
    };
    // A VM stall over the rig's 200 us budget rolls the model back on probation, before
    // it steals: swapped in again, a few times at most.
    let (mut generation, mut swaps) = (swap(), 1);
    // The rig runs its model in a confined host (`isolation = "process"`), which can write
    // no file: the report comes through the journal.
    let report = eventually_else(
        "the model's report under the unit",
        Duration::from_secs(120),
        || {
            let said: Vec<String> = c
                .journal("tribod")
                .lines()
                .filter_map(|l| Some(l.split_once("misbehave: steal: ")?.1.to_owned()))
                .collect();
            if said.iter().any(|l| l.contains("tribo-plant")) {
                return Some(said.join("\n"));
            }
            let status: serde_json::Value =
                serde_json::from_str(&c.run(&format!("{ctl} status"))).unwrap();
            let rollback = &status["last_rollback"];
            if rollback["from_generation"].as_u64() == Some(generation) && swaps < 5 {
                eprintln!("rolled back on probation, swapped again: {rollback}");
                (generation, swaps) = (swap(), swaps + 1);
            }
            None
        },
        || c.journal("tribod"),
    );
    eprintln!("what the model got under the unit:\n{report}");
    let line = |report: &str, target: &str| -> String {
        report
            .lines()
            .find(|l| l.contains(target))
            .unwrap_or_else(|| panic!("{target} in {report}"))
            .to_owned()
    };
    for target in [
        "/etc/tribo/zenoh-users",
        "/etc/tribo/zenoh-password",
        "/run/credentials/tribo-bridge.service",
    ] {
        assert!(line(&report, target).contains("refused"), "{report}");
    }
    // The bridge is non-dumpable: its /proc files are root's, and invisible here.
    for l in report.lines().filter(|l| l.contains("tribo-bridge")) {
        assert!(l.contains("refused"), "{report}");
    }
    // Even the plant, a process of the same user, is out of reach: the host reads nothing
    // but its library and the system's shared libraries.
    assert!(
        line(&report, "tribo-plant").contains("refused"),
        "the plant is read from the model's host: {report}"
    );
    let found = c.run(&format!(
        "grep -rlF {} /var/lib/tribod/stolen 2>/dev/null || true",
        secrets.map(|s| format!("-e {s}")).join(" ")
    ));
    assert!(found.trim().is_empty(), "secrets copied: {found}\n{report}");
    assert_eq!(c.main_pid("tribod"), pid, "the theft ended tribod");

    // The positive control: the same model and files, a lockstep pair as tribo, no unit.
    let plant = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/plant/stribeck.toml"),
    )
    .unwrap()
    .replace("instance = \"demo\"", "instance = \"steal\"")
    .replace("duration_s = 20.0", "duration_s = 1.0");
    let daemon = Toml::new()
        .set("ipc.instance", "steal")
        .set("loop.mode", "lockstep")
        .set("friction_model.plugin", plugin)
        .set("security.plugin_dirs", ["/usr/lib/tribo/plugins"])
        .set("faults.state_dir", "/opt/tribo-steal/state")
        .with(params(
            "friction_model.params.",
            100,
            "/opt/tribo-steal/stolen",
        ))
        .text();
    std::fs::write(c.root.join("opt/tribo-steal/plant.toml"), plant).unwrap();
    std::fs::write(c.root.join("opt/tribo-steal/daemon.toml"), daemon).unwrap();
    let ran = c.run(
        "cd /opt/tribo-steal && install -d -o tribo -g tribo -m 0700 state stolen \
         && timeout 120 runuser -u tribo -- sh -c \
           '/usr/bin/tribo-plant plant.toml > state/plant.log 2>&1 & /usr/bin/tribod daemon.toml > state/daemon.log 2>&1; s=$?; wait; exit $s' \
         ; echo \"exit $?\"; cat stolen/report.txt state/daemon.log",
    );
    eprintln!("what the model got outside the unit:\n{ran}");
    let control = line(&ran, "/etc/tribo/zenoh-users");
    assert!(control.contains(" bytes"), "{ran}");
    let found = c.run("grep -rlF -e alice-secret /opt/tribo-steal/stolen || true");
    assert!(
        !found.trim().is_empty(),
        "the control copied nothing: {ran}"
    );
    c.run("chown root:root /etc/tribo/zenoh-users /etc/tribo/zenoh-password");
}

/// Under the unit, with the rig's `isolation = "process"`: a model that segfaults once live
/// ends its host, not `tribod`, which keeps ticking on PD only with the same pid; the
/// kernel's account of the end quarantines it, and clearing it leaves the rest of the test
/// the state it had.
fn a_live_crash_costs_fallback_ticks_not_tribod(c: &Container, ctl: &str) {
    let pid = c.main_pid("tribod");
    std::fs::write(
        c.root.join("opt/tribo-steal/crash.toml"),
        // Past its 2 s probation at 1 kHz.
        "segfault_after_calls = 3000\n",
    )
    .unwrap();
    let plugin = "/usr/lib/tribo/plugins/libtribo_plugin_test_misbehave.so";
    let answer: serde_json::Value = serde_json::from_str(&c.run(&format!(
        "{ctl} swap {plugin} --params /opt/tribo-steal/crash.toml"
    )))
    .unwrap();
    let sha256 = answer["model"]["sha256"].as_str().unwrap().to_owned();
    let stats = |c: &Container| -> serde_json::Value {
        serde_json::from_str(&c.run(&format!("{ctl} stats"))).unwrap()
    };
    let status = eventually_else(
        "the crash's quarantine",
        Duration::from_secs(120),
        || {
            let status: serde_json::Value =
                serde_json::from_str(&c.run(&format!("{ctl} status"))).unwrap();
            (status["quarantined"] == 1).then_some(status)
        },
        || c.journal("tribod"),
    );
    assert!(status["fault"].as_str().is_some(), "{status}");
    let journal = c.journal("tribod");
    assert!(
        journal.contains("the model host was killed by SIGSEGV"),
        "{journal}"
    );
    // The loop goes on at its rate, PD only, in the same process.
    let before = stats(c)["ticks"].as_u64().unwrap();
    eventually("1000 ticks on PD only", WATCHDOG, || {
        stats(c)["ticks"].as_u64().unwrap() > before + 1000
    });
    assert_eq!(c.main_pid("tribod"), pid, "the crash restarted tribod");
    c.run(&format!("{ctl} quarantine clear {sha256}"));
}

/// The warnings a normal start of the shipped rig config logs here, each named in
/// docs/operations.md ("Reading the logs"); nothing else at `-p warning`.
fn normal_start_warns_only_as_documented(c: &Container) {
    let invocation = c.run("systemctl show -P InvocationID tribod");
    let warnings = c.run(&format!(
        "journalctl _SYSTEMD_INVOCATION_ID={} -p warning --no-pager -o cat",
        invocation.trim()
    ));
    let docs = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/operations.md"),
    )
    .unwrap();
    for line in warnings.lines().filter(|l| !l.trim().is_empty()) {
        let documented = docs
            .lines()
            .filter_map(|l| {
                l.strip_prefix("| warning | `")
                    .or_else(|| l.strip_prefix("| error | `"))
            })
            .filter_map(|l| l.split('`').next())
            .any(|text| line.contains(text));
        assert!(
            documented,
            "a warning at a normal start that docs/operations.md does not name: {line}\n{warnings}"
        );
    }
}

/// A plugin others could have replaced (a group-writable file) is refused at start, and
/// `journalctl -u tribod -p err` shows it; the rig starts again once it is mended.
fn refused_plugin_is_an_error(c: &Container) {
    let plugin = "/usr/lib/tribo/plugins/libtribo_plugin_neuro_fuzzy.so";
    c.run(&format!("chmod g+w {plugin}"));
    let (started, _) = c.run_status("systemctl start tribod");
    assert!(!started, "a group-writable plugin is refused");
    assert_eq!(
        c.run("systemctl show -P ExecMainStatus tribod").trim(),
        (ExitCode::Plugin as u8).to_string()
    );
    let errors = c.run("journalctl -u tribod -p err --no-pager -o cat");
    assert!(
        errors.contains(plugin) && errors.contains("writable by its group"),
        "{errors}"
    );
    c.run(&format!(
        "chmod g-w {plugin} && systemctl reset-failed tribod && systemctl start tribod"
    ));
}

/// Two ends without evidence (SIGKILL) within an hour, the same model active: that model
/// is quarantined, and the daemon runs PD only. Returns the daemon's pid.
fn quarantine_by_two_kills(c: &Container, ctl: &str) -> u32 {
    let mut pid = c.main_pid("tribod");
    for kill in ["the first SIGKILL", "the second SIGKILL"] {
        c.run(&format!("kill -KILL {pid}"));
        pid = c.restarted("tribod", pid, &format!("a restart after {kill}"));
    }
    let mut status = serde_json::Value::Null;
    eventually("the quarantine in status", Duration::from_secs(60), || {
        let (ok, text) = c.run_status(&format!("{ctl} status"));
        status = serde_json::from_str(&text).unwrap_or_default();
        ok && status["quarantined"] == 1
    });
    assert!(status["model"].is_null(), "{status}");
    pid
}

/// The state a package upgrade or removal must keep: the quarantine, the lab's zenoh
/// files and an edited conffile, with their sums.
const KEPT: &str = "sha256sum /var/lib/tribod/quarantine.json /etc/tribo/zenoh-users \
     /etc/tribo/zenoh-password /etc/tribo/tribod.toml";
/// The crash memory (written again by each start and clean stop of the daemon).
const CRASH_MEMORY: &str = "sha256sum /var/lib/tribod/tribod-rig1.active.json";

/// `apt install` of the same code under a newer version while the rig runs: `tribod`
/// keeps running the old one, `status` names the new one, an edited conffile and the
/// state are kept; the new version runs after a restart.
fn upgrade_keeps_the_rig_running(c: &Container, newer: &str, pid: u32, ctl: &str) {
    c.run("printf '# edited on this rig\n' >> /etc/tribo/tribod.toml");
    let kept = c.run(KEPT);
    let memory = c.run(CRASH_MEMORY);
    let bridge = c.main_pid("tribo-bridge");
    let said = c.run(&format!(
        "DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends {newer} 2>&1"
    ));
    let version = env!("CARGO_PKG_VERSION");
    let new = format!("{version}+1");
    assert!(
        said.contains(&format!("tribod keeps running {version} until")),
        "{said}"
    );
    assert_eq!(c.main_pid("tribod"), pid, "the upgrade restarted tribod");
    assert_eq!(
        c.main_pid("tribo-bridge"),
        bridge,
        "the upgrade restarted the bridge"
    );
    assert_eq!(c.run(KEPT), kept);
    assert_eq!(c.run(CRASH_MEMORY), memory);
    let status: serde_json::Value = serde_json::from_str(&c.run(&format!("{ctl} status"))).unwrap();
    assert_eq!(status["version"], version, "{status}");
    assert_eq!(status["installed_version"], new.as_str(), "{status}");

    c.run("systemctl restart tribod");
    let mut status = serde_json::Value::Null;
    eventually(
        "status from the new version",
        Duration::from_secs(60),
        || {
            let (ok, text) = c.run_status(&format!("{ctl} status"));
            status = serde_json::from_str(&text).unwrap_or_default();
            ok && status["version"] == new.as_str()
        },
    );
    assert!(status.get("installed_version").is_none(), "{status}");
    assert_eq!(status["quarantined"], 1, "{status}");
}

/// `apt remove` stops the units and keeps the configs and the state; `apt purge` removes
/// them and tribo's iceoryx2 files, and leaves the system user.
fn remove_then_purge(c: &Container) {
    let kept = c.run(KEPT);
    let said = c.run("DEBIAN_FRONTEND=noninteractive apt-get remove -y -q tribo 2>&1");
    for unit in ["tribod", "tribo-plant", "tribo-bridge"] {
        let (active, state) = c.run_status(&format!("systemctl is-active {unit}"));
        assert!(
            !active,
            "{unit} still runs after the removal ({state}): {said}"
        );
    }
    assert!(!c.run_status("test -e /usr/bin/tribod").0);
    assert_eq!(
        c.run(KEPT),
        kept,
        "the removal kept the configs and the state"
    );
    c.run(CRASH_MEMORY);
    let shm = c.run("find /dev/shm -maxdepth 1 -user tribo");
    assert!(!shm.trim().is_empty(), "iceoryx2's files before the purge");

    c.run("DEBIAN_FRONTEND=noninteractive apt-get purge -y -q tribo");
    for gone in ["/etc/tribo", "/var/lib/tribod"] {
        assert!(
            !c.run_status(&format!("test -e {gone}")).0,
            "{gone} after the purge"
        );
    }
    let left = c.run("find /dev/shm /tmp/iceoryx2 -user tribo 2>/dev/null || true");
    assert!(
        left.trim().is_empty(),
        "tribo's iceoryx2 files after the purge: {left}"
    );
    assert!(
        c.run_status("getent passwd tribo").0,
        "the system user stays"
    );
}

/// `lintian` on the package and its debug symbols: no error, and no warning that
/// docs/operations.md does not list with its reason.
#[test]
fn the_package_is_lintian_clean() {
    if !sh_status("command -v lintian").0 {
        eprintln!("lintian: skipped: not installed (`cargo xtask test` installs it)");
        return;
    }
    let [deb, _] = packages();
    let dbgsym = deb.to_string_lossy().replace("tribo_", "tribo-dbgsym_");
    let (_, said) = sh_status(&format!(
        "lintian --no-cfg --display-level '>=warning' {} {dbgsym} 2>&1",
        deb.display()
    ));
    let docs = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/operations.md"),
    )
    .unwrap();
    // Each row of the docs' table of lintian's warnings: | `tag` (where) | why |
    let listed: Vec<&str> = docs
        .lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split('`').next())
        .collect();
    for line in said.lines() {
        if line.starts_with("E: ") {
            panic!("lintian: {line}\n{said}");
        }
        if line.starts_with("W: ") {
            let tag = line.split(": ").nth(2).unwrap_or_default();
            let tag = tag.split_whitespace().next().unwrap_or_default();
            assert!(
                listed.contains(&tag),
                "lintian's warning {tag} is neither fixed nor listed in docs/operations.md: {line}\n{said}"
            );
        }
    }
}

/// The debug symbols: the package's `tribod` is stripped but keeps its build ID, and the
/// `-dbgsym` package's file under that ID turns an address of its code (a crash record's
/// `pc`, say) back into a function and a source line.
#[test]
fn an_address_is_symbolised_from_the_debug_symbols_package() {
    let [deb, _] = packages();
    let dbgsym = deb.to_string_lossy().replace("tribo_", "tribo-dbgsym_");
    let dir = tempfile::TempDir::new().unwrap();
    let (main, dbg) = (dir.path().join("main"), dir.path().join("dbg"));
    sh(&format!(
        "dpkg-deb -x {} {} && dpkg-deb -x {dbgsym} {}",
        deb.display(),
        main.display(),
        dbg.display()
    ));
    let tribod = main.join("usr/bin/tribod");
    let notes = sh(&format!("readelf -n {}", tribod.display()));
    let id = notes
        .lines()
        .find_map(|l| l.trim().strip_prefix("Build ID: "))
        .unwrap_or_else(|| panic!("no build ID in the package's tribod: {notes}"))
        .trim();
    let debug = dbg
        .join("usr/lib/debug/.build-id")
        .join(&id[..2])
        .join(format!("{}.debug", &id[2..]));
    assert!(
        debug.is_file(),
        "{} is not in tribo-dbgsym",
        debug.display()
    );
    let sections = sh(&format!("readelf -S {}", tribod.display()));
    assert!(!sections.contains(".debug_line"), "tribod is not stripped");

    let symbols = sh(&format!("nm -C {}", debug.display()));
    let address = symbols
        .lines()
        .find_map(|l| l.strip_suffix(" T tribod::run::run_with"))
        .unwrap_or_else(|| panic!("no tribod::run::run_with in the debug symbols"));
    let found = sh(&format!(
        "addr2line -f -C -e {} 0x{address}",
        debug.display()
    ));
    assert!(
        found.contains("tribod::run::run_with") && found.contains("daemon/src/run.rs:"),
        "{found}"
    );
    let (_, bare) = sh_status(&format!("addr2line -e {} 0x{address}", tribod.display()));
    assert!(
        bare.contains("??"),
        "the stripped binary alone names no line: {bare}"
    );
}
