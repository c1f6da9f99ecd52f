//! Running as a service: systemd's notification protocol against a real socket, and the
//! faults a rig service must survive, each through real processes.

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::time::{Duration, Instant};

use tribo_tests::*;

/// A notify socket like systemd's: what `tribod` sends, with when it arrived.
struct NotifySocket {
    socket: UnixDatagram,
    path: String,
}

impl NotifySocket {
    fn bind(dir: &Path) -> Self {
        let path = dir.join("notify.sock");
        let socket = UnixDatagram::bind(&path).unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        Self {
            socket,
            path: path.display().to_string(),
        }
    }

    /// Every message received for `how_long`, with its arrival time.
    fn collect(&self, how_long: Duration) -> Vec<(Instant, String)> {
        let end = Instant::now() + how_long;
        let mut out = Vec::new();
        let mut buf = [0u8; 4096];
        while Instant::now() < end {
            if let Ok(n) = self.socket.recv(&mut buf) {
                out.push((
                    Instant::now(),
                    String::from_utf8_lossy(&buf[..n]).into_owned(),
                ));
            }
        }
        out
    }
}

#[test]
fn systemd_hears_ready_watchdog_pings_and_their_end_when_the_loop_stalls() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("notify");
    let notify = NotifySocket::bind(dir.path());
    let _plant = Proc::spawn(
        dir.path(),
        "plant",
        &tribo_plant(),
        &[&write(
            dir.path(),
            "plant.toml",
            &plant_config(&instance, 600.0, "mode = \"realtime\""),
        )],
    );
    // The model stalls the loop from its 1500th call on: 5 s inside one estimate.
    let so = plugin("test_misbehave").display().to_string();
    let daemon = Proc::spawn_env(
        dir.path(),
        "daemon",
        &tribod(),
        &[&write(
            dir.path(),
            "daemon.toml",
            &daemon_config(
                &instance,
                &format!(
                    "[loop]\nmode = \"realtime\"\nmax_sensor_age_ms = 50\n[friction_model]\nplugin = {so:?}\n[friction_model.params]\nsleep_after_calls = 1500\nsleep_us = 5000000"
                ),
            ),
        )],
        &[
            ("NOTIFY_SOCKET", notify.path.as_str()),
            ("WATCHDOG_USEC", "200000"),
        ],
    );
    let started = Instant::now();
    let messages = notify.collect(Duration::from_secs(6));
    let ready = messages
        .iter()
        .position(|(_, m)| m.contains("READY=1"))
        .unwrap_or_else(|| panic!("no READY=1 in {messages:?}"));
    // READY comes once the services exist: the control service answers by then.
    assert!(
        json(&triboctl(
            dir.path(),
            &["--instance", &instance, "--json", "status"]
        ))
        .is_object()
    );
    let pings: Vec<Instant> = messages
        .iter()
        .filter(|(_, m)| m.contains("WATCHDOG=1"))
        .map(|(t, _)| *t)
        .collect();
    assert!(
        messages[..ready]
            .iter()
            .all(|(_, m)| !m.contains("WATCHDOG=1")),
        "a ping before READY: {messages:?}"
    );
    // Pings every 100 ms while the loop runs (the first ~1.5 s)...
    assert!(pings.len() >= 5, "{} pings: {messages:?}", pings.len());
    // ...and none from a little after the stall began until the collection ended.
    let last = *pings.last().unwrap();
    assert!(
        last.duration_since(started) < Duration::from_secs(3),
        "pings went on for {:?}, into the stall",
        last.duration_since(started)
    );
    let statuses = messages
        .iter()
        .filter(|(_, m)| m.contains("STATUS=ticks "))
        .count();
    assert!(statuses >= 1, "no STATUS= line: {messages:?}");
    daemon.signal("KILL");
}

#[test]
fn stopping_is_sent_on_sigterm() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("notify-stop");
    let notify = NotifySocket::bind(dir.path());
    let _plant = Proc::spawn(
        dir.path(),
        "plant",
        &tribo_plant(),
        &[&write(
            dir.path(),
            "plant.toml",
            &plant_config(&instance, 600.0, "mode = \"realtime\""),
        )],
    );
    let daemon = Proc::spawn_env(
        dir.path(),
        "daemon",
        &tribod(),
        &[&write(
            dir.path(),
            "daemon.toml",
            &daemon_config(
                &instance,
                "[loop]\nmode = \"realtime\"\nmax_sensor_age_ms = 50",
            ),
        )],
        &[("NOTIFY_SOCKET", notify.path.as_str())],
    );
    let early = notify.collect(Duration::from_millis(1500));
    assert!(
        early.iter().any(|(_, m)| m.contains("READY=1")),
        "{early:?}"
    );
    // No WATCHDOG_USEC: no pings.
    assert!(early.iter().all(|(_, m)| !m.contains("WATCHDOG=1")));
    daemon.signal("TERM");
    let late = notify.collect(Duration::from_millis(1500));
    assert!(
        late.iter().any(|(_, m)| m.contains("STOPPING=1")),
        "{late:?}"
    );
    assert!(daemon.wait(Duration::from_secs(20)).status.success());
}

