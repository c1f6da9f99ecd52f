//! Hot swaps of the friction model in a running `tribod`, through real processes and real
//! `.so` files: bumpless swaps back and forth, a hand-over that leaves the trace
//! bit-identical, misbehaving models rolled back on probation, refused swaps that change
//! nothing, `set` applied at one tick, a client killed mid-swap, SIGHUP reloads, and
//! recordings started and stopped.
//!
//! Every behaviour here is asserted in lockstep, on trace rows: the plant's clock is the
//! loop's, so a stall of the host delays a run but changes none of its rows. Only where a
//! command lands depends on the host, and the assertions hold wherever it lands. What a
//! swap costs in deadline misses is a timing verdict: `tribo-measure --swaps` measures it
//! beside a run without swaps and the host's own timer baseline.

use std::path::Path;
use std::time::Duration;

use tribo_protocol::control::{Refusal, StatusAnswer};
use tribo_tests::*;

/// A lockstep plant and daemon on `instance`, the daemon with plugin `model` and a calm
/// budget, once the loop has run 1000 ticks.
fn with_model(dir: &Path, instance: &str, model: &str) -> (Proc, Proc) {
    lockstep_pair(dir, instance, Toml::new().model(model).calm(), 1000)
}

/// Polls `status` until `done` holds (watchdog 60 s).
fn wait_status(instance: &str, what: &str, done: impl Fn(&StatusAnswer) -> bool) -> StatusAnswer {
    let client = Client::wait_for(instance);
    eventually(what, WATCHDOG, || Some(client.status()).filter(&done))
}

fn count(v: &serde_json::Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("no {key} in {v}"))
}

/// The active model's origin in `status`.
fn origin(status: &StatusAnswer) -> Option<&str> {
    status.model.as_ref().map(|m| m.origin.as_str())
}

/// The row indices where the model generation changes.
fn switches(generation: &[f64]) -> Vec<usize> {
    (1..generation.len())
        .filter(|&i| generation[i] != generation[i - 1])
        .collect()
}

