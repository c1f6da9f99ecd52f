//! Two rigs on one machine, each a realtime plant, a tribod and a tribo-bridge of its own,
//! in zenoh peer mode on 127.0.0.1; `triboctl --remote` on the desk side. Both bridges ask
//! every session to log in (zenoh's user/password authentication: the lab's one users
//! file); rig `a` allows no remote command that changes it, rig `b` allows swaps. Nothing
//! here asserts a wall-clock figure: the telemetry rate is judged on the samples' plant
//! time, and every wait is for an event.

use std::io::Write;
use std::net::TcpStream;
use std::path::Path;
use std::time::Duration;

use tribo_protocol::control::{StatsAnswer, StatusAnswer};
use tribo_tests::*;

/// The desk's login.
const OPERATOR: Option<&str> = Some("operator");

fn tribo_bridge() -> std::path::PathBuf {
    bin_dir().join("tribo-bridge")
}

struct Rig {
    dir: TempDir,
    name: &'static str,
    instance: String,
    endpoint: String,
    metrics: String,
    plant: Proc,
    daemon: Proc,
    bridge: Option<Proc>,
}

impl Rig {
    fn path(&self) -> &Path {
        self.dir.path()
    }

    /// A rig: plant and daemon, then its bridge, listening on loopback, logging in as
    /// `rig-NAME`, serving the changing commands `allow`.
    fn start(name: &'static str, allow: &[&str]) -> Self {
        let dir = TempDir::new().unwrap();
        let users = secret_file(
            dir.path(),
            "zenoh-users",
            "operator:operator-secret\nviewer:viewer-secret\nrig-a:rig-a-secret\nrig-b:rig-b-secret\n",
        );
        let own = secret_file(dir.path(), "own-password", &format!("rig-{name}-secret\n"));
        let roles = write(
            dir.path(),
            "zenoh-roles.toml",
            "operator = [\"operator\"]\nviewer = [\"viewer\"]\nbridge = [\"rig-a\", \"rig-b\"]\n",
        );
        let auth = Toml::new()
            .set("zenoh.auth.users_file", &users)
            .set("zenoh.auth.roles_file", &roles)
            .set("zenoh.auth.user", format!("rig-{name}"))
            .set("zenoh.auth.password_file", &own);
        let instance = unique_instance(name);
        let (plant, daemon) = running_pair(
            dir.path(),
            &instance,
            Toml::new()
                .model("stribeck")
                .calm()
                .set("telemetry.rate_hz", 100.0),
        );
        let port = free_port();
        let metrics = format!("127.0.0.1:{}", free_port());
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut rig = Self {
            dir,
            name,
            instance,
            endpoint,
            metrics,
            plant,
            daemon,
            bridge: None,
        };
        let config = Toml::new()
            .set("bridge.rig", name)
            .set("bridge.instances", [&rig.instance])
            .set("zenoh.listen", [&rig.endpoint])
            .with(auth)
            .set("metrics.listen", &rig.metrics)
            .set("remote.allow", allow.to_vec())
            .set("foxglove.listen", "");
        write(rig.path(), "bridge.toml", &config.text());
        rig.start_bridge("bridge");
        rig
    }

    fn start_bridge(&mut self, log: &str) {
        let bridge = Proc::spawn_env(
            self.path(),
            log,
            &tribo_bridge(),
            &["bridge.toml"],
            &[("RUST_LOG", "info")],
        );
        wait_for_log(self.path(), log, "bridge serving");
        self.bridge = Some(bridge);
    }

    /// The operator's password file.
    fn secret(&self) -> String {
        self.secret_of("operator")
    }

    /// `user`'s password file.
    fn secret_of(&self, user: &str) -> String {
        secret_file(
            self.path(),
            &format!("{user}-password"),
            &format!("{user}-secret\n"),
        )
    }

