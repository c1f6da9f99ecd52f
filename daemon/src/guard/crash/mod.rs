//! Crash memory: which model was active when `tribod` last died, what the evidence says
//! of why, and the quarantine of libraries that evidence names.
//!
//! One daemon per instance: [`InstanceLock`] (`flock` on `<state_dir>/tribod-<instance>.lock`)
//! is taken before anything of the instance is touched, so a second daemon is refused
//! first and writes nothing.
//!
//! Before the tick that switches a model in, the control thread writes the model it is
//! making active to `<state_dir>/tribod-<instance>.active.json` (generation, path,
//! SHA-256, origin), with the code ranges of every library the process has mapped; a stop
//! of the daemon's own making records `"ended": "clean"`. What ends the process otherwise
//! leaves its evidence in `<state_dir>/tribod-<instance>.end` (see
//! [`tribo_rt::process::record_ends`]): a fault signal with its program counter, or an
//! `exit` and whether it came from inside a model call; the supervisor marks a stall, and
//! whether the loop was inside a model call then.
//!
//! At the next start a record without `"ended"` is judged on that evidence alone:
//!
//! - **The evidence names a model** (a signal the kernel raised for an instruction in a
//!   mapped library's code; a stall or an `exit` inside a model call): that library is
//!   quarantined, and a start, swap or reload with it is refused, naming the crash, until
//!   an operator clears it (`triboctl quarantine clear SHA`).
//! - **No evidence names one** (SIGKILL, the OOM killer, a power cut, a stop that timed
//!   out, a signal sent by a process, a fault outside any model's code): "ended
//!   abnormally", with the cause as far as known. The active model runs again, shown as a
//!   suspect in `status`; a second such end with the same library active within
//!   [`UNEXPLAINED_WINDOW_S`] quarantines it.
//!
//! Every write is a whole file written to a temporary file of its own and renamed over the
//! old one, the file and the directory `fsync`ed (the record's from a thread of its own
//! right after, so that a busy disk never holds the control thread): a crash mid-write
//! leaves the old record, never half of one. An unreadable record is set aside (renamed `*.unreadable-<time>`)
//! and reported; it never blocks a start. None of this runs on the loop thread.

mod durable;
mod lock;
mod quarantine;
mod record;
mod verdict;

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use tribo_plugin_api::calls;
use tribo_protocol::control::CrashRecord;
use tribo_rt::process::Evidence;

use durable::{Durable, read_or_set_aside, remove_abandoned_writes, unix_now, write_json};
pub use lock::InstanceLock;
pub use quarantine::{Quarantine, QuarantineError};
pub use record::{ActiveModel, UNEXPLAINED_LIMIT, UNEXPLAINED_WINDOW_S};
use record::{Mapped, Record, Unexplained};
use verdict::{count_unexplained, judge};

/// The crash memory of one instance.
#[derive(Debug)]
pub struct CrashMemory {
    record_path: PathBuf,
    evidence_path: PathBuf,
    quarantine: Quarantine,
    record: Mutex<Record>,
    previous: Option<CrashRecord>,
    _lock: InstanceLock,
}