#[test]
fn ten_swaps_back_and_forth_are_bumpless() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-ten");
    let slew: usize = 50;
    let coulomb_params = write(dir.path(), "coulomb.toml", "mu_coulomb = 0.1\n");
    // 5 s of simulated time first: the start-up transient is over before the first swap.
    let (_plant, daemon) = lockstep_pair(
        dir.path(),
        &instance,
        Toml::new()
            .model("stribeck")
            .set("swap.slew_ticks", slew)
            .calm()
            .traced("daemon.csv")
            .set("summary.json_path", "summary.json"),
        5000,
    );
    let swaps = 10;
    for n in 0..swaps {
        // A generous watchdog: the swap's pre-flight runs a child process, which a busy
        // host (a parallel test run, a CPU-bound neighbour) can keep waiting for seconds.
        let answer = if n % 2 == 0 {
            json(&ctl(
                dir.path(),
                &instance,
                &[
                    "--timeout-ms",
                    "60000",
                    "swap",
                    &so("coulomb"),
                    "--params",
                    &coulomb_params,
                ],
            ))
        } else {
            json(&ctl(
                dir.path(),
                &instance,
                &["--timeout-ms", "60000", "swap", &so("stribeck")],
            ))
        };
        assert_eq!(answer["generation"], n + 2, "{answer}");
        // The next swap comes after this one's slew is over and the loop is calm again.
        let at = ticks(&instance);
        wait_for_ticks(dir.path(), &instance, at + 10 * slew as u64);
    }
    let s = status(&instance);
    assert_eq!(s.generation, swaps + 1);
    assert_eq!(model_name(&s), Some("stribeck"));
    assert_eq!(s.previous_model.map(|m| m.name).as_deref(), Some("coulomb"));
    assert_eq!(s.swaps.done, swaps);
    // The staged copies: the start-up model's and one per swap.
    assert_eq!(s.libraries_mapped as u64, swaps + 1);
    let out = stop(daemon);
    assert!(!out.stderr.contains("rolled back"), "{}", out.stderr);
    // The real binary's allocation audit: its loop thread allocated nothing, swaps and
    // all (the counter itself is shown to count in `tests/rt_path.rs`).
    let summary = read_json(&dir.path().join("summary.json"));
    assert_eq!(summary["loop_allocations"], 0, "{summary}");
    // iceoryx2's own, apart: one per actuator sample it loaned, and a few more when a
    // connection to the plant's ports is set up inside the loop.
    let ipc = summary["ipc_allocations"].as_u64().unwrap();
    assert!(ipc >= summary["ticks"].as_u64().unwrap(), "{summary}");

    let trace = Trace::read(&dir.path().join("daemon.csv"));
    let generation = trace.column("model_generation");
    let comp = trace.column("friction_estimate_n");
    let flags = trace.column("flags");
    let changes = switches(&generation);
    assert_eq!(changes.len() as u64, swaps, "{changes:?}");
    for (n, &i) in changes.iter().enumerate() {
        assert_eq!(generation[i], (n + 2) as f64, "row {i}");
    }
    let delta = |i: usize| (comp[i] - comp[i - 1]).abs();
    // The natural tick-to-tick change of the compensation, away from any swap.
    let natural = (changes[0] - 2500..changes[0] - 10)
        .map(delta)
        .fold(0.0, f64::max);
    for &i in &changes {
        let step = (comp[i + slew + 5] - comp[i - 1]).abs();
        assert!(step > 1.0, "the models differ by {step} N only at row {i}");
        let limit = natural + 1.05 * step / slew as f64 + 1e-9;
        for j in i..i + slew + 5 {
            assert!(
                delta(j) <= limit,
                "row {j}: the compensation moved {} N in one tick across a swap (limit {limit} N, step {step} N)",
                delta(j)
            );
        }
        // The transfer is flagged from the switching tick until the last tick that still
        // applies part of the offset.
        for (j, f) in flags.iter().enumerate().take(i + slew + 2).skip(i - 1) {
            let transfer = *f as u32 & 32 != 0;
            assert_eq!(
                transfer,
                (i..i + slew - 1).contains(&j),
                "MODEL_TRANSFER at row {j}, swap at {i}"
            );
        }
    }
}

/// The loop takes a command at its next controlled tick, which a lockstep pair on a host
/// loaded with other pairs and a CPU-bound neighbour has been seen to reach only after more
/// than the default 2 s: a test about the trace, not the host, waits up to a minute.

#[test]
fn a_handover_between_identical_models_leaves_the_trace_identical() {
    // The reference: two minutes of simulated time. The swapped run's plant runs an hour
    // and is stopped once the swap has been in for 20 s of it, however fast the host runs
    // lockstep; the two traces are compared over the rows both have.
    let plant = |instance: &str, duration_s: f64| plant_config(instance, duration_s, Toml::new());
    let daemon = |instance: &str| {
        daemon_config(
            instance,
            Toml::new()
                .model("stribeck")
                .calm()
                .set("swap.activation_timeout_ms", 60_000)
                .traced("daemon.csv"),
        )
    };
    // Without a swap.
    let plain = TempDir::new().unwrap();
    let instance = unique_instance("handover-plain");
    let reference = run_pair(plain.path(), &plant(&instance, 120.0), &daemon(&instance));

    // The same run, with a swap mid-way.
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("handover-swap");
    let plant_proc = Proc::spawn(
        dir.path(),
        "plant",
        &tribo_plant(),
        &[&write(dir.path(), "plant.toml", &plant(&instance, 3600.0))],
    );
    let daemon_proc = Proc::spawn(
        dir.path(),
        "daemon",
        &tribod(),
        &[&write(dir.path(), "daemon.toml", &daemon(&instance))],
    );
    wait_for_ticks(dir.path(), &instance, 5001);
    let answer = json(&ctl(
        dir.path(),
        &instance,
        &[
            "--timeout-ms",
            "60000",
            "swap",
            &so("stribeck"),
            "--handover",
        ],
    ));
    assert_eq!(answer["handover"], true);
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 20_000);
    let daemon_out = stop(daemon_proc);
    assert!(daemon_out.status.success(), "{}", daemon_out.stderr);
    drop(plant_proc);

    let swapped = Trace::read(&dir.path().join("daemon.csv"));
    let changes = switches(&swapped.column("model_generation"));
    assert_eq!(changes.len(), 1, "{changes:?}");
    let (a, b) = (
        reference.daemon_trace.column("force_n"),
        swapped.column("force_n"),
    );
    assert!(
        changes[0] > 5000 && changes[0] + 1000 < a.len().min(b.len()),
        "the swap happened at row {} of {} (the reference has {})",
        changes[0],
        b.len(),
        a.len()
    );
    let first_difference = a
        .iter()
        .zip(&b)
        .position(|(x, y)| x.to_bits() != y.to_bits());
    assert_eq!(
        first_difference, None,
        "the actuator trace differs (swap at row {})",
        changes[0]
    );
}