    /// The arguments `--remote VIA --rig NAME --instance I [--user U --password-file F]
    /// ARGS` of a desk's triboctl, logged in as `login` (user, password file) when given.
    fn desk_args<'a>(
        &'a self,
        via: &'a str,
        login: Option<(&'a str, &'a str)>,
        args: &[&'a str],
    ) -> Vec<&'a str> {
        let mut all = vec![
            "--remote",
            via,
            "--rig",
            self.name,
            "--instance",
            &self.instance,
        ];
        if let Some((user, password_file)) = login {
            all.extend(["--user", user, "--password-file", password_file]);
        }
        all.extend_from_slice(args);
        all
    }

    /// `triboctl --remote VIA --rig NAME --instance I --json ARGS`, logged in as `user`
    /// (with its right password) when given.
    fn remote(&self, via: &str, user: Option<&str>, args: &[&str]) -> Finished {
        let secret = self.secret_of(user.unwrap_or("operator"));
        let args = [&["--json"], args].concat();
        let login = user.map(|u| (u, secret.as_str()));
        triboctl(self.path(), &self.desk_args(via, login, &args))
    }

    /// Stops the bridge, the daemon and the plant with SIGTERM, each ending well, and
    /// checks that the instance left no iceoryx2 service behind (the feeds included).
    fn shut_down(self) {
        let Self {
            dir,
            instance,
            plant,
            daemon,
            bridge,
            ..
        } = self;
        if let Some(bridge) = bridge {
            stop(bridge);
        }
        stop(daemon);
        stop(plant);
        assert_eq!(
            tribo_rt::ipc::existing_services(&instance).unwrap(),
            Vec::<String>::new(),
            "services left in {}",
            dir.path().display()
        );
    }

    fn scrape(&self) -> String {
        http_get(&self.metrics, "/metrics").expect("the bridge serves /metrics, answering 200")
    }
}

/// Every sample line of a Prometheus text scrape, `(name, labels, value)`; panics on a
/// line that is neither a comment nor a sample.
fn samples(text: &str) -> Vec<(String, String, f64)> {
    assert!(text.trim_end().ends_with("# EOF"), "no # EOF: {text}");
    let mut out = Vec::new();
    for line in text.lines() {
        if line.is_empty() || line.starts_with('#') {
            assert!(
                line.is_empty()
                    || line.starts_with("# HELP ")
                    || line.starts_with("# TYPE ")
                    || line.starts_with("# UNIT ")
                    || line == "# EOF",
                "{line}"
            );
            continue;
        }
        let (series, value) = line.rsplit_once(' ').unwrap_or_else(|| panic!("{line}"));
        let value: f64 = value.parse().unwrap_or_else(|_| panic!("value of {line}"));
        let (name, labels) = match series.split_once('{') {
            Some((name, rest)) => (
                name,
                rest.strip_suffix('}').unwrap_or_else(|| panic!("{line}")),
            ),
            None => (series, ""),
        };
        assert!(
            name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'),
            "{line}"
        );
        out.push((name.to_owned(), labels.to_owned(), value));
    }
    out
}

fn value(samples: &[(String, String, f64)], name: &str, label: &str) -> f64 {
    samples
        .iter()
        .find(|(n, l, _)| n == name && l.contains(label))
        .unwrap_or_else(|| panic!("no {name} with {label}"))
        .2
}

