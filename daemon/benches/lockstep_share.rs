//! Spin lockstep's share of the bare-iceoryx2 round-trip limit, both measured in the same
//! run, in turns: `ROUNDS` rounds, each a bare ping-pong batch (two threads, one round trip
//! a step: the most steps a second any lockstep over iceoryx2 could make) and a real
//! `tribo-plant` and `tribod` pair in spin lockstep for `STEPS` steps (the plant's own
//! `run_s`, without start-up), the order alternating. Prints each side's median and the
//! share's median over the rounds with its 95 % bootstrap interval.
//!
//! `cargo build --release --workspace && cargo bench -p tribod --bench lockstep_share`

use iceoryx2::prelude::*;

#[path = "../../rt/benches/pingpong/mod.rs"]
mod pingpong;

mod pair;

use pair::{STEPS, run_pair};
const ROUNDS: usize = 11;
/// Bare round trips in a batch.
const BATCH: u64 = 200_000;

fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    set_log_level(LogLevel::Error);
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
    let dir = std::env::temp_dir().join(format!("tribo-share-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let on = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut bare = pingpong::bare_round_trips(
        pingpong::Wait::Spin,
        "share",
        pingpong::Peer {
            cpu: None,
            active: std::sync::Arc::clone(&on),
        },
    );
    let mut bare_batch = || {
        on.store(true, std::sync::atomic::Ordering::Relaxed);
        let t = bare(BATCH);
        on.store(false, std::sync::atomic::Ordering::Relaxed);
        BATCH as f64 / t.as_secs_f64()
    };
    bare_batch();
    let (mut limits, mut steps, mut shares) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..ROUNDS {
        let (limit, rate) = if round % 2 == 0 {
            let limit = bare_batch();
            (
                limit,
                STEPS as f64 / run_pair(&bin, &dir, "spin", round as u64).as_secs_f64(),
            )
        } else {
            let rate = STEPS as f64 / run_pair(&bin, &dir, "spin", round as u64).as_secs_f64();
            (bare_batch(), rate)
        };
        limits.push(limit);
        steps.push(rate);
        shares.push(rate / limit);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let mut sorted = shares.clone();
    sorted.sort_by(f64::total_cmp);
    println!("spin lockstep against the bare round-trip limit, {ROUNDS} rounds in turns");
    println!(
        "  bare iceoryx2 round trips  median {:>9.0} /s ({:.3} us)",
        median(&limits),
        1e6 / median(&limits)
    );
    println!(
        "  spin lockstep steps        median {:>9.0} /s",
        median(&steps)
    );
    println!(
        "  share of the limit         median {:.1} % (rounds from {:.1} % to {:.1} %)",
        100.0 * median(&shares),
        100.0 * sorted[0],
        100.0 * sorted[sorted.len() - 1]
    );
}
