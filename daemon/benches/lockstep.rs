//! Lockstep closed-loop throughput: real `tribo-plant` and `tribod` processes exchanging
//! 50 000 steps over iceoryx2, with busy-polling and with blocking wake-ups, in steps per
//! second. The time is the plant's own `run_s` (first sample sent to last period stepped):
//! the steady loop, without the processes' start-up. Spinning, the plant is pinned to CPU 0
//! and the daemon to CPU 1 where the host has two.
//!
//! `cargo build --release --workspace && cargo bench -p tribod --bench lockstep`

use criterion::{Criterion, Throughput, criterion_main};

mod pair;
#[path = "../../rt/benches/rounds/mod.rs"]
mod rounds;

use pair::run_pair;

/// Steps of one run.
const STEPS: u64 = 50_000;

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
    // Spinning, each side on a CPU of its own where the host has two. Blocking, unpinned:
    // the scheduler may then put both on one CPU, where a wake-up is a context switch and
    // not another vCPU's exit from idle (on 2026-12-21, pinned apart: 5 700 steps/s;
    // unpinned: 10 300).
    let spin_cpus = rounds::two_cpus();
    let cpus = |wait| if wait == "spin" { spin_cpus } else { None };
    for wait in ["spin", "event"] {
        let mut round = 0;
        group.bench_function(wait, |b| {
            b.iter_custom(|iters| {
                (0..iters)
                    .map(|_| {
                        round += 1;
                        run_pair(&bin, &dir, wait, STEPS, cpus(wait), round)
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
