//! A model beside the loop, not inside it (`[friction_model] isolation = "process"`),
//! through real processes: the lockstep run is bit-for-bit the in-process one (estimates,
//! weights, the saved state); a model host that dies costs ticks of fallback, never the
//! daemon, and the kernel's account of its end is the evidence that quarantines it; what
//! a hostile model tries once live is refused; a late host holds the estimate for the
//! tick, and too many late answers in a row end it; swaps work, and `tribod` maps no
//! model library at all.

use std::path::Path;
use std::time::Duration;

use tribo_protocol::actuator_flags;
use tribo_tests::*;

/// `[friction_model] isolation`.
fn isolated(isolation: &str) -> Toml {
    Toml::new().set("friction_model.isolation", isolation)
}

/// The neuro-fuzzy model from zero weights under the paper's law, its weights traced every
/// tick and its state saved at the end, on a noisy plant: everything a host must carry
/// across (the per-tick estimate, diagnostics, export and render) shows in the files.
fn adaptive_run(dir: &Path, isolation: &str) -> PairRun {
    let instance = unique_instance(&format!("iso-bits-{isolation}"));
    let plant = plant_config(
        &instance,
        3.0,
        Toml::new()
            .set("sensor.position_noise_m", 1e-5)
            .set("sensor.velocity_noise_m_per_s", 1e-3)
            .set("sensor.seed", 11),
    );
    let daemon = daemon_config(
        &instance,
        Toml::new()
            .model("neuro_fuzzy")
            .set("friction_model.params.law", "lyapunov")
            .set("friction_model.params.save_to", "learnt.toml")
            .set("trace.weights_every_ticks", 1)
            .with(paths_in(dir))
            .with(isolated(isolation)),
    );
    let daemon = format!("{daemon}\nweights_path = \"weights.csv\"\n");
    run_pair(dir, &plant, &daemon)
}

#[test]
fn a_model_in_its_host_runs_the_lockstep_trace_bit_for_bit() {
    let inside = TempDir::new().unwrap();
    let beside = TempDir::new().unwrap();
    adaptive_run(inside.path(), "none");
    let run = adaptive_run(beside.path(), "process");
    assert_eq!(run.summary["ticks"].as_u64(), Some(3000));
    for file in ["plant.csv", "weights.csv", "learnt.toml"] {
        let a = std::fs::read(inside.path().join(file)).unwrap();
        let b = std::fs::read(beside.path().join(file)).unwrap();
        assert!(a.len() > 1000, "{file} is {} bytes", a.len());
        assert!(a == b, "{file} differs between isolation none and process");
    }
    // And the Stribeck model, on the same noisy plant.
    let traces: Vec<Vec<u8>> = ["none", "process"]
        .iter()
        .map(|isolation| {
            let dir = TempDir::new().unwrap();
            let instance = unique_instance(&format!("iso-bits-stribeck-{isolation}"));
            let plant = plant_config(
                &instance,
                3.0,
                Toml::new()
                    .set("sensor.position_noise_m", 1e-5)
                    .set("sensor.seed", 11),
            );
            let daemon = daemon_config(
                &instance,
                Toml::new()
                    .model("stribeck")
                    .set("friction_model.params.mu_static", 0.35)
                    .with(isolated(isolation)),
            );
            run_pair(dir.path(), &plant, &daemon);
            std::fs::read(dir.path().join("plant.csv")).unwrap()
        })
        .collect();
    assert!(traces[0] == traces[1], "the Stribeck run differs");
}

