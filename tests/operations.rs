//! Running as a service: systemd's notification protocol against a real socket, and the
//! faults a rig service must survive, each through real processes.

use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::time::{Duration, Instant};

use tribo_tests::*;

/// The realtime tests of this file take turns: two plant-daemon pairs at once on a 2-core
/// machine would measure each other's scheduling.
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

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

    /// Messages with their arrival times, until `done` says the ones so far are enough
    /// (panics after `watchdog`).
    fn collect_until(
        &self,
        watchdog: Duration,
        mut done: impl FnMut(&[(Instant, String)]) -> bool,
    ) -> Vec<(Instant, String)> {
        let end = Instant::now() + watchdog;
        let mut out = Vec::new();
        let mut buf = [0u8; 4096];
        while !done(&out) {
            assert!(Instant::now() < end, "after {watchdog:?}: {out:?}");
            if let Ok(n) = self.socket.recv(&mut buf) {
                out.push((
                    Instant::now(),
                    String::from_utf8_lossy(&buf[..n]).into_owned(),
                ));
            }
        }
        out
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
    let _serial = serial();
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("notify");
    let notify = NotifySocket::bind(dir.path());
    let _plant = spawn_realtime_plant(dir.path(), &instance, "plant");
    // The model stalls the loop after its 1500th call: a minute inside one estimate. The
    // supervisor would end the process first; here it waits ten minutes, so the pings'
    // end can be seen on its own.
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
                Toml::new()
                    .set("loop.mode", "realtime")
                    .set("loop.max_sensor_age_ms", 50.0)
                    .set("friction_model.plugin", &so)
                    .set("friction_model.params.sleep_after_calls", 1500)
                    .set("friction_model.params.sleep_us", 60_000_000)
                    .set("faults.loop_stall_ms", 600_000),
            ),
        )],
        &[
            ("NOTIFY_SOCKET", notify.path.as_str()),
            ("WATCHDOG_USEC", "200000"),
        ],
    );
    // Until the pings have stopped for 3 s (15 watchdog periods) while STATUS lines went on:
    // the daemon is alive and withholds the pings because the loop no longer moves.
    let is_ping = |m: &str| m.contains("WATCHDOG=1");
    let messages = notify.collect_until(Duration::from_secs(60), |m| {
        let Some(last) = m.iter().rposition(|(_, m)| is_ping(m)) else {
            return false;
        };
        let statuses_since = m[last..]
            .iter()
            .filter(|(_, m)| m.contains("STATUS=ticks "))
            .count();
        m[last].0.elapsed() >= Duration::from_secs(3) && statuses_since >= 2
    });
    let ready = messages
        .iter()
        .position(|(_, m)| m.contains("READY=1"))
        .unwrap_or_else(|| panic!("no READY=1 in {messages:?}"));
    // READY comes once the services exist: the control service answers by then, and says
    // the loop is stuck in the call after the model's 1500th.
    Client::connect(&instance)
        .expect("the control service is up at READY")
        .status();
    let ticks = ticks(&instance);
    assert!(ticks <= 1500, "{ticks} ticks: the loop was not stuck");
    assert!(
        messages[..ready].iter().all(|(_, m)| !is_ping(m)),
        "a ping before READY: {messages:?}"
    );
    // Pings every 100 ms while the loop ran (its first 1500 ticks).
    let pings = messages.iter().filter(|(_, m)| is_ping(m)).count();
    assert!(pings >= 5, "{pings} pings: {messages:?}");
    let statuses = messages
        .iter()
        .filter(|(_, m)| m.contains("STATUS=ticks "))
        .count();
    assert!(statuses >= 1, "no STATUS= line: {messages:?}");
    daemon.signal("KILL");
}

