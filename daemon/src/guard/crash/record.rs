//! What a run's record holds: the model made active, the libraries mapped, and the ends
//! without evidence counted against a library.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use tribo_plugin_api::host::Library;

/// Ends without evidence with the same library active quarantine it when two fall within
/// this many seconds.
pub const UNEXPLAINED_WINDOW_S: u64 = 3600;
/// How many ends without evidence within the window quarantine a library.
pub const UNEXPLAINED_LIMIT: usize = 2;

/// The model a record names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActiveModel {
    /// Its generation in that run.
    pub generation: u64,
    /// The plugin's model name.
    pub name: String,
    /// The library file asked for.
    pub path: PathBuf,
    /// SHA-256 of the bytes mapped, hex.
    pub sha256: String,
    /// `config`, `triboctl`, `reload` or `rollback`.
    pub origin: String,
}

impl ActiveModel {
    /// The record of `library` made active as `generation` from `origin`.
    pub fn of(library: &Library, generation: u64, origin: &str) -> Self {
        Self {
            generation,
            name: library.name().to_owned(),
            path: library.path().to_owned(),
            sha256: library.sha256().to_owned(),
            origin: origin.to_owned(),
        }
    }
}

/// A library the process had mapped, and where its code lay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct Mapped {
    pub(super) name: String,
    pub(super) path: PathBuf,
    pub(super) sha256: String,
    /// `[start, end)` of each executable segment.
    pub(super) code: Vec<[u64; 2]>,
}

impl Mapped {
    pub(super) fn contains(&self, pc: u64) -> bool {
        self.code
            .iter()
            .any(|[start, end]| (*start..*end).contains(&pc))
    }
}

/// An end without evidence against the model, with that model active.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct Unexplained {
    pub(super) sha256: String,
    pub(super) at_unix_s: u64,
}

/// One run's record.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct Record {
    pub(super) pid: u32,
    pub(super) started_unix_s: u64,
    pub(super) active: Option<ActiveModel>,
    /// `"clean"` once the daemon has stopped of its own accord.
    pub(super) ended: Option<String>,
    /// Set by the supervisor when it ended a stalled loop.
    #[serde(default)]
    pub(super) stalled: bool,
    /// ... and the loop was inside a call into a model then.
    #[serde(default)]
    pub(super) stalled_in_model: bool,
    /// Every library mapped, with its code ranges.
    #[serde(default)]
    pub(super) mapped: Vec<Mapped>,
    /// Recent ends without evidence, carried from run to run.
    #[serde(default)]
    pub(super) unexplained: Vec<Unexplained>,
}