/// A realtime daemon config on `instance` with a trace, stale after 5 periods (5 ms).
fn realtime_daemon(instance: &str, extra: &str) -> String {
    daemon_config(
        instance,
        &format!(
            "[loop]\nmode = \"realtime\"\nmax_sensor_age_ms = 5.0\n[friction_model]\nplugin = {:?}\n[trace]\npath = \"daemon.csv\"\n{extra}",
            plugin("stribeck").display().to_string()
        ),
    )
}

fn spawn_plant(dir: &Path, instance: &str, name: &str) -> Proc {
    let cfg = write(
        dir,
        &format!("{name}.toml"),
        &plant_config(instance, 600.0, "mode = \"realtime\""),
    );
    Proc::spawn(
        dir,
        name,
        &tribo_plant(),
        &[&cfg, "--trace", &format!("{name}.csv")],
    )
}

fn stats_of(dir: &Path, instance: &str) -> serde_json::Value {
    json(&triboctl(dir, &["--instance", instance, "--json", "stats"]))
}

fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(20);
    while !done() {
        assert!(Instant::now() < deadline, "never saw {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Starts a plant and a daemon with `sensor_recovery`, kills the plant mid-run once the
/// daemon's sensor fault latched, and starts another plant.
fn plant_dies_and_comes_back(recovery: &str) -> (TempDir, String, Proc, Proc) {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance(&format!("plant-dies-{recovery}"));
    let plant = spawn_plant(dir.path(), &instance, "plant");
    let daemon_cfg = write(
        dir.path(),
        "daemon.toml",
        &realtime_daemon(
            &instance,
            &format!("[faults]\nsensor_recovery = \"{recovery}\""),
        ),
    );
    let daemon = Proc::spawn(dir.path(), "daemon", &tribod(), &[&daemon_cfg]);
    wait_until("the loop ticking", || {
        let out = triboctl(dir.path(), &["--instance", &instance, "--json", "stats"]);
        out.status.success() && json(&out)["ticks"].as_u64().unwrap() > 1000
    });
    plant.signal("KILL");
    let _ = plant.wait(Duration::from_secs(10));
    wait_until("the sensor fault", || {
        stats_of(dir.path(), &instance)["sensor_fault"] == true
    });
    std::thread::sleep(Duration::from_millis(300));
    let again = spawn_plant(dir.path(), &instance, "plant2");
    (dir, instance, daemon, again)
}

#[test]
fn the_plant_dies_the_daemon_commands_zero_and_resumes_when_it_is_back() {
    let (dir, instance, daemon, _plant) = plant_dies_and_comes_back("automatic");
    wait_until("automatic recovery", || {
        let s = stats_of(dir.path(), &instance);
        s["sensor_fault"] == false && s["plant_restarts"] == 1
    });
    let s = stats_of(dir.path(), &instance);
    assert_eq!(s["sensor_faults"], 1);
    std::thread::sleep(Duration::from_millis(300));
    daemon.signal("TERM");
    let out = daemon.wait(Duration::from_secs(20));
    assert!(out.status.success(), "{}", out.stderr);
    assert_eq!(
        out.stderr.matches("sensor fault latched").count(),
        1,
        "{}",
        out.stderr
    );

    let trace = Trace::read(&dir.path().join("daemon.csv"));
    let seq = trace.column("sensor_sequence");
    let flags = trace.column("flags");
    let force = trace.column("force_n");
    // The first stale row: how many ticks after the last new sample of the dead plant.
    let first_stale = flags
        .iter()
        .position(|&f| f as u32 & 4 != 0)
        .expect("stale rows");
    let last_new = (1..first_stale)
        .rev()
        .find(|&i| seq[i] != seq[i - 1])
        .unwrap();
    let periods = first_stale - last_new;
    eprintln!("sensor stale detected {periods} periods after the plant's last sample");
    assert!(
        (4..=7).contains(&periods),
        "detected after {periods} periods"
    );
    // Zero force for every stale row, control again after.
    let stale: Vec<usize> = (0..flags.len())
        .filter(|&i| flags[i] as u32 & 4 != 0)
        .collect();
    assert!(stale.iter().all(|&i| force[i] == 0.0));
    let resumed = *stale.last().unwrap() + 1;
    assert!(resumed < force.len() && force[resumed..].iter().any(|&f| f != 0.0));
}

#[test]
fn with_manual_recovery_the_fault_stays_until_fault_reset() {
    let (dir, instance, daemon, _plant) = plant_dies_and_comes_back("manual");
    wait_until("the new plant's samples", || {
        stats_of(dir.path(), &instance)["plant_restarts"] == 1
    });
    std::thread::sleep(Duration::from_millis(500));
    let before = stats_of(dir.path(), &instance);
    assert_eq!(before["sensor_fault"], true, "{before}");
    let status = json(&triboctl(
        dir.path(),
        &["--instance", &instance, "--json", "status"],
    ));
    assert_eq!(status["sensor_fault"], true);
    let reset = json(&triboctl(
        dir.path(),
        &["--instance", &instance, "--json", "fault", "reset"],
    ));
    assert_eq!(reset["sensor_fault_cleared"], true, "{reset}");
    let after = stats_of(dir.path(), &instance);
    assert_eq!(after["sensor_fault"], false);
    // Nothing left to reset.
    let again = triboctl(dir.path(), &["--instance", &instance, "fault", "reset"]);
    assert_eq!(again.code(), Some(1));
    std::thread::sleep(Duration::from_millis(300));
    let stale_then = count_stale(&after);
    let later = stats_of(dir.path(), &instance);
    assert_eq!(
        count_stale(&later),
        stale_then,
        "still stale after the reset"
    );
    daemon.signal("TERM");
    assert!(daemon.wait(Duration::from_secs(20)).status.success());
}

fn count_stale(v: &serde_json::Value) -> u64 {
    v["stale_ticks"].as_u64().unwrap()
}

#[test]
fn the_daemon_dies_the_plant_applies_zero_and_a_new_daemon_takes_over() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("daemon-dies");
    let plant = spawn_plant(dir.path(), &instance, "plant");
    let cfg = write(dir.path(), "daemon.toml", &realtime_daemon(&instance, ""));
    let first = Proc::spawn(dir.path(), "daemon1", &tribod(), &[&cfg]);
    wait_until("the first daemon ticking", || {
        let out = triboctl(dir.path(), &["--instance", &instance, "--json", "stats"]);
        out.status.success() && json(&out)["ticks"].as_u64().unwrap() > 1000
    });
    first.signal("KILL");
    let _ = first.wait(Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(500));
    let second = Proc::spawn(dir.path(), "daemon2", &tribod(), &[&cfg]);
    wait_until("the second daemon ticking", || {
        let out = triboctl(dir.path(), &["--instance", &instance, "--json", "stats"]);
        out.status.success() && json(&out)["ticks"].as_u64().unwrap() > 500
    });
    second.signal("TERM");
    let out = second.wait(Duration::from_secs(20));
    assert!(out.status.success(), "{}", out.stderr);
    plant.signal("TERM");
    let _ = plant.wait(Duration::from_secs(20));

    // The plant's ground truth: zero force from a few periods after the kill until the
    // second daemon answered, then control again.
    let trace = Trace::read(&dir.path().join("plant.csv"));
    let stale = trace.column("actuator_stale");
    let force = trace.column("force_n");
    let start = stale
        .iter()
        .position(|&s| s == 0.0)
        .expect("a controlled period");
    // The longest stale stretch between control periods is the daemon's absence (a VM
    // stall may add a short one).
    let mut runs = Vec::new();
    let mut i = start;
    while i < stale.len() {
        if stale[i] == 1.0 {
            // The stretch after the second daemon stopped never ends: not counted.
            let Some(end) = (i..stale.len()).find(|&j| stale[j] == 0.0) else {
                break;
            };
            runs.push((i, end));
            i = end;
        } else {
            i += 1;
        }
    }
    let (gap_start, gap_end) = runs
        .into_iter()
        .max_by_key(|(a, b)| b - a)
        .expect("a stale stretch");
    assert!(
        gap_end - gap_start > 300,
        "stale for {} periods only",
        gap_end - gap_start
    );
    assert!(force[gap_start..gap_end].iter().all(|&f| f == 0.0));
    // The force held before the stretch: at most the plant's stale_after_periods (3).
    let held = (0..gap_start)
        .rev()
        .take_while(|&i| force[i] == force[gap_start - 1])
        .count();
    eprintln!(
        "daemon killed: the plant held the last command {held} periods, then zero force for {} periods until the new daemon",
        gap_end - gap_start
    );
    assert!(held <= 4, "the last command was held for {held} periods");
}