#[test]
fn two_rigs_are_seen_read_and_operated_over_zenoh() {
    let a = Rig::start("a", &[]);
    let b = Rig::start("b", &["swap"]);

    // fleet through both rigs' bridges lists both.
    let secret = b.secret();
    let mut listed = String::new();
    eventually("fleet listing both rigs", Duration::from_secs(60), || {
        let out = triboctl(
            a.path(),
            &[
                "--remote",
                &a.endpoint,
                "--remote",
                &b.endpoint,
                "--user",
                "operator",
                "--password-file",
                &secret,
                "--json",
                "fleet",
            ],
        );
        listed = out.stdout.clone();
        let lines: Vec<serde_json::Value> = out
            .stdout
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect();
        [(&a, "a"), (&b, "b")].iter().all(|(rig, name)| {
            lines.iter().any(|l| {
                l["rig"] == *name
                    && l["instance"] == rig.instance.as_str()
                    && l["ticks"].as_u64().is_some_and(|t| t > 0)
            })
        })
    });
    assert!(listed.contains("stribeck"), "{listed}");

    // Remote status and stats are the local ones.
    let local = status(&a.instance);
    let remote = json(&a.remote(&a.endpoint, OPERATOR, &["status"]));
    let keys = |v: &serde_json::Value| v.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(keys(&serde_json::to_value(&local).unwrap()), keys(&remote));
    let remote: StatusAnswer = serde_json::from_value(remote).unwrap();
    assert_eq!(
        (
            &local.instance,
            &local.mode,
            local.rate_hz,
            local.generation,
            &local.law,
            &local.model
        ),
        (
            &remote.instance,
            &remote.mode,
            remote.rate_hz,
            remote.generation,
            &remote.law,
            &remote.model
        )
    );
    let before = stats(&a.instance);
    let remote_stats = json(&a.remote(&a.endpoint, OPERATOR, &["stats"]));
    let after = stats(&a.instance);
    assert_eq!(
        keys(&serde_json::to_value(&before).unwrap()),
        keys(&remote_stats)
    );
    let remote_stats: StatsAnswer = serde_json::from_value(remote_stats).unwrap();
    assert!(
        before.counted.ticks <= remote_stats.counted.ticks
            && remote_stats.counted.ticks <= after.counted.ticks
    );

    // Telemetry at 100 Hz of plant time: 10 ms apart, in order.
    let out = a.remote(
        &a.endpoint,
        OPERATOR,
        &["watch", "telemetry", "--count", "40"],
    );
    assert!(out.status.success(), "{}", out.stderr);
    let rows: Vec<serde_json::Value> = out
        .stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 40);
    let mut steps: Vec<f64> = rows
        .windows(2)
        .map(|w| w[1]["plant_time_s"].as_f64().unwrap() - w[0]["plant_time_s"].as_f64().unwrap())
        .collect();
    steps.sort_by(f64::total_cmp);
    let median = steps[steps.len() / 2];
    assert!(
        (0.0095..=0.0115).contains(&median),
        "median step {median} s"
    );
    assert!(
        rows.iter().all(|r| r["model_generation"] == 1),
        "{}",
        out.stdout
    );

    // A remote swap: refused by default (rig a), refused to a session that does not log in
    // (rig b), done for one that does (rig b), and announced on b's events.
    let coulomb = so("coulomb");
    let refused = a.remote(&a.endpoint, OPERATOR, &["swap", &coulomb]);
    refused.refused(ExitCode::Refused, "[remote] allow");
    let anonymous = b.remote(&b.endpoint, None, &["swap", &coulomb]);
    anonymous.refused(ExitCode::Ipc, "cannot open a zenoh session");
    let wrong = secret_file(b.path(), "wrong-password", "guess\n");
    let login = Some(("operator", wrong.as_str()));
    let guessed = triboctl(
        b.path(),
        &b.desk_args(&b.endpoint, login, &["swap", &coulomb]),
    );
    guessed.ended(ExitCode::Ipc);
    assert_eq!(status(&b.instance).generation, 1);
    assert_eq!(status(&a.instance).generation, 1);

    let secret_b = b.secret();
    let login = Some(("operator", secret_b.as_str()));
    let watcher = Proc::spawn(
        b.path(),
        "events",
        &bin_dir().join("triboctl"),
        &b.desk_args(&b.endpoint, login, &["watch", "events"]),
    );
    wait_for_log(b.path(), "events", "triboctl: watching");
    let done = json(&b.remote(&b.endpoint, OPERATOR, &["swap", &coulomb]));
    assert_eq!(done["generation"], 2, "{done}");
    assert_eq!(status(&b.instance).model.unwrap().name, "coulomb");
    // The daemon's swap and the bridge's word of who sent it, in either order, among
    // whatever else the rig said meanwhile (a stall of this VM: sensor stale, recovered).
    let printed = b.path().join("events.stdout");
    let (swap, sent) = eventually("the swap's two events", WATCHDOG, || {
        let events: Vec<serde_json::Value> = std::fs::read_to_string(&printed)
            .unwrap_or_default()
            .lines()
            // A line still being written is read again on the next look.
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect();
        let swap = events.iter().find(|e| e["kind"] == "swap").cloned();
        let sent = events
            .iter()
            .find(|e| e["kind"] == "remote-command")
            .cloned();
        swap.zip(sent)
    });
    drop(watcher);
    assert_eq!(swap["model_generation"], 2, "{swap}");
    assert!(
        sent["user"] == "operator" && sent["command"] == "swap" && sent["outcome"] == "done",
        "{sent}"
    );
    // A rig is reached through its own bridge: b serves nothing of a's.
    let relayed = a.remote(&b.endpoint, OPERATOR, &["--timeout-ms", "3000", "status"]);
    relayed.refused(ExitCode::Ipc, "no bridge serves");

    // /metrics parses, and its counters move.
    let instance = format!("instance=\"{}\"", b.instance);
    let first = samples(&b.scrape());
    assert_eq!(value(&first, "tribo_up", &instance), 1.0);
    let ticks_before = value(&first, "tribo_ticks_total", &instance);
    eventually("tribo_ticks_total moving", Duration::from_secs(60), || {
        value(&samples(&b.scrape()), "tribo_ticks_total", &instance) > ticks_before
    });
    let now = samples(&b.scrape());
    assert!(value(&now, "tribo_model_generation", "model=\"coulomb\"") >= 2.0);
    assert!(
        value(
            &now,
            "tribo_remote_requests_total",
            "command=\"swap\",outcome=\"served\""
        ) >= 1.0
    );
    assert!(
        value(
            &samples(&a.scrape()),
            "tribo_remote_requests_total",
            "command=\"swap\",outcome=\"refused\""
        ) >= 1.0
    );
    for name in [
        "tribo_deadline_misses_total",
        "tribo_stale_ticks_total",
        "tribo_refused_samples_total",
        "tribo_wake_up_latency_seconds_count",
        "tribo_sensor_to_command_seconds_count",
        "tribo_compute_seconds_count",
    ] {
        assert!(
            now.iter()
                .any(|(n, l, _)| n == name && l.contains(&instance)),
            "no {name}"
        );
    }
    // Latencies are histograms, every value counted in +Inf.
    let count = value(&now, "tribo_sensor_to_command_seconds_count", &instance);
    assert!(count > 0.0);
    let infinite = now
        .iter()
        .find(|(n, l, _)| {
            n == "tribo_sensor_to_command_seconds_bucket"
                && l.contains(&instance)
                && l.contains("le=\"+Inf\"")
        })
        .map(|(_, _, v)| *v);
    assert_eq!(infinite, Some(count), "{now:?}");
    b.shut_down();
    a.shut_down();
}

