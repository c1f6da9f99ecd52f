//! What happens when a model that passed its pre-flight takes the daemon down after going
//! live, through real processes: the crash memory names it at the restart and
//! quarantines it, the restarted daemon runs the config's model and refuses the library
//! until an operator clears it; a model stuck in a call is ended by the supervisor (exit
//! 7), and SIGTERM ends a stuck daemon too. The realtime plant applies zero force
//! whenever the commands are stale, throughout.

use std::path::Path;
use std::time::Duration;

use tribo_rt::ipc::existing_services;
use tribo_tests::*;

/// A realtime pair with Stribeck from the config, `faults` the `[faults]` body, and a
/// budget no stall of the host reaches (else probation could roll the model back before
/// it misbehaves).
fn pair(dir: &Path, instance: &str, faults: &str) -> (Proc, Proc) {
    running_pair(
        dir,
        instance,
        &format!(
            "[friction_model]\nplugin = {:?}\n[swap]\n{CALM_BUDGET}\n[faults]\n{faults}",
            so("stribeck")
        ),
    )
}

/// Swaps in the misbehaving model with `params`; returns its SHA-256.
fn swap_misbehave(dir: &Path, instance: &str, params: &str) -> String {
    let file = write(dir, "misbehave.toml", params);
    let answer = json(&ctl(
        dir,
        instance,
        &["swap", &so("test_misbehave"), "--params", &file],
    ));
    answer["model"]["sha256"].as_str().unwrap().to_owned()
}

/// Starts the daemon again on the config `running_pair` wrote, as systemd would.
fn restart(dir: &Path, instance: &str) -> Proc {
    let daemon = Proc::spawn(dir, "daemon-again", &tribod(), &["daemon.toml"]);
    wait_until(
        "the restarted tribod answering",
        Duration::from_secs(30),
        || ctl(dir, instance, &["status"]).status.success(),
    );
    daemon
}

/// Stops the plant and checks its trace: zero force on every stale row, and stale rows
/// there were (the daemon was gone for a while).
fn stop_plant_and_check(dir: &Path, plant: Proc) {
    plant.signal("TERM");
    let out = plant.wait(Duration::from_secs(30));
    assert!(out.status.success(), "{}", out.stderr);
    let trace = Trace::read(&dir.join("plant.csv"));
    let stale = trace.column("actuator_stale");
    let force = trace.column("force_n");
    assert!(stale.contains(&1.0), "the daemon was never missed");
    for (i, (&s, &f)) in stale.iter().zip(&force).enumerate() {
        assert!(
            s == 0.0 || f == 0.0,
            "row {i}: force {f} N on a stale command"
        );
    }
}

/// The restarted daemon's account of the crash, and the quarantine it keeps.
fn assert_quarantined(dir: &Path, instance: &str, sha256: &str, stalled: bool) {
    let status = status(dir, instance);
    let crash = &status["previous_crash"];
    assert_eq!(crash["model"], "misbehave", "{status}");
    assert_eq!(crash["sha256"], sha256, "{status}");
    assert_eq!(crash["generation"], 2, "{status}");
    assert_eq!(crash["stalled"], stalled, "{status}");
    // The config's model runs again.
    assert_eq!(status["model"]["name"], "stribeck", "{status}");
    assert_eq!(status["quarantined"], 1, "{status}");
    let log = std::fs::read_to_string(dir.join("daemon-again.stderr")).unwrap();
    assert!(log.contains("the previous run ended abnormally"), "{log}");
    // The same file again: refused, naming the crash.
    let out = ctl(dir, instance, &["swap", &so("test_misbehave")]);
    assert_eq!(out.code(), Some(1), "{}", out.stderr);
    assert!(out.stderr.contains("is quarantined"), "{}", out.stderr);
    assert!(out.stderr.contains("ended abnormally"), "{}", out.stderr);
    let listed = json(&ctl(dir, instance, &["quarantine", "list"]));
    assert_eq!(listed["quarantined"][0]["sha256"], sha256, "{listed}");
    // Cleared by an operator: loadable again.
    let cleared = json(&ctl(dir, instance, &["quarantine", "clear", sha256]));
    assert_eq!(cleared["cleared"]["model"], "misbehave", "{cleared}");
    assert_eq!(cleared["quarantined"], serde_json::json!([]), "{cleared}");
    let not_there = ctl(dir, instance, &["quarantine", "clear", sha256]);
    assert_eq!(not_there.code(), Some(1), "{}", not_there.stderr);
}