impl CrashMemory {
    /// Opens the memory of `instance` in `dir`, whose lock the caller took: reads what the
    /// last run left and, when it did not end cleanly, judges it on the evidence (see the
    /// module's docs), says so in the log, and quarantines what the evidence names.
    pub fn open(lock: InstanceLock, dir: &Path, instance: &str) -> Result<Self, String> {
        let record_path = dir.join(format!("tribod-{instance}.active.json"));
        let evidence_path = dir.join(format!("tribod-{instance}.end"));
        remove_abandoned_writes(&record_path);
        let now = unix_now();
        let mut carried = Vec::new();
        let previous = match read_or_set_aside::<Record>(&record_path) {
            Err(e) => {
                tracing::error!("crash memory: {e}; the previous run's end is unknown");
                Some(CrashRecord {
                    pid: 0,
                    started_unix_s: 0,
                    stalled: false,
                    generation: 0,
                    model: None,
                    path: None,
                    sha256: None,
                    cause: format!("the crash memory's record was unreadable: {e}"),
                    blamed: false,
                    suspect: false,
                    unexplained_ends: 0,
                })
            }
            Ok(None) => None,
            Ok(Some(last)) => {
                carried = last
                    .unexplained
                    .iter()
                    .filter(|u| now.saturating_sub(u.at_unix_s) < UNEXPLAINED_WINDOW_S)
                    .cloned()
                    .collect();
                if last.ended.as_deref() == Some("clean") {
                    None
                } else {
                    let evidence = std::fs::read_to_string(&evidence_path)
                        .ok()
                        .and_then(|t| Evidence::parse(&t));
                    Some(Self::account(&last, evidence, &mut carried, now))
                }
            }
        };
        let memory = Self {
            record_path,
            evidence_path,
            quarantine: Quarantine::in_dir(dir),
            record: Mutex::new(Record {
                pid: std::process::id(),
                started_unix_s: now,
                unexplained: carried,
                ..Record::default()
            }),
            previous,
            _lock: lock,
        };
        if let Some(crash) = memory.previous.as_ref().filter(|c| c.blamed) {
            memory
                .quarantine
                .blame(
                    crash.sha256.as_deref().unwrap_or_default(),
                    crash.model.as_deref().unwrap_or_default(),
                    crash.path.as_deref().unwrap_or_default(),
                    format!(
                        "tribod (pid {}) ended abnormally while it was mapped, generation {}: {}",
                        crash.pid, crash.generation, crash.cause
                    ),
                )
                .map_err(|e| e.to_string())?;
        }
        memory.write()?;
        Ok(memory)
    }

    /// The account of `last`'s end: the verdict, logged; an end without evidence with a
    /// model active is added to `unexplained`, and the limit reached blames the model.
    fn account(
        last: &Record,
        evidence: Option<Evidence>,
        unexplained: &mut Vec<Unexplained>,
        now: u64,
    ) -> CrashRecord {
        let verdict = judge(last, evidence);
        let active = last.active.as_ref();
        let mut crash = CrashRecord {
            pid: last.pid,
            started_unix_s: last.started_unix_s,
            stalled: last.stalled,
            generation: active.map_or(0, |a| a.generation),
            model: active.map(|a| a.name.clone()),
            path: active.map(|a| a.path.display().to_string()),
            sha256: active.map(|a| a.sha256.clone()),
            cause: verdict.cause.clone(),
            blamed: false,
            suspect: false,
            unexplained_ends: 0,
        };
        if let Some(m) = &verdict.blamed {
            if crash.sha256.as_deref() != Some(&m.sha256) {
                // Another mapped library than the active one: a shadow, a previous one.
                crash.generation = 0;
            }
            crash.model = Some(m.name.clone());
            crash.path = Some(m.path.display().to_string());
            crash.sha256 = Some(m.sha256.clone());
            crash.blamed = true;
            tracing::error!(
                pid = crash.pid,
                model = m.name,
                generation = crash.generation,
                path = %m.path.display(),
                sha256 = m.sha256,
                "the previous run ended abnormally: {}; the evidence names this model: it is quarantined",
                verdict.cause
            );
        } else if let Some(a) = active.filter(|_| !verdict.unexplained) {
            tracing::warn!(
                pid = crash.pid,
                model = a.name,
                generation = a.generation,
                "the previous run ended abnormally: {}; it says nothing against the model, which runs again",
                verdict.cause
            );
        } else if let Some(a) = active {
            count_unexplained(&mut crash, a, &verdict.cause, unexplained, now);
        } else {
            tracing::warn!(
                pid = crash.pid,
                "the previous run ended abnormally: {}; no model was active",
                verdict.cause
            );
        }
        crash
    }