#[test]
fn a_nan_answer_latches_the_fault_and_a_spinning_thread_in_the_host_costs_nothing() {
    // NaN from call 1501 on: refused at the exchange, the fault latched, the host alive.
    let dir = TempDir::new().unwrap();
    let run = misbehave_beside(
        dir.path(),
        "iso-nan",
        Toml::new().set("friction_model.params.nan_after_calls", 1500),
        3.0,
    );
    let flags = run.daemon_trace.column("flags");
    let pd_only = |f: &f64| *f as u32 & actuator_flags::PD_ONLY_FALLBACK != 0;
    assert_eq!(flags.iter().position(pd_only), Some(1500));
    assert!(
        run.daemon.stderr.contains("non-finite"),
        "{}",
        run.daemon.stderr
    );
    assert!(
        !run.daemon.stderr.contains("the model host was"),
        "{}",
        run.daemon.stderr
    );
    // A thread of the model's that spins from call 500 on: the host still answers every
    // tick, and the trace is the one without it.
    let spun = TempDir::new().unwrap();
    let run = misbehave_beside(
        spun.path(),
        "iso-spin-thread",
        Toml::new().set("friction_model.params.spin_thread_after_calls", 500),
        3.0,
    );
    assert!(run.daemon_trace.column("flags").iter().all(|&f| f == 0.0));
    let calm = TempDir::new().unwrap();
    misbehave_beside(calm.path(), "iso-calm", Toml::new(), 3.0);
    assert!(
        std::fs::read(spun.path().join("plant.csv")).unwrap()
            == std::fs::read(calm.path().join("plant.csv")).unwrap()
    );
}

/// A lockstep pair whose daemon runs misbehave in its host with `params`; the daemon's
/// output once the run is over (it must end well).
fn misbehave_beside(dir: &Path, tag: &str, params: Toml, duration_s: f64) -> PairRun {
    let instance = unique_instance(tag);
    run_pair(
        dir,
        &plant_config(&instance, duration_s, Toml::new()),
        &daemon_config(
            &instance,
            Toml::new()
                .model("test_misbehave")
                .with(isolated("process"))
                .with(paths_in(dir))
                .set("faults.state_dir", dir)
                .with(params),
        ),
    )
}

#[test]
fn a_host_that_dies_costs_ticks_of_fallback_not_the_daemon() {
    let cases = [
        ("segfault_after_calls", None, "was killed by SIGSEGV"),
        ("abort_after_calls", None, "was killed by SIGABRT"),
        ("exit_after_calls", Some(0), "exited with status 0"),
        ("exit_after_calls", Some(3), "exited with status 3"),
        // Lockstep has no budget: a host that never answers is ended as hung, below the
        // loop's stall limit.
        (
            "spin_after_calls",
            None,
            "was killed by tribod, since it did not answer (hung)",
        ),
    ];
    for (key, status, end) in cases {
        let dir = TempDir::new().unwrap();
        let mut params = Toml::new().set(&format!("friction_model.params.{key}"), 1500);
        if let Some(status) = status {
            params = params.set("friction_model.params.exit_status", status);
        }
        let run = misbehave_beside(dir.path(), "iso-dies", params, 3.0);
        // Every sample answered, the rest PD only.
        assert_eq!(run.summary["ticks"].as_u64(), Some(3000), "{key}");
        let stderr = &run.daemon.stderr;
        assert!(
            stderr.contains(&format!("the model host {end}")),
            "{key}: {stderr}"
        );
        let pd_only = |f: &f64| *f as u32 & actuator_flags::PD_ONLY_FALLBACK != 0;
        let flags = run.daemon_trace.column("flags");
        let first = flags.iter().position(pd_only);
        assert_eq!(first, Some(1500), "{key}: PD only from row {first:?}");
        assert!(flags[1500..].iter().all(pd_only), "{key}");
        // The kernel's account is evidence against the model: it is quarantined.
        let quarantine = read_json(&dir.path().join("quarantine.json"));
        let entry = &quarantine[0];
        assert_eq!(entry["model"], "misbehave", "{key}: {quarantine}");
        assert!(
            entry["reason"].as_str().unwrap().contains(end),
            "{key}: {quarantine}"
        );
    }
}

const ESCAPES: [&str; 8] = [
    "socket",
    "spawn",
    "kill_parent",
    "limit_parent",
    "set_affinity",
    "ptrace_parent",
    "write_file",
    "read_file",
];

