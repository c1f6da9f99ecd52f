//! Why the control thread refused a request. Each text is what `triboctl` prints; every
//! one says whether anything changed.

use tribo_protocol::control::{Refusal, Refused, Request};

/// A refused or failed control request.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// Not a request this daemon reads.
    #[error("bad request: {0}; this tribod answers {commands}", commands = Request::commands())]
    BadRequest(String),
    /// A field out of its range (see [`Request::check`]).
    #[error("refused, nothing changed: {command} {why}")]
    OutOfRange {
        /// The request's command.
        command: &'static str,
        /// The field and its range.
        why: String,
    },
    /// A changing request while a job runs.
    #[error(
        "busy: {job} in progress; nothing changed ({request} is refused until it ends; `status` shows its progress)"
    )]
    Busy {
        /// The job, as `swap of PATH`.
        job: String,
        /// The refused request's command.
        request: &'static str,
    },
    /// `swap-cancel` with no swap running.
    #[error("swap-cancel: no swap is in progress; nothing to cancel")]
    NoJob,
    /// The queue to the loop is full.
    #[error("the loop's command queue is full (is the loop running?); nothing was changed")]
    QueueFull,
    /// The loop did not answer within the activation timeout.
    #[error(
        "the loop did not take the command within {timeout_ms} ms (it takes commands on controlled ticks only: is the plant running?); it stays queued and takes effect at the loop's next controlled tick"
    )]
    NotTaken {
        /// `[swap] activation_timeout_ms`.
        timeout_ms: u64,
    },
    /// The loop has ended.
    #[error("the daemon is stopping: the loop has ended and took nothing more")]
    Stopping,
    /// The loop refused the command; nothing changed.
    #[error("{what}{why}")]
    Loop {
        /// What was refused, as the text's start.
        what: &'static str,
        /// The loop's reason.
        why: String,
    },
    /// Refused here, before anything reached the loop.
    #[error("{0}")]
    Refused(String),
    /// A latched fault stands in the way.
    #[error("{0}")]
    Faulted(String),
    /// The trace writer thread has ended.
    #[error("the trace writer is gone")]
    WriterGone,
    /// The quarantine list refused the change, or cannot be read.
    #[error(transparent)]
    Quarantine(#[from] crate::guard::crash::QuarantineError),
}

impl ControlError {
    /// The kind a client branches on.
    pub fn kind(&self) -> Refusal {
        match self {
            Self::BadRequest(_) | Self::OutOfRange { .. } => Refusal::Invalid,
            Self::Busy { .. } => Refusal::Busy,
            Self::NoJob => Refusal::NoJob,
            Self::QueueFull => Refusal::QueueFull,
            Self::NotTaken { .. } => Refusal::NotTaken,
            Self::Stopping => Refusal::Stopping,
            Self::Loop { .. } | Self::Refused(_) => Refusal::Declined,
            Self::Faulted(_) => Refusal::Faulted,
            Self::WriterGone => Refusal::WriterGone,
            Self::Quarantine(_) => Refusal::Declined,
        }
    }

    /// A refusal of the loop's, prefixed by what it refused (`"the loop refused the swap: "`).
    pub fn by_loop(what: &'static str) -> impl FnOnce(String) -> Self {
        move |why| Self::Loop { what, why }
    }
}

impl From<ControlError> for Refused {
    fn from(e: ControlError) -> Self {
        Refused::new(e.kind(), e.to_string())
    }
}

impl From<String> for ControlError {
    fn from(why: String) -> Self {
        Self::Refused(why)
    }
}

impl From<&str> for ControlError {
    fn from(why: &str) -> Self {
        Self::Refused(why.to_owned())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_text_says_what_happened_to_the_request() {
        let busy = ControlError::Busy {
            job: "swap of /x.so".into(),
            request: "set",
        };
        assert!(
            busy.to_string()
                .starts_with("busy: swap of /x.so in progress; nothing changed (set is refused")
        );
        let refused = ControlError::by_loop("the loop refused the set: ")("no".into());
        assert_eq!(refused.to_string(), "the loop refused the set: no");
        let timeout = ControlError::NotTaken { timeout_ms: 250 }.to_string();
        assert!(timeout.contains("within 250 ms"), "{timeout}");
        assert!(
            ControlError::BadRequest("eh".into())
                .to_string()
                .contains("status")
        );
    }
}