/// A zenoh session of the test's own, through `rig`'s bridge, logged in as `user`.
fn session_as(rig: &Rig, user: &str) -> zenoh::Session {
    use tribo_remote::session::{Auth, Credentials, Mode, SessionSettings};
    SessionSettings {
        mode: Mode::Client,
        listen: Vec::new(),
        connect: vec![rig.endpoint.clone()],
        multicast_scouting: false,
        gossip: false,
        max_message_bytes: tribo_remote::session::MAX_MESSAGE_BYTES,
        access_control: None,
        tls: None,
        auth: Some(Auth {
            users_file: None,
            credentials: Some(Credentials {
                user: user.into(),
                password: format!("{user}-secret"),
            }),
        }),
        exit_on_connect_failure: true,
    }
    .open()
    .unwrap()
}

#[test]
fn roles_hold_in_zenoh_and_in_the_bridge_and_nobody_else_serves_a_rig() {
    use zenoh::Wait;
    let a = Rig::start("a", &["swap"]);
    let coulomb = so("coulomb");
    // A viewer reads, and cannot swap although [remote] allow lists swap: zenoh drops
    // the query unanswered.
    let viewed = json(&a.remote(&a.endpoint, Some("viewer"), &["status"]));
    assert_eq!(viewed["generation"], 1);
    // A reading command on a command key (the table says who may send it; no list of
    // the bridge's named it).
    let brief = json(&a.remote(&a.endpoint, Some("viewer"), &["status", "--brief"]));
    assert_eq!(
        (&brief["generation"], &brief["model"]),
        (&1.into(), &"stribeck".into()),
        "{brief}"
    );
    let denied = a.remote(
        &a.endpoint,
        Some("viewer"),
        &["--timeout-ms", "3000", "swap", &coulomb],
    );
    assert!(denied.stderr.contains("no answer"), "{}", denied.stderr);
    // Nor under the operator's name: a key names its sender, and zenoh checks it.
    let viewer = session_as(&a, "viewer");
    let swap = serde_json::json!({"command": "swap", "plugin": coulomb}).to_string();
    let forged = tribo_remote::keys::command("a", &a.instance, "swap", "operator");
    let replies = viewer
        .get(&forged)
        .payload(swap.clone())
        .timeout(Duration::from_secs(3))
        .wait()
        .unwrap();
    assert!(replies.recv().is_err(), "a forged key was answered");

    // Another node that declares the rig's keys is never asked: not a user, not a bridge.
    let mut intruders = Vec::new();
    for user in ["operator", "rig-b"] {
        let session = session_as(&a, user);
        let queryables: Vec<_> = [
            tribo_remote::keys::command("a", &a.instance, "*", "*"),
            tribo_remote::keys::of("a", &a.instance, "status"),
        ]
        .into_iter()
        .map(|key| session.declare_queryable(key).wait().unwrap())
        .collect();
        intruders.push((session, queryables));
    }
    let done = json(&a.remote(&a.endpoint, OPERATOR, &["swap", &coulomb]));
    assert_eq!(done["generation"], 2, "{done}");
    let served = json(&a.remote(&a.endpoint, OPERATOR, &["status"]));
    assert_eq!(served["model"]["name"], "coulomb");
    for (_, queryables) in &intruders {
        for q in queryables {
            assert!(q.try_recv().unwrap().is_none(), "an intruder was asked");
        }
    }
    drop(intruders);

    // A remote swap naming a file outside [paths] models is refused and writes nothing.
    let outside = a.path().join("pwned.txt");
    let evil = write(
        a.path(),
        "evil.toml",
        &format!("save_to = {:?}", outside.display().to_string()),
    );
    let out = a.remote(
        &a.endpoint,
        OPERATOR,
        &["swap", &so("neuro_fuzzy"), "--params", &evil],
    );
    out.refused(ExitCode::Refused, "parameter save_to");
    assert!(!outside.exists());
    assert_eq!(status(&a.instance).generation, 2);
    a.shut_down();
}

