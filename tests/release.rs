//! The realtime loop released by the sample (`[loop] release = "sample"`) against a real
//! realtime plant that applies each command on arrival: one tick per sample, each command
//! answering the sample that released it; a plant that stalls gets fail-safe ticks from
//! the deadline and no catch-up burst; a plant at twice the rate gets one tick per sample,
//! the overtaken ones counted as misses. Only pairings and counts are asserted, never a
//! latency.

use std::time::{Duration, Instant};

use tribo_protocol::actuator_flags::SENSOR_STALE;
use tribo_tests::*;

/// A realtime plant applying on arrival, at `rate_hz` for `duration_s`.
fn plant(instance: &str, rate_hz: f64, duration_s: f64) -> String {
    plant_config(
        instance,
        duration_s,
        Toml::new()
            .set("run.mode", "realtime")
            .set("run.apply", "on_arrival")
            .set("run.rate_hz", rate_hz),
    )
}

/// A 1 kHz daemon released by the sample, PD only, waiting with `wait`.
fn daemon_waiting(instance: &str, wait: &str) -> String {
    daemon_config(
        instance,
        Toml::new()
            .set("loop.mode", "realtime")
            .set("loop.release", "sample")
            .set("loop.wait", wait)
            .set("loop.rate_hz", 1000.0)
            .set("loop.max_sensor_age_ms", 3.0),
    )
}

/// The same, blocked on the plant's wake-up.
fn daemon(instance: &str) -> String {
    daemon_waiting(instance, "event")
}

/// The CPU time `pid` has used, in clock ticks (user and system).
fn cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The fields after the command's closing parenthesis: utime and stime are 14 and 15.
    let after = &stat[stat.rfind(')').unwrap() + 2..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    fields[11].parse::<u64>().unwrap() + fields[12].parse::<u64>().unwrap()
}

/// The daemon trace's rows as (sensor sequence, stale).
fn answered(trace: &Trace) -> Vec<(u64, bool)> {
    let sequences = trace.column("sensor_sequence");
    let flags = trace.column("flags");
    sequences
        .iter()
        .zip(&flags)
        .map(|(&s, &f)| (s as u64, (f as u32) & SENSOR_STALE != 0))
        .collect()
}

/// What the ticks of a trace answered.
struct Paired {
    /// Ticks on a fresh sample.
    fresh: u64,
    /// Samples answered, by a fresh tick or by a stale one (a new sample that came too
    /// late to be used).
    answered: u64,
}

/// Every fresh tick answers a sample no tick answered before, in order; a stale tick
/// answers the last sample again (the deadline's) or a new one that came too late, never
/// an older one.
fn assert_paired(rows: &[(u64, bool)]) -> Paired {
    let mut last: Option<u64> = None;
    let (mut fresh, mut answered) = (0, 0);
    for (i, &(sequence, stale)) in rows.iter().enumerate() {
        let new = last.is_none_or(|l| sequence > l);
        if stale {
            assert!(
                new || last == Some(sequence),
                "stale tick {i} answers sample {sequence}, after {last:?}"
            );
        } else {
            assert!(
                new,
                "tick {i} answers sample {sequence}, after {last:?}: answered twice or out of order"
            );
            fresh += 1;
        }
        answered += u64::from(new);
        last = Some(sequence);
    }
    Paired { fresh, answered }
}

/// Every sample from the first answered to the last was answered by one tick or passed
/// over: read unused behind a newer one (skipped) or lost in a full buffer during a stall
/// (a sequence gap). Under `skip` each one passed over is a miss, and nothing else is.
/// Skipped besides are the samples the plant sent before the loop began and those the
/// end of run's drain read behind it: at most the first answered sequence and the
/// plant's samples after the last answered (`sent` in all: the plant publishes one before
/// its first step and one after each).
fn assert_counted(rows: &[(u64, bool)], paired: &Paired, sent: u64, s: &serde_json::Value) {
    assert_eq!(
        count(s, "dropped_trace_rows") + count(s, "lost_trace_rows"),
        0,
        "{s}"
    );
    let (first, last) = (rows[0].0, rows.last().unwrap().0);
    let missing = last - first + 1 - paired.answered;
    let (skipped, gaps) = (count(s, "skipped_samples"), count(s, "sequence_gaps"));
    let tail = sent.saturating_sub(last + 1);
    assert!(
        (missing..=missing + first + tail).contains(&(skipped + gaps)),
        "{missing} of samples {first}..={last} unanswered, {skipped} skipped and {gaps} lost \
         ({first} sent before the first tick, {tail} after the last): {s}"
    );
    assert_eq!(
        count(s, "deadline_misses"),
        missing,
        "misses against samples {first}..={last} unanswered: {s}"
    );
}

