//! Crash memory: which model was active when `tribod` last died, and the quarantine of
//! libraries that killed it.
//!
//! Before the tick that switches a model in, the control thread writes the model it is
//! making active to `<state_dir>/tribod-<instance>.active.json` (generation, path,
//! SHA-256, origin), and a stop of the daemon's own making records `"ended": "clean"`. A
//! record without it at the next start means the process died (a signal, a model that
//! called `exit`, the supervisor ending a stalled loop): the daemon says so in its log
//! and in `status`, and quarantines the model's SHA-256 in `<state_dir>/quarantine.json`.
//! A start, swap or reload with a quarantined library is refused, naming the crash,
//! until an operator clears it (`triboctl quarantine clear SHA`).
//!
//! Every write is a whole file written beside the old one and renamed over it, so a
//! crash mid-write leaves the old record, never half of one. None of this runs on the
//! loop thread.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use tribo_plugin_api::host::Library;
use tribo_protocol::control::{CrashRecord, QuarantineEntry};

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

/// One run's record.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct Record {
    pid: u32,
    started_unix_s: u64,
    active: Option<ActiveModel>,
    /// `"clean"` once the daemon has stopped of its own accord.
    ended: Option<String>,
    /// Set by the supervisor when it ended a stalled loop.
    #[serde(default)]
    stalled: bool,
}

fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// Writes `value` as JSON to `path` through a temporary file and a rename.
fn write_json(path: &Path, value: &impl Serialize) -> std::io::Result<()> {
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string_pretty(value).expect("records are plain data");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Option<T>, String> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| format!("{}: {e}", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(format!("{}: {e}", path.display())),
    }
}

/// The quarantine: `<state_dir>/quarantine.json`, shared by the instances of one state
/// directory (a library that killed one daemon is not trusted by the others).
#[derive(Debug, Clone)]
pub struct Quarantine {
    path: PathBuf,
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

    fn add(&self, entry: QuarantineEntry) -> Result<(), String> {
        let mut all = self.list()?;
        if all.iter().any(|q| q.sha256 == entry.sha256) {
            return Ok(());
        }
        all.push(entry);
        write_json(&self.path, &all).map_err(|e| format!("{}: {e}", self.path.display()))
    }

    /// Lifts the quarantine of `sha256`; returns the entry removed.
    pub fn clear(&self, sha256: &str) -> Result<QuarantineEntry, String> {
        let mut all = self.list()?;
        let Some(at) = all
            .iter()
            .position(|q| q.sha256.eq_ignore_ascii_case(sha256))
        else {
            return Err(format!("SHA-256 {sha256} is not quarantined"));
        };
        let entry = all.remove(at);
        write_json(&self.path, &all).map_err(|e| format!("{}: {e}", self.path.display()))?;
        tracing::warn!(sha256 = %entry.sha256, model = %entry.model, "quarantine cleared");
        Ok(entry)
    }
}

/// The crash memory of one instance.
#[derive(Debug)]
pub struct CrashMemory {
    record_path: PathBuf,
    quarantine: Quarantine,
    record: Mutex<Record>,
    previous: Option<CrashRecord>,
}

impl CrashMemory {
    /// Opens the memory of `instance` in `dir`: reads what the last run left, and when it
    /// did not end cleanly, quarantines the model that was active and says so in the log.
    pub fn open(dir: &Path, instance: &str) -> Result<Self, String> {
        let record_path = dir.join(format!("tribod-{instance}.active.json"));
        let last: Option<Record> = read_json(&record_path)?;
        let memory = Self {
            record_path,
            quarantine: Quarantine::in_dir(dir),
            record: Mutex::new(Record {
                pid: std::process::id(),
                started_unix_s: unix_now(),
                ..Record::default()
            }),
            previous: last
                .filter(|r| r.ended.as_deref() != Some("clean"))
                .map(|r| CrashRecord {
                    pid: r.pid,
                    started_unix_s: r.started_unix_s,
                    stalled: r.stalled,
                    generation: r.active.as_ref().map_or(0, |a| a.generation),
                    model: r.active.as_ref().map(|a| a.name.clone()),
                    path: r.active.as_ref().map(|a| a.path.display().to_string()),
                    sha256: r.active.as_ref().map(|a| a.sha256.clone()),
                }),
        };
        if let Some(crash) = &memory.previous {
            let how = if crash.stalled {
                "the supervisor ended its stalled loop"
            } else {
                "it did not stop cleanly"
            };
            match (&crash.model, &crash.sha256) {
                (Some(model), Some(sha256)) => {
                    tracing::error!(
                        pid = crash.pid,
                        model,
                        generation = crash.generation,
                        path = crash.path.as_deref().unwrap_or(""),
                        sha256,
                        "the previous run ended abnormally ({how}) with this model active; it is quarantined"
                    );
                    memory.quarantine.add(QuarantineEntry {
                        sha256: sha256.clone(),
                        model: model.clone(),
                        path: crash.path.clone().unwrap_or_default(),
                        reason: format!(
                            "tribod (pid {}) ended abnormally ({how}) while it was active as generation {}",
                            crash.pid, crash.generation
                        ),
                        since_unix_s: unix_now(),
                    })?;
                }
                _ => tracing::error!(
                    pid = crash.pid,
                    "the previous run ended abnormally ({how}) with no model active"
                ),
            }
        }
        memory.write()?;
        Ok(memory)
    }

