//! One lockstep run of real `tribo-plant` and `tribod` processes, both benches' own.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// Runs `steps` lockstep steps with `wait` (`spin` or `event`) on an instance of its own,
/// the plant's loop pinned to `cpus.0` and the daemon's to `cpus.1` when given; the
/// plant's steady `run_s`.
pub fn run_pair(
    bin: &Path,
    dir: &Path,
    wait: &str,
    steps: u64,
    cpus: Option<(usize, usize)>,
    round: u64,
) -> Duration {
    let pin = |cpu: Option<usize>| {
        cpu.map(|cpu| format!("[realtime]\ncpu = {cpu}\n"))
            .unwrap_or_default()
    };
    let instance = format!("bench-{}-{wait}-{round}", std::process::id());
    std::fs::write(
        dir.join("plant.toml"),
        format!(
            "[ipc]\ninstance = \"{instance}\"\n[run]\nduration_s = {:?}\nwait = \"{wait}\"\n{}",
            steps as f64 / 1000.0,
            pin(cpus.map(|(plant, _)| plant))
        ),
    )
    .unwrap();
    let summary = dir.join("plant-summary.json");
    std::fs::write(
        dir.join("daemon.toml"),
        format!(
            "[ipc]\ninstance = \"{instance}\"\n[loop]\nwait = \"{wait}\"\n{}",
            pin(cpus.map(|(_, daemon)| daemon))
        ),
    )
    .unwrap();
    let mut plant = Command::new(bin.join("tribo-plant"))
        .arg(dir.join("plant.toml"))
        .arg("--summary-json")
        .arg(&summary)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let daemon = Command::new(bin.join("tribod"))
        .arg(dir.join("daemon.toml"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(daemon.success() && plant.wait().unwrap().success());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(summary["periods"], steps);
    Duration::from_secs_f64(summary["run_s"].as_f64().unwrap())
}