#[test]
fn a_dead_bridge_or_a_stuck_reader_leaves_the_loop_ticking() {
    let mut a = Rig::start("a", &[]);
    // A remote reader that never reads: stopped, it holds its link open and full.
    let secret = a.secret();
    let login = Some(("operator", secret.as_str()));
    let stuck = Proc::spawn(
        a.path(),
        "stuck",
        &bin_dir().join("triboctl"),
        &a.desk_args(&a.endpoint, login, &["watch", "telemetry"]),
    );
    wait_for_log(a.path(), "stuck", "triboctl: watching");
    stuck.signal("STOP");
    let before = ticks(&a.instance);
    wait_for_ticks(a.path(), &a.instance, before + 2000);
    let served = json(&a.remote(&a.endpoint, OPERATOR, &["status"]));
    assert_eq!(served["generation"], 1);

    // The bridge stuck (stopped): its subscriber queue fills and the daemon counts what it
    // drops. (Stopped, not killed, for this: a dead node's ports are removed by the next
    // process anywhere on the machine that cleans up dead nodes at its start, a parallel
    // test's plant for one, and then nothing is left to drop for.)
    let bridge = a.bridge.take().unwrap();
    bridge.signal("STOP");
    let dropped = |_: &Path, instance: &str| stats(instance).written.telemetry_dropped;
    eventually("telemetry drops counted", Duration::from_secs(60), || {
        dropped(a.path(), &a.instance) > 0
    });
    // Then dead: the loop ticks on.
    bridge.signal("KILL");
    let _ = bridge.wait(Duration::from_secs(30));
    let before = ticks(&a.instance);
    wait_for_ticks(a.path(), &a.instance, before + 1000);
    assert_eq!(status(&a.instance).generation, 1);

    // Restarted, it serves again and the daemon's drops stop growing once it reads.
    a.start_bridge("bridge-again");
    let served = json(&a.remote(&a.endpoint, OPERATOR, &["status"]));
    assert_eq!(served["instance"], a.instance.as_str());
    let out = a.remote(
        &a.endpoint,
        OPERATOR,
        &["watch", "telemetry", "--count", "5"],
    );
    assert!(out.status.success(), "{}", out.stderr);
    stuck.signal("CONT");
    drop(stuck);
    a.shut_down();
}

