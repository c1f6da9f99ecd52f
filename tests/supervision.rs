//! What happens when a model that passed its pre-flight takes the daemon down after going
//! live, through real processes: the crash memory names it at the restart and
//! quarantines it, the restarted daemon runs the config's model and refuses the library
//! until an operator clears it; a model stuck in a call is ended by the supervisor (exit
//! 7), and SIGTERM ends a stuck daemon too. The realtime plant applies zero force
//! whenever the commands are stale, throughout.

use std::path::Path;
use std::time::Duration;

use tribo_protocol::control::CrashRecord;
use tribo_rt::ipc::existing_services;
use tribo_tests::*;

/// A realtime pair with Stribeck from the config, `faults` the `[faults]` body, and a
/// budget no stall of the host reaches (else probation could roll the model back before
/// it misbehaves).
fn pair(dir: &Path, instance: &str, faults: Toml) -> (Proc, Proc) {
    running_pair(
        dir,
        instance,
        Toml::new().model("stribeck").calm().with(faults),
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
    Client::wait_for(instance);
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
    let status = status(instance);
    let crash = status.previous_crash.as_ref().expect("a previous crash");
    assert_eq!(crash.model.as_deref(), Some("misbehave"), "{status:?}");
    assert_eq!(crash.sha256.as_deref(), Some(sha256), "{status:?}");
    assert_eq!(crash.generation, 2, "{status:?}");
    assert_eq!(crash.stalled, stalled, "{status:?}");
    // The config's model runs again.
    assert_eq!(model_name(&status), Some("stribeck"), "{status:?}");
    assert_eq!(status.quarantined, 1, "{status:?}");
    let log = std::fs::read_to_string(dir.join("daemon-again.stderr")).unwrap();
    assert!(log.contains("the previous run ended abnormally"), "{log}");
    // The same file again: refused, naming the crash.
    let out = ctl(dir, instance, &["swap", &so("test_misbehave")]);
    out.refused(ExitCode::Refused, "is quarantined");
    assert!(out.stderr.contains("ended abnormally"), "{}", out.stderr);
    let listed = json(&ctl(dir, instance, &["quarantine", "list"]));
    assert_eq!(listed["quarantined"][0]["sha256"], sha256, "{listed}");
    // Cleared by an operator: loadable again.
    let cleared = json(&ctl(dir, instance, &["quarantine", "clear", sha256]));
    assert_eq!(cleared["cleared"]["model"], "misbehave", "{cleared}");
    assert_eq!(cleared["quarantined"], serde_json::json!([]), "{cleared}");
    let not_there = ctl(dir, instance, &["quarantine", "clear", sha256]);
    not_there.ended(ExitCode::Refused);
}

/// On a fresh pair with `[faults]` body `faults`, swaps in the misbehaving model with
/// `params` (it passes the pre-flight: a hundred calls), waits for the daemon to end with
/// `code` (`None`: a signal), restarts it and checks the crash memory and the quarantine,
/// then the plant's trace; returns the first daemon's stderr.
fn quarantined_after(tag: &str, faults: Toml, params: &str, code: Option<ExitCode>) -> String {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance(tag);
    let (plant, daemon) = pair(dir.path(), &instance, faults);
    let sha256 = swap_misbehave(dir.path(), &instance, params);
    let ended = daemon.wait(Duration::from_secs(60));
    match code {
        Some(code) => {
            ended.ended(code);
        }
        None => assert_eq!(ended.code(), None, "killed by a signal: {}", ended.stderr),
    }

    let again = restart(dir.path(), &instance);
    assert_quarantined(
        dir.path(),
        &instance,
        &sha256,
        code == Some(ExitCode::Stalled),
    );
    stop(again);
    stop_plant_and_check(dir.path(), plant);
    assert!(existing_services(&instance).unwrap().is_empty());
    ended.stderr
}

#[test]
fn a_model_that_crashes_the_daemon_is_quarantined_at_the_restart() {
    // SIGSEGV on its 1501st live tick.
    quarantined_after(
        "crash-quarantine",
        Toml::new(),
        "segfault_after_calls = 1500",
        None,
    );
}

#[test]
fn a_model_that_ends_the_process_with_status_0_is_quarantined_too() {
    let stderr = quarantined_after(
        "exit0-quarantine",
        Toml::new(),
        "exit_after_calls = 1500\nexit_status = 0",
        Some(ExitCode::Ok),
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
        Toml::new().set("faults.loop_stall_ms", 500),
        "sleep_after_calls = 1500\nsleep_us = 60000000",
        Some(ExitCode::Stalled),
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
    let (plant, daemon) = pair(
        dir.path(),
        &instance,
        Toml::new().set("faults.loop_stall_ms", 600000),
    );
    swap_misbehave(
        dir.path(),
        &instance,
        "sleep_after_calls = 1500\nsleep_us = 60000000",
    );
    // Stuck, and seen to be: the heartbeat ages while status still answers.
    let client = Client::wait_for(&instance);
    eventually("the heartbeat to age", Duration::from_secs(60), || {
        client.stats().heartbeat_age_ms > 1000.0
    });
    drop(client);
    let status = status(&instance);
    assert!(status.heartbeat_age_ms > 1000.0, "{status:?}");
    daemon.signal("TERM");
    let ended = daemon.wait(Duration::from_secs(30));
    ended.ended(ExitCode::Stalled).says("did not stop within");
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
        Toml::new()
            .model("test_misbehave")
            .set("friction_model.params.segfault_after_calls", 1500)
            .calm(),
    );
    let sha256 = active_sha256(&instance);
    let died = daemon.wait(Duration::from_secs(60));
    assert_eq!(died.code(), None, "killed by a signal: {}", died.stderr);

    // Restarted: PD only, the fault says why, and it stays up (no restart loop).
    let again = restart(dir.path(), &instance);
    let status = status(&instance);
    assert!(status.model.is_none(), "{status:?}");
    assert_eq!(
        status.previous_crash.as_ref().map(|c| c.generation),
        Some(1),
        "{status:?}"
    );
    let fault = status.fault.as_deref().unwrap_or_default();
    assert!(
        fault.contains("is quarantined") && fault.contains(&sha256) && fault.contains("PD only"),
        "{status:?}"
    );
    let at = ticks(&instance);
    wait_for_ticks(dir.path(), &instance, at + 500);
    // An operator swaps a good model in: the fault is gone.
    json(&ctl(dir.path(), &instance, &["swap", &so("stribeck")]));
    let status = tribo_tests::status(&instance);
    assert!(status.fault.is_none(), "{status:?}");
    assert_eq!(model_name(&status), Some("stribeck"), "{status:?}");
    stop(again);
    stop_plant_and_check(dir.path(), plant);
}

/// The SHA-256 of the model the daemon on `instance` runs.
fn active_sha256(instance: &str) -> String {
    status(instance).model.expect("a model is active").sha256
}

/// `previous_crash` of the daemon on `instance`, after a restart.
fn previous_crash(instance: &str) -> CrashRecord {
    status(instance).previous_crash.expect("a previous crash")
}

#[test]
fn an_external_kill_segv_quarantines_nothing() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("external-segv");
    let (plant, daemon) = pair(dir.path(), &instance, Toml::new());
    // An operator's `kill -SEGV PID`: a signal sent by a process, not a fault. It ends the
    // daemon at once (the first one, too).
    daemon.signal("SEGV");
    let died = daemon.wait(Duration::from_secs(60));
    assert_eq!(died.code(), None, "ended by the signal: {}", died.stderr);

    let again = restart(dir.path(), &instance);
    let crash = previous_crash(&instance);
    assert!(crash.cause.contains("SIGSEGV sent by process"), "{crash:?}");
    // Explained, and not by the model: not even a suspect.
    assert!(!crash.blamed, "{crash:?}");
    assert!(!crash.suspect, "{crash:?}");
    assert_eq!(crash.unexplained_ends, 0, "{crash:?}");
    assert_eq!(crash.model.as_deref(), Some("stribeck"), "{crash:?}");
    let status = status(&instance);
    assert_eq!(status.quarantined, 0, "{status:?}");
    assert_eq!(model_name(&status), Some("stribeck"), "{status:?}");
    assert!(status.fault.is_none(), "{status:?}");
    stop(again);
    stop_plant_and_check(dir.path(), plant);
}

