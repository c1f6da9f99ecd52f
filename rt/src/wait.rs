//! How a lockstep side waits for its peer's next sample, shared by `tribod` and
//! `tribo-plant` (`[loop] wait` and `[run] wait`).

use serde::{Deserialize, Serialize};

/// How a lockstep side waits for its peer. Use the same on both sides.
///
/// Measured on a 2-vCPU VM (`docs/performance.md`): `spin` runs about 220 000 steps/s
/// quiet and 77 000 beside a CPU-bound process; `event` 13 000 quiet (each wake-up from
/// an idle vCPU is slow) and 80 000 beside it. Two spinning sides that share one core
/// take turns a scheduler slice at a time: `spin` wants a core for each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Wait {
    /// Block on the peer's wake-up event (cheap on CPU, tens of us per wake-up on a VM).
    Event,
    /// Busy-poll for the sample (one core spins; about a microsecond per round trip).
    /// Never notifies.
    Spin,
}

impl Wait {
    /// Whether a side notifies its peer after each sample it sends.
    pub fn notifies(self) -> bool {
        self == Self::Event
    }

    /// The wait for a host with `cores` cores for the two sides: `spin` with one each,
    /// else `event`.
    pub fn for_cores(cores: usize) -> Self {
        if cores >= 2 { Self::Spin } else { Self::Event }
    }
}