#[test]
fn misbehaving_models_are_rolled_back_on_probation() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-misbehave");
    // The budget is half a second, past any stall of the host; the slow model takes three
    // (the supervisor, which would end a loop that stands still for 2 s, waits a minute).
    let (_plant, daemon) = lockstep_pair(
        dir.path(),
        &instance,
        Toml::new()
            .model("stribeck")
            .set("swap.probation_ms", 3000)
            .set("swap.budget_us", 500_000.0)
            .set("faults.loop_stall_ms", 60_000)
            .traced("daemon.csv"),
        1000,
    );
    let cases = [
        ("panic_after_calls = 300", "panicked"),
        ("nan_after_calls = 300", "non-finite"),
        (
            "sleep_after_calls = 300\nsleep_us = 3000000",
            "over its budget",
        ),
    ];
    for (n, (params, cause)) in cases.iter().enumerate() {
        let file = write(dir.path(), &format!("misbehave-{n}.toml"), params);
        // A generous watchdog: the swap's pre-flight runs a child process, which a busy
        // host (a parallel test run) can keep waiting for seconds.
        let answer = json(&ctl(
            dir.path(),
            &instance,
            &[
                "--timeout-ms",
                "60000",
                "swap",
                &so("test_misbehave"),
                "--params",
                &file,
            ],
        ));
        let bad = answer["generation"].as_u64().unwrap();
        let s = wait_status(&instance, "the rollback", |s| {
            s.last_rollback
                .as_ref()
                .is_some_and(|r| r.from_generation == bad)
        });
        let rollback = s.last_rollback.as_ref().expect("a rollback");
        assert!(rollback.automatic, "{s:?}");
        assert_eq!(rollback.to_generation, 1, "{s:?}");
        assert!(
            rollback
                .cause
                .as_deref()
                .unwrap_or_default()
                .contains(cause),
            "{cause}: {s:?}"
        );
        assert_eq!(s.generation, 1);
        assert_eq!(model_name(&s), Some("stribeck"));
        assert_eq!(s.fault, None, "{s:?}");
    }
    // The loop goes on with the model it rolled back to.
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    stop(daemon);

    // The actuator never carried a bad value: every estimate is finite, and each
    // misbehaving generation acted on exactly its 300 good calls (the 301st was replaced
    // by the previous model's estimate within its tick).
    let trace = Trace::read(&dir.path().join("daemon.csv"));
    let generation = trace.column("model_generation");
    let flags = trace.column("flags");
    let estimate = trace.column("friction_estimate_n");
    let force = trace.column("force_n");
    assert!(estimate.iter().chain(&force).all(|v| v.is_finite()));
    for bad in 2..=4 {
        let rows = generation
            .iter()
            .zip(&flags)
            .filter(|&(&g, &f)| g == f64::from(bad) && f as u32 & 4 == 0)
            .count();
        assert_eq!(rows, 300, "generation {bad} acted on {rows} ticks");
    }
}