#[test]
fn what_a_hostile_model_tries_once_live_is_refused() {
    let dir = TempDir::new().unwrap();
    let secret = dir.path().join("secret");
    std::fs::write(&secret, "the lab's password\n").unwrap();
    let attempts = |names: &[&str]| {
        Toml::new()
            .set("friction_model.params.attempt_after_calls", 500)
            .set(
                "friction_model.params.attempt",
                names.iter().map(|n| n.to_string()).collect::<Vec<_>>(),
            )
            .set("friction_model.params.attempt_path", &secret)
    };
    let run = misbehave_beside(dir.path(), "iso-escape", attempts(&ESCAPES), 1.0);
    for name in ESCAPES {
        assert!(
            run.daemon
                .stderr
                .contains(&format!("misbehave: attempt {name}: refused")),
            "{name}: {}",
            run.daemon.stderr
        );
    }
    // No attempt got through: the model never turned NaN, nothing fell back.
    assert!(run.daemon_trace.column("flags").iter().all(|&f| f == 0.0));
    assert_eq!(
        std::fs::read_to_string(&secret).unwrap(),
        "the lab's password\n"
    );

    // The same model inside tribod gets through (the attempts that would not harm the
    // test's own processes): the refusals above are the host's doing.
    let inside = TempDir::new().unwrap();
    let harmless = [
        "socket",
        "spawn",
        "limit_parent",
        "set_affinity",
        "read_file",
    ];
    let instance = unique_instance("iso-escape-inside");
    let run = run_pair(
        inside.path(),
        &plant_config(&instance, 1.0, Toml::new()),
        &daemon_config(
            &instance,
            Toml::new()
                .model("test_misbehave")
                .with(attempts(&harmless)),
        ),
    );
    for name in harmless {
        assert!(
            run.daemon
                .stderr
                .contains(&format!("misbehave: attempt {name}: allowed")),
            "{name}: {}",
            run.daemon.stderr
        );
    }
}

#[test]
fn a_late_host_falls_back_for_the_tick_and_repeated_lateness_ends_it() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("iso-late");
    // From its 3001st call the model takes 20 ms a call, past any budget.
    let (plant, daemon) = running_pair(
        dir.path(),
        &instance,
        Toml::new()
            .model("test_misbehave")
            .with(isolated("process"))
            .set("friction_model.host_budget_us", 500.0)
            .set("friction_model.params.sleep_after_calls", 3000)
            .set("friction_model.params.sleep_us", 20_000)
            .set("faults.state_dir", dir.path())
            .traced("daemon.csv"),
    );
    let fault = eventually_else(
        "the host's fault latched",
        Duration::from_secs(60),
        || status(&instance).fault,
        || logs(dir.path()),
    );
    assert!(fault.contains("host"), "{fault}: {}", logs(dir.path()));
    let before = stats(&instance);
    assert!(before.counted.model_host_late >= 9, "{:?}", before.counted);
    // The loop keeps its rate on PD only.
    let at = before.counted.ticks;
    wait_for_ticks(dir.path(), &instance, at + 500);
    let out = stop(daemon);
    assert!(out.status.success(), "{}", out.stderr);
    assert!(
        out.stderr
            .contains("the model host was killed by tribod after 10 late answers in a row"),
        "{}",
        out.stderr
    );
    drop(plant);
    // Held ticks first, then PD only to the end.
    let flags: Vec<u32> = Trace::read(&dir.path().join("daemon.csv"))
        .column("flags")
        .iter()
        .map(|&f| f as u32)
        .collect();
    let held = flags
        .iter()
        .position(|f| f & actuator_flags::MODEL_HELD != 0)
        .expect("a held tick");
    let pd_only = flags
        .iter()
        .position(|f| f & actuator_flags::PD_ONLY_FALLBACK != 0)
        .expect("PD only");
    assert!(
        // A held tick may come earlier too: a host that misses its budget once on a busy
        // machine is held over for that tick, nothing more.
        held < pd_only && pd_only >= 3000,
        "held at {held}, PD only at {pd_only}"
    );
    assert!(
        flags[pd_only..]
            .iter()
            .all(|f| f & actuator_flags::PD_ONLY_FALLBACK != 0)
    );
}