fn count(summary: &serde_json::Value, key: &str) -> u64 {
    summary[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{key} in {summary}"))
}

#[test]
fn each_tick_answers_the_sample_that_released_it() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("release-pairs");
    let run = run_pair(
        dir.path(),
        &plant(&instance, 1000.0, 10.5),
        &daemon(&instance),
    );
    let rows = answered(&run.daemon_trace);
    let s = &run.summary;
    assert_eq!(rows.len() as u64, count(s, "ticks"));
    assert!(rows.len() >= 10_000, "{} ticks", rows.len());
    let paired = assert_paired(&rows);
    assert_counted(&rows, &paired, run.plant_trace.rows.len() as u64 + 1, s);
    assert_eq!(count(s, "stale_ticks"), rows.len() as u64 - paired.fresh);
    assert_eq!(s["loop_allocations"], 0, "{s}");
    assert!(run.plant_trace.rows.len() >= 10_000);
}

#[test]
fn a_plant_that_stalls_gets_fail_safe_ticks_from_the_deadline_and_no_burst() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("release-stall");
    // A supervisor that ends a loop that stops moving for 200 ms: the deadline's ticks
    // keep it moving while the plant is silent for longer.
    let (plant, daemon) = spawn_pair_traced(
        dir.path(),
        &plant(&instance, 1000.0, 600.0),
        &(daemon(&instance) + "[faults]\nloop_stall_ms = 200\n"),
        "csv",
    );
    wait_for_ticks(dir.path(), &instance, 1000);
    // Each stall: stale ticks from the deadline on, one a period at most however late the
    // loop wakes (no burst), so never more than the periods from the stop to the count
    // read after the samples are back (stale ticks of the host's own stalls included).
    let mut stale_in_stalls = 0;
    for ms in [50, 400] {
        let before = stats(&instance).counted.stale_ticks;
        let stopped = Instant::now();
        plant.signal("STOP");
        std::thread::sleep(Duration::from_millis(ms));
        plant.signal("CONT");
        let resumed = ticks(&instance);
        wait_for_ticks(dir.path(), &instance, resumed + 1000);
        let stale = stats(&instance).counted.stale_ticks - before;
        let periods = stopped.elapsed().as_millis() as u64 + 2;
        assert!(
            stale <= periods,
            "{stale} stale ticks in {periods} periods of a {ms} ms stall"
        );
        stale_in_stalls += stale;
    }
    daemon.signal("TERM");
    let daemon = daemon.wait(WATCHDOG);
    daemon.succeeded();
    plant.signal("TERM");
    plant.wait(WATCHDOG).succeeded();

    let summary = read_json(&dir.path().join("summary.json"));
    let rows = answered(&Trace::read(&dir.path().join("daemon.csv")));
    let fresh = assert_paired(&rows).fresh;
    let stale = count(&summary, "stale_ticks");
    assert_eq!(stale, rows.len() as u64 - fresh, "{summary}");
    // The 400 ms stall alone is hundreds of deadlines past: stale ticks, the fault latched
    // (and cleared by itself when the samples came back).
    assert!(stale_in_stalls >= 100, "{stale_in_stalls}: {summary}");
    assert!(count(&summary, "sensor_faults") >= 1, "{summary}");
    // The fail-safe command on each stale tick, and control again after the longest run
    // of them, from the next sample on.
    let trace = Trace::read(&dir.path().join("daemon.csv"));
    let force = trace.column("force_n");
    assert!(
        (0..rows.len())
            .filter(|&i| rows[i].1)
            .all(|i| force[i] == 0.0)
    );
    let (mut longest, mut run_end, mut run) = (0, 0, 0);
    for (i, row) in rows.iter().enumerate() {
        run = if row.1 { run + 1 } else { 0 };
        if run > longest {
            (longest, run_end) = (run, i + 1);
        }
    }
    let fresh_after = rows[run_end..].iter().filter(|r| !r.1).count();
    assert!(
        fresh_after >= 500,
        "{fresh_after} fresh ticks after the longest stale run"
    );
}

#[test]
fn a_plant_at_twice_the_rate_gets_one_tick_per_sample_and_its_misses_counted() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("release-double");
    let run = run_pair(
        dir.path(),
        &plant(&instance, 2000.0, 3.0),
        &daemon(&instance),
    );
    let rows = answered(&run.daemon_trace);
    let s = &run.summary;
    let paired = assert_paired(&rows);
    assert!(
        paired.fresh >= 3000,
        "{} fresh ticks at 2 kHz for 3 s: {s}",
        paired.fresh
    );
    assert_counted(&rows, &paired, run.plant_trace.rows.len() as u64 + 1, s);
}

