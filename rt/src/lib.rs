//! What `tribod` and `tribo-plant` share at run time, beside the wire contract
//! ([`tribo_protocol`]): the iceoryx2 ports of both sides ([`ipc`], [`control`]) and the
//! start-up cleanup of what dead processes left ([`cleanup`]), the observers' feeds ([`feed`]), the clock and its pacer
//! ([`clock`]), real-time setup and the doctor ([`realtime`]), what a process does about untrusted code
//! ([`process`]: a confined child, an exit at once, an exit it did not make), latency histograms
//! ([`stats`]), MCAP recordings ([`recording`]), config-file conventions ([`config`]), logging, to the journal natively under systemd ([`logging`])
//! and the one set of exit codes every binary uses ([`ExitCode`]).
//!
//! A call across processes with no syscall but its wake-ups ([`exchange`]), and the
//! confinement of a process that runs untrusted code for its whole life ([`sandbox`]).
//!
//! Unsafe code is denied here and allowed only in the modules that call the C library
//! (`clock`, `realtime`, `process`, `exchange`, `sandbox`) and in the counting allocator (`audit`), each block with its
//! SAFETY comment.

#![deny(unsafe_code)]

pub mod cleanup;
pub mod clock;
pub mod config;
pub mod control;
pub mod exchange;
pub mod feed;
pub mod ipc;
pub mod logging;
pub mod process;
pub mod realtime;
pub mod recording;
pub mod sandbox;
pub mod stats;
pub mod wait;

pub use ipc::{Endpoint, OpenError};
/// The allocation audit, from its own crate (the plugins' tests use it too).
pub use tribo_audit as audit;

/// The exit codes of every tribo binary: one meaning per number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ExitCode {
    /// Done, or stopped cleanly (the plant's end of run, SIGINT, SIGTERM).
    Ok = 0,
    /// The daemon refused the request; nothing changed (`triboctl`).
    Refused = 1,
    /// Bad arguments or config.
    Usage = 2,
    /// A plugin library was refused.
    Plugin = 3,
    /// The shared-memory services could not be opened: a protocol mismatch, or (for
    /// `triboctl`) no daemon on the instance.
    Ipc = 4,
    /// The run failed: no peer, the peer went silent, a file could not be written, or
    /// (for `triboctl`) no answer in time.
    Failed = 5,
    /// A real-time setting was not granted and `require_rt = true`.
    NotGranted = 6,
    /// The control loop stalled (a model stuck in a call) and the daemon's supervisor
    /// ended the process; the model is quarantined at the next start.
    Stalled = 7,
    /// The request was refused for now, nothing changed: another one is in progress, the
    /// loop did not take it in time, a queue is full, or the bridge could not reach the
    /// daemon; asking again may succeed (`triboctl`).
    Busy = 8,
}

impl ExitCode {
    /// How `triboctl` ends for a refusal of `kind`.
    pub fn of_refusal(kind: tribo_protocol::control::Refusal) -> Self {
        if kind.is_transient() {
            Self::Busy
        } else {
            Self::Refused
        }
    }
}

impl From<ExitCode> for std::process::ExitCode {
    fn from(code: ExitCode) -> Self {
        Self::from(code as u8)
    }
}

pub use logging::init as init_logging;