#[test]
fn swaps_work_under_isolation_and_tribod_maps_no_model() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("iso-swap");
    let (plant, daemon) = lockstep_pair(
        dir.path(),
        &instance,
        Toml::new()
            .model("neuro_fuzzy")
            .calm()
            .set("friction_model.params.law", "lyapunov")
            .set("faults.state_dir", dir.path())
            .with(paths_in(dir.path()))
            .with(isolated("process")),
        2000,
    );
    let ask = |args: &[&str]| json(&ctl(dir.path(), &instance, args));
    // A hand-over to a new instance in a new host; adaptation held and resumed there.
    let answer = ask(&[
        "--timeout-ms",
        "60000",
        "swap",
        &so("neuro_fuzzy"),
        "--handover",
    ]);
    assert_eq!(answer["handover"], true, "{answer}");
    assert_eq!(ask(&["model", "adapt", "off"])["adapting"], false);
    assert_eq!(ask(&["model", "adapt", "on"])["adapting"], true);
    let saved = ask(&["model", "save", "saved.toml"]);
    assert_eq!(saved["model"], "neuro-fuzzy", "{saved}");
    assert!(
        std::fs::read_to_string(dir.path().join("saved.toml"))
            .unwrap()
            .contains("theta"),
        "{saved}"
    );
    // Stribeck after a shadow trial beside the active model, each in its host; then back.
    let shadowed = ask(&[
        "--timeout-ms",
        "60000",
        "swap",
        &so("stribeck"),
        "--shadow",
        "500",
    ]);
    assert_eq!(shadowed["shadow"]["ticks"], 500, "{shadowed}");
    let s = status(&instance);
    assert_eq!(model_name(&s), Some("stribeck"), "{s:?}");
    assert_eq!(s.generation, 3, "{s:?}");

    // A SIGKILL from outside on the active model's host (the newest: the previous model's
    // stays for a rollback, the first one's has ended): the loop goes on PD only, and the
    // end says nothing against the model.
    // Past its probation (2000 ticks), where a host's end would roll it back instead.
    let swapped_at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, swapped_at + 3000);
    let hosts = eventually("two model hosts", WATCHDOG, || {
        let hosts = hosts_of(daemon.pid());
        (hosts.len() == 2).then_some(hosts)
    });
    kill(*hosts.iter().max().unwrap(), "KILL");
    let fault = eventually_else(
        "the host's end latched",
        WATCHDOG,
        || status(&instance).fault,
        || format!("{hosts:?}\n{}", logs(dir.path())),
    );
    assert!(fault.contains("host"), "{fault}");
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 1000);
    assert_eq!(status(&instance).quarantined, 0);
    // Back to the previous model, whose host still runs: the fault is gone with it.
    ask(&["rollback"]);
    let s = status(&instance);
    assert_eq!(model_name(&s), Some("neuro-fuzzy"), "{s:?}");
    assert_eq!(s.fault, None, "{s:?}");
    // Three libraries staged and tried, none mapped by tribod itself.
    assert_eq!(s.libraries_mapped, 0, "{s:?}");
    let maps = std::fs::read_to_string(format!("/proc/{}/maps", daemon.pid())).unwrap();
    assert!(
        !maps.contains("tribo_plugin"),
        "tribod maps a model:\n{maps}"
    );
    let out = stop(daemon);
    assert!(out.status.success(), "{}", out.stderr);
    assert!(
        out.stderr
            .contains("was killed by SIGKILL from outside tribod"),
        "{}",
        out.stderr
    );
    drop(plant);
}

/// The model hosts `tribod` (pid `daemon`) runs: its children started with `--model-host`.
fn hosts_of(daemon: u32) -> Vec<u32> {
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
            let parent = stat
                .rsplit_once(") ")
                .and_then(|(_, rest)| rest.split(' ').nth(1)?.parse::<u32>().ok());
            let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
            parent == Some(daemon) && cmdline.split(|&b| b == 0).any(|a| a == b"--model-host")
        })
        .collect()
}

fn kill(pid: u32, signal: &str) {
    let done = std::process::Command::new("kill")
        .args([&format!("-{signal}"), &pid.to_string()])
        .status()
        .unwrap();
    assert!(done.success());
}