#[test]
fn a_sigkill_quarantines_nothing_and_a_second_within_the_hour_does() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("sigkill-suspect");
    let (plant, daemon) = pair(dir.path(), &instance, Toml::new());
    let sha256 = active_sha256(&instance);
    daemon.signal("KILL");
    daemon.wait(Duration::from_secs(60));

    // No evidence: the same model runs again, as a suspect.
    let again = restart(dir.path(), &instance);
    let crash = previous_crash(&instance);
    assert!(crash.cause.contains("cause unknown"), "{crash:?}");
    assert!(crash.suspect, "{crash:?}");
    assert_eq!(crash.unexplained_ends, 1, "{crash:?}");
    let status = tribo_tests::status(&instance);
    assert_eq!(
        status.model.as_ref().map(|m| m.sha256.as_str()),
        Some(sha256.as_str()),
        "{status:?}"
    );
    assert_eq!(status.quarantined, 0, "{status:?}");
    let log = std::fs::read_to_string(dir.path().join("daemon-again.stderr")).unwrap();
    assert!(log.contains("it runs again, as a suspect"), "{log}");

    // The second end without evidence with the same library active, within the hour.
    again.signal("KILL");
    again.wait(Duration::from_secs(60));
    let third = restart(dir.path(), &instance);
    let crash = previous_crash(&instance);
    assert!(crash.blamed, "{crash:?}");
    assert_eq!(crash.unexplained_ends, 2, "{crash:?}");
    let status = tribo_tests::status(&instance);
    assert!(status.model.is_none(), "PD only: {status:?}");
    assert_eq!(status.quarantined, 1, "{status:?}");
    stop(third);
    stop_plant_and_check(dir.path(), plant);
}

