//! The quarantine list: libraries the evidence of a crash named, refused until cleared.

use std::fs::File;
use std::path::{Path, PathBuf};

use tribo_protocol::control::QuarantineEntry;

use super::durable::{Durable, read_json, read_or_set_aside, remove_abandoned_writes, write_json};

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
    pub fn list(&self) -> Result<Vec<QuarantineEntry>, String> {
        Ok(read_json(&self.path)?.unwrap_or_default())
    }

    /// Refuses a library whose hash is quarantined, naming the crash.
    pub fn gate(&self, sha256: &str) -> Result<(), String> {
        match self
            .list()?
            .into_iter()
            .find(|q| q.sha256.eq_ignore_ascii_case(sha256))
        {
            None => Ok(()),
            Some(q) => Err(format!(
                "SHA-256 {} ({}) is quarantined: {}; clear it with `triboctl quarantine clear {}`",
                q.sha256, q.model, q.reason, q.sha256
            )),
        }
    }

    /// Runs `change` on the list under the quarantine's lock, and writes what it returns.
    fn change<R>(
        &self,
        change: impl FnOnce(&mut Vec<QuarantineEntry>) -> Result<R, String>,
    ) -> Result<R, String> {
        let named = |e: std::io::Error| format!("{}: {e}", self.path.display());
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

    pub(super) fn add(&self, entry: QuarantineEntry) -> Result<(), String> {
        self.change(|all| {
            if !all.iter().any(|q| q.sha256 == entry.sha256) {
                all.push(entry);
            }
            Ok(())
        })
    }

    /// Lifts the quarantine of `sha256`; returns the entry removed.
    pub fn clear(&self, sha256: &str) -> Result<QuarantineEntry, String> {
        let entry = self.change(|all| {
            let Some(at) = all
                .iter()
                .position(|q| q.sha256.eq_ignore_ascii_case(sha256))
            else {
                return Err(format!("SHA-256 {sha256} is not quarantined"));
            };
            Ok(all.remove(at))
        })?;
        tracing::warn!(sha256 = %entry.sha256, model = %entry.model, "quarantine cleared");
        Ok(entry)
    }
}