    /// What the previous run's record said, when it did not end cleanly.
    pub fn previous_crash(&self) -> Option<&CrashRecord> {
        self.previous.as_ref()
    }

    fn write(&self) -> Result<(), String> {
        let record = self.record.lock().unwrap_or_else(|p| p.into_inner());
        write_json(&self.record_path, &*record)
            .map_err(|e| format!("{}: {e}", self.record_path.display()))
    }

    /// Records `model` as the one being made active (before the tick that switches it in;
    /// `None`: no model, PD only).
    pub fn activate(&self, model: Option<ActiveModel>) {
        self.record.lock().unwrap_or_else(|p| p.into_inner()).active = model;
        if let Err(e) = self.write() {
            tracing::warn!("crash memory: cannot write the active model: {e}");
        }
    }

    /// The model recorded as active.
    pub fn active(&self) -> Option<ActiveModel> {
        self.record
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .active
            .clone()
    }

    /// Records that the supervisor ended a stalled loop (the next start quarantines).
    pub fn stalled(&self) {
        self.record
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .stalled = true;
        let _ = self.write();
    }

    /// Records a stop of the daemon's own making.
    pub fn ended_cleanly(&self) {
        self.record.lock().unwrap_or_else(|p| p.into_inner()).ended = Some("clean".into());
        if let Err(e) = self.write() {
            tracing::warn!("crash memory: cannot record the clean stop: {e}");
        }
    }

    /// The quarantine this memory adds to.
    pub fn quarantine(&self) -> &Quarantine {
        &self.quarantine
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(sha: &str) -> ActiveModel {
        ActiveModel {
            generation: 3,
            name: "misbehave".into(),
            path: "/opt/libm.so".into(),
            sha256: sha.into(),
            origin: "triboctl".into(),
        }
    }

    #[test]
    fn a_run_that_did_not_end_cleanly_quarantines_its_active_model() {
        let dir = tempfile::tempdir().unwrap();
        let first = CrashMemory::open(dir.path(), "rig").unwrap();
        assert!(first.previous_crash().is_none());
        first.activate(Some(model("ab12")));
        drop(first); // died: no clean end recorded

        let second = CrashMemory::open(dir.path(), "rig").unwrap();
        let crash = second.previous_crash().unwrap();
        assert_eq!(crash.sha256.as_deref(), Some("ab12"));
        assert_eq!(crash.generation, 3);
        let refused = second.quarantine().gate("AB12").unwrap_err();
        assert!(refused.contains("is quarantined"), "{refused}");
        assert!(
            refused.contains("triboctl quarantine clear ab12"),
            "{refused}"
        );
        assert!(second.quarantine().gate("cd34").is_ok());
        second.ended_cleanly();

        // A clean end: nothing new, the quarantine stays until cleared.
        let third = CrashMemory::open(dir.path(), "rig").unwrap();
        assert!(third.previous_crash().is_none());
        let quarantine = third.quarantine();
        assert_eq!(quarantine.list().unwrap().len(), 1);
        assert!(
            quarantine
                .clear("cd34")
                .unwrap_err()
                .contains("not quarantined")
        );
        assert_eq!(quarantine.clear("ab12").unwrap().model, "misbehave");
        assert!(quarantine.gate("ab12").is_ok());
    }

    #[test]
    fn instances_keep_records_of_their_own() {
        let dir = tempfile::tempdir().unwrap();
        let a = CrashMemory::open(dir.path(), "a").unwrap();
        a.activate(Some(model("ab12")));
        let b = CrashMemory::open(dir.path(), "b").unwrap();
        assert!(b.previous_crash().is_none());
        b.ended_cleanly();
        assert!(
            CrashMemory::open(dir.path(), "b")
                .unwrap()
                .previous_crash()
                .is_none()
        );
    }

    #[test]
    fn an_unreadable_record_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("tribod-rig.active.json"), "{ half").unwrap();
        let err = CrashMemory::open(dir.path(), "rig").unwrap_err();
        assert!(err.contains("tribod-rig.active.json"), "{err}");
    }
}