#[test]
fn a_second_daemon_on_a_live_instance_changes_nothing() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("second-daemon");
    let (plant, daemon) = pair(dir.path(), &instance, Toml::new());
    // The running daemon's files, as they are before the second one starts.
    let record = dir.path().join(format!("tribod-{instance}.active.json"));
    let before = std::fs::read(&record).unwrap();
    let at = ticks(&instance);

    let second = Proc::spawn(dir.path(), "second", &tribod(), &["daemon.toml"])
        .wait(Duration::from_secs(60));
    second.refused(ExitCode::Ipc, "another tribod serves instance");
    // Nothing it could have touched was: the record, the quarantine, the live daemon.
    assert_eq!(std::fs::read(&record).unwrap(), before);
    assert!(!dir.path().join("quarantine.json").exists());
    wait_for_ticks(dir.path(), &instance, at + 500);
    let status = status(&instance);
    assert_eq!(model_name(&status), Some("stribeck"), "{status:?}");
    assert_eq!(status.quarantined, 0, "{status:?}");

    // The live daemon's own clean stop is what the record says at the next start.
    stop(daemon);
    let again = restart(dir.path(), &instance);
    assert_eq!(tribo_tests::status(&instance).previous_crash, None);
    stop(again);
    stop_plant_and_check(dir.path(), plant);
}

#[test]
fn a_record_cut_short_by_a_kill_mid_write_never_blocks_the_next_start() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("record-cut");
    // What a daemon killed in the middle of writing its record could leave, were writes
    // not whole: half a record, and the temporary file of the write it was making.
    std::fs::write(
        dir.path().join(format!("tribod-{instance}.active.json")),
        "{\n  \"pid\": 4242,\n  \"started_unix_s\": 17",
    )
    .unwrap();
    std::fs::write(
        dir.path()
            .join(format!("tribod-{instance}.active.json.4242.3.tmp")),
        "{\n  \"pid\": 42",
    )
    .unwrap();
    let (plant, daemon) = pair(dir.path(), &instance, Toml::new());
    let crash = previous_crash(&instance);
    assert!(
        crash.cause.contains("unreadable") && crash.cause.contains("set aside as"),
        "{crash:?}"
    );
    let status = status(&instance);
    assert_eq!(model_name(&status), Some("stribeck"), "{status:?}");
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(!names.iter().any(|n| n.ends_with(".tmp")), "{names:?}");
    assert!(
        names.iter().any(|n| n.contains(".active.json.unreadable-")),
        "{names:?}"
    );
    stop(daemon);
    stop_plant_and_check(dir.path(), plant);
}

/// One thread of a process, as `/proc` shows it.
#[derive(Debug)]
struct ThreadView {
    tid: u32,
    name: String,
    /// The scheduling policy (0 SCHED_OTHER, 1 SCHED_FIFO).
    policy: u32,
    /// The CPUs it may run on (`Cpus_allowed_list`).
    cpus: String,
}

