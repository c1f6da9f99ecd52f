//! Plugins through the real daemon process: refused libraries leave nothing behind, and a
//! model that fails mid-run is caught at the boundary and never reaches the actuator.

use tribo_protocol::actuator_flags;
use tribo_rt::ipc::existing_services;
use tribo_tests::*;

fn daemon_with_plugin(dir: &std::path::Path, instance: &str, plugin: &str, params: &str) -> String {
    write(
        dir,
        "daemon.toml",
        &daemon_config(
            instance,
            Toml::new()
                .set("loop.startup_timeout_ms", 20000)
                .set("friction_model.plugin", plugin)
                .set("friction_model.params", tribo_tests::params(params)),
        ),
    )
}

/// Runs the daemon (not --check) on a plugin it must refuse; returns its stderr.
fn refused(tag: &str, plugin: &str, params: &str) -> String {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance(tag);
    let cfg = daemon_with_plugin(dir.path(), &instance, plugin, params);
    let out = run(dir.path(), "tribod", &tribod(), &[&cfg]);
    out.ended(ExitCode::Plugin);
    assert_eq!(
        existing_services(&instance).unwrap(),
        Vec::<String>::new(),
        "shared memory left behind"
    );
    assert!(!dir.path().join("daemon.csv").exists());
    out.stderr
}

#[test]
fn a_plugin_with_the_wrong_abi_version_is_refused() {
    let stderr = refused(
        "wrong-abi",
        &plugin("test_wrong_abi").display().to_string(),
        "",
    );
    assert!(
        stderr.contains(&format!(
            "ABI version 999, but this tribod speaks ABI version {}",
            tribo_plugin_api::abi::ABI_VERSION
        )),
        "{stderr}"
    );
}

#[test]
fn a_library_without_the_entry_symbol_is_refused() {
    let stderr = refused(
        "no-entry",
        &plugin("test_no_entry").display().to_string(),
        "",
    );
    assert!(
        stderr.contains("has no `tribo_plugin_entry` entry symbol"),
        "{stderr}"
    );
}

#[test]
fn a_file_that_is_not_a_library_is_refused() {
    let dir = TempDir::new().unwrap();
    let fake = write(
        dir.path(),
        "libtribo_plugin_fake.so",
        "#!/bin/sh\necho not a library\n",
    );
    let stderr = refused("not-a-library", &fake, "");
    assert!(stderr.contains("not a loadable shared library"), "{stderr}");
}

#[test]
fn a_model_whose_create_fails_is_refused_with_its_message() {
    let stderr = refused(
        "create-fails",
        &plugin("test_misbehave").display().to_string(),
        "fail_create = \"the rulebase file is missing\"",
    );
    assert!(
        stderr.contains("create failed: the rulebase file is missing"),
        "{stderr}"
    );
}

#[test]
fn check_loads_the_plugin_without_starting_the_loop() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("check");
    let cfg = daemon_with_plugin(
        dir.path(),
        &instance,
        &plugin("stribeck").display().to_string(),
        "",
    );
    let out = run(dir.path(), "tribod", &tribod(), &["--check", &cfg]);
    assert!(out.status.success(), "{}", out.stderr);
    assert!(
        out.stdout.contains("plugin stribeck 0.1.0"),
        "{}",
        out.stdout
    );
    assert!(out.stdout.contains("sha256"), "{}", out.stdout);
    assert!(out.stdout.contains("F_hat(v0) = 3.862"), "{}", out.stdout);
    assert!(existing_services(&instance).unwrap().is_empty());
}

/// Runs a lockstep pair with the misbehaving plugin; returns the run.
fn failing_model(tag: &str, params: &str) -> PairRun {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance(tag);
    let plugin = plugin("test_misbehave").display().to_string();
    let run = run_pair(
        dir.path(),
        &plant_config(&instance, 1.0, Toml::new()),
        &daemon_config(
            &instance,
            Toml::new()
                .set("friction_model.plugin", plugin.as_str())
                .set("friction_model.params", tribo_tests::params(params)),
        ),
    );
    let failures = run.daemon.stderr.matches("friction model failed").count();
    assert_eq!(failures, 1, "logged once:\n{}", run.daemon.stderr);
    let flags = run.daemon_trace.column("flags");
    let estimate = run.daemon_trace.column("friction_estimate_n");
    let fallback = f64::from(actuator_flags::PD_ONLY_FALLBACK | actuator_flags::MODEL_FAULT);
    // Ticks 0..100 use the model; from tick 100 on PD only, and never a non-finite value.
    assert!(flags[..100].iter().all(|&f| f == 0.0));
    assert!(estimate[..100].iter().all(|&e| e.abs() == 3.75));
    assert!(
        flags[100..].iter().all(|&f| f == fallback),
        "fallback flagged on every later tick"
    );
    assert!(estimate[100..].iter().all(|&e| e == 0.0));
    assert!(
        run.daemon_trace
            .column("force_n")
            .iter()
            .all(|f| f.is_finite())
    );
    assert!(
        run.plant_trace
            .column("force_n")
            .iter()
            .all(|f| f.is_finite())
    );
    run
}

#[test]
fn a_panicking_model_is_caught_and_the_loop_falls_back_to_pd() {
    let run = failing_model("panics", "panic_after_calls = 100");
    let fault = run.summary["model_fault"].as_str().unwrap();
    assert!(
        fault.contains("panicking on call 101 as configured"),
        "{fault}"
    );
    assert_eq!(run.summary["ticks"].as_u64(), Some(1000));
}

#[test]
fn a_non_finite_estimate_never_reaches_the_actuator() {
    let run = failing_model("nan", "nan_after_calls = 100");
    assert!(
        run.summary["model_fault"]
            .as_str()
            .unwrap()
            .contains("non-finite")
    );
}
