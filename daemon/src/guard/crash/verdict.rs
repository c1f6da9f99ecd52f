//! What the evidence says of a run that did not end cleanly: which model, if any, is
//! blamed, and what the operator is told.

use tribo_protocol::control::CrashRecord;
use tribo_rt::process::{Evidence, signal_name};

use super::record::{
    ActiveModel, Mapped, Record, UNEXPLAINED_LIMIT, UNEXPLAINED_WINDOW_S, Unexplained,
};

/// What the evidence says of a run that did not end cleanly.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Verdict {
    /// The library the evidence names (active or not), when it names one.
    pub(super) blamed: Option<Mapped>,
    /// True when nothing explains the end: it counts against the active model.
    pub(super) unexplained: bool,
    /// How the run ended, in words.
    pub(super) cause: String,
}

/// An end without evidence with `a` active: counted against it; too many within the window
/// quarantine it, fewer make it a suspect.
pub(super) fn count_unexplained(
    crash: &mut CrashRecord,
    a: &ActiveModel,
    cause: &str,
    unexplained: &mut Vec<Unexplained>,
    now: u64,
) {
    unexplained.push(Unexplained {
        sha256: a.sha256.clone(),
        at_unix_s: now,
    });
    let count = unexplained.iter().filter(|u| u.sha256 == a.sha256).count();
    crash.unexplained_ends = count as u32;
    if count >= UNEXPLAINED_LIMIT {
        crash.blamed = true;
        crash.cause = format!(
            "{}; the {count}th end without evidence within {} s with it active",
            cause, UNEXPLAINED_WINDOW_S
        );
        tracing::error!(
            pid = crash.pid,
            model = a.name,
            generation = a.generation,
            sha256 = a.sha256,
            "the previous run ended abnormally: {}; {count} such ends within {} s with this model active: it is quarantined",
            cause,
            UNEXPLAINED_WINDOW_S
        );
    } else {
        crash.suspect = true;
        tracing::warn!(
            pid = crash.pid,
            model = a.name,
            generation = a.generation,
            sha256 = a.sha256,
            "the previous run ended abnormally: {}; no evidence names this model: it runs again, as a suspect ({count} such end within {} s; {UNEXPLAINED_LIMIT} quarantine it)",
            cause,
            UNEXPLAINED_WINDOW_S
        );
    }
}

/// Judges `last` (a record without a clean end) on `evidence` alone.
pub(super) fn judge(last: &Record, evidence: Option<Evidence>) -> Verdict {
    // The model active at the end, with its code when it was mapped.
    let active = || {
        last.active.as_ref().map(|a| {
            last.mapped
                .iter()
                .find(|m| m.sha256 == a.sha256)
                .cloned()
                .unwrap_or_else(|| Mapped {
                    name: a.name.clone(),
                    path: a.path.clone(),
                    sha256: a.sha256.clone(),
                    code: Vec::new(),
                })
        })
    };
    match evidence {
        Some(Evidence::Signal {
            signal,
            code,
            address,
            pc,
            in_untrusted,
            ..
        }) if code > 0 => fault_verdict(last, signal, code, address, pc, in_untrusted),
        // abort() or raise() from inside a model call: the model ended the process.
        Some(Evidence::Signal {
            signal,
            sender,
            in_untrusted: true,
            ..
        }) if sender == last.pid as i32 => blamed(
            active(),
            format!(
                "{} raised by the process itself from inside a call into the model {{model}}",
                signal_name(signal)
            ),
        ),
        Some(Evidence::Signal { signal, sender, .. }) => sent_verdict(signal, sender),
        Some(Evidence::Exit { in_untrusted: true }) => blamed(
            active(),
            "exit() called from inside a call into the model {model}".into(),
        ),
        Some(Evidence::Exit { in_untrusted: false }) => {
            unexplained("exit() called outside any model call".into())
        }
        None if last.stalled && last.stalled_in_model => blamed(
            active(),
            "the supervisor ended its loop, stalled inside a call into the model {model}".into(),
        ),
        None if last.stalled => unexplained(
            "the supervisor ended its loop, stalled outside any model call".into(),
        ),
        None => unexplained(
            "cause unknown: no evidence (SIGKILL, the OOM killer, a power cut, or a stop that timed out)".into(),
        ),
    }
}

/// The model `m` is blamed; `{model}` in `cause` names it. No model: unexplained.
pub(super) fn blamed(m: Option<Mapped>, cause: String) -> Verdict {
    match m {
        Some(m) => Verdict {
            cause: cause.replace("{model}", &m.name),
            blamed: Some(m),
            unexplained: false,
        },
        None => unexplained(cause.replace("{model}", "no model")),
    }
}

pub(super) fn unexplained(cause: String) -> Verdict {
    Verdict {
        blamed: None,
        unexplained: true,
        cause,
    }
}

/// A signal the kernel raised for a faulting instruction: the model whose code holds it.
pub(super) fn fault_verdict(
    last: &Record,
    signal: i32,
    code: i32,
    address: u64,
    pc: u64,
    in_untrusted: bool,
) -> Verdict {
    let what = format!(
        "{} (si_code {code}) at address {address:#x}, raised by the instruction at {pc:#x}",
        signal_name(signal)
    );
    match last.mapped.iter().find(|m| m.contains(pc)) {
        Some(m) => blamed(
            Some(m.clone()),
            format!("{what} in the code of the model {{model}}"),
        ),
        None => unexplained(format!(
            "{what}, outside any model's code{}",
            if in_untrusted {
                " (the thread was inside a model call)"
            } else {
                ""
            }
        )),
    }
}

/// A signal another process sent.
pub(super) fn sent_verdict(signal: i32, sender: i32) -> Verdict {
    // systemd: a watchdog timeout, a stop that timed out. Why it came to that is not known
    // (the supervisor acts first on a loop stuck in a model).
    if sender == 1 {
        return unexplained(format!(
            "{} sent by systemd (PID 1): a watchdog timeout or a stop that timed out",
            signal_name(signal)
        ));
    }
    // An operator's kill, another program's: explained, and not by the model.
    Verdict {
        blamed: None,
        unexplained: false,
        cause: format!(
            "{} sent by process {sender}, not raised by a fault of its code",
            signal_name(signal)
        ),
    }
}