/// The resident memory of process `pid`, bytes.
fn rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS");
    kb * 1024
}

/// A PromQL query's first value from the Prometheus server at `addr`.
fn promql(addr: &str, query: &str) -> Option<f64> {
    let encoded: String = query
        .bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b == b'_' {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect();
    let body = http_get(addr, &format!("/api/v1/query?query={encoded}"))?;
    let answer: serde_json::Value = serde_json::from_str(&body).ok()?;
    answer["data"]["result"][0]["value"][1]
        .as_str()?
        .parse()
        .ok()
        .filter(|v: &f64| v.is_finite())
}

#[test]
fn metrics_hold_against_slow_and_hostile_clients_and_prometheus_reads_them() {
    let a = Rig::start("a", &[]);
    let bridge_pid = a.bridge.as_ref().unwrap().pid();
    eventually(
        "the bridge's first look at the daemon",
        Duration::from_secs(60),
        || a.scrape().contains("tribo_up"),
    );
    // Slow clients: each sends a byte of its request every 1.5 s.
    let slow: Vec<_> = (0..4)
        .map(|_| {
            let mut stream = TcpStream::connect(&a.metrics).unwrap();
            std::thread::spawn(move || {
                for byte in b"GET /metrics HTTP/1.1\r\n" {
                    if stream.write_all(&[*byte]).is_err() {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(1500));
                }
            })
        })
        .collect();
    // A scrape is answered beside them, at once and whole.
    assert!(a.scrape().contains("tribo_up"));
    // A request line of 64 MiB without an end is refused long before it is read.
    let before = rss_bytes(bridge_pid);
    let mut hostile = TcpStream::connect(&a.metrics).unwrap();
    hostile
        .set_write_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let chunk = vec![b'a'; 64 * 1024];
    let mut sent = hostile.write_all(b"GET /").map(|()| 5usize).unwrap();
    while sent < 64 << 20 {
        match hostile.write(&chunk) {
            Ok(n) => sent += n,
            Err(_) => break,
        }
    }
    assert!(sent < 64 << 20, "the whole 64 MiB line was taken");
    let grown = rss_bytes(bridge_pid).saturating_sub(before);
    assert!(grown < 4 << 20, "the bridge grew by {grown} bytes");
    assert!(a.scrape().contains("tribo_up"));

    // As Prometheus expects: promtool finds nothing to say but that an OpenMetrics
    // counter's samples (`NAME_total`) are not its family's name (`NAME`, which has the
    // help text), which its text-format reader does not know.
    let text = a.scrape();
    let scrape = write(a.path(), "scrape.txt", &text);
    let checked = std::process::Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(std::fs::File::open(&scrape).unwrap())
        .output()
        .expect("promtool (the prometheus package: cargo xtask setup installs it)");
    let said = String::from_utf8_lossy(&checked.stdout).into_owned()
        + &String::from_utf8_lossy(&checked.stderr);
    let counter_form = |line: &str| {
        line.strip_suffix("_total no help text")
            .is_some_and(|family| {
                text.contains(&format!("# TYPE {family} counter\n"))
                    && text.contains(&format!("# HELP {family} "))
            })
    };
    let findings: Vec<&str> = said
        .lines()
        .filter(|l| !l.trim().is_empty() && !counter_form(l))
        .collect();
    assert!(findings.is_empty(), "promtool: {findings:?}\n{text}");

    // A real Prometheus server scraping the bridge.
    let web = format!("127.0.0.1:{}", free_port());
    let config = write(
        a.path(),
        "prometheus.yml",
        &format!(
            "global:\n  scrape_interval: 1s\nscrape_configs:\n  - job_name: tribo\n    static_configs:\n      - targets: [{:?}]\n",
            a.metrics
        ),
    );
    let tsdb = a.path().join("tsdb");
    let server = Proc::spawn(
        a.path(),
        "prometheus",
        Path::new("/usr/bin/prometheus"),
        &[
            &format!("--config.file={config}"),
            &format!("--storage.tsdb.path={}", tsdb.display()),
            &format!("--web.listen-address={web}"),
        ],
    );
    let ticks = |q: &str| promql(&web, q);
    let mut first = None;
    eventually(
        "Prometheus holding tribo_ticks_total",
        Duration::from_secs(120),
        || {
            first = ticks("tribo_ticks_total");
            first.is_some()
        },
    );
    eventually(
        "tribo_ticks_total moving in Prometheus",
        Duration::from_secs(120),
        || ticks("tribo_ticks_total") > first,
    );
    let p99 = "histogram_quantile(0.99, tribo_wake_up_latency_seconds_bucket)";
    let mut seen = None;
    eventually(
        "a p99 of the wake-up latency",
        Duration::from_secs(60),
        || {
            seen = promql(&web, p99);
            seen.is_some_and(|v| v > 0.0)
        },
    );
    // The same buckets: within one bucket of the daemon's own p99.
    let from_prometheus = seen.unwrap() * 1e9;
    let own = stats(&a.instance).wake_up_p99_ns as f64;
    let bounds = tribo_protocol::control::LATENCY_BUCKETS_NS;
    let bucket = |ns: f64| {
        bounds
            .iter()
            .position(|&b| ns <= b as f64)
            .unwrap_or(bounds.len())
    };
    assert!(
        bucket(from_prometheus).abs_diff(bucket(own)) <= 1,
        "Prometheus p99 {from_prometheus} ns, stats {own} ns"
    );
    server.signal("TERM");
    drop(server);
    for thread in slow {
        let _ = thread.join();
    }
    a.shut_down();
}

/// A CA and, signed by it, a certificate for `names` (with its key), as PEM files in
/// `dir` named `tag.crt` and `tag.key`; the CA as `tag-ca.crt`.
fn certificates(dir: &Path, tag: &str, leaves: &[(&str, &[&str])]) -> String {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair, KeyUsagePurpose,
    };
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, format!("{tag} lab CA"));
    ca.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    let ca_key = KeyPair::generate().unwrap();
    let ca_cert = ca.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca, ca_key);
    for (name, alt_names) in leaves {
        let alt: Vec<String> = alt_names.iter().map(|s| (*s).to_owned()).collect();
        let mut params = CertificateParams::new(alt).unwrap();
        params.distinguished_name.push(DnType::CommonName, *name);
        let key = KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &issuer).unwrap();
        write(dir, &format!("{name}.crt"), &cert.pem());
        secret_file(dir, &format!("{name}.key"), &key.serialize_pem());
    }
    write(dir, &format!("{tag}-ca.crt"), &ca_cert.pem())
}

