//! Realtime mode through real processes: both sides on their own clocks, clean shutdown on
//! SIGTERM, the plant's fail-safe when the daemon disappears, and start-up timeouts.

use std::time::Duration;

use tribo_rt::ipc::existing_services;
use tribo_tests::*;

fn wait_for_rows(path: &std::path::Path, rows: usize) {
    eventually(
        &format!("{rows} rows in {}", path.display()),
        Duration::from_secs(30),
        || {
            std::fs::read_to_string(path)
                .map(|t| t.lines().count())
                .unwrap_or(0)
                >= rows
        },
    );
}

#[test]
fn sigterm_stops_both_cleanly_and_the_plant_fails_safe_meanwhile() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("realtime");
    let plant_cfg = write(
        dir.path(),
        "plant.toml",
        &plant_config(
            &instance,
            600.0,
            Toml::new()
                .set("run.mode", "realtime")
                .set("run.stale_after_periods", 5),
        ),
    );
    let daemon_cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(
            &instance,
            Toml::new()
                .set("loop.mode", "realtime")
                .set("loop.max_sensor_age_ms", 50.0)
                .set("summary.stats_path", "stats.json"),
        ),
    );
    let plant = Proc::spawn(
        dir.path(),
        "plant",
        &tribo_plant(),
        &[&plant_cfg, "--trace", "plant.csv"],
    );
    let daemon = Proc::spawn(
        dir.path(),
        "daemon",
        &tribod(),
        &[
            &daemon_cfg,
            "--trace",
            "daemon.csv",
            "--summary-json",
            "summary.json",
        ],
    );
    // The trace is written in large blocks: rows in the file mean the loop is well under way.
    wait_for_rows(&dir.path().join("daemon.csv"), 2);
    wait_for_ticks(dir.path(), &instance, 1001);
    // The live stats file is rewritten every second while the loop runs.
    let mut live = serde_json::Value::Null;
    eventually(
        "the live stats file past 500 ticks",
        Duration::from_secs(60),
        || {
            live = std::fs::read_to_string(dir.path().join("stats.json"))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
                .unwrap_or_default();
            live["ticks"].as_u64().is_some_and(|t| t > 500)
        },
    );
    assert!(live["wake_up_p99_ns"].as_u64().unwrap() > 0, "{live}");

    daemon.signal("TERM");
    let daemon = daemon.wait(Duration::from_secs(20));
    daemon.succeeded();
    assert!(
        daemon.stdout.contains("tribod summary"),
        "{}",
        daemon.stdout
    );
    let summary = read_json(&dir.path().join("summary.json"));
    let ticks = summary["ticks"].as_u64().unwrap();
    assert!(ticks > 1000, "only {ticks} ticks");
    // Every tick reached the trace: flushed on shutdown, nothing dropped.
    let rows = Trace::read(&dir.path().join("daemon.csv")).rows.len() as u64;
    assert_eq!(rows, ticks);
    assert_eq!(summary["dropped_trace_rows"].as_u64(), Some(0));
    // The real binary's allocation audit of the realtime loop (IPC included).
    assert_eq!(summary["loop_allocations"], 0, "{summary}");
    // iceoryx2's own, apart: one per actuator sample it loaned, and a few more when a
    // connection to the plant's ports is set up inside the loop.
    let ipc = summary["ipc_allocations"].as_u64().unwrap();
    assert!(ipc >= summary["ticks"].as_u64().unwrap(), "{summary}");

    // With the daemon gone the plant applies zero force after the stale limit.
    let mut plant = plant;
    std::thread::sleep(Duration::from_millis(300));
    assert!(plant.is_running());
    plant.signal("TERM");
    let plant = plant.wait(Duration::from_secs(20));
    plant.succeeded();
    let trace = Trace::read(&dir.path().join("plant.csv"));
    let stale = trace.column("actuator_stale");
    let force = trace.column("force_n");
    // Zero force on every stale period, and the periods after the daemon's last command
    // are all stale.
    assert!(
        stale
            .iter()
            .zip(&force)
            .all(|(s, f)| *s == 0.0 || *f == 0.0)
    );
    let last_fresh = stale.iter().rposition(|s| *s == 0.0).unwrap();
    assert!(last_fresh + 1 < stale.len(), "no stale period at the end");
    assert!(
        stale.iter().filter(|s| **s == 0.0).count() > 1000,
        "fresh commands while the daemon ran"
    );

    assert!(
        existing_services(&instance).unwrap().is_empty(),
        "shared memory left behind"
    );
}