#[test]
fn refused_swaps_change_nothing() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-refused");
    // Plugins from the build directory and from this test's own.
    let plugins = dir.path().join("plugins");
    std::fs::create_dir(&plugins).unwrap();
    let (_plant, daemon) = lockstep_pair(
        dir.path(),
        &instance,
        Toml::new()
            .model("stribeck")
            .set("security.plugin_dirs", [bin_dir(), plugins.clone()]),
        1000,
    );
    let before = status(&instance);
    let text = write(&plugins, "libnot.so", "not a library\n");
    let missing = plugins.join("libmissing.so").display().to_string();
    // A good library, but outside the plugin directories.
    let outside = dir.path().join("libtribo_plugin_coulomb.so");
    std::fs::copy(plugin("coulomb"), &outside).unwrap();
    let outside = outside.display().to_string();
    let wrong_pin = "0".repeat(64);
    let cases: [(&[&str], &str); 7] = [
        (&["swap", &missing], "cannot read the file"),
        (&["swap", &text], "not a loadable shared library"),
        (&["swap", &outside], "not in a plugin directory"),
        (
            &["swap", &so("coulomb"), "--sha256", &wrong_pin],
            "is not the pinned",
        ),
        (&["swap", &so("test_wrong_abi")], "ABI version"),
        (&["swap", &so("test_no_entry")], "entry symbol"),
        (
            &["swap", &so("test_misbehave"), "--handover"],
            "cannot be handed over",
        ),
    ];
    for (args, message) in cases {
        let out = ctl(dir.path(), &instance, args);
        out.refused(ExitCode::Refused, message);
    }
    let create = write(dir.path(), "fail.toml", "fail_create = \"no such rig\"");
    let out = ctl(
        dir.path(),
        &instance,
        &["swap", &so("test_misbehave"), "--params", &create],
    );
    out.refused(ExitCode::Refused, "no such rig");
    // Bad arguments are the client's: exit 2, nothing sent.
    let bad = write(dir.path(), "bad.toml", "= nope");
    let out = ctl(
        dir.path(),
        &instance,
        &["swap", &so("coulomb"), "--params", &bad],
    );
    out.ended(ExitCode::Usage);
    let endless = ["swap", &so("coulomb"), "--shadow", "1000000000000"];
    let out = ctl(dir.path(), &instance, &endless);
    out.refused(
        ExitCode::Usage,
        "shadow_ticks = 1000000000000 is out of range",
    );
    // And the daemon's, for a client that does not check: refused by name, at once.
    let client = tribo_rt::control::ControlClient::connect(&instance).unwrap();
    let raw = format!(
        r#"{{"command":"swap","plugin":{:?},"shadow_ticks":1000000000000}}"#,
        so("coulomb")
    );
    let refused = client
        .request(&raw, std::time::Duration::from_secs(60))
        .unwrap()
        .unwrap_err();
    assert_eq!(refused.kind, Refusal::Invalid, "{refused}");
    assert!(
        refused.reason.contains("shadow_ticks = 1000000000000"),
        "{refused}"
    );
    let answered = json(&ctl(dir.path(), &instance, &["status"]));
    assert_eq!(answered["instance"], instance.as_str());

    let after = status(&instance);
    assert_eq!(
        (before.generation, &before.model, &before.previous_model),
        (after.generation, &after.model, &after.previous_model)
    );
    assert_eq!((after.swaps.done, after.swaps.refused), (0, 8));
    stop(daemon);
}

/// `x_ref` and `kp` implied by one trace row: x_ref = x - e, and from the law
/// u = k x_ref - kp e - kd v - F_hat.
fn implied(row: &[f64], k: f64, kd: f64) -> (f64, Option<f64>) {
    let (x, v, e, u, f) = (row[1], row[2], row[3], row[4], row[5]);
    let x_ref = x - e;
    let kp = (e.abs() > 1e-6).then(|| (k * x_ref - kd * v - f - u) / e);
    (x_ref, kp)
}