#[test]
fn a_tls_link_takes_only_desks_with_a_certificate_of_the_labs_ca() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("tls");
    let (plant, daemon) = running_pair(dir.path(), &instance, Toml::new());
    let d = dir.path();
    let ca = certificates(
        d,
        "lab",
        &[("rig-tls", &["localhost"]), ("desk", &["desk.lab"])],
    );
    let other_ca = certificates(d, "other", &[("stranger", &["stranger.lab"])]);
    let users = secret_file(
        d,
        "zenoh-users",
        "operator:operator-secret\nrig-tls:rig-secret\n",
    );
    let roles = write(
        d,
        "roles.toml",
        "operator = [\"operator\"]\nbridge = [\"rig-tls\"]\n",
    );
    let own = secret_file(d, "own-password", "rig-secret\n");
    let password = secret_file(d, "desk-password", "operator-secret\n");
    let endpoint = format!("tls/localhost:{}", free_port());
    let path = |name: &str| d.join(name).display().to_string();
    write(
        d,
        "bridge.toml",
        &Toml::new()
            .set("bridge.rig", "tls")
            .set("bridge.instances", [&instance])
            .set("zenoh.listen", [&endpoint])
            .set("zenoh.tls.root_ca_certificate", &ca)
            .set("zenoh.tls.listen_certificate", path("rig-tls.crt"))
            .set("zenoh.tls.listen_private_key", path("rig-tls.key"))
            .set("zenoh.tls.mutual", true)
            .set("zenoh.auth.users_file", &users)
            .set("zenoh.auth.roles_file", &roles)
            .set("zenoh.auth.user", "rig-tls")
            .set("zenoh.auth.password_file", &own)
            .set("metrics.listen", "")
            .set("foxglove.listen", "")
            .text(),
    );
    let bridge = Proc::spawn_env(
        d,
        "bridge",
        &bin_dir().join("tribo-bridge"),
        &["bridge.toml"],
        &[("RUST_LOG", "info")],
    );
    wait_for_log(d, "bridge", "bridge serving");
    let desk = |extra: &[&str]| {
        let mut args = vec![
            "--remote",
            &endpoint,
            "--rig",
            "tls",
            "--instance",
            &instance,
            "--user",
            "operator",
            "--password-file",
            &password,
            "--json",
        ];
        args.extend_from_slice(extra);
        args.push("status");
        triboctl(d, &args)
    };
    let (desk_cert, desk_key, stranger_cert, stranger_key) = (
        path("desk.crt"),
        path("desk.key"),
        path("stranger.crt"),
        path("stranger.key"),
    );
    let served = desk(&["--ca", &ca, "--cert", &desk_cert, "--key", &desk_key]);
    assert!(served.status.success(), "{}", served.stderr);
    assert_eq!(json(&served)["instance"], instance.as_str());
    // No certificate, a stranger's, or the wrong CA: no session.
    for extra in [
        vec!["--ca", ca.as_str()],
        vec![
            "--ca",
            &ca,
            "--cert",
            &stranger_cert,
            "--key",
            &stranger_key,
        ],
        vec!["--ca", &other_ca, "--cert", &desk_cert, "--key", &desk_key],
    ] {
        let out = desk(&extra);
        out.ended(ExitCode::Ipc);
    }
    // A tls/ endpoint without the lab's CA is the operator's mistake.
    let out = desk(&[]);
    out.refused(ExitCode::Usage, "--ca");
    stop(bridge);
    stop(daemon);
    stop(plant);
}

