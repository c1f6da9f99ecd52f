//! The spin round trip of tribo's protocol over bare iceoryx2's, taken in turns, so that
//! both see the same host: `ROUNDS` rounds, each a batch of tribo round trips and a batch
//! of bare ones (the order alternating), the peers pinned to CPU 1 and the measuring
//! thread to CPU 0 where the host has two. A peer echoes only in its own batch and sleeps
//! in the other's. Prints each side's median round trip and the ratio's median over the
//! rounds with its 95 % bootstrap interval.
//!
//! `cargo bench -p tribo-rt --bench ipc_ratio`

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;

mod pingpong;

use pingpong::{Peer, Wait, bare_round_trips, pin, tribo_round_trips};

/// Rounds of one tribo batch and one bare batch.
const ROUNDS: usize = 41;
/// Round trips in a batch (about 30 ms).
const BATCH: u64 = 20_000;

fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The 95 % percentile-bootstrap interval of the median (a fixed-seed generator: the same
/// rounds give the same interval).
fn interval(values: &[f64]) -> (f64, f64) {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut medians: Vec<f64> = (0..2000)
        .map(|_| {
            let resample: Vec<f64> = (0..values.len())
                .map(|_| values[(next() % values.len() as u64) as usize])
                .collect();
            median(&resample)
        })
        .collect();
    medians.sort_by(f64::total_cmp);
    (medians[50], medians[1949])
}

fn main() {
    set_log_level(LogLevel::Error);
    let two = std::thread::available_parallelism().is_ok_and(|n| n.get() >= 2);
    let (own_cpu, peer_cpu) = if two {
        (Some(0), Some(1))
    } else {
        (None, None)
    };
    let peer = |active: &Arc<AtomicBool>| Peer {
        cpu: peer_cpu,
        active: Arc::clone(active),
    };
    let tribo_on = Arc::new(AtomicBool::new(false));
    let bare_on = Arc::new(AtomicBool::new(false));
    let mut tribo = tribo_round_trips(Wait::Spin, "ratio", peer(&tribo_on));
    let mut bare = bare_round_trips(Wait::Spin, "ratio", peer(&bare_on));
    let _pinned = pin(own_cpu);
    let batch = |on: &AtomicBool, run: &mut dyn FnMut(u64) -> Duration| {
        on.store(true, Ordering::Relaxed);
        // The peer wakes from its 100 us rest within the first round trips.
        let elapsed = run(BATCH);
        on.store(false, Ordering::Relaxed);
        elapsed.as_secs_f64() * 1e9 / BATCH as f64
    };
    // Warm-up: caches, page faults, the peers' first wake-ups.
    for _ in 0..5 {
        batch(&tribo_on, &mut tribo);
        batch(&bare_on, &mut bare);
    }
    let (mut t, mut b, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..ROUNDS {
        let (tn, bn) = if round % 2 == 0 {
            let tn = batch(&tribo_on, &mut tribo);
            (tn, batch(&bare_on, &mut bare))
        } else {
            let bn = batch(&bare_on, &mut bare);
            (batch(&tribo_on, &mut tribo), bn)
        };
        t.push(tn);
        b.push(bn);
        ratios.push(tn / bn);
    }
    let (low, high) = interval(&ratios);
    println!(
        "spin round trip, {ROUNDS} rounds of {BATCH} each in turns{}",
        if two {
            ", peers on CPU 1, this thread on CPU 0"
        } else {
            ", unpinned (one CPU)"
        }
    );
    println!("  tribo          median {:>8.1} ns", median(&t));
    println!("  bare iceoryx2  median {:>8.1} ns", median(&b));
    println!(
        "  tribo / bare   median {:.3} [95 % bootstrap {low:.3}, {high:.3}]",
        median(&ratios)
    );
    println!(
        "  bare round-trip limit: {:.0} round trips/s",
        1e9 / median(&b)
    );
}