    /// From now on, how this process ends is recorded where the next start reads it
    /// ([`tribo_rt::process::record_ends`]); what the previous one left there is cleared.
    pub fn record_ends(&self) -> Result<(), String> {
        let named = |e: std::io::Error| format!("{}: {e}", self.evidence_path.display());
        let file = File::options()
            .write(true)
            .create(true)
            .truncate(true)
            .open(&self.evidence_path)
            .map_err(named)?;
        file.sync_all().map_err(named)?;
        tribo_rt::process::record_ends(file, calls::on_this_thread)
    }

    /// What the previous run's record said, when it did not end cleanly.
    pub fn previous_crash(&self) -> Option<&CrashRecord> {
        self.previous.as_ref()
    }

    fn write(&self) -> Result<(), String> {
        let mut record = self.record.lock().unwrap_or_else(|p| p.into_inner());
        record.mapped = calls::mapped()
            .into_iter()
            .map(|m| Mapped {
                name: m.name,
                path: m.path,
                sha256: m.sha256,
                code: m.ranges.into_iter().map(|(a, b)| [a, b]).collect(),
            })
            .collect();
        write_json(&self.record_path, &*record, Durable::Soon)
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

    /// Records the code of every library mapped so far (after a library is mapped and
    /// before any of its code runs on the loop: a shadow trial, say).
    pub fn note_mapped(&self) {
        if let Err(e) = self.write() {
            tracing::warn!("crash memory: cannot write the mapped libraries: {e}");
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

    /// Records that the supervisor ended a stalled loop, and whether the loop was inside a
    /// model call then (only then does the next start quarantine).
    pub fn stalled(&self, in_model: bool) {
        {
            let mut record = self.record.lock().unwrap_or_else(|p| p.into_inner());
            record.stalled = true;
            record.stalled_in_model = in_model;
        }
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

    fn open(dir: &Path, instance: &str) -> CrashMemory {
        CrashMemory::open(InstanceLock::take(dir, instance).unwrap(), dir, instance).unwrap()
    }

    /// A run of `instance` that dies with `model` active, its code at 0x1000..0x2000, and
    /// `evidence` (a line of the end file) left behind.
    fn died(dir: &Path, instance: &str, model: Option<ActiveModel>, evidence: &str) {
        let memory = open(dir, instance);
        let mut record = memory.record.lock().unwrap().clone();
        record.active = model.clone();
        record.mapped = model
            .iter()
            .map(|m| Mapped {
                name: m.name.clone(),
                path: m.path.clone(),
                sha256: m.sha256.clone(),
                code: vec![[0x1000, 0x2000]],
            })
            .collect();
        write_json(&memory.record_path, &record, Durable::Now).unwrap();
        std::fs::write(&memory.evidence_path, evidence).unwrap();
        drop(memory);
    }

    #[test]
    fn a_fault_in_the_models_code_quarantines_it() {
        let dir = tempfile::tempdir().unwrap();
        died(
            dir.path(),
            "rig",
            Some(model("ab12")),
            "signal 11 code 1 sender 0 addr 0x10 pc 0x1800 in_untrusted 1\n",
        );
        let second = open(dir.path(), "rig");
        let crash = second.previous_crash().unwrap();
        assert!(crash.blamed && !crash.suspect, "{crash:?}");
        assert_eq!(crash.sha256.as_deref(), Some("ab12"));
        assert_eq!(crash.generation, 3);
        assert!(crash.cause.contains("SIGSEGV"), "{}", crash.cause);
        assert!(
            crash.cause.contains("in the code of the model misbehave"),
            "{}",
            crash.cause
        );
        let refused = second.quarantine().gate("AB12").unwrap_err();
        assert!(
            matches!(&refused, QuarantineError::Quarantined(q) if q.sha256 == "ab12"),
            "{refused}"
        );
        assert!(
            refused
                .to_string()
                .contains("triboctl quarantine clear ab12"),
            "{refused}"
        );
        assert!(second.quarantine().gate("cd34").is_ok());
        second.ended_cleanly();
        drop(second);

        // A clean end: nothing new, the quarantine stays until cleared.
        let third = open(dir.path(), "rig");
        assert!(third.previous_crash().is_none());
        let quarantine = third.quarantine();
        assert_eq!(quarantine.list().unwrap().len(), 1);
        assert_eq!(
            quarantine.clear("cd34").unwrap_err(),
            QuarantineError::NotQuarantined("cd34".into())
        );
        assert_eq!(quarantine.clear("ab12").unwrap().model, "misbehave");
        assert!(quarantine.gate("ab12").is_ok());
    }

    #[test]
    fn ends_the_evidence_does_not_pin_on_the_model_quarantine_nothing() {
        for (evidence, cause) in [
            // A watchdog's SIGABRT, sent by systemd.
            (
                "signal 6 code 0 sender 1 addr 0x0 pc 0x1800 in_untrusted 0",
                "sent by systemd",
            ),
            // A fault outside the model's code.
            (
                "signal 11 code 1 sender 0 addr 0x8 pc 0x9000 in_untrusted 0",
                "outside any model's code",
            ),
            ("exit in_untrusted 0", "outside any model call"),
            // SIGKILL, a power cut: nothing at all.
            ("", "cause unknown"),
        ] {
            let dir = tempfile::tempdir().unwrap();
            died(dir.path(), "rig", Some(model("ab12")), evidence);
            let second = open(dir.path(), "rig");
            let crash = second.previous_crash().unwrap();
            assert!(!crash.blamed && crash.suspect, "{evidence}: {crash:?}");
            assert!(crash.cause.contains(cause), "{evidence}: {}", crash.cause);
            assert_eq!(crash.unexplained_ends, 1);
            assert!(second.quarantine().list().unwrap().is_empty(), "{evidence}");
        }
    }

    #[test]
    fn a_signal_an_operator_sent_says_nothing_against_the_model() {
        let dir = tempfile::tempdir().unwrap();
        // kill -SEGV: sent by process 77, not raised by a fault (the pc is the model's).
        died(
            dir.path(),
            "rig",
            Some(model("ab12")),
            "signal 11 code 0 sender 77 addr 0x0 pc 0x1800 in_untrusted 1",
        );
        let second = open(dir.path(), "rig");
        let crash = second.previous_crash().unwrap();
        assert!(!crash.blamed && !crash.suspect, "{crash:?}");
        assert_eq!(crash.unexplained_ends, 0);
        assert!(
            crash.cause.contains("sent by process 77"),
            "{}",
            crash.cause
        );
        assert!(second.record.lock().unwrap().unexplained.is_empty());
        assert!(second.quarantine().list().unwrap().is_empty());
    }

    #[test]
    fn abort_from_inside_a_model_call_names_the_model() {
        let dir = tempfile::tempdir().unwrap();
        let memory = open(dir.path(), "rig");
        let pid = memory.record.lock().unwrap().pid;
        drop(memory);
        died(
            dir.path(),
            "rig",
            Some(model("ab12")),
            &format!("signal 6 code -6 sender {pid} addr 0x0 pc 0x7000 in_untrusted 1"),
        );
        let crash = open(dir.path(), "rig").previous_crash().cloned().unwrap();
        assert!(crash.blamed, "{crash:?}");
        assert!(
            crash.cause.contains("SIGABRT raised by the process itself"),
            "{}",
            crash.cause
        );
    }

    #[test]
    fn a_second_end_without_evidence_within_the_hour_quarantines_the_model() {
        let dir = tempfile::tempdir().unwrap();
        died(dir.path(), "rig", Some(model("ab12")), "");
        // The restarted run dies the same way with the same model.
        let again = open(dir.path(), "rig");
        assert!(again.previous_crash().unwrap().suspect);
        let carried = again.record.lock().unwrap().unexplained.clone();
        assert_eq!(carried.len(), 1);
        drop(again);
        let memory = open(dir.path(), "rig");
        let mut record = memory.record.lock().unwrap().clone();
        record.active = Some(model("ab12"));
        write_json(&memory.record_path, &record, Durable::Now).unwrap();
        drop(memory);
        let third = open(dir.path(), "rig");
        let crash = third.previous_crash().unwrap();
        assert!(crash.blamed && !crash.suspect, "{crash:?}");
        assert_eq!(crash.unexplained_ends, 2);
        assert!(third.quarantine().gate("ab12").is_err());
    }

    #[test]
    fn a_stall_or_an_exit_inside_a_model_call_names_the_active_model() {
        let dir = tempfile::tempdir().unwrap();
        died(dir.path(), "a", Some(model("ab12")), "exit in_untrusted 1");
        let crash = open(dir.path(), "a").previous_crash().cloned().unwrap();
        assert!(crash.blamed, "{crash:?}");
        assert!(
            crash.cause.contains("exit() called from inside"),
            "{}",
            crash.cause
        );

        let memory = open(dir.path(), "b");
        memory.activate(Some(model("cd34")));
        memory.stalled(true);
        drop(memory);
        let crash = open(dir.path(), "b").previous_crash().cloned().unwrap();
        assert!(crash.blamed && crash.stalled, "{crash:?}");
        let memory = open(dir.path(), "c");
        memory.activate(Some(model("ef56")));
        memory.stalled(false);
        drop(memory);
        let crash = open(dir.path(), "c").previous_crash().cloned().unwrap();
        assert!(!crash.blamed && crash.suspect, "{crash:?}");
        assert!(
            crash.cause.contains("outside any model call"),
            "{}",
            crash.cause
        );
    }

    #[test]
    fn a_second_daemon_is_refused_before_it_touches_anything() {
        let dir = tempfile::tempdir().unwrap();
        let first = open(dir.path(), "rig");
        first.activate(Some(model("ab12")));
        let before = std::fs::read(&first.record_path).unwrap();
        let refused = InstanceLock::take(dir.path(), "rig").unwrap_err();
        assert!(
            refused.contains("another tribod serves instance \"rig\""),
            "{refused}"
        );
        assert!(
            refused.contains(&format!("pid {}", std::process::id())),
            "{refused}"
        );
        assert_eq!(std::fs::read(&first.record_path).unwrap(), before);
        // Another instance is its own.
        assert!(InstanceLock::take(dir.path(), "other").is_ok());
    }

    #[test]
    fn instances_keep_records_of_their_own() {
        let dir = tempfile::tempdir().unwrap();
        let a = open(dir.path(), "a");
        a.activate(Some(model("ab12")));
        let b = open(dir.path(), "b");
        assert!(b.previous_crash().is_none());
        b.ended_cleanly();
        drop(b);
        assert!(open(dir.path(), "b").previous_crash().is_none());
    }

    #[test]
    fn an_unreadable_record_is_set_aside_and_reported_never_a_refusal() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("tribod-rig.active.json"), "{ half").unwrap();
        // What a writer killed mid-write leaves besides: its temporary file.
        std::fs::write(
            dir.path().join("tribod-rig.active.json.999999999.0.tmp"),
            "{",
        )
        .unwrap();
        let memory = open(dir.path(), "rig");
        let crash = memory.previous_crash().unwrap();
        assert!(crash.cause.contains("unreadable"), "{}", crash.cause);
        assert!(
            crash.cause.contains("tribod-rig.active.json"),
            "{}",
            crash.cause
        );
        assert!(crash.cause.contains("set aside as"), "{}", crash.cause);
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(
            names
                .iter()
                .any(|n| n.starts_with("tribod-rig.active.json.unreadable-")),
            "{names:?}"
        );
        assert!(!names.iter().any(|n| n.ends_with(".tmp")), "{names:?}");
        // The new record is whole.
        let text = std::fs::read_to_string(dir.path().join("tribod-rig.active.json")).unwrap();
        assert!(serde_json::from_str::<Record>(&text).is_ok(), "{text}");
    }
}