#[test]
fn a_daemon_without_a_plant_gives_up_after_its_startup_timeout() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("no-plant");
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(
            &instance,
            Toml::new()
                .set("loop.mode", "realtime")
                .set("loop.startup_timeout_ms", 300),
        ),
    );
    let out = run(dir.path(), "tribod", &tribod(), &[&cfg]);
    out.ended(ExitCode::Failed)
        .says("no sensor sample from instance");
    assert!(existing_services(&instance).unwrap().is_empty());
}

#[test]
fn a_plant_without_a_daemon_gives_up_after_its_startup_timeout() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("no-daemon");
    let cfg = write(
        dir.path(),
        "plant.toml",
        &plant_config(
            &instance,
            1.0,
            Toml::new().set("run.startup_timeout_ms", 300),
        ),
    );
    let out = run(dir.path(), "plant", &tribo_plant(), &[&cfg]);
    // A failed run is 5 for every binary.
    out.ended(ExitCode::Failed).says("no daemon connected");
}

/// `apply = "on_arrival"` and `"on_arrival_polled"`: the plant applies each of the daemon's
/// commands from the instant it arrived (its trace's forces are the daemon's commands,
/// exactly), and records one sensor-to-actuator time per command.
#[test]
fn the_plant_applies_each_command_from_its_arrival_and_times_it() {
    for apply in ["on_arrival", "on_arrival_polled"] {
        let dir = TempDir::new().unwrap();
        let instance = unique_instance("on-arrival");
        let plant_cfg = write(
            dir.path(),
            "plant.toml",
            &plant_config(
                &instance,
                0.6,
                Toml::new()
                    .set("run.mode", "realtime")
                    .set("run.apply", apply)
                    .set("run.stale_after_periods", 1000),
            ),
        );
        let daemon_cfg = write(
            dir.path(),
            "daemon.toml",
            &daemon_config(
                &instance,
                Toml::new()
                    .set("loop.mode", "realtime")
                    .set("loop.phase_lock_offset_us", 200.0)
                    .set("loop.max_sensor_age_ms", 50.0),
            ),
        );
        let plant = Proc::spawn(
            dir.path(),
            "plant",
            &tribo_plant(),
            &[
                &plant_cfg,
                "--trace",
                "plant.csv",
                "--summary-json",
                "plant-summary.json",
            ],
        );
        let daemon = Proc::spawn(
            dir.path(),
            "daemon",
            &tribod(),
            &[&daemon_cfg, "--trace", "daemon.csv"],
        );
        let plant = plant.wait(Duration::from_secs(60));
        let daemon = daemon.wait(Duration::from_secs(60));
        assert!(
            plant.status.success() && daemon.status.success(),
            "{apply}: {}\n{}",
            plant.stderr,
            daemon.stderr
        );
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join("plant-summary.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(summary["apply"], apply);
        let commands = Trace::read(&dir.path().join("daemon.csv"));
        let sent: Vec<u64> = commands
            .column("force_n")
            .iter()
            .map(|f| f.to_bits())
            .collect();
        let timed = summary["round_trip_ns"]["count"].as_u64().unwrap();
        // Each command the plant saw is timed once. It sees most: the last few come after
        // its end, and a host stall can overflow its subscriber's buffer.
        assert!(
            2 * timed > sent.len() as u64 && timed <= sent.len() as u64,
            "{apply}: {timed} timed of {} sent",
            sent.len()
        );
        let plant_trace = Trace::read(&dir.path().join("plant.csv"));
        let applied: Vec<(f64, f64)> = plant_trace
            .column("force_n")
            .into_iter()
            .zip(plant_trace.column("actuator_stale"))
            .filter(|(_, stale)| *stale == 0.0)
            .collect();
        assert!(
            applied.len() > 100,
            "{apply}: {} periods applied",
            applied.len()
        );
        for (force, _) in &applied {
            assert!(
                sent.contains(&force.to_bits()),
                "{apply}: the plant applied {force} N, which the daemon never sent"
            );
        }
    }
}
