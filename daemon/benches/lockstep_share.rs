//! Spin lockstep's share of the bare-iceoryx2 round-trip limit, measured in the same run,
//! in turns: `ROUNDS` rounds, each of three sides in a rotating order:
//!
//! - the limit: a bare ping-pong batch (two threads, one round trip a step: the most steps
//!   a second any lockstep over iceoryx2 could make);
//! - the floor: the same ping-pong with the default plant stepping its period and taking
//!   its next sample, and the default PD law answering it, between an answer and the next
//!   send (what a lockstep of this plant and law could make with nothing else to do);
//! - a real `tribo-plant` and `tribod` pair in spin lockstep for `STEPS` steps (the
//!   plant's own `run_s`, without start-up).
//!
//! Prints each side's median, the floor's and the pair's share of the limit and the
//! pair's share of the floor, each a median over the rounds with its 95 % bootstrap
//! interval.
//!
//! `cargo build --release --workspace && cargo bench -p tribod --bench lockstep_share`

use std::sync::Arc;
use std::time::Duration;

use iceoryx2::prelude::*;
use tribo_plant::config::PlantConfig;
use tribod::config::DaemonConfig;
use tribod::cycle::law::Controller;

#[path = "../../rt/benches/pingpong/mod.rs"]
mod pingpong;
#[path = "../../rt/benches/rounds/mod.rs"]
mod rounds;

mod pair;

use pair::run_pair;
use pingpong::{Gate, Wait};
use rounds::{median, ratios, two_cpus, with_interval};
const ROUNDS: usize = 11;
/// Bare round trips in a batch.
const BATCH: u64 = 200_000;
/// Steps of the floor's batch and of the pair's run: long enough (about a second) that
/// the processes' first milliseconds (page faults, the writer's start) weigh little.
const STEPS: u64 = 200_000;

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
    // The pair's plant and the bare ping-pongs' measuring thread on one CPU, the daemon
    // and the bare peers on the other.
    let cpus = two_cpus();
    let (peer, floor_peer) = (
        pingpong::Peer::gated(cpus.map(|(_, peer)| peer)),
        pingpong::Peer::gated(cpus.map(|(_, peer)| peer)),
    );
    let (gate, floor_gate) = (Arc::clone(&peer.gate), Arc::clone(&floor_peer.gate));
    let mut bare = pingpong::bare_round_trips(Wait::Spin, "share", peer);
    // The floor: the same default plant under the same default PD law, the plant stepping
    // its period and taking its next sample, the law answering it, between an answer and
    // the next send, over bare iceoryx2 with an echoing peer.
    let mut sim = PlantConfig::from_str("plant.toml".as_ref(), "")
        .unwrap()
        .simulation();
    let law = DaemonConfig::from_str("daemon.toml".as_ref(), "").unwrap();
    let mut controller = Controller::new(law.control, None);
    let mut force = 0.0;
    let mut floor = pingpong::bare_round_trips_with(Wait::Spin, "floor", floor_peer, move || {
        std::hint::black_box(sim.advance(force, false));
        let sample = sim.measure(0);
        force = controller
            .tick(&sample, sample.plant_time_s, law.period_s(), None)
            .force_n;
    });
    let _pinned = pingpong::pin(cpus.map(|(own, _)| own));
    let batch = |gate: &Gate, run: &mut dyn FnMut(u64) -> Duration, n: u64| {
        n as f64 / gate.open_for(|| run(n)).as_secs_f64()
    };
    batch(&gate, &mut bare, BATCH);
    batch(&floor_gate, &mut floor, STEPS);
    let (mut limits, mut floors, mut steps) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..ROUNDS {
        // Each of the three first in one round of three.
        for side in 0..3 {
            match (round + side) % 3 {
                0 => limits.push(batch(&gate, &mut bare, BATCH)),
                1 => floors.push(batch(&floor_gate, &mut floor, STEPS)),
                _ => steps.push(
                    STEPS as f64
                        / run_pair(&bin, &dir, "spin", STEPS, cpus, round as u64).as_secs_f64(),
                ),
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "spin lockstep against the bare round-trip limit, {ROUNDS} rounds in turns{}",
        if cpus.is_some() {
            ", the plants and the measuring thread on CPU 0, the daemon and the bare peers on CPU 1"
        } else {
            ", unpinned (one CPU)"
        }
    );
    println!(
        "  bare iceoryx2 round trips           median {:>9.0} /s ({:.3} us)",
        median(&limits),
        1e6 / median(&limits)
    );
    for (what, rates) in [
        ("the plant over bare iceoryx2 (floor)", &floors),
        ("tribo's spin lockstep", &steps),
    ] {
        println!(
            "  {what:<36} median {:>9.0} /s: {} % of the limit",
            median(rates),
            with_interval(&ratios(rates, &limits), 100.0, 1)
        );
    }
    println!(
        "  tribo's lockstep over the floor     median {} %",
        with_interval(&ratios(&steps, &floors), 100.0, 1)
    );
}
