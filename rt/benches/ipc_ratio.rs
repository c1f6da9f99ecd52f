//! The spin round trip of tribo's protocol over bare iceoryx2's, taken in turns, so that
//! both see the same host: `ROUNDS` rounds, each a batch of tribo round trips and a batch
//! of bare ones (the order alternating), the peers pinned to CPU 1 and the measuring
//! thread to CPU 0 where the host has two. A peer echoes only in its own batch and blocks
//! in the other's. Prints each side's median round trip and the ratio's median over the
//! rounds with its 95 % bootstrap interval.
//!
//! `cargo bench -p tribo-rt --bench ipc_ratio`

use std::sync::Arc;
use std::time::Duration;

use iceoryx2::prelude::*;

mod pingpong;
mod rounds;

use pingpong::{Gate, Peer, Wait, bare_round_trips, pin, tribo_round_trips};
use rounds::{median, ratios, two_cpus, with_interval};

/// Rounds of one tribo batch and one bare batch.
const ROUNDS: usize = 41;
/// Round trips in a batch (about 30 ms).
const BATCH: u64 = 20_000;

fn main() {
    set_log_level(LogLevel::Error);
    let cpus = two_cpus();
    let peer = Peer::gated(cpus.map(|(_, peer)| peer));
    let (tribo_peer, bare_peer) = (peer.clone(), Peer::gated(peer.cpu));
    let (tribo_on, bare_on) = (Arc::clone(&tribo_peer.gate), Arc::clone(&bare_peer.gate));
    let mut tribo = tribo_round_trips(Wait::Spin, "ratio", tribo_peer);
    let mut bare = bare_round_trips(Wait::Spin, "ratio", bare_peer);
    let _pinned = pin(cpus.map(|(own, _)| own));
    let batch = |gate: &Gate, run: &mut dyn FnMut(u64) -> Duration| {
        gate.open_for(|| run(BATCH)).as_secs_f64() * 1e9 / BATCH as f64
    };
    // Warm-up: caches, page faults, the peers' first wake-ups.
    for _ in 0..5 {
        batch(&tribo_on, &mut tribo);
        batch(&bare_on, &mut bare);
    }
    let (mut t, mut b) = (Vec::new(), Vec::new());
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
    }
    println!(
        "spin round trip, {ROUNDS} rounds of {BATCH} each in turns{}",
        if cpus.is_some() {
            ", peers on CPU 1, this thread on CPU 0"
        } else {
            ", unpinned (one CPU)"
        }
    );
    println!("  tribo          median {:>8.1} ns", median(&t));
    println!("  bare iceoryx2  median {:>8.1} ns", median(&b));
    println!(
        "  tribo / bare   median {}",
        with_interval(&ratios(&t, &b), 1.0, 3)
    );
    println!(
        "  bare round-trip limit: {:.0} round trips/s",
        1e9 / median(&b)
    );
}
