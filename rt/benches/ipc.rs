//! IPC round trip: tribo's protocol (`Endpoint`, 64-byte samples, attribute-checked
//! services) against a bare iceoryx2 publish-subscribe ping-pong of the same payload size,
//! in the same run, with busy-polling and with blocking wake-ups. The echoing peer is a
//! thread with its own iceoryx2 node. (`--bench ipc_ratio` takes the two in turns.)
//!
//! `cargo bench -p tribo-rt --bench ipc`

use criterion::{Criterion, criterion_main};
use iceoryx2::prelude::*;

mod pingpong;

use pingpong::{Peer, Wait, bare_round_trips, tribo_round_trips};

fn round_trip(c: &mut Criterion) {
    set_log_level(LogLevel::Error);
    let mut group = c.benchmark_group("ipc_round_trip");
    for (wait, name) in [(Wait::Spin, "spin"), (Wait::Event, "event")] {
        // One peer at a time: each closure stops its peer thread when dropped.
        {
            let mut tribo = tribo_round_trips(wait, name, Peer::always());
            group.bench_function(format!("tribo_{name}"), |b| b.iter_custom(&mut tribo));
        }
        {
            let mut raw = bare_round_trips(wait, name, Peer::always());
            group.bench_function(format!("bare_iceoryx2_{name}"), |b| b.iter_custom(&mut raw));
        }
    }
    group.finish();
}

#[allow(missing_docs)]
mod group {
    criterion::criterion_group!(benches, super::round_trip);
}
use group::benches;
criterion_main!(benches);