#[test]
fn set_is_validated_and_applied_at_one_tick() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-set");
    let (_plant, daemon) = lockstep_pair(
        dir.path(),
        &instance,
        Toml::new()
            .model("stribeck")
            .set("limits.kp_n_per_m", [100.0, 2000.0])
            .traced("daemon.csv"),
        1000,
    );
    let before = status(&instance);
    for (args, code, message) in [
        (
            &["set", "kp=5000"][..],
            ExitCode::Refused,
            "outside [limits]",
        ),
        (
            &["set", "x_ref=0.002", "kp=5000"][..],
            ExitCode::Refused,
            "kp_n_per_m = 5000",
        ),
        // triboctl knows the live values: an unknown one is a bad argument, never sent.
        (
            &["set", "stiffness=1"][..],
            ExitCode::Usage,
            "not a live value",
        ),
        (&["set", "kp=abc"][..], ExitCode::Usage, "not a number"),
        (&["set", "kp"][..], ExitCode::Usage, "not KEY=VALUE"),
    ] {
        ctl(dir.path(), &instance, args).refused(code, message);
    }
    // A client of another build that sends one anyway is refused by the daemon, by name.
    let client = tribo_rt::control::ControlClient::connect(&instance).unwrap();
    let refused = client
        .request(
            r#"{"command":"set","values":{"stiffness":1.0}}"#,
            std::time::Duration::from_secs(20),
        )
        .unwrap()
        .unwrap_err();
    assert_eq!(refused.kind, Refusal::Invalid, "{refused}");
    assert!(
        refused.reason.contains("bad request") && refused.reason.contains("stiffness"),
        "{refused}"
    );
    assert_eq!(status(&instance).live, before.live);
    let answer = json(&ctl(
        dir.path(),
        &instance,
        &["set", "x_ref=0.002", "kp=900"],
    ));
    assert_eq!(answer["live"]["kp_n_per_m"], 900.0);
    let s = status(&instance);
    assert_eq!((s.live.x_ref_m, s.live.kp_n_per_m), (0.002, 900.0));
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    stop(daemon);

    // Every row is either all old values or all new ones, and the switch is one row.
    let trace = Trace::read(&dir.path().join("daemon.csv"));
    let mut switch = None;
    for (i, row) in trace.rows.iter().enumerate() {
        if row[9] as u32 & 0b110 != 0 {
            continue; // saturated or stale: the law's output is not u
        }
        let (x_ref, kp) = implied(row, 763.0, 10.7);
        let new = (x_ref - 0.002).abs() < 1e-12;
        assert!(new || x_ref.abs() < 1e-12, "row {i}: x_ref {x_ref}");
        if new && switch.is_none() {
            switch = Some(i);
        }
        assert!(
            new == switch.is_some(),
            "row {i}: x_ref back to the old value"
        );
        if let Some(kp) = kp {
            let expected = if new { 900.0 } else { 763.0 };
            assert!(
                (kp - expected).abs() < 1e-3,
                "row {i}: kp {kp}, expected {expected} (x_ref {x_ref})"
            );
        }
    }
    assert!(switch.is_some(), "the set never showed in the trace");
}

#[test]
fn set_recreates_a_model_whose_law_depends_on_the_gains() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-set-nf");
    let (_plant, daemon) = with_model(dir.path(), &instance, "neuro_fuzzy");
    let answer = json(&ctl(dir.path(), &instance, &["set", "kd=12"]));
    assert_eq!(answer["model_recreated_as_generation"], 2, "{answer}");
    let s = status(&instance);
    assert_eq!(s.generation, 2);
    assert_eq!(model_name(&s), Some("neuro-fuzzy"));
    assert_eq!(origin(&s), Some("set"));
    assert_eq!(s.fault, None);
    stop(daemon);
}

