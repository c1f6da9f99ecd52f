//! The loop thread: what runs on the real-time path, once a tick, and what it shares.
//!
//! - [`tick`]: one tick, top to bottom (the sample gate, freshness, commands, the law, the
//!   actuator sample, the trace row, the figures);
//! - [`law`]: the PD law with the friction-compensation term;
//! - [`models`]: the friction model's instances and how they are swapped, shadowed and
//!   rolled back at one tick;
//! - [`samples`]: the gate every sensor sample passes first;
//! - [`figures`]: the loop's counters and histograms, read by the other threads, and the
//!   run's summary.
//!
//! Nothing here allocates, locks, blocks or logs once the loop runs.

pub mod figures;
pub mod law;
pub mod models;
pub mod samples;
pub mod tick;