#[test]
fn stopping_is_sent_on_sigterm() {
    let _serial = serial();
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("notify-stop");
    let notify = NotifySocket::bind(dir.path());
    let _plant = spawn_realtime_plant(dir.path(), &instance, "plant");
    let daemon = Proc::spawn_env(
        dir.path(),
        "daemon",
        &tribod(),
        &[&write(
            dir.path(),
            "daemon.toml",
            &daemon_config(
                &instance,
                Toml::new()
                    .set("loop.mode", "realtime")
                    .set("loop.max_sensor_age_ms", 50.0),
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
fn realtime_daemon(instance: &str, extra: Toml) -> String {
    realtime_daemon_aged(instance, 5.0, extra)
}

/// [`realtime_daemon`], stale after `age_ms`.
fn realtime_daemon_aged(instance: &str, age_ms: f64, extra: Toml) -> String {
    daemon_config(
        instance,
        Toml::new()
            .set("loop.mode", "realtime")
            .set("loop.max_sensor_age_ms", age_ms)
            .model("stribeck")
            .traced("daemon.csv")
            .with(extra),
    )
}

/// Starts a plant and a daemon with `sensor_recovery` (stale after `age_ms`), kills the
/// plant mid-run, waits for the daemon's sensor fault, and starts another plant.
fn plant_dies_and_comes_back(recovery: &str, age_ms: f64) -> (TempDir, String, Proc, Proc) {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance(&format!("plant-dies-{recovery}"));
    let plant = spawn_realtime_plant(dir.path(), &instance, "plant");
    let daemon_cfg = write(
        dir.path(),
        "daemon.toml",
        &realtime_daemon_aged(
            &instance,
            age_ms,
            Toml::new().set("faults.sensor_recovery", recovery),
        ),
    );
    let daemon = Proc::spawn(
        dir.path(),
        "daemon",
        &tribod(),
        &[&daemon_cfg, "--summary-json", "summary.json"],
    );
    wait_for_ticks(dir.path(), &instance, 1001);
    plant.signal("KILL");
    let _ = plant.wait(Duration::from_secs(10));
    let faulted = eventually("the sensor fault", WATCHDOG, || {
        Some(stats(&instance)).filter(|s| s.sensor_fault)
    });
    // A stale stretch of 300 ticks before the new plant.
    eventually("300 stale ticks", WATCHDOG, || {
        stats(&instance).counted.stale_ticks >= faulted.counted.stale_ticks + 300
    });
    let again = spawn_realtime_plant(dir.path(), &instance, "plant2");
    (dir, instance, daemon, again)
}

#[test]
fn the_plant_dies_the_daemon_commands_zero_and_resumes_when_it_is_back() {
    let _serial = serial();
    let (dir, instance, daemon, _plant) = plant_dies_and_comes_back("automatic", 5.0);
    eventually("automatic recovery", WATCHDOG, || {
        let s = stats(&instance);
        !s.sensor_fault && s.counted.plant_restarts == 1
    });
    // Controlled again for 300 ticks.
    wait_for_ticks(dir.path(), &instance, ticks(&instance) + 300);
    daemon.signal("TERM");
    let out = daemon.wait(Duration::from_secs(20));
    assert!(out.status.success(), "{}", out.stderr);
    // Each sensor fault is logged once (a stall of this VM past the 5 ms may add one).
    let summary = read_json(&dir.path().join("summary.json"));
    let faults = summary["sensor_faults"].as_u64().unwrap();
    assert!(faults >= 1);
    assert_eq!(
        out.stderr.matches("sensor fault latched").count() as u64,
        faults,
        "{}",
        out.stderr
    );

    let trace = Trace::read(&dir.path().join("daemon.csv"));
    let seq = trace.column("sensor_sequence");
    let flags = trace.column("flags");
    let force = trace.column("force_n");
    // The stale stretch the kill caused is the last one before the new plant's first
    // sample (its sequence starts over); a stall of this VM may have caused an earlier one.
    let stale_row = |i: usize| flags[i] as u32 & 4 != 0;
    let restart = (1..seq.len())
        .find(|&i| seq[i] < seq[i - 1])
        .expect("the new plant's samples");
    let mut first_stale = (0..restart)
        .rev()
        .find(|&i| stale_row(i))
        .expect("stale rows");
    while first_stale > 0 && stale_row(first_stale - 1) {
        first_stale -= 1;
    }
    let last_new = (1..first_stale)
        .rev()
        .find(|&i| seq[i] != seq[i - 1])
        .unwrap();
    let periods = first_stale - last_new;
    eprintln!("sensor stale detected {periods} periods after the plant's last sample");
    // Never later than the 5 ms age allows, with two periods of jitter (fewer rows when a
    // stall of the VM skipped releases meanwhile).
    assert!(
        (1..=7).contains(&periods),
        "detected after {periods} periods"
    );
    // Zero force for every stale row, control again after.
    let stale: Vec<usize> = (0..flags.len())
        .filter(|&i| flags[i] as u32 & 4 != 0)
        .collect();
    assert!(stale.iter().all(|&i| force[i] == 0.0));
    // Control again after the kill's stale stretch: from the new plant's first fresh
    // sample on (a stall of this VM just before the stop may add a stretch at the end).
    let resumed = (restart..flags.len())
        .find(|&i| !stale_row(i))
        .expect("fresh rows after the restart");
    assert!(force[resumed..].iter().any(|&f| f != 0.0));
}

#[test]
fn with_manual_recovery_the_fault_stays_until_fault_reset() {
    let _serial = serial();
    // Stale after 50 ms: a stall of this VM must not latch a second fault after the reset.
    let (dir, instance, daemon, _plant) = plant_dies_and_comes_back("manual", 50.0);
    eventually("the new plant's samples", WATCHDOG, || {
        stats(&instance).counted.plant_restarts == 1
    });
    // 500 ticks of the new plant's samples: the fault stays, unasked.
    wait_for_ticks(dir.path(), &instance, ticks(&instance) + 500);
    let before = stats(&instance);
    assert!(before.sensor_fault, "{before:?}");
    let status = status(&instance);
    assert!(status.sensor_fault);
    let reset = json(&triboctl(
        dir.path(),
        &["--instance", &instance, "--json", "fault", "reset"],
    ));
    assert_eq!(reset["sensor_fault_cleared"], true, "{reset}");
    let after = stats(&instance);
    assert!(!after.sensor_fault);
    // Nothing left to reset.
    let again = triboctl(dir.path(), &["--instance", &instance, "fault", "reset"]);
    again.ended(ExitCode::Refused);
    // Controlled again: the ticks after the reset are fresh. A stall of the host past the
    // 50 ms age may latch a new fault (which stays until its own reset); only then may
    // stale ticks follow.
    let at = after.counted.ticks;
    wait_for_ticks(dir.path(), &instance, at + 500);
    let later = stats(&instance);
    assert!(
        later.counted.stale_ticks == after.counted.stale_ticks
            || later.counted.sensor_faults > after.counted.sensor_faults,
        "stale ticks after the reset without a new fault: {after:?} then {later:?}"
    );
    daemon.signal("TERM");
    assert!(daemon.wait(Duration::from_secs(20)).status.success());
}

#[test]
fn the_daemon_dies_the_plant_applies_zero_and_a_new_daemon_takes_over() {
    let _serial = serial();
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("daemon-dies");
    let plant = spawn_realtime_plant(dir.path(), &instance, "plant");
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &realtime_daemon(&instance, Toml::new()),
    );
    let first = Proc::spawn(dir.path(), "daemon1", &tribod(), &[&cfg]);
    wait_for_ticks(dir.path(), &instance, 1001);
    first.signal("KILL");
    let _ = first.wait(Duration::from_secs(10));
    // A second without a daemon: hundreds of the plant's periods however the host stalls.
    std::thread::sleep(Duration::from_millis(1000));
    let second = Proc::spawn(dir.path(), "daemon2", &tribod(), &[&cfg]);
    wait_for_ticks(dir.path(), &instance, 501);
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

#[test]
fn sigkill_at_any_moment_of_start_up_never_wedges_the_next_start() {
    let _serial = serial();
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("startup-kill");
    // PD only: the daemon creates its services a few milliseconds in.
    let daemon_cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(
            &instance,
            Toml::new()
                .set("loop.mode", "realtime")
                .set("loop.max_sensor_age_ms", 5.0),
        ),
    );
    let plant_cfg = write(
        dir.path(),
        "plant.toml",
        &plant_config(&instance, 600.0, Toml::new().set("run.mode", "realtime")),
    );
    // Kills at random microseconds 0 to 30 ms into start-up, daemon and plant
    // alternately, so that some land inside iceoryx2's creation of a service: between
    // creating a file or segment and finishing it. The seed is printed; a failure names it.
    let seed = std::env::var("TRIBO_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| u64::from(std::process::id()) ^ 0x9e37_79b9_7f4a_7c15);
    eprintln!("kill points from seed {seed} (TRIBO_KILL_SEED={seed} repeats them)");
    let mut state = seed;
    let mut next_us = || {
        // xorshift64: a reproducible sequence without a dependency.
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state % 30_000
    };
    let mut kills = Vec::new();
    for round in 0..60u64 {
        let (program, cfg) = if round % 2 == 0 {
            (tribod(), &daemon_cfg)
        } else {
            (tribo_plant(), &plant_cfg)
        };
        let at_us = next_us();
        kills.push(at_us);
        let p = Proc::spawn(dir.path(), &format!("killed-{round}"), &program, &[cfg]);
        std::thread::sleep(Duration::from_micros(at_us));
        p.signal("KILL");
        let _ = p.wait(Duration::from_secs(10));
    }
    eprintln!("killed at {kills:?} us");
    let plant = Proc::spawn(dir.path(), "plant", &tribo_plant(), &[&plant_cfg]);
    let daemon = Proc::spawn(dir.path(), "daemon", &tribod(), &[&daemon_cfg]);
    wait_for_ticks(dir.path(), &instance, 201);
    daemon.signal("TERM");
    plant.signal("TERM");
    let out = daemon.wait(Duration::from_secs(20));
    assert!(out.status.success(), "{}", out.stderr);
    let plant_out = plant.wait(Duration::from_secs(20));
    let removed: Vec<&str> = out
        .stderr
        .lines()
        .chain(plant_out.stderr.lines())
        .filter(|l| l.contains("start-up cleanup removed unfinished"))
        .collect();
    eprintln!("start-up cleanup of unfinished services: {removed:#?}");
}

#[test]
fn sigterm_at_any_moment_stops_cleanly_and_leaves_nothing_behind() {
    let _serial = serial();
    for delay_ms in [0u64, 2, 5, 10, 20, 40, 80, 160, 320] {
        let dir = TempDir::new().unwrap();
        let instance = unique_instance(&format!("sigterm-{delay_ms}"));
        // No plant: the daemon is alone on its services, so "nothing left" is checkable.
        let cfg = write(
            dir.path(),
            "daemon.toml",
            &realtime_daemon(&instance, Toml::new()),
        );
        let daemon = Proc::spawn(
            dir.path(),
            "daemon",
            &tribod(),
            &[&cfg, "--summary-json", "summary.json"],
        );
        std::thread::sleep(Duration::from_millis(delay_ms));
        daemon.signal("TERM");
        let out = daemon.wait(Duration::from_secs(20));
        // Before its handler is installed (the first milliseconds, more on a loaded host)
        // SIGTERM ends the process as the default action does. The handler comes before
        // anything is created or logged, so such a process has said nothing and left
        // nothing.
        let by_signal = out.code().is_none();
        assert!(
            out.status.success() || (by_signal && out.stderr.is_empty()),
            "SIGTERM after {delay_ms} ms: {:?}\n{}",
            out.status,
            out.stderr
        );
        if out.status.success() {
            let summary = read_json(&dir.path().join("summary.json"));
            assert_eq!(summary["ticks"], 0);
            let trace = std::fs::read_to_string(dir.path().join("daemon.csv")).unwrap();
            assert!(trace.starts_with("time_s,"), "SIGTERM after {delay_ms} ms");
        }
        let left = tribo_rt::ipc::existing_services(&instance).unwrap();
        assert!(left.is_empty(), "SIGTERM after {delay_ms} ms left {left:?}");
    }
}

#[test]
fn sigterm_mid_run_flushes_every_trace_row() {
    let _serial = serial();
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("sigterm-run");
    let _plant = spawn_realtime_plant(dir.path(), &instance, "plant");
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &realtime_daemon(&instance, Toml::new()),
    );
    for (n, signal) in ["TERM", "INT"].iter().enumerate() {
        let daemon = Proc::spawn(
            dir.path(),
            &format!("daemon-{n}"),
            &tribod(),
            &[&cfg, "--summary-json", "summary.json"],
        );
        wait_for_ticks(dir.path(), &instance, 301 + 97 * n as u64);
        daemon.signal(signal);
        let out = daemon.wait(Duration::from_secs(20));
        assert!(out.status.success(), "SIG{signal}: {}", out.stderr);
        let summary = read_json(&dir.path().join("summary.json"));
        let rows = Trace::read(&dir.path().join("daemon.csv")).rows.len() as u64;
        assert_eq!(rows, summary["ticks"].as_u64().unwrap(), "SIG{signal}");
        assert_eq!(summary["dropped_trace_rows"], 0);
    }
}

/// A stand-in plant in this process, in lockstep: publishes `samples` one by one and
/// waits for each answer.
fn feed(instance: &str, samples: &[tribo_protocol::SensorSample]) {
    let ep = tribo_rt::ipc::PlantEndpoint::open_plant(instance).unwrap();
    eventually("the daemon's subscriber", WATCHDOG, || ep.peer_connected());
    for s in samples {
        ep.send(*s).unwrap();
        ep.notify().unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        'answer: loop {
            while let Some(a) = ep.receive().unwrap() {
                if a.sensor_sequence == s.sequence {
                    assert!(a.force_n.is_finite());
                    break 'answer;
                }
            }
            assert!(Instant::now() < deadline, "no answer to {}", s.sequence);
            ep.wait(Duration::from_millis(10)).unwrap();
        }
    }
}

#[test]
fn bad_samples_are_counted_by_kind_and_never_used() {
    let _serial = serial();
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("bad-samples");
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(
            &instance,
            Toml::new()
                .model("stribeck")
                .traced("daemon.csv")
                .set("faults.max_belt_speed_m_per_s", 2.0),
        ),
    );
    let daemon = Proc::spawn(
        dir.path(),
        "daemon",
        &tribod(),
        &[&cfg, "--summary-json", "summary.json"],
    );
    let t0 = tribo_rt::clock::now_ns();
    let good = |sequence: u64| tribo_protocol::SensorSample {
        sequence,
        timestamp_ns: t0 + sequence * 1_000_000,
        plant_time_s: sequence as f64 * 1e-3,
        position_m: 0.002,
        velocity_m_per_s: 0.01,
        belt_speed_m_per_s: 0.3,
        measured_friction_n: f64::NAN,
        flags: 0,
        reserved: 0,
    };
    let mut samples: Vec<_> = (0..100).map(good).collect();
    let mut nan = good(100);
    nan.velocity_m_per_s = f64::NAN;
    let mut inf = good(101);
    inf.position_m = f64::INFINITY;
    let mut repeated = good(102);
    repeated.timestamp_ns = good(99).timestamp_ns;
    let mut backwards = good(103);
    backwards.timestamp_ns = good(50).timestamp_ns;
    let mut fast = good(104);
    fast.belt_speed_m_per_s = 7.0;
    samples.extend([nan, inf, repeated, backwards, fast]);
    // Then a gap of five lost samples, and good ones again.
    samples.extend((110..200).map(good));
    let mut end = good(200);
    end.flags = tribo_protocol::sensor_flags::END_OF_RUN;
    feed(&instance, &samples);
    let ep = tribo_rt::ipc::PlantEndpoint::open_plant(&instance).unwrap();
    ep.send(end).unwrap();
    ep.notify().unwrap();
    let out = daemon.wait(Duration::from_secs(30));
    assert!(out.status.success(), "{}", out.stderr);
    let summary = read_json(&dir.path().join("summary.json"));
    for (key, expected) in [
        ("invalid_samples", 5),
        ("refused_non_finite", 2),
        ("refused_time", 2),
        ("refused_belt_speed", 1),
        ("sequence_gaps", 5),
        ("plant_restarts", 0),
    ] {
        assert_eq!(summary[key], expected, "{key}: {summary}");
    }
    // Logged when the refusals began, once.
    assert_eq!(
        out.stderr.matches("refusing sensor samples").count(),
        1,
        "{}",
        out.stderr
    );
    // The refused samples got zero force and no estimate; every other one was controlled.
    let trace = Trace::read(&dir.path().join("daemon.csv"));
    let seq = trace.column("sensor_sequence");
    let force = trace.column("force_n");
    let estimate = trace.column("friction_estimate_n");
    let flags = trace.column("flags");
    assert_eq!(seq.len(), samples.len());
    for i in 0..seq.len() {
        let refused = (100.0..=104.0).contains(&seq[i]);
        assert_eq!(
            flags[i] as u32 & 4 != 0,
            refused,
            "row {i} (sequence {})",
            seq[i]
        );
        if refused {
            assert_eq!((force[i], estimate[i]), (0.0, 0.0), "row {i}");
        } else {
            assert!(estimate[i] > 0.0 && force[i].is_finite(), "row {i}");
        }
    }
}

#[test]
fn a_trace_that_cannot_be_written_costs_rows_never_ticks() {
    let _serial = serial();
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("full-disk");
    let _plant = spawn_realtime_plant(dir.path(), &instance, "plant");
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &realtime_daemon(&instance, Toml::new()),
    );
    // /dev/full: every write fails with ENOSPC, like a full disk.
    let daemon = Proc::spawn(
        dir.path(),
        "daemon",
        &tribod(),
        &[
            &cfg,
            "--trace",
            "/dev/full",
            "--summary-json",
            "summary.json",
        ],
    );
    eventually("rows lost while the loop ticks", WATCHDOG, || {
        let s = stats(&instance);
        s.counted.lost_trace_rows > 500 && s.counted.ticks > 1500
    });
    // The loop goes on while every write fails: a loop that waited for the disk would
    // stop here.
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    daemon.signal("TERM");
    let out = daemon.wait(Duration::from_secs(20));
    assert!(out.status.success(), "{}", out.stderr);
    assert!(
        out.stderr.contains("cannot write the trace /dev/full"),
        "{}",
        out.stderr
    );
    let summary = read_json(&dir.path().join("summary.json"));
    assert!(
        summary["trace_error"]
            .as_str()
            .unwrap()
            .contains("No space left")
    );
    let ticks = summary["ticks"].as_u64().unwrap();
    let lost = summary["dropped_trace_rows"].as_u64().unwrap();
    // Nearly every row lost (a first buffer's worth may be in flight). Whether a failing
    // disk makes ticks late is a timing verdict: the measurement run's.
    assert!(
        lost + 20_000 >= ticks && lost > 0,
        "{lost} of {ticks} rows lost"
    );
}

#[test]
fn a_blocked_trace_file_never_stalls_the_loop_or_its_shutdown() {
    let _serial = serial();
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("blocked-trace");
    let _plant = spawn_realtime_plant(dir.path(), &instance, "plant");
    // A FIFO that is opened for reading and never read: the writer blocks once the pipe
    // is full, like a hung network mount.
    let fifo = dir.path().join("trace.fifo");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    let reader = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc_o_nonblock())
        .open(&fifo)
        .unwrap();
    let cfg = write(
        dir.path(),
        "daemon.toml",
        // The trace is the FIFO, given on the command line.
        &daemon_config(
            &instance,
            Toml::new()
                .set("loop.mode", "realtime")
                .set("loop.max_sensor_age_ms", 5.0)
                .model("stribeck")
                .set("trace.queue_rows", 1024),
        ),
    );
    let daemon = Proc::spawn(
        dir.path(),
        "daemon",
        &tribod(),
        &[
            &cfg,
            "--trace",
            fifo.to_str().unwrap(),
            "--summary-json",
            "summary.json",
        ],
    );
    eventually(
        "rows dropped from the full queue while the loop ticks",
        WATCHDOG,
        || {
            let s = stats(&instance);
            s.counted.lost_trace_rows > 1000 && s.counted.ticks > 3000
        },
    );
    // The writer is stuck in a write for good now, and the loop goes on without it.
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    // The watchdog of `wait` is the check that shutdown is not held by the writer.
    daemon.signal("TERM");
    let out = daemon.wait(Duration::from_secs(30));
    assert!(out.status.success(), "{}", out.stderr);
    let summary = read_json(&dir.path().join("summary.json"));
    assert!(
        summary["dropped_trace_rows"].as_u64().unwrap() > 1000,
        "{summary}"
    );
    assert!(
        summary["trace_error"]
            .as_str()
            .unwrap()
            .contains("did not finish"),
        "{summary}"
    );
    drop(reader);
}