#[test]
fn killing_triboctl_mid_swap_leaves_the_loop_and_the_swap_alone() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-kill");
    let (_plant, daemon) = with_model(dir.path(), &instance, "stribeck");
    let before = stats(&instance);
    // A shadow trial of 30 000 ticks: a second or more in lockstep on any host, so the client is
    // killed while the daemon is still working on its swap.
    let client = Proc::spawn(
        dir.path(),
        "killed",
        &bin_dir().join("triboctl"),
        &[
            "--instance",
            &instance,
            "swap",
            &so("coulomb"),
            "--shadow",
            "30000",
        ],
    );
    // Killed once the daemon has the request (a loaded host may take longer than any fixed
    // sleep to start triboctl and send it).
    wait_for_log(dir.path(), "daemon", "swap requested");
    client.signal("KILL");
    let killed = client.wait(Duration::from_secs(10));
    assert!(
        killed.stdout.is_empty(),
        "the swap was over before the client was killed: {}",
        killed.stdout
    );
    let s = wait_status(&instance, "the shadowed swap", |s| s.generation == 2);
    assert_eq!(model_name(&s), Some("coulomb"));
    let after = stats(&instance);
    assert!(after.counted.ticks >= before.counted.ticks + 30_000);
    // Lockstep answers every sample: nothing went stale around the killed client.
    assert_eq!(after.counted.stale_ticks, before.counted.stale_ticks);
    // The daemon still answers everything.
    json(&ctl(dir.path(), &instance, &["rollback"]));
    assert_eq!(model_name(&status(&instance)), Some("stribeck"));
    stop(daemon);
}

#[test]
fn sighup_reloads_the_config_and_refuses_a_bad_one() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-hup");
    let (_plant, daemon) = with_model(dir.path(), &instance, "stribeck");
    write(
        dir.path(),
        "daemon.toml",
        &daemon_config(
            &instance,
            Toml::new()
                .set("loop.mode", "lockstep")
                .set("control.kp_n_per_m", 800.0)
                .model("coulomb")
                .calm(),
        ),
    );
    daemon.signal("HUP");
    let s = wait_status(&instance, "the reload", |s| {
        model_name(s) == Some("coulomb") && s.live.kp_n_per_m == 800.0
    });
    assert_eq!(origin(&s), Some("reload"));

    // Out of range: refused, naming the key.
    let bad = Toml::new().set("loop.rate_hz", 0);
    write(dir.path(), "daemon.toml", &bad.text());
    daemon.signal("HUP");
    let log = wait_for_log(
        dir.path(),
        "daemon",
        "the config is invalid; the running configuration stays",
    );
    assert!(log.contains("loop.rate_hz"), "{log}");
    let after = status(&instance);
    assert_eq!(after.generation, s.generation);
    assert_eq!(after.live, s.live);
    assert_eq!(after.model, s.model);
    stop(daemon);
}

/// The control thread once cleared the published model fault when it took in a "fault
/// cleared" report, after the loop had latched the fault again: `status` (and systemd's
/// STATUS line) then said "none" while the loop ran PD only.
#[test]
fn a_fault_reset_on_a_model_still_failing_shows_the_fault_again() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-fault-owner");
    let (_plant, daemon) = lockstep_pair(
        dir.path(),
        &instance,
        Toml::new()
            .model("test_misbehave")
            .set("friction_model.params.nan_after_calls", 500)
            .calm(),
        1000,
    );
    for round in 0..10 {
        wait_status(&instance, "the fault latched", |s| {
            s.fault.as_deref() == Some("the model returned a non-finite estimate")
        });
        // The model goes on returning NaN: the loop latches the fault again at once.
        let out = ctl(dir.path(), &instance, &["fault", "reset"]);
        assert!(out.status.success(), "round {round}: {}", out.stderr);
    }
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    let s = status(&instance);
    assert_eq!(
        s.fault.as_deref(),
        Some("the model returned a non-finite estimate"),
        "{s:?}"
    );
    assert!(s.fault_since.is_some(), "{s:?}");
    // The live figures (what systemd's STATUS line shows) say the same.
    let live = stats(&instance);
    assert_eq!(
        live.model_fault.as_deref(),
        Some("the model returned a non-finite estimate"),
        "{live:?}"
    );
    stop(daemon);
}

