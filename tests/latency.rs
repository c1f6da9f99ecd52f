//! The real-time loop and its measurement through real processes: a short measurement run
//! writes a consistent report, `require_rt` refuses what cannot be granted, and the
//! overrun policy counts misses as documented.

use std::time::Duration;

use tribo_rt::ipc::existing_services;
use tribo_tests::*;

fn ordered(p: &serde_json::Value) -> bool {
    let keys = ["min", "p50", "p90", "p99", "p99_9", "p99_99", "max"];
    let values: Vec<u64> = keys.iter().map(|k| p[*k].as_u64().unwrap()).collect();
    values.windows(2).all(|w| w[0] <= w[1])
}

/// Runs `tribo-measure ARGS --no-rt --out DIR/measure` to success; its output and folder.
fn measure(dir: &std::path::Path, args: &[&str]) -> (Finished, std::path::PathBuf) {
    let out = dir.join("measure");
    let mut all = args.to_vec();
    all.extend(["--no-rt", "--out", out.to_str().unwrap()]);
    let run = Proc::spawn(dir, "measure", &bin_dir().join("tribo-measure"), &all)
        .wait(Duration::from_secs(180));
    assert!(run.status.success(), "{}\n{}", run.stdout, run.stderr);
    (run, out)
}

#[test]
fn a_short_measurement_run_writes_a_consistent_report() {
    let dir = TempDir::new().unwrap();
    let (run, out) = measure(
        dir.path(),
        &[
            "--duration",
            "1.5",
            "--rounds",
            "2",
            "--no-cyclictest",
            "--phase-lock-offset-us",
            "200",
        ],
    );
    assert!(
        run.stdout
            .contains("full loop / timer baseline, wake-up p99"),
        "{}",
        run.stdout
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let runs = report["runs"].as_array().unwrap();
    let names: Vec<&str> = runs.iter().map(|r| r["name"].as_str().unwrap()).collect();
    let kinds = [
        "timer",
        "ipc",
        "full-stribeck",
        "full-neuro-fuzzy",
        "sample-event",
        "sample-spin",
        "full-neuro-fuzzy-sample",
        "isolated-neuro-fuzzy-sample",
        "event-ping",
    ];
    assert_eq!(names, kinds);
    for r in runs {
        let name = r["name"].as_str().unwrap();
        let ticks = r["ticks"].as_u64().unwrap();
        let expected = r["expected_ticks"].as_u64().unwrap();
        let misses = r["deadline_misses"].as_u64().unwrap();
        let stale = r["stale_ticks"].as_u64().unwrap();
        let by_sample = name.contains("sample");
        // Every tick recorded one wake-up latency; released by the sample, all but the
        // first (the backlog of the loop's start) and those the deadline released.
        let woken = r["wake_up_ns"]["count"].as_u64().unwrap();
        if by_sample {
            assert!(woken < ticks && woken + stale + 2 >= ticks, "{name}: {r}");
        } else {
            assert_eq!(woken, ticks, "{name}");
        }
        let recorded: u64 = r["wake_up_recorded"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p[1].as_u64().unwrap())
            .sum();
        assert_eq!(recorded, woken, "{name}: histogram total");
        // The IPC runs start ticking with the plant's first sample, a few ms in (more when
        // the host stalls at that moment: stalls of 190 ms have been seen). Released by
        // the sample, the plant's clock paces the ticks: a few more than the daemon's
        // duration holds.
        let startup = 2 * if name == "timer" { 2 } else { 500 };
        let beyond = if by_sample { 2 * 3 } else { 0 };
        assert!(
            ticks + misses + startup >= expected && ticks <= expected + beyond,
            "{name}: {ticks} ticks + {misses} misses vs {expected}"
        );
        assert!(
            ordered(&r["wake_up_ns"]),
            "{name}: percentiles out of order"
        );
        assert!(ordered(&r["period_error_ns"]), "{name}");
        if name == "event-ping" {
            assert!(r["plant_config"].is_null() && r["sensor_to_actuator_ns"].is_null());
            continue;
        }
        if name != "timer" {
            assert!(
                ordered(&r["compute_ns"]) && r["compute_ns"]["count"].as_u64().unwrap() > 0,
                "{name}"
            );
            // Sensor-to-actuator, end to end: the plant applies each command as it
            // arrives and records every one, its histogram merged over the rounds.
            let s2a = &r["sensor_to_actuator_ns"];
            let commands = s2a["count"].as_u64().unwrap();
            assert!(ordered(s2a) && commands > 0, "{name}: {s2a}");
            let recorded: u64 = r["sensor_to_actuator_recorded"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p[1].as_u64().unwrap())
                .sum();
            assert_eq!(
                recorded, commands,
                "{name}: sensor-to-actuator histogram total"
            );
            assert!(
                r["plant_config"]
                    .as_str()
                    .unwrap()
                    .contains("apply = \"on_arrival\""),
                "{name}"
            );
        } else {
            assert!(r["sensor_to_actuator_ns"].is_null(), "{name}");
        }
        let daemon = r["daemon_config"].as_str().unwrap();
        assert!(daemon.contains("[loop]"));
        assert_eq!(
            daemon.contains("phase_lock_offset_us = 200.0"),
            name != "timer" && !by_sample,
            "{name}: {daemon}"
        );
        assert_eq!(
            daemon.contains("release = \"sample\""),
            by_sample,
            "{name}: {daemon}"
        );
    }
    // Two rounds of the kinds, in rotating order, each window's figures kept.
    let rounds = report["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 2);
    assert_eq!(rounds[0]["order"], serde_json::json!(names));
    let mut rotated = kinds.to_vec();
    rotated.rotate_left(1);
    assert_eq!(rounds[1]["order"], serde_json::json!(rotated));
    for (i, run) in runs.iter().enumerate() {
        let windows: u64 = rounds
            .iter()
            .map(|r| r["windows"][i]["ticks"].as_u64().unwrap())
            .sum();
        assert_eq!(windows, run["ticks"].as_u64().unwrap(), "{}", run["name"]);
    }
    // A ratio per loop, its interval around its median, "noise" exactly when it spans 1.
    let ratios = report["ratios"].as_array().unwrap();
    let loops: Vec<&str> = ratios.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(loops, kinds[1..]);
    for r in ratios {
        let (low, median, high) = (
            r["low"].as_f64().unwrap(),
            r["median"].as_f64().unwrap(),
            r["high"].as_f64().unwrap(),
        );
        assert!(low <= median && median <= high, "{r}");
        assert_eq!(r["per_round"].as_array().unwrap().len(), 2);
        assert_eq!(r["within_noise"], low <= 1.0 && 1.0 <= high, "{r}");
    }
    assert!(run.stdout.contains("sensor-to-actuator"), "{}", run.stdout);
    // Released by the sample: the sensor-to-actuator ratios to the timer-released loop,
    // and the goal's differences against the timer's and the event ping's wake-up.
    let s2a: Vec<&str> = report["sensor_to_actuator"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(s2a, kinds[2..8]);
    for key in ["released_over_wake_up", "released_over_ping"] {
        let differences = report[key].as_array().unwrap();
        assert_eq!(differences.len(), 4, "{key}");
        for d in differences {
            let (low, median, high) = (
                d["low"].as_f64().unwrap(),
                d["median"].as_f64().unwrap(),
                d["high"].as_f64().unwrap(),
            );
            assert!(low <= median && median <= high, "{key}: {d}");
        }
    }
    let host = report["host_miss_fraction"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&host));
    assert!(
        run.stdout
            .contains("the host itself (timer baseline) missed"),
        "{}",
        run.stdout
    );
    assert!(report["host"]["kernel_release"].as_str().is_some());
    assert!(report["full_over_timer_p99"].as_f64().unwrap() > 0.0);
    let histogram = std::fs::read_to_string(out.join("histogram.txt")).unwrap();
    assert!(histogram.starts_with("# Histogram of wake-up latency"));
    assert!(out.join(report["plot"].as_str().unwrap()).is_file());
    // Over time: every run's slices in time order, their worst no worse than the run's
    // maximum and its maximum among them.
    for r in runs {
        over_time_holds_the_run(r);
    }
}

/// A run's worst latency over time: slices in time order, each no worse than the run's
/// maximum, and the maximum among them.
fn over_time_holds_the_run(run: &serde_json::Value) {
    let name = run["name"].as_str().unwrap();
    let series = run["wake_up_over_time"].as_array().unwrap();
    assert!(!series.is_empty(), "{name}: no slices");
    let at = |p: &serde_json::Value| (p[0].as_u64().unwrap(), p[1].as_u64().unwrap());
    let max = run["wake_up_ns"]["max"].as_u64().unwrap();
    let mut previous = 0;
    let mut worst = 0;
    for p in series {
        let (t, v) = at(p);
        assert!(t > previous, "{name}: slices in time order");
        previous = t;
        worst = worst.max(v);
    }
    // The summary's maximum is the histogram's, which rounds to its precision.
    let close = |a: u64, b: u64| a.abs_diff(b) <= a.max(b) / 500 + 1000;
    assert!(
        close(worst, max),
        "{name}: worst slice {worst} ns, max {max} ns"
    );
    assert!(run["over_time_slice_s"].as_f64().unwrap() > 0.0, "{name}");
}

#[test]
fn a_swap_measurement_accounts_for_every_swap_and_runs_beside_the_timer_baseline() {
    let dir = TempDir::new().unwrap();
    let (run, out) = measure(dir.path(), &["--swaps", "6", "--duration", "4"]);
    assert!(
        run.stdout.contains("host noise (timer baseline)"),
        "{}",
        run.stdout
    );
    let report = read_json(&out.join("report.json"));
    let swaps = &report["swaps"];
    let runs: Vec<&str> = swaps["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(runs, ["timer", "no-swaps", "swaps"]);
    // Every swap asked for is accounted for, whatever the host did to it.
    let n = |key: &str| swaps[key].as_u64().unwrap();
    assert_eq!(
        n("done") + n("refused") + n("late") + n("not_tried"),
        6,
        "{swaps}"
    );
    let records = swaps["swaps"].as_array().unwrap();
    assert_eq!(records.len() as u64, 6 - n("not_tried"));
    for record in records {
        if record["outcome"] == "done" {
            let stages = &record["daemon_ms"]["stages_ms"];
            assert!(stages["copy_and_hash"].as_f64().unwrap() > 0.0, "{record}");
        } else {
            assert!(record["reason"].is_string(), "{record}");
        }
    }
    let windows = swaps["misses_per_window"].as_array().unwrap();
    assert_eq!(windows[0].as_array().unwrap().len(), records.len());
    assert_eq!(windows[1].as_array().unwrap().len(), records.len());
    // The plot marks each swap inside the swap run's time.
    let runs = swaps["runs"].as_array().unwrap();
    for r in runs {
        over_time_holds_the_run(r);
    }
    let slices = runs[2]["wake_up_over_time"].as_array().unwrap();
    let (first, last) = (
        slices[0][0].as_u64().unwrap(),
        slices.last().unwrap()[0].as_u64().unwrap(),
    );
    for record in records {
        let sent = record["sent_ns"].as_u64().unwrap();
        assert!(first < sent && sent < last, "{record}: within the run");
    }
    assert!(out.join(report["plot"].as_str().unwrap()).is_file());
}

#[test]
fn require_rt_refuses_a_setting_that_cannot_be_granted() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("require-rt");
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(
            &instance,
            Toml::new()
                .set("loop.mode", "realtime")
                .set("realtime.cpu", 999)
                .set("realtime.require_rt", true),
        ),
    );
    let out = run(dir.path(), "tribod", &tribod(), &[&cfg]);
    out.ended(ExitCode::NotGranted)
        .says("real-time settings not granted and require_rt = true: cpu affinity CPU 999");
    assert!(
        existing_services(&instance).unwrap().is_empty(),
        "nothing left half-running"
    );
    // The preflight says so too, before anything starts.
    let doctor = run(dir.path(), "doctor", &tribod(), &["--doctor", &cfg]);
    doctor.ended(ExitCode::NotGranted);
    assert!(
        doctor.stdout.contains("CPU 999: NOT grantable"),
        "{}",
        doctor.stdout
    );

    let plant_cfg = write(
        dir.path(),
        "plant.toml",
        &plant_config(
            &instance,
            1.0,
            Toml::new()
                .set("realtime.cpu", 999)
                .set("realtime.require_rt", true),
        ),
    );
    let plant = run(dir.path(), "plant", &tribo_plant(), &[&plant_cfg]);
    plant.ended(ExitCode::NotGranted);
}

/// Runs a realtime pair for 2 s whose model sleeps 2.5 ms per call from call 200 on.
/// Returns ticks, misses, and the misses that followed a long tick.
fn overrun(policy: &str) -> (u64, u64, u64) {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance(&format!("overrun-{policy}"));
    let plugin = plugin("test_misbehave").display().to_string();
    let plant = Proc::spawn(
        dir.path(),
        "plant",
        &tribo_plant(),
        &[&write(
            dir.path(),
            "plant.toml",
            &plant_config(&instance, 4.0, Toml::new().set("run.mode", "realtime")),
        )],
    );
    let daemon = run(
        dir.path(),
        "tribod",
        &tribod(),
        &[
            &write(
                dir.path(),
                "daemon.toml",
                &daemon_config(
                    &instance,
                    Toml::new()
                        .set("loop.mode", "realtime")
                        .set("loop.duration_s", 2.0)
                        .set("loop.max_sensor_age_ms", 50.0)
                        .set("loop.overrun", policy)
                        .set("friction_model.plugin", plugin.as_str())
                        .set("friction_model.params.sleep_after_calls", 200)
                        .set("friction_model.params.sleep_us", 2500),
                ),
            ),
            "--summary-json",
            "summary.json",
        ],
    );
    assert!(daemon.status.success(), "{}", daemon.stderr);
    drop(plant);
    let s = read_json(&dir.path().join("summary.json"));
    let misses = s["deadline_misses"].as_u64().unwrap();
    // Every miss has one cause: the previous tick ran long (the model) or the wake-up was
    // late (the OS; a loaded machine adds some of those).
    let after_long_tick = s["misses_after_long_tick"].as_u64().unwrap();
    assert_eq!(
        after_long_tick + s["misses_late_wake_up"].as_u64().unwrap(),
        misses
    );
    (s["ticks"].as_u64().unwrap(), misses, after_long_tick)
}

#[test]
fn the_overrun_policy_counts_misses_as_documented() {
    // skip: each late tick drops the releases that passed, so ticks + misses never exceed
    // the releases (the exact identity, under any wake-ups, is the pacer's unit test; here
    // the releases before the plant's first sample are neither).
    let (ticks, misses, after_long_tick) = overrun("skip");
    assert!(
        ticks < 1500,
        "the sleeping model slowed the loop: {ticks} ticks"
    );
    assert!(
        ticks + misses <= 2001,
        "skip: {ticks} ticks + {misses} misses > 2000 releases"
    );
    // Each sleeping tick drops the one or two releases that passed during it.
    assert!(
        after_long_tick >= ticks - 200 - 2,
        "{after_long_tick} misses after a long tick"
    );
    // late: every release runs; each tick after the model starts sleeping starts after the
    // next release time and counts once.
    let (ticks, misses, after_long_tick) = overrun("late");
    assert!(ticks < 1500, "{ticks} ticks");
    let sleeping = ticks - 200;
    assert!(
        after_long_tick + 3 >= sleeping,
        "late: {after_long_tick} misses after a long tick for {sleeping} late ticks"
    );
    // Under "late" a tick counts at most once (a stall of the machine early in the run may
    // make a few of the first 200 ticks late too, so the bound is the ticks run).
    assert!(misses <= ticks, "late: {misses} misses for {ticks} ticks");
}