fn libc_o_nonblock() -> i32 {
    0o4000
}

#[test]
fn the_rig_configs_check_in_an_installed_layout() {
    let dir = TempDir::new().unwrap();
    let root = dir.path();
    for d in ["plugins", "state/stage", "run"] {
        std::fs::create_dir_all(root.join(d)).unwrap();
    }
    std::fs::copy(
        plugin("neuro_fuzzy"),
        root.join("plugins/libtribo_plugin_neuro_fuzzy.so"),
    )
    .unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let installed = |text: String| {
        text.replace(
            "/usr/lib/tribo/plugins",
            &root.join("plugins").display().to_string(),
        )
        .replace("/var/lib/tribod", &root.join("state").display().to_string())
        .replace("/run/tribod", &root.join("run").display().to_string())
    };
    let daemon = installed(std::fs::read_to_string(repo.join("configs/rig/tribod.toml")).unwrap());
    let plant =
        installed(std::fs::read_to_string(repo.join("configs/rig/tribo-plant.toml")).unwrap());
    let out = run(
        root,
        "tribod",
        &tribod(),
        &["--check", &write(root, "tribod.toml", &daemon)],
    );
    assert!(out.status.success(), "{}", out.stderr);
    assert!(out.stdout.contains("plugin neuro-fuzzy"), "{}", out.stdout);
    let out = run(
        root,
        "plant",
        &tribo_plant(),
        &["--check", &write(root, "plant.toml", &plant)],
    );
    assert!(out.status.success(), "{}", out.stderr);
    // The units start what the configs describe.
    let unit = std::fs::read_to_string(repo.join("configs/systemd/tribod.service")).unwrap();
    for line in [
        "Type=notify",
        "WatchdogSec=",
        "RemoveIPC=no",
        "ExecReload=/bin/kill -HUP $MAINPID",
        "StateDirectory=tribod tribod/stage",
    ] {
        assert!(unit.contains(line), "tribod.service lacks {line}");
    }
}