#[test]
fn a_long_swap_holds_no_status_more_commands_than_the_queue_are_busy_and_cancel_ends_it() {
    let a = Rig::start("a", &["swap"]);
    let secret = a.secret();
    let login = Some(("operator", secret.as_str()));
    let ctl = bin_dir().join("triboctl");
    let swap = |name: &str, shadow: &str| {
        Proc::spawn(
            a.path(),
            name,
            &ctl,
            &a.desk_args(
                &a.endpoint,
                login,
                &[
                    "--timeout-ms",
                    "300000",
                    "swap",
                    &so("stribeck"),
                    "--shadow",
                    shadow,
                ],
            ),
        )
    };
    // A shadow trial of 30 s of ticks holds the daemon's control thread that long.
    let mut long = swap("long", "30000");
    wait_for_log(a.path(), "daemon", "swap requested");
    // Remote status is answered meanwhile (from the bridge's latest look).
    let during = json(&a.remote(&a.endpoint, OPERATOR, &["status"]));
    assert_eq!(during["instance"], a.instance.as_str());
    assert!(long.is_running(), "the status waited for the swap");
    // Four more: two wait in the bridge's queue, the others are answered busy at once.
    let mut more: Vec<Proc> = (0..4).map(|i| swap(&format!("more-{i}"), "10")).collect();
    eventually("two answered at once", Duration::from_secs(120), || {
        more.iter_mut()
            .map(|p| !p.is_running())
            .filter(|done| *done)
            .count()
            >= 2
    });
    // A cancel never waits behind them: the long swap ends, refused as cancelled.
    let cancelled = json(&a.remote(&a.endpoint, OPERATOR, &["swap", "--cancel"]));
    assert_eq!(cancelled["cancelled"], "swap", "{cancelled}");
    let long = long.wait(Duration::from_secs(120));
    long.refused(ExitCode::Refused, "cancelled by the operator");
    let ends: Vec<Finished> = more
        .into_iter()
        .map(|p| p.wait(Duration::from_secs(180)))
        .collect();
    let busy = ends.iter().filter(|e| e.stderr.contains("busy:")).count();
    assert!(busy >= 2, "{ends:?}");
    for end in &ends {
        assert!(
            end.status.success() || (end.is(ExitCode::Busy) && end.stderr.contains("busy:")),
            "{}",
            end.stderr
        );
    }
    a.shut_down();
}