/// On a fresh pair with `[faults]` body `faults`, swaps in the misbehaving model with
/// `params` (it passes the pre-flight: a hundred calls), waits for the daemon to end with
/// `code` (`None`: a signal), restarts it and checks the crash memory and the quarantine,
/// then the plant's trace; returns the first daemon's stderr.
fn quarantined_after(tag: &str, faults: &str, params: &str, code: Option<i32>) -> String {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance(tag);
    let (plant, daemon) = pair(dir.path(), &instance, faults);
    let sha256 = swap_misbehave(dir.path(), &instance, params);
    let ended = daemon.wait(Duration::from_secs(60));
    assert_eq!(ended.code(), code, "{}", ended.stderr);

    let again = restart(dir.path(), &instance);
    assert_quarantined(dir.path(), &instance, &sha256, code == Some(7));
    stop(again);
    stop_plant_and_check(dir.path(), plant);
    assert!(existing_services(&instance).unwrap().is_empty());
    ended.stderr
}

#[test]
fn a_model_that_crashes_the_daemon_is_quarantined_at_the_restart() {
    // SIGSEGV on its 1501st live tick.
    quarantined_after("crash-quarantine", "", "segfault_after_calls = 1500", None);
}

#[test]
fn a_model_that_ends_the_process_with_status_0_is_quarantined_too() {
    let stderr = quarantined_after(
        "exit0-quarantine",
        "",
        "exit_after_calls = 1500\nexit_status = 0",
        Some(0),
    );
    // It did not vanish without a word.
    assert!(
        stderr.contains("a library it loaded called exit()"),
        "{stderr}"
    );
}

#[test]
fn a_stuck_model_is_ended_by_the_supervisor_and_quarantined() {
    // A minute inside one estimate; the supervisor waits half a second.
    let stderr = quarantined_after(
        "stall",
        "loop_stall_ms = 500",
        "sleep_after_calls = 1500\nsleep_us = 60000000",
        Some(7),
    );
    assert!(
        stderr.contains("it is stuck in this model") && stderr.contains("misbehave"),
        "{stderr}"
    );
}

#[test]
fn sigterm_ends_a_daemon_whose_loop_is_stuck() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("stuck-term");
    // The supervisor would wait ten minutes: only the stop signal ends it.
    let (plant, daemon) = pair(dir.path(), &instance, "loop_stall_ms = 600000");
    swap_misbehave(
        dir.path(),
        &instance,
        "sleep_after_calls = 1500\nsleep_us = 60000000",
    );
    // Stuck, and seen to be: the heartbeat ages while status still answers.
    wait_until("the heartbeat to age", Duration::from_secs(60), || {
        let out = ctl(dir.path(), &instance, &["stats"]);
        out.status.success()
            && serde_json::from_str::<serde_json::Value>(&out.stdout)
                .ok()
                .and_then(|s| s["heartbeat_age_ms"].as_f64())
                .is_some_and(|age| age > 1000.0)
    });
    let status = status(dir.path(), &instance);
    assert!(
        status["heartbeat_age_ms"].as_f64().unwrap() > 1000.0,
        "{status}"
    );
    daemon.signal("TERM");
    let ended = daemon.wait(Duration::from_secs(30));
    assert_eq!(ended.code(), Some(7), "{}", ended.stderr);
    assert!(
        ended.stderr.contains("did not stop within"),
        "{}",
        ended.stderr
    );
    stop_plant_and_check(dir.path(), plant);
    // What the next start does first: the dead daemon's services go.
    tribo_rt::cleanup::remove_stale_and_log(&instance);
    assert!(existing_services(&instance).unwrap().is_empty());
}

#[test]
fn a_quarantined_config_model_starts_pd_only_with_the_fault_shown() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("config-quarantined");
    // The config's own model crashes the daemon on its 1501st live tick.
    let (plant, daemon) = running_pair(
        dir.path(),
        &instance,
        &format!(
            "[friction_model]\nplugin = {:?}\n[friction_model.params]\nsegfault_after_calls = 1500\n[swap]\n{CALM_BUDGET}",
            so("test_misbehave")
        ),
    );
    let sha256 = status(dir.path(), &instance)["model"]["sha256"]
        .as_str()
        .unwrap()
        .to_owned();
    let died = daemon.wait(Duration::from_secs(60));
    assert_eq!(died.code(), None, "killed by a signal: {}", died.stderr);

    // Restarted: PD only, the fault says why, and it stays up (no restart loop).
    let again = restart(dir.path(), &instance);
    let status = status(dir.path(), &instance);
    assert!(status["model"].is_null(), "{status}");
    assert_eq!(status["previous_crash"]["generation"], 1, "{status}");
    let fault = status["fault"].as_str().unwrap_or_default();
    assert!(
        fault.contains("is quarantined") && fault.contains(&sha256) && fault.contains("PD only"),
        "{status}"
    );
    let at = ticks(dir.path(), &instance);
    wait_for_ticks(dir.path(), &instance, at + 500);
    // An operator swaps a good model in: the fault is gone.
    json(&ctl(dir.path(), &instance, &["swap", &so("stribeck")]));
    let status = tribo_tests::status(dir.path(), &instance);
    assert!(status["fault"].is_null(), "{status}");
    assert_eq!(status["model"]["name"], "stribeck", "{status}");
    stop(again);
    stop_plant_and_check(dir.path(), plant);
}
