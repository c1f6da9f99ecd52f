//! Lockstep closed-loop throughput: real `tribo-plant` and `tribod` processes exchanging
//! 50 000 steps over iceoryx2, with busy-polling and with blocking wake-ups, in steps per
//! second. The time is the plant's own `run_s` (first sample sent to last period stepped):
//! the steady loop, without the processes' start-up.
//!
//! `cargo build --release --workspace && cargo bench -p tribod --bench lockstep`

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use criterion::{Criterion, Throughput, criterion_main};

const STEPS: u64 = 50_000;

fn run_pair(bin: &Path, dir: &Path, wait: &str, round: u64) -> Duration {
    let instance = format!("bench-{}-{wait}-{round}", std::process::id());
    std::fs::write(
        dir.join("plant.toml"),
        format!(
            "[ipc]\ninstance = \"{instance}\"\n[run]\nduration_s = {:?}\nwait = \"{wait}\"\n",
            STEPS as f64 / 1000.0
        ),
    )
    .unwrap();
    let summary = dir.join("plant-summary.json");
    std::fs::write(
        dir.join("daemon.toml"),
        format!("[ipc]\ninstance = \"{instance}\"\n[loop]\nwait = \"{wait}\"\n"),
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
    assert_eq!(summary["periods"], STEPS);
    Duration::from_secs_f64(summary["run_s"].as_f64().unwrap())
}

fn lockstep(c: &mut Criterion) {
    let bin = std::env::current_exe()
        .unwrap()
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .to_owned();
    assert!(
        bin.join("tribo-plant").is_file(),
        "cargo build --release --workspace first"
    );
    let dir = std::env::temp_dir().join(format!("tribo-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut group = c.benchmark_group("lockstep_closed_loop");
    group
        .sample_size(10)
        .throughput(Throughput::Elements(STEPS));
    for wait in ["spin", "event"] {
        let mut round = 0;
        group.bench_function(wait, |b| {
            b.iter_custom(|iters| {
                (0..iters)
                    .map(|_| {
                        round += 1;
                        run_pair(&bin, &dir, wait, round)
                    })
                    .sum()
            })
        });
    }
    group.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

#[allow(missing_docs)]
mod group {
    criterion::criterion_group!(benches, super::lockstep);
}
use group::benches;
criterion_main!(benches);