fn threads(pid: u32) -> Vec<ThreadView> {
    let mut all = Vec::new();
    for entry in std::fs::read_dir(format!("/proc/{pid}/task")).unwrap() {
        let task = entry.unwrap().path();
        let Ok(stat) = std::fs::read_to_string(task.join("stat")) else {
            continue; // ended meanwhile
        };
        let Ok(status) = std::fs::read_to_string(task.join("status")) else {
            continue;
        };
        let name = stat[stat.find('(').unwrap() + 1..stat.rfind(')').unwrap()].to_owned();
        // Fields after the name, from field 3 (state) on: policy is field 41.
        let fields: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..]
            .split_whitespace()
            .collect();
        all.push(ThreadView {
            tid: task.file_name().unwrap().to_string_lossy().parse().unwrap(),
            name,
            policy: fields[41 - 3].parse().unwrap(),
            cpus: status
                .lines()
                .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
                .unwrap()
                .trim()
                .to_owned(),
        });
    }
    all
}

/// The realtime section of a rig: SCHED_FIFO 80 on CPU 1, memory locked, nothing less.
fn rig_realtime() -> Toml {
    Toml::new()
        .set("realtime.policy", "fifo")
        .set("realtime.priority", 80)
        .set("realtime.cpu", 1)
        .set("realtime.lock_memory", true)
        .set("realtime.require_rt", true)
}

/// True where a FIFO-pinned pair can run: root (CI), two CPUs at least.
fn fifo_allowed(test: &str) -> bool {
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let ok = tribo_rt::realtime::effective_uid() == 0 && cpus >= 2;
    if !ok {
        eprintln!("{test}: skipped: SCHED_FIFO and pinning need root and 2 CPUs (CI has both)");
    }
    ok
}

/// A FIFO-pinned realtime pair (as a rig runs it) on `instance` with `[faults]`
/// `loop_stall_ms = stall_ms`, whose threads are checked: the loop at SCHED_FIFO on CPU 1,
/// every helper at SCHED_OTHER off it. Then the misbehaving model is swapped in, to spin
/// forever in its estimate at FIFO 80 on the loop's CPU.
fn fifo_pair_stuck_in_a_model(dir: &Path, instance: &str, stall_ms: u64) -> (Proc, Proc) {
    let (plant, daemon) = pair(
        dir,
        instance,
        Toml::new()
            .set("faults.loop_stall_ms", stall_ms)
            .with(rig_realtime()),
    );
    let seen = threads(daemon.pid());
    let main = seen.iter().find(|t| t.tid == daemon.pid()).unwrap();
    assert_eq!((main.policy, main.cpus.as_str()), (1, "1"), "{seen:?}");
    for name in ["tribod-supervis", "tribod-control", "tribod-writer"] {
        let helper = seen
            .iter()
            .find(|t| t.name == name)
            .unwrap_or_else(|| panic!("no thread {name}: {seen:?}"));
        assert!(
            !helper.cpus.split([',', '-']).any(|c| c == "1"),
            "{name} may run on the loop's CPU: {seen:?}"
        );
    }
    for other in seen.iter().filter(|t| t.tid != daemon.pid()) {
        assert_eq!(other.policy, 0, "{other:?} inherited the loop's policy");
    }
    swap_misbehave(dir, instance, "spin_after_calls = 1500");
    (plant, daemon)
}

/// Both cases in one test, one after the other: two loops spinning at FIFO 80 on CPU 1
/// at once would starve each other (the one that does not hold the CPU never runs, and
/// its supervisor rightly says the loop stalled outside any model call).
#[test]
fn a_fifo_pinned_loop_spinning_in_a_model_is_still_supervised() {
    if !fifo_allowed("a_fifo_pinned_loop_spinning_in_a_model_is_still_supervised") {
        return;
    }
    // The supervisor ends it after loop_stall_ms, naming the model.
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("fifo-stall");
    let (plant, daemon) = fifo_pair_stuck_in_a_model(dir.path(), &instance, 1500);
    let ended = daemon.wait(Duration::from_secs(120));
    ended.ended(ExitCode::Stalled);
    assert!(
        ended.stderr.contains("it is stuck in this model") && ended.stderr.contains("misbehave"),
        "{}",
        ended.stderr
    );
    stop_plant_and_check(dir.path(), plant);

    // The supervisor would wait ten minutes: SIGTERM ends it.
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("fifo-term");
    let (plant, daemon) = fifo_pair_stuck_in_a_model(dir.path(), &instance, 600_000);
    let client = Client::wait_for(&instance);
    eventually("the heartbeat to age", Duration::from_secs(60), || {
        client.stats().heartbeat_age_ms > 1000.0
    });
    drop(client);
    daemon.signal("TERM");
    let ended = daemon.wait(Duration::from_secs(60));
    ended.ended(ExitCode::Stalled).says("did not stop within");
    stop_plant_and_check(dir.path(), plant);
}