/// A reload once compared a few sections by hand: changes to `[faults]`, `[security]`,
/// `[summary]`, the timeouts and more were neither applied nor logged.
#[test]
fn sighup_names_every_section_that_takes_a_restart_and_applies_security() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-hup-sections");
    let (_plant, daemon) = with_model(dir.path(), &instance, "stribeck");
    // The running config (the model, lockstep, the calm budget) with one change.
    let config = |instance: &str, change: Toml| {
        let running = Toml::new()
            .model("stribeck")
            .set("loop.mode", "lockstep")
            .calm();
        daemon_config(instance, running.with(change))
    };
    let changes = [
        ("[ipc]", config("elsewhere", Toml::new())),
        (
            "[loop]",
            config(&instance, Toml::new().set("loop.sensor_timeout_ms", 9000)),
        ),
        (
            "[realtime]",
            config(&instance, Toml::new().set("realtime.timer_slack_ns", 1000)),
        ),
        (
            "[plant]",
            config(&instance, Toml::new().set("plant.mass_kg", 0.7)),
        ),
        (
            "[control] law",
            config(&instance, Toml::new().set("control.law", "open-loop")),
        ),
        (
            "[trace]",
            config(&instance, Toml::new().set("trace.queue_rows", 4096)),
        ),
        (
            "[summary]",
            config(&instance, Toml::new().set("summary.window_s", 3.0)),
        ),
        (
            "[swap]",
            config(&instance, Toml::new().set("swap.budget_us", 4_000_000.0)),
        ),
        (
            "[limits]",
            config(
                &instance,
                Toml::new().set("limits.kp_n_per_m", [0.0, 4000.0]),
            ),
        ),
        (
            "[faults]",
            config(
                &instance,
                Toml::new().set("faults.sensor_recovery", "manual"),
            ),
        ),
    ];
    for (n, (section, text)) in changes.iter().enumerate() {
        write(dir.path(), "daemon.toml", text);
        daemon.signal("HUP");
        // Reloads are logged in order: this one's line is the (n + 1)th.
        let needle = format!("SIGHUP: {section} changed; that takes a restart, not applied");
        eventually(&needle, Duration::from_secs(60), || {
            let log = std::fs::read_to_string(dir.path().join("daemon.stderr")).unwrap();
            log.matches("changed; that takes a restart").count() > n
        });
        let log = std::fs::read_to_string(dir.path().join("daemon.stderr")).unwrap();
        let line = log
            .lines()
            .filter(|l| l.contains("changed; that takes a restart"))
            .nth(n)
            .unwrap();
        assert!(line.contains(&needle), "{section}: {line}");
    }
    // [security] applies at once: narrowed to a directory without the build's plugins, a
    // swap from the build directory is refused.
    let plugins = dir.path().join("plugins");
    std::fs::create_dir(&plugins).unwrap();
    write(
        dir.path(),
        "daemon.toml",
        &config(
            &instance,
            Toml::new().set("security.plugin_dirs", [&plugins]),
        ),
    );
    daemon.signal("HUP");
    wait_for_log(dir.path(), "daemon", "SIGHUP: [security] applied");
    let out = ctl(dir.path(), &instance, &["swap", &so("coulomb")]);
    out.refused(ExitCode::Refused, "not in a plugin directory");
    assert_eq!(status(&instance).generation, 1);
    stop(daemon);
}

/// A signal that arrived while the lockstep loop waited for a sample ended the run with
/// "cannot wait on ...: InterruptSignal" (one SIGHUP reload in ten).
#[test]
fn signals_during_a_lockstep_wait_never_end_the_run() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-hup-storm");
    let (_plant, daemon) = lockstep_pair(dir.path(), &instance, Toml::new(), 1000);
    // Each reload finds the config unchanged and changes nothing.
    for _ in 0..100 {
        daemon.signal("HUP");
        std::thread::sleep(Duration::from_millis(2));
    }
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    let out = stop(daemon);
    assert!(!out.stderr.contains("InterruptSignal"), "{}", out.stderr);
}

