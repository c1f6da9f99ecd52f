//! `triboctl` against a running `tribod`, through real processes: status and live
//! statistics over the control service, a fault shown as it happens, a clear answer when no
//! daemon runs, and clients killed mid-request that never hold up the loop.

use std::time::Duration;

use tribo_tests::*;

#[test]
fn status_and_stats_come_from_the_running_loop() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("ctl-status");
    let so = plugin("stribeck").display().to_string();
    let (_plant, daemon) = running_pair(
        dir.path(),
        &instance,
        Toml::new().set("friction_model.plugin", &so),
    );

    let status = status(&instance);
    assert_eq!(status.mode, "realtime");
    assert_eq!(status.rate_hz, 1000.0);
    let model = status.model.expect("a model is active");
    assert_eq!((model.name.as_str(), model.generation), ("stribeck", 1));
    assert_eq!(model.sha256.len(), 64);
    assert_eq!(status.fault, None);

    // The figures move with the loop.
    let first = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, first + 300);
    let second = stats(&instance);
    assert!(second.wake_up_p50_ns > 0);

    // `status --brief`: the same instance, model and figures, on one line's worth.
    let brief = json(&ctl(dir.path(), &instance, &["status", "--brief"]));
    assert_eq!(brief["instance"], instance.as_str(), "{brief}");
    assert_eq!(brief["model"], "stribeck", "{brief}");
    assert_eq!(brief["generation"], 1, "{brief}");
    assert!(
        brief["ticks"].as_u64().unwrap() >= second.counted.ticks,
        "{brief}"
    );
    assert!(
        brief["fault"].is_null() && brief["job"].is_null(),
        "{brief}"
    );
    assert!(brief.get("rollbacks").is_none(), "{brief}");

    // Human output names the same things.
    let human = triboctl(dir.path(), &["--instance", &instance, "status"]);
    assert!(
        human.stdout.contains("stribeck") && human.stdout.contains("realtime"),
        "{}",
        human.stdout
    );

    daemon.signal("TERM");
    assert!(daemon.wait(Duration::from_secs(20)).status.success());
}

#[test]
fn a_model_fault_shows_in_status() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("ctl-fault");
    let so = plugin("test_misbehave").display().to_string();
    let (_plant, daemon) = running_pair(
        dir.path(),
        &instance,
        Toml::new()
            .set("friction_model.plugin", &so)
            .set("friction_model.params.nan_after_calls", 500),
    );
    // No other fault shows on the way.
    eventually("the non-finite fault", WATCHDOG, || {
        let status = status(&instance);
        if status.fault.as_deref() == Some("the model returned a non-finite estimate") {
            return true;
        }
        assert_eq!(status.fault, None, "{status:?}");
        false
    });
    daemon.signal("TERM");
    assert!(daemon.wait(Duration::from_secs(20)).status.success());
}

#[test]
fn without_a_daemon_triboctl_says_so() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("ctl-none");
    let out = triboctl(dir.path(), &["--instance", &instance, "status"]);
    out.refused(
        ExitCode::Ipc,
        &format!("no tribod answers on instance \"{instance}\""),
    );
    let bad = triboctl(dir.path(), &["--instance", &instance, "teleport"]);
    bad.ended(ExitCode::Usage);
}

#[test]
fn killing_triboctl_mid_request_does_not_disturb_the_loop() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("ctl-kill");
    // In lockstep every sample is answered at once: a loop held up by the control thread
    // would show as ticks that stop, never as stale ones.
    let (_plant, daemon) = lockstep_pair(dir.path(), &instance, Toml::new(), 1000);
    let before = stats(&instance);
    for round in 0..20 {
        let client = Proc::spawn(
            dir.path(),
            &format!("killed-{round}"),
            &bin_dir().join("triboctl"),
            &["--instance", &instance, "stats"],
        );
        std::thread::sleep(Duration::from_millis(round % 5));
        client.signal("KILL");
        let _ = client.wait(Duration::from_secs(10));
    }
    wait_for_ticks(dir.path(), &instance, before.counted.ticks + 1000);
    let after = stats(&instance);
    assert_eq!(after.counted.stale_ticks, before.counted.stale_ticks);
    assert_eq!(
        after.counted.deadline_misses,
        before.counted.deadline_misses
    );
    daemon.signal("TERM");
    let daemon = daemon.wait(Duration::from_secs(20));
    assert!(daemon.status.success(), "{}", daemon.stderr);
}
