//! The quarantine list: libraries the evidence of a crash named, refused until cleared.

use std::fs::File;
use std::path::{Path, PathBuf};

use tribo_protocol::control::QuarantineEntry;

use super::durable::{Durable, read_json, read_or_set_aside, remove_abandoned_writes, write_json};

/// Why a quarantine question or change failed, or a library was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QuarantineError {
    /// The library is quarantined: refused, naming the crash and the way out.
    #[error(
        "SHA-256 {} ({}) is quarantined: {}; clear it with `triboctl quarantine clear {}`",
        .0.sha256, .0.model, .0.reason, .0.sha256
    )]
    Quarantined(Box<QuarantineEntry>),
    /// `quarantine clear` of a library that is not quarantined.
    #[error("SHA-256 {0} is not quarantined")]
    NotQuarantined(String),
    /// The list could not be read or written: the file and why.
    #[error("{0}")]
    File(String),
}

/// The quarantine: `<state_dir>/quarantine.json`, shared by the instances of one state
/// directory (a library that killed one daemon is not trusted by the others). A change is
/// made under an exclusive `flock` of `quarantine.lock`, so two instances never lose each
/// other's entries.
#[derive(Debug, Clone)]
pub struct Quarantine {
    pub(super) path: PathBuf,
}

impl Quarantine {
    /// The quarantine kept in `state_dir`.
    pub fn in_dir(state_dir: &Path) -> Self {
        Self {
            path: state_dir.join("quarantine.json"),
        }
    }

    /// Every quarantined library, oldest first.
    pub fn list(&self) -> Result<Vec<QuarantineEntry>, QuarantineError> {
        Ok(read_json(&self.path)
            .map_err(QuarantineError::File)?
            .unwrap_or_default())
    }

    /// Refuses a library whose hash is quarantined, naming the crash.
    pub fn gate(&self, sha256: &str) -> Result<(), QuarantineError> {
        match self
            .list()?
            .into_iter()
            .find(|q| q.sha256.eq_ignore_ascii_case(sha256))
        {
            None => Ok(()),
            Some(q) => Err(QuarantineError::Quarantined(Box::new(q))),
        }
    }

    /// Runs `change` on the list under the quarantine's lock, and writes what it returns.
    fn change<R>(
        &self,
        change: impl FnOnce(&mut Vec<QuarantineEntry>) -> Result<R, QuarantineError>,
    ) -> Result<R, QuarantineError> {
        let named =
            |e: std::io::Error| QuarantineError::File(format!("{}: {e}", self.path.display()));
        let lock = File::options()
            .write(true)
            .create(true)
            .truncate(false)
            .open(self.path.with_extension("lock"))
            .map_err(named)?;
        lock.lock().map_err(named)?;
        remove_abandoned_writes(&self.path);
        let mut all = match read_or_set_aside(&self.path) {
            Ok(all) => all.unwrap_or_default(),
            Err(e) => {
                tracing::error!("quarantine: {e}; starting a new list");
                Vec::new()
            }
        };
        let result = change(&mut all)?;
        write_json(&self.path, &all, Durable::Now).map_err(named)?;
        Ok(result)
    }

    /// Quarantines the library `sha256` (model `model`, file `path`) from now, for
    /// `reason`.
    pub fn blame(
        &self,
        sha256: &str,
        model: &str,
        path: &str,
        reason: String,
    ) -> Result<(), QuarantineError> {
        self.add(QuarantineEntry {
            sha256: sha256.to_owned(),
            model: model.to_owned(),
            path: path.to_owned(),
            reason,
            since_unix_s: super::durable::unix_now(),
        })
    }

    /// Adds `entry` (once per SHA-256).
    pub(super) fn add(&self, entry: QuarantineEntry) -> Result<(), QuarantineError> {
        self.change(|all| {
            if !all.iter().any(|q| q.sha256 == entry.sha256) {
                all.push(entry);
            }
            Ok(())
        })
    }

    /// Lifts the quarantine of `sha256`; returns the entry removed.
    pub fn clear(&self, sha256: &str) -> Result<QuarantineEntry, QuarantineError> {
        let entry = self.change(|all| {
            let Some(at) = all
                .iter()
                .position(|q| q.sha256.eq_ignore_ascii_case(sha256))
            else {
                return Err(QuarantineError::NotQuarantined(sha256.to_owned()));
            };
            Ok(all.remove(at))
        })?;
        tracing::warn!(sha256 = %entry.sha256, model = %entry.model, "quarantine cleared");
        Ok(entry)
    }
}
