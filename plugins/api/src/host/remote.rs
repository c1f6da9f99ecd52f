//! A library mapped only in other processes: what its owner must provide.
//!
//! [`Library::elsewhere`] makes a [`Library`] from what a model host reported of the
//! descriptor, and a [`Spawner`] that starts hosts. Its [`Library::instantiate`] asks the
//! spawner for a [`Remote`], and the [`Instance`] it returns forwards every call to it.
//! How a host is confined and how the calls cross to it is the spawner's business (in
//! `tribod`, `guard::host`).

use std::path::PathBuf;
use std::sync::Arc;

#[cfg(doc)]
use super::Instance;
use super::{CreateError, EstimateError, Library, StateTransferError};
use crate::{ModelContext, TickInput};

/// A flag of [`Facts::flags`] beside the descriptor's `model_flags`: the library has a
/// `render_state` (never set in a descriptor, whose flags use the low bits).
pub const RENDERS_STATE: u32 = 1 << 31;

/// What a model host read from a library's descriptor, and where the library is.
#[derive(Debug, Clone)]
pub struct Facts {
    /// The file as configured.
    pub path: PathBuf,
    /// The file the host mapped (a staged copy).
    pub loaded_from: PathBuf,
    /// SHA-256 of the file, hex.
    pub sha256: String,
    /// The model's name.
    pub name: String,
    /// Its version.
    pub version: String,
    /// Its state format.
    pub state_format: String,
    /// The descriptor's `model_flags`, with [`RENDERS_STATE`].
    pub flags: u32,
}

/// Starts model hosts for one library.
pub trait Spawner: Send + Sync + core::fmt::Debug {
    /// A new instance in a host of its own, created from `params_toml` in `context`, and
    /// the model's warnings.
    fn instantiate(
        &self,
        params_toml: &str,
        context: &ModelContext,
    ) -> Result<(Box<dyn Remote>, Vec<String>), CreateError>;
    /// The library's document of `state`, rendered in a host; the error is the reason.
    fn render_state(&self, state: &[u8]) -> Result<String, String>;
}

/// One instance in a model host: the calls of [`Instance`], answered there. The per-tick
/// ones (`estimate`, and the hand-over's export and import) allocate nothing.
pub trait Remote: Send + core::fmt::Debug {
    /// One tick ([`Instance::estimate`]); [`EstimateError::Late`] when the host does not
    /// answer within its budget, [`EstimateError::HostEnded`] when it is gone.
    fn estimate(&mut self, input: &TickInput) -> Result<f64, EstimateError>;
    /// [`Instance::reset`].
    fn reset(&mut self) -> Result<(), EstimateError>;
    /// [`Instance::diagnostics`]; 0 when the host cannot answer.
    fn diagnostics(&self, out: &mut [f64]) -> usize;
    /// [`Instance::export_state_into`].
    fn export_state_into(&mut self, buf: &mut [u8]) -> Result<usize, StateTransferError>;
    /// [`Instance::import_state_from`].
    fn import_state_from(&mut self, state: &[u8]) -> Result<(), StateTransferError>;
    /// [`Instance::last_error`]: the model's message, or what became of its host.
    fn last_error(&self) -> String;
}

impl Library {
    /// What this library is: what a host reports of it to its owner.
    pub fn facts(&self) -> Facts {
        Facts {
            path: self.path.clone(),
            loaded_from: self.loaded_from.clone(),
            sha256: self.sha256.clone(),
            name: self.name.clone(),
            version: self.version.clone(),
            state_format: self.state_format.clone(),
            flags: self.flags
                | if self.renders_state() {
                    RENDERS_STATE
                } else {
                    0
                },
        }
    }

    /// A library mapped only in the hosts `spawner` starts, described by `facts`.
    pub fn elsewhere(facts: Facts, spawner: Arc<dyn Spawner>) -> Self {
        Self {
            code: super::Code::Elsewhere(spawner),
            flags: facts.flags,
            load_cost: super::LoadCost::default(),
            path: facts.path,
            loaded_from: facts.loaded_from,
            sha256: facts.sha256,
            name: facts.name,
            version: facts.version,
            state_format: facts.state_format,
        }
    }
}