#[test]
fn recordings_start_and_stop_while_running() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-record");
    let (_plant, daemon) = lockstep_pair(dir.path(), &instance, paths_in(dir.path()), 1000);
    let out = ctl(dir.path(), &instance, &["record", "stop"]);
    out.refused(ExitCode::Refused, "no recording");
    let path = dir.path().join("rec.csv");
    json(&ctl(
        dir.path(),
        &instance,
        &["record", "start", path.to_str().unwrap()],
    ));
    assert!(status(&instance).recording.is_some());
    let again = ctl(
        dir.path(),
        &instance,
        &["record", "start", path.to_str().unwrap()],
    );
    again.ended(ExitCode::Refused);
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    let stopped = json(&ctl(dir.path(), &instance, &["record", "stop"]));
    let rows = count(&stopped, "rows");
    assert!(rows >= 1000, "{stopped}");
    let trace = Trace::read(&path);
    assert_eq!(trace.rows.len() as u64, rows);
    stop(daemon);
}

#[test]
fn a_shadow_trial_is_a_job_status_follows_cancel_ends_it_and_sigterm_stops_it_cleanly() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("swap-job");
    let body = Toml::new().set("faults.state_dir", dir.path()).calm();
    let (plant, daemon) = lockstep_pair(dir.path(), &instance, body.clone(), 100);
    // The longest shadow trial a request may ask for.
    let long_swap = |name: &str| {
        Proc::spawn(
            dir.path(),
            name,
            &bin_dir().join("triboctl"),
            &[
                "--instance",
                &instance,
                "--timeout-ms",
                "600000",
                "swap",
                &so("stribeck"),
                "--shadow",
                "3000000",
            ],
        )
    };
    // The control thread answers while the trial runs: status shows the job's progress.
    let trial_running = || {
        let client = Client::wait_for(&instance);
        let mut job = None;
        eventually(
            "status showing the shadow trial",
            Duration::from_secs(120),
            || {
                job = client.status().job;
                job.as_ref().is_some_and(|j| j.shadow_ticks_done > 0)
            },
        );
        job.expect("a job")
    };
    let before = status(&instance).generation;
    let swap = long_swap("swap-1");
    let job = trial_running();
    assert_eq!(job.command, "swap", "{job:?}");
    assert_eq!(job.shadow_ticks, 3_000_000, "{job:?}");
    assert!(job.subject.ends_with("libtribo_plugin_stribeck.so"));
    assert!(stats(&instance).counted.ticks > 0);
    // A second change is refused as busy; a cancel ends the trial.
    let second = ctl(dir.path(), &instance, &["swap", &so("coulomb")]);
    second.refused(ExitCode::Busy, "busy: swap of");
    let cancelled = json(&ctl(dir.path(), &instance, &["swap", "--cancel"]));
    assert_eq!(cancelled["cancelled"], "swap", "{cancelled}");
    let swap = swap.wait(Duration::from_secs(60));
    swap.refused(ExitCode::Refused, "cancelled by the operator");
    let after = status(&instance);
    assert_eq!(after.job, None, "{after:?}");
    assert_eq!(after.generation, before, "{after:?}");
    let nothing = ctl(dir.path(), &instance, &["swap", "--cancel"]);
    nothing.refused(ExitCode::Refused, "no swap is in progress");

    // A stop during a trial ends it at once.
    let swap = long_swap("swap-2");
    trial_running();
    let out = stop(daemon);
    assert!(out.status.success(), "{}", out.stderr);
    let swap = swap.wait(Duration::from_secs(60));
    swap.refused(ExitCode::Refused, "stopping");
    drop(plant);
    // The next start finds a clean end and quarantines nothing.
    let (_plant, daemon) = lockstep_pair(dir.path(), &instance, body, 100);
    let status = status(&instance);
    assert_eq!(status.quarantined, 0, "{status:?}");
    assert_eq!(status.previous_crash, None, "{status:?}");
    stop(daemon);
}