#[test]
fn a_notifier_that_connects_a_late_listener_inside_the_loop_allocates_as_iceoryx2() {
    // The daemon's notifier exists before the plant's listener: its first notify in the
    // loop connects it, inside iceoryx2's call (the cause of a CI run's 87 allocations).
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("release-late-listener");
    let daemon_cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(&instance, Toml::new().set("loop.mode", "lockstep")),
    );
    let daemon = Proc::spawn(
        dir.path(),
        "daemon",
        &tribod(),
        &[&daemon_cfg, "--summary-json", "summary.json"],
    );
    wait_for_log(dir.path(), "daemon", "control loop starting");
    let plant_cfg = write(
        dir.path(),
        "plant.toml",
        &plant_config(&instance, 2.0, Toml::new()),
    );
    run(dir.path(), "plant", &tribo_plant(), &[&plant_cfg]).succeeded();
    daemon.wait(WATCHDOG).succeeded();
    let summary = read_json(&dir.path().join("summary.json"));
    assert_eq!(summary["loop_allocations"], 0, "{summary}");
    assert_eq!(summary["first_loop_allocation"], serde_json::Value::Null);
    assert!(count(&summary, "ipc_allocations") > count(&summary, "ticks"));
}

#[test]
fn spinning_each_tick_answers_its_sample_and_a_silent_plant_keeps_no_cpu_busy() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("release-spin");
    let (plant, daemon) = spawn_pair_traced(
        dir.path(),
        &plant(&instance, 1000.0, 600.0),
        &daemon_waiting(&instance, "spin"),
        "csv",
    );
    wait_for_ticks(dir.path(), &instance, 2000);
    // A plant silent for a second: the loop spins only around the sample it expects,
    // then blocks, so the second costs it a small share of a CPU, not the whole of one.
    let hz = 100; // USER_HZ, the unit of /proc/PID/stat's times
    plant.signal("STOP");
    let before = cpu_ticks(daemon.pid());
    std::thread::sleep(Duration::from_secs(1));
    let used = cpu_ticks(daemon.pid()) - before;
    plant.signal("CONT");
    let resumed = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, resumed + 1000);
    daemon.signal("TERM");
    daemon.wait(WATCHDOG).succeeded();
    plant.signal("TERM");
    plant.wait(WATCHDOG).succeeded();
    assert!(
        used < hz / 2,
        "the loop used {used} of {hz} clock ticks while the plant was silent for a second"
    );
    let summary = read_json(&dir.path().join("summary.json"));
    let rows = answered(&Trace::read(&dir.path().join("daemon.csv")));
    let fresh = assert_paired(&rows).fresh;
    assert_eq!(count(&summary, "stale_ticks"), rows.len() as u64 - fresh);
    assert!(fresh >= 3000, "{fresh} fresh ticks: {summary}");
    assert_eq!(summary["loop_allocations"], 0, "{summary}");
}

#[test]
fn a_hot_swap_and_its_probation_run_on_a_loop_released_by_the_sample() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("release-swap");
    let daemon_toml = daemon_config(
        &instance,
        Toml::new()
            .set("loop.mode", "realtime")
            .set("loop.release", "sample")
            .set("loop.max_sensor_age_ms", 3.0)
            .model("stribeck")
            .set("swap.probation_ms", 200.0),
    );
    let (plant, daemon) = spawn_pair_traced(
        dir.path(),
        &plant(&instance, 1000.0, 600.0),
        &daemon_toml,
        "csv",
    );
    wait_for_ticks(dir.path(), &instance, 1000);
    // A generous watchdog: the swap's pre-flight runs a child process.
    let answer = json(&ctl(
        dir.path(),
        &instance,
        &["--timeout-ms", "60000", "swap", &so("coulomb")],
    ));
    assert_eq!(answer["generation"], 2, "{answer}");
    // Past the probation: the new model stays.
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    let s = status(&instance);
    assert_eq!((model_name(&s), s.generation), (Some("coulomb"), 2));
    assert_eq!(s.swaps.done, 1);
    let out = stop(daemon);
    out.succeeded();
    assert!(!out.stderr.contains("rolled back"), "{}", out.stderr);
    plant.signal("TERM");
    plant.wait(WATCHDOG).succeeded();
    let summary = read_json(&dir.path().join("summary.json"));
    assert_eq!(summary["loop_allocations"], 0, "{summary}");
    // One switch of generation in the trace, and every tick still answers its sample.
    let trace = Trace::read(&dir.path().join("daemon.csv"));
    let generation = trace.column("model_generation");
    let switches = generation.windows(2).filter(|w| w[0] != w[1]).count();
    assert_eq!(switches, 1);
    assert_eq!(generation.last(), Some(&2.0));
    assert_paired(&answered(&trace));
}
