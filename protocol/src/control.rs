//! The control protocol: what `triboctl` asks a running `tribod`, and what it answers.
//!
//! On the wire a request and its response are one fixed-size [`ControlMessage`] each,
//! carrying UTF-8 JSON: a [`Request`] (tagged by `"command"`), and back either the answer
//! to it (status 0, one of the answer types below) or the reason the daemon refused it
//! (status: the [`Refusal`]'s kind; text: why; nothing changed). [`Response::parse`] reads an answer as the
//! type its request calls for.

use std::collections::BTreeMap;
use std::path::PathBuf;

use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use crate::figures::{LoopCounters, WriterCounters};

/// Bytes of text one message holds.
pub const BODY_BYTES: usize = 8184;

/// [`ControlMessage::status`] of a request or an answer. Any other status is a
/// [`Refusal`]: a client of protocol 2 reads every non-zero status as a refusal and
/// prints its text, so kinds added later still read there.
pub const STATUS_OK: u32 = 0;

/// What kind of refusal a refused request met: a refusal's [`ControlMessage::status`],
/// and on the zenoh network the schema of the reply's encoding (`text/plain;busy`). The
/// text beside it says why, for a person; a program branches on the kind. Nothing
/// changed in any of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Refusal {
    /// A refusal without a kind: what a daemon older than the kinds sends (status 1), or
    /// a status this build does not know.
    Unknown = 1,
    /// Not a request that can be taken: malformed, an unknown command, a field out of
    /// range.
    Invalid = 2,
    /// Understood, and refused on its merits (a plugin that failed its pre-flight, a
    /// value beyond its limit, no previous model to roll back to).
    Declined = 3,
    /// Another changing request is in progress; ask again when it ends.
    Busy = 4,
    /// The loop did not take the command in time; it stays queued.
    NotTaken = 5,
    /// The queue to the loop, or the bridge's to the daemon, is full.
    QueueFull = 6,
    /// `swap-cancel` with no swap in progress.
    NoJob = 7,
    /// The daemon is stopping.
    Stopping = 8,
    /// A latched fault stands in the way (`fault-reset` while the sensor is still stale).
    Faulted = 9,
    /// The trace writer has ended.
    WriterGone = 10,
    /// The bridge's access rules do not let this user ask this.
    Forbidden = 11,
    /// The bridge got no answer from the daemon: none serves the instance, or it did not
    /// answer in time.
    Unreachable = 12,
}

impl Refusal {
    /// Every kind, in status order.
    pub const ALL: [Self; 12] = [
        Self::Unknown,
        Self::Invalid,
        Self::Declined,
        Self::Busy,
        Self::NotTaken,
        Self::QueueFull,
        Self::NoJob,
        Self::Stopping,
        Self::Faulted,
        Self::WriterGone,
        Self::Forbidden,
        Self::Unreachable,
    ];

    /// The kind a message's status carries: `None` for [`STATUS_OK`], [`Refusal::Unknown`]
    /// for a status this build does not know.
    pub fn of_status(status: u32) -> Option<Self> {
        (status != STATUS_OK).then(|| {
            Self::ALL
                .into_iter()
                .find(|kind| *kind as u32 == status)
                .unwrap_or(Self::Unknown)
        })
    }

    /// Its name on the wire and in logs (`busy`, `not-taken`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Unknown => "unknown",
            Self::Invalid => "invalid",
            Self::Declined => "declined",
            Self::Busy => "busy",
            Self::NotTaken => "not-taken",
            Self::QueueFull => "queue-full",
            Self::NoJob => "no-job",
            Self::Stopping => "stopping",
            Self::Faulted => "faulted",
            Self::WriterGone => "writer-gone",
            Self::Forbidden => "forbidden",
            Self::Unreachable => "unreachable",
        }
    }

    /// The kind named `name`, [`Refusal::Unknown`] for a name this build does not know.
    pub fn named(name: &str) -> Self {
        Self::ALL
            .into_iter()
            .find(|kind| kind.name() == name)
            .unwrap_or(Self::Unknown)
    }

    /// Whether asking again later may succeed, with nothing else changed.
    pub fn is_transient(self) -> bool {
        matches!(
            self,
            Self::Busy | Self::QueueFull | Self::NotTaken | Self::Unreachable
        )
    }
}

impl core::fmt::Display for Refusal {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// As its [`Refusal::name`]: the names are declared once, there.
impl Serialize for Refusal {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

/// A refused request: its kind, and the reason as text.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{reason}")]
pub struct Refused {
    /// What kind of refusal.
    pub kind: Refusal,
    /// Why, for a person.
    pub reason: String,
}

impl Refused {
    /// A refusal of `kind` for `reason`.
    pub fn new(kind: Refusal, reason: impl Into<String>) -> Self {
        Self {
            kind,
            reason: reason.into(),
        }
    }
}

/// One request or response: a status and UTF-8 text (JSON).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("tribo::ControlMessage")]
pub struct ControlMessage {
    /// Length of the text in `body`.
    pub len: u32,
    /// [`STATUS_OK`] for a request or an answer, a [`Refusal`] for a refusal.
    pub status: u32,
    /// The text.
    pub body: [u8; BODY_BYTES],
}

/// A message that cannot be built or read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MessageError {
    /// The text does not fit one message.
    #[error("the message is {0} bytes, more than the {BODY_BYTES} one message holds")]
    TooLong(usize),
    /// The text is not UTF-8.
    #[error("the message is not UTF-8")]
    NotUtf8,
}

impl ControlMessage {
    /// A message holding `text`.
    pub fn new(status: u32, text: &str) -> Result<Self, MessageError> {
        if text.len() > BODY_BYTES {
            return Err(MessageError::TooLong(text.len()));
        }
        let mut body = [0u8; BODY_BYTES];
        body[..text.len()].copy_from_slice(text.as_bytes());
        Ok(Self {
            len: text.len() as u32,
            status,
            body,
        })
    }

    /// The text.
    pub fn text(&self) -> Result<&str, MessageError> {
        let len = (self.len as usize).min(BODY_BYTES);
        core::str::from_utf8(&self.body[..len]).map_err(|_| MessageError::NotUtf8)
    }
}

/// The values an operator may change on a running loop (`triboctl set`), all at one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LiveKey {
    /// The position set-point, m.
    XRefM,
    /// The proportional gain, N/m.
    KpNPerM,
    /// The derivative gain, N s/m.
    KdNSPerM,
    /// The actuator limit, N.
    UMaxN,
}

impl LiveKey {
    /// Every live value, in the order they are shown.
    pub const ALL: [LiveKey; 4] = [Self::XRefM, Self::KpNPerM, Self::KdNSPerM, Self::UMaxN];

    /// The key's name on the wire and in the config (`x_ref_m`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::XRefM => "x_ref_m",
            Self::KpNPerM => "kp_n_per_m",
            Self::KdNSPerM => "kd_n_s_per_m",
            Self::UMaxN => "u_max_n",
        }
    }

    /// The short name `triboctl set` also takes (`x_ref`, `kp`, `kd`, `u_max`).
    pub fn short_name(self) -> &'static str {
        match self {
            Self::XRefM => "x_ref",
            Self::KpNPerM => "kp",
            Self::KdNSPerM => "kd",
            Self::UMaxN => "u_max",
        }
    }

    /// The key named `name` (long or short), if there is one.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == name || k.short_name() == name)
    }

    /// "x_ref_m, kp_n_per_m, kd_n_s_per_m, u_max_n", for messages.
    pub fn list() -> String {
        Self::ALL.map(Self::name).join(", ")
    }
}

/// The live values, all four.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LiveValues {
    /// Position set-point, m.
    pub x_ref_m: f64,
    /// Proportional gain, N/m.
    pub kp_n_per_m: f64,
    /// Derivative gain, N s/m.
    pub kd_n_s_per_m: f64,
    /// Actuator limit, N.
    pub u_max_n: f64,
}

impl LiveValues {
    /// The value of `key`.
    pub fn get(&self, key: LiveKey) -> f64 {
        match key {
            LiveKey::XRefM => self.x_ref_m,
            LiveKey::KpNPerM => self.kp_n_per_m,
            LiveKey::KdNSPerM => self.kd_n_s_per_m,
            LiveKey::UMaxN => self.u_max_n,
        }
    }

    /// Sets `key` to `value`.
    pub fn set(&mut self, key: LiveKey, value: f64) {
        match key {
            LiveKey::XRefM => self.x_ref_m = value,
            LiveKey::KpNPerM => self.kp_n_per_m = value,
            LiveKey::KdNSPerM => self.kd_n_s_per_m = value,
            LiveKey::UMaxN => self.u_max_n = value,
        }
    }
}

/// A request to `tribod`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "command", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Request {
    /// Mode, rate, uptime, the active model and the fault state: a [`StatusAnswer`].
    Status,
    /// One line's worth of `status` and `stats`, cheap to poll: a [`BriefAnswer`].
    Brief,
    /// The loop's counters and latency so far: a [`StatsAnswer`].
    Stats,
    /// Hot-swap the friction model: a [`SwapAnswer`].
    Swap {
        /// The plugin library, an absolute path.
        plugin: PathBuf,
        /// The model's parameters (a TOML table); none: a new build of the active model
        /// keeps the active parameters, another model gets its defaults.
        #[serde(default)]
        params: Option<String>,
        /// Refuse the library unless its SHA-256 is this (64 hex digits).
        #[serde(default)]
        sha256: Option<String>,
        /// Hand the active instance's state over to the new one.
        #[serde(default)]
        handover: bool,
        /// Run the new instance beside the active one for this many ticks first.
        #[serde(default)]
        shadow_ticks: u64,
    },
    /// End the swap in progress (its shadow trial): a [`CancelAnswer`].
    SwapCancel,
    /// Return to the previous model instance: a [`RollbackAnswer`].
    Rollback,
    /// Set live values at one tick, all together: a [`SetAnswer`].
    Set {
        /// The new values.
        values: BTreeMap<LiveKey, f64>,
    },
    /// Clear a latched sensor or model fault: a [`FaultResetAnswer`].
    FaultReset,
    /// Start writing the trace to `path`: a [`RecordAnswer`].
    RecordStart {
        /// The CSV file, an absolute path.
        path: PathBuf,
    },
    /// Stop the recording: a [`RecordAnswer`].
    RecordStop,
    /// The libraries quarantined after a crash: a [`QuarantineAnswer`].
    QuarantineList,
    /// Lift the quarantine of one library: a [`QuarantineAnswer`].
    QuarantineClear {
        /// The library's SHA-256, hex.
        sha256: String,
    },
    /// Hold (`adapt: false`) or resume on-line adaptation, at one tick: an
    /// [`AdaptAnswer`].
    ModelAdapt {
        /// Let the models adapt.
        adapt: bool,
    },
    /// Write the active model's learnt state as its document (for the neuro-fuzzy model,
    /// a rulebase file) to `path`: a [`SaveAnswer`].
    ModelSave {
        /// The file, an absolute path; replaced whole or not at all.
        path: PathBuf,
    },
}

/// Who may send a command; each level may send the commands of the levels below.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Authority {
    /// Reads only: `status`, `stats`, `quarantine list`.
    Read,
    /// Tunes the running model: live values, adaptation.
    Tune,
    /// Operates the rig: swaps, rollbacks, fault reset, recordings.
    Operate,
    /// Administers it: lifts quarantines, writes model files.
    Administer,
}

/// The most ticks a shadow trial may run: five minutes at the highest loop rate (10 kHz).
pub const MAX_SHADOW_TICKS: u64 = 3_000_000;
/// The longest model parameters taken, bytes of TOML.
pub const MAX_PARAMS_BYTES: usize = 16 * 1024;
/// The longest path taken, bytes.
pub const MAX_PATH_BYTES: usize = 4096;

impl Request {
    /// Whether every field is within its range: `Err` names the first one that is not,
    /// and its range. Checked where a request is made (`triboctl`), passed on (the bridge)
    /// and answered (`tribod`).
    pub fn check(&self) -> Result<(), String> {
        let path = |key: &str, p: &std::path::Path| {
            let len = p.as_os_str().len();
            if len == 0 || len > MAX_PATH_BYTES {
                Err(format!(
                    "{key} must be 1 to {MAX_PATH_BYTES} bytes, got {len}"
                ))
            } else {
                Ok(())
            }
        };
        let sha = |s: &str| {
            if s.len() == 64 && s.chars().all(|c| c.is_ascii_hexdigit()) {
                Ok(())
            } else {
                Err(format!("sha256 must be 64 hex digits, got {s:?}"))
            }
        };
        match self {
            Self::Swap {
                plugin,
                params,
                sha256,
                shadow_ticks,
                ..
            } => {
                path("plugin", plugin)?;
                if let Some(p) = params
                    && p.len() > MAX_PARAMS_BYTES
                {
                    return Err(format!(
                        "params must be at most {MAX_PARAMS_BYTES} bytes, got {}",
                        p.len()
                    ));
                }
                if let Some(s) = sha256 {
                    sha(s)?;
                }
                if *shadow_ticks > MAX_SHADOW_TICKS {
                    return Err(format!(
                        "shadow_ticks = {shadow_ticks} is out of range [0, {MAX_SHADOW_TICKS}] (five minutes at 10 kHz)"
                    ));
                }
                Ok(())
            }
            Self::Set { values } => {
                if values.is_empty() {
                    return Err("set needs at least one value".into());
                }
                match values.iter().find(|(_, v)| !v.is_finite()) {
                    Some((key, v)) => Err(format!("{} = {v} is not a finite number", key.name())),
                    None => Ok(()),
                }
            }
            Self::RecordStart { path: p } | Self::ModelSave { path: p } => path("path", p),
            Self::QuarantineClear { sha256 } => sha(sha256),
            Self::Status
            | Self::Brief
            | Self::Stats
            | Self::SwapCancel
            | Self::Rollback
            | Self::FaultReset
            | Self::RecordStop
            | Self::QuarantineList
            | Self::ModelAdapt { .. } => Ok(()),
        }
    }

    /// Whether it changes the rig: every request whose [`Authority`] is more than
    /// [`Authority::Read`].
    pub fn changes_rig(&self) -> bool {
        self.authority() != Authority::Read
    }

    /// Who may send it.
    pub fn authority(&self) -> Authority {
        Self::authority_of(self.name()).expect("every command is in Request::TABLE")
    }

    /// Every command's name on the wire, and who may send it: the one list the bridge's
    /// roles, `[remote] allow` and the messages are made from.
    pub const TABLE: [(&'static str, Authority); 14] = [
        ("status", Authority::Read),
        ("brief", Authority::Read),
        ("stats", Authority::Read),
        ("quarantine-list", Authority::Read),
        ("set", Authority::Tune),
        ("model-adapt", Authority::Tune),
        ("swap", Authority::Operate),
        ("swap-cancel", Authority::Operate),
        ("rollback", Authority::Operate),
        ("fault-reset", Authority::Operate),
        ("record-start", Authority::Operate),
        ("record-stop", Authority::Operate),
        ("quarantine-clear", Authority::Administer),
        ("model-save", Authority::Administer),
    ];

    /// Commands that come with another: a rig whose `[remote] allow` lists the second
    /// takes the first too (one that takes swaps takes their cancel).
    pub const COMES_WITH: [(&'static str, &'static str); 1] = [("swap-cancel", "swap")];

    /// Who may send the command `name` (None: no such command).
    pub fn authority_of(name: &str) -> Option<Authority> {
        Self::TABLE
            .iter()
            .find(|(n, _)| *n == name)
            .map(|&(_, authority)| authority)
    }

    /// The commands that change a rig, by name.
    pub fn changing() -> impl Iterator<Item = &'static str> {
        Self::TABLE
            .into_iter()
            .filter(|(_, a)| *a != Authority::Read)
            .map(|(n, _)| n)
    }

    /// The commands that only read, by name.
    pub fn reading() -> impl Iterator<Item = &'static str> {
        Self::TABLE
            .into_iter()
            .filter(|(_, a)| *a == Authority::Read)
            .map(|(n, _)| n)
    }

    /// Every command's name, for messages.
    pub fn commands() -> String {
        Self::TABLE.map(|(n, _)| n).join(", ")
    }

    /// The command's name on the wire.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Status => "status",
            Self::Brief => "brief",
            Self::Stats => "stats",
            Self::Swap { .. } => "swap",
            Self::SwapCancel => "swap-cancel",
            Self::Rollback => "rollback",
            Self::Set { .. } => "set",
            Self::FaultReset => "fault-reset",
            Self::RecordStart { .. } => "record-start",
            Self::RecordStop => "record-stop",
            Self::QuarantineList => "quarantine-list",
            Self::QuarantineClear { .. } => "quarantine-clear",
            Self::ModelAdapt { .. } => "model-adapt",
            Self::ModelSave { .. } => "model-save",
        }
    }
}

/// One model instance, as `status` and the answers describe it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// Its generation (1 for the model the daemon started with).
    pub generation: u64,
    /// The plugin's model name.
    pub name: String,
    /// The plugin's version.
    pub version: String,
    /// The library file asked for.
    pub path: String,
    /// The private copy actually mapped.
    pub loaded_from: String,
    /// SHA-256 of the library, hex.
    pub sha256: String,
    /// The format of the state it exports and imports (empty: stateless).
    pub state_format: String,
    /// Its parameters, TOML.
    pub params: String,
    /// How it came: `config`, `swap`, `set`, `reload`.
    pub origin: String,
}

/// Where a latched model fault began.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FaultSince {
    /// The model generation that faulted.
    pub generation: u64,
    /// The loop's tick.
    pub tick: u64,
}

/// A rollback, on request or after a failed probation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RollbackRecord {
    /// The generation rolled back from.
    pub from_generation: u64,
    /// The generation active again.
    pub to_generation: u64,
    /// The loop's tick.
    pub tick: u64,
    /// True when probation rolled it back, false on request.
    pub automatic: bool,
    /// Why probation rolled it back.
    pub cause: Option<String>,
    /// The daemon's uptime then, s.
    pub uptime_s: f64,
}

/// Swaps since start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SwapCounts {
    /// Swaps that went active.
    pub done: u64,
    /// Swaps refused.
    pub refused: u64,
}

/// The answer to [`Request::Status`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusAnswer {
    /// The instance.
    pub instance: String,
    /// The version of tribo this daemon runs: its package's, when installed from one.
    #[serde(default)]
    pub version: String,
    /// A version installed since this daemon started (a package upgrade), which takes
    /// effect at its next restart; absent while the running one is the installed one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub installed_version: Option<String>,
    /// `lockstep`, `realtime` or `timer`.
    pub mode: String,
    /// The loop rate, Hz.
    pub rate_hz: f64,
    /// The control law.
    pub law: String,
    /// Seconds since start.
    pub uptime_s: f64,
    /// The active model's generation (0: none).
    pub generation: u64,
    /// The active model.
    pub model: Option<ModelInfo>,
    /// The model a rollback returns to.
    pub previous_model: Option<ModelInfo>,
    /// Plugin libraries mapped in the process.
    pub libraries_mapped: usize,
    /// The latched model fault, if any.
    pub fault: Option<String>,
    /// True while the sensor fault is latched.
    pub sensor_fault: bool,
    /// Where the latched model fault began.
    pub fault_since: Option<FaultSince>,
    /// The live values in force.
    pub live: LiveValues,
    /// The `[limits]` a `set` must keep: `[lowest, highest]` of each live value.
    pub limits: BTreeMap<LiveKey, [f64; 2]>,
    /// Swaps since start.
    pub swaps: SwapCounts,
    /// The newest rollback.
    pub last_rollback: Option<RollbackRecord>,
    /// The latest rollbacks, oldest first.
    pub rollbacks: Vec<RollbackRecord>,
    /// The trace file being recorded.
    pub recording: Option<String>,
    /// Milliseconds since the loop last moved (the supervisor's view; a healthy loop
    /// shows a few).
    #[serde(default)]
    pub heartbeat_age_ms: f64,
    /// The previous run, when it ended abnormally: which model was active then.
    #[serde(default)]
    pub previous_crash: Option<CrashRecord>,
    /// Libraries quarantined.
    #[serde(default)]
    pub quarantined: usize,
    /// True while an operator holds adaptation (`triboctl model adapt off`).
    #[serde(default)]
    pub adaptation_held: bool,
    /// The changing request in progress, if one is (a swap in its shadow trial).
    #[serde(default)]
    pub job: Option<JobStatus>,
}

/// The answer to [`Request::SwapCancel`]: the job told to end. The swap's own answer
/// says how it ended (refused: cancelled, unless it was done first).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CancelAnswer {
    /// The command cancelled.
    pub cancelled: String,
    /// What it worked on.
    pub subject: String,
}

/// The answer to [`Request::Brief`]: what a fleet view shows of an instance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BriefAnswer {
    /// The instance.
    pub instance: String,
    /// Seconds since start.
    pub uptime_s: f64,
    /// The active model's generation (0: none).
    pub generation: u64,
    /// The active model's name.
    pub model: Option<String>,
    /// The latched model fault, if any.
    pub fault: Option<String>,
    /// True while the sensor fault is latched.
    pub sensor_fault: bool,
    /// Control ticks run.
    pub ticks: u64,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// The changing request in progress.
    pub job: Option<JobStatus>,
}

/// A changing request in progress, as `status` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobStatus {
    /// The command (`swap`, `reload`).
    pub command: String,
    /// What it works on (the plugin).
    pub subject: String,
    /// Seconds since it began.
    pub running_s: f64,
    /// Ticks of shadow trial asked for (0: none).
    pub shadow_ticks: u64,
    /// Ticks the loop has run since the trial began, at most `shadow_ticks`.
    pub shadow_ticks_done: u64,
}

/// The answer to [`Request::Stats`]: the loop's figures so far.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatsAnswer {
    /// What the loop counts (flattened: each counter is a field of the answer).
    #[serde(flatten)]
    pub counted: LoopCounters,
    /// What the writer thread counts (flattened too).
    #[serde(flatten)]
    pub written: WriterCounters,
    /// True while the sensor fault is latched.
    pub sensor_fault: bool,
    /// The active model's latched fault.
    pub model_fault: Option<String>,
    /// Wake-up latency, median, ns.
    pub wake_up_p50_ns: u64,
    /// ... p99.
    pub wake_up_p99_ns: u64,
    /// ... p99.9.
    pub wake_up_p99_9_ns: u64,
    /// Compute time of a tick, median, ns.
    pub compute_p50_ns: u64,
    /// ... p99.
    pub compute_p99_ns: u64,
    /// From the sensor sample's timestamp to the command on it leaving the daemon, median,
    /// ns: the daemon's share of the round trip (the plant's clock and the daemon's are
    /// the host's one monotonic clock).
    #[serde(default)]
    pub sensor_to_command_p50_ns: u64,
    /// ... p99.
    #[serde(default)]
    pub sensor_to_command_p99_ns: u64,
    /// Milliseconds since the loop last moved (see [`StatusAnswer::heartbeat_age_ms`]).
    #[serde(default)]
    pub heartbeat_age_ms: f64,
    /// The latency histograms since start, in fixed buckets (for Prometheus).
    #[serde(default)]
    pub histograms: Option<Histograms>,
    /// The live view's figures for this instance: its bridge adds them to the `stats` it
    /// serves (`triboctl --remote stats`); a local `stats` has none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub live_view: Option<LiveViewStats>,
}

/// What the live view (Foxglove, served by `tribo-bridge`) did with one instance's messages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LiveViewStats {
    /// Clients connected to the view.
    pub clients: u64,
    /// The instance's messages written to clients.
    pub sent: u64,
    /// The instance's messages a client lost because it fell a whole queue behind
    /// (`[foxglove] queue`); the loop never waits for a client.
    pub lost: u64,
}

/// The daemon's latency histograms, in the buckets of [`LATENCY_BUCKETS_NS`] and
/// [`COMPUTE_BUCKETS_NS`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Histograms {
    /// Wake-up latency.
    pub wake_up: Buckets,
    /// Compute time of a tick.
    pub compute: Buckets,
    /// Sensor sample to command.
    pub sensor_to_command: Buckets,
}

/// One histogram: `counts[i]` values at most `le_ns[i]` (and above the bound before);
/// the last count is of the values above every bound.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Buckets {
    /// Upper bounds, ns, increasing.
    pub le_ns: Vec<u64>,
    /// Per bucket (not cumulative), one more than `le_ns`.
    pub counts: Vec<u64>,
    /// The sum of the values, ns (to the resolution of the daemon's recording).
    pub sum_ns: u64,
}

/// Bucket bounds for latencies of a 1 to 10 kHz loop, ns: 1 µs to 10 ms.
pub const LATENCY_BUCKETS_NS: [u64; 14] = [
    1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000, 200_000, 500_000, 1_000_000, 2_000_000,
    5_000_000, 10_000_000, 20_000_000,
];

/// Bucket bounds for a tick's compute time, ns: 100 ns to 100 µs (a tenth of a 10 kHz
/// period is 10 µs).
pub const COMPUTE_BUCKETS_NS: [u64; 10] = [
    100, 200, 500, 1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000,
];

/// How a shadow trial went.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ShadowSummary {
    /// Ticks the shadow ran.
    pub ticks: u64,
    /// Largest |new - active| estimate, N.
    pub max_difference_n: f64,
    /// Mean |new - active| estimate, N.
    pub mean_difference_n: f64,
    /// The slowest estimate of the shadow, µs.
    pub max_estimate_us: f64,
}

/// What the stages of preparing a swap cost, ms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StageCosts {
    /// Copying the library to the stage directory while hashing it and checking its headers.
    pub copy_and_hash: f64,
    /// The pre-flight: the copy tried in a child process.
    #[serde(default)]
    pub preflight: f64,
    /// Mapping it and checking its ABI.
    pub map_and_check: f64,
    /// Creating the instance.
    pub create: f64,
}

/// The answer to [`Request::Swap`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SwapAnswer {
    /// The new model's generation.
    pub generation: u64,
    /// The new model.
    pub model: ModelInfo,
    /// Whether the active instance's state was handed over.
    pub handover: bool,
    /// The shadow trial, when one ran.
    pub shadow: Option<ShadowSummary>,
    /// Request to command sent, ms.
    pub prepare_ms: f64,
    /// The stages of the preparation.
    pub stages_ms: StageCosts,
    /// Command sent to the switching tick, ms.
    pub switch_ms: f64,
    /// Request to the switching tick, ms.
    pub total_ms: f64,
    /// What the model warned of when created.
    pub warnings: Vec<String>,
}

/// The answer to [`Request::Rollback`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RollbackAnswer {
    /// The generation rolled back from.
    pub from_generation: u64,
    /// The generation active now.
    pub generation: u64,
    /// The model active now.
    pub model: Option<ModelInfo>,
    /// Request to the switching tick, ms.
    pub total_ms: f64,
}

/// The answer to [`Request::ModelAdapt`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdaptAnswer {
    /// The tick from which it holds.
    pub tick: u64,
    /// Whether the models adapt from that tick on.
    pub adapting: bool,
}

/// The answer to [`Request::ModelSave`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SaveAnswer {
    /// The file written.
    pub saved: String,
    /// The model's name.
    pub model: String,
    /// Its generation.
    pub generation: u64,
    /// The tick whose state was saved.
    pub tick: u64,
    /// Bytes written.
    pub bytes: usize,
}

/// The answer to [`Request::Set`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SetAnswer {
    /// The tick at which all values changed.
    pub tick: u64,
    /// The live values now in force.
    pub live: LiveValues,
    /// The generation of the model re-created for the new values, if one was.
    pub model_recreated_as_generation: Option<u64>,
    /// Request to the switching tick, ms.
    pub total_ms: f64,
}

/// The answer to [`Request::FaultReset`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct FaultResetAnswer {
    /// The sensor fault was latched and is cleared.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub sensor_fault_cleared: bool,
    /// The model fault that was cleared.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_fault_cleared: Option<FaultSince>,
}

/// The answer to [`Request::RecordStart`] and [`Request::RecordStop`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RecordAnswer {
    /// Recording began.
    Started {
        /// The file.
        recording: String,
    },
    /// Recording ended.
    Stopped {
        /// The file.
        stopped: String,
        /// Rows written.
        rows: u64,
    },
}

/// A library refused until an operator clears it: it was active when `tribod` died.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QuarantineEntry {
    /// SHA-256 of the library, hex.
    pub sha256: String,
    /// The plugin's model name.
    pub model: String,
    /// The library file it was loaded from.
    pub path: String,
    /// What happened.
    pub reason: String,
    /// When it was quarantined, seconds since 1970.
    pub since_unix_s: u64,
}

/// What the previous run's crash memory said, when that run did not end cleanly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CrashRecord {
    /// The process that died.
    pub pid: u32,
    /// When it started, seconds since 1970.
    pub started_unix_s: u64,
    /// True when the supervisor ended it because its loop stalled.
    pub stalled: bool,
    /// The generation of the model active then (0: none).
    pub generation: u64,
    /// That model's name (or, when the evidence names another mapped library, that one's).
    pub model: Option<String>,
    /// Its library file.
    pub path: Option<String>,
    /// Its SHA-256.
    pub sha256: Option<String>,
    /// How the run ended, as far as the evidence tells: a fault in a model's code, a stall
    /// or an `exit` inside a model call, a signal sent by a process, or "cause unknown"
    /// (SIGKILL, the OOM killer, a power cut, a stop that timed out leave no evidence).
    #[serde(default)]
    pub cause: String,
    /// True when the evidence names the model: it is quarantined.
    #[serde(default)]
    pub blamed: bool,
    /// True when the run ended without evidence against the model but with it active: it
    /// runs again, and a second such end within an hour quarantines it.
    #[serde(default)]
    pub suspect: bool,
    /// Ends without evidence with this model active in the last hour, this one included.
    #[serde(default)]
    pub unexplained_ends: u32,
}

/// The answer to [`Request::QuarantineList`] and [`Request::QuarantineClear`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QuarantineAnswer {
    /// The entry just cleared, for `quarantine-clear`.
    pub cleared: Option<QuarantineEntry>,
    /// Every library still quarantined, oldest first.
    pub quarantined: Vec<QuarantineEntry>,
}

/// Any answer, as the request it answers calls for.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum Response {
    /// To [`Request::Status`].
    Status(Box<StatusAnswer>),
    /// To [`Request::Brief`].
    Brief(BriefAnswer),
    /// To [`Request::Stats`].
    Stats(Box<StatsAnswer>),
    /// To [`Request::Swap`].
    Swap(Box<SwapAnswer>),
    /// To [`Request::SwapCancel`].
    Cancel(CancelAnswer),
    /// To [`Request::Rollback`].
    Rollback(Box<RollbackAnswer>),
    /// To [`Request::Set`].
    Set(SetAnswer),
    /// To [`Request::FaultReset`].
    FaultReset(FaultResetAnswer),
    /// To [`Request::RecordStart`] and [`Request::RecordStop`].
    Record(RecordAnswer),
    /// To [`Request::QuarantineList`] and [`Request::QuarantineClear`].
    Quarantine(QuarantineAnswer),
    /// To [`Request::ModelAdapt`].
    Adapt(AdaptAnswer),
    /// To [`Request::ModelSave`].
    Save(SaveAnswer),
}

impl Response {
    /// Reads `text` as the answer to `request`.
    pub fn parse(request: &Request, text: &str) -> Result<Self, serde_json::Error> {
        Ok(match request {
            Request::Status => Self::Status(serde_json::from_str(text)?),
            Request::Brief => Self::Brief(serde_json::from_str(text)?),
            Request::Stats => Self::Stats(serde_json::from_str(text)?),
            Request::Swap { .. } => Self::Swap(serde_json::from_str(text)?),
            Request::SwapCancel => Self::Cancel(serde_json::from_str(text)?),
            Request::Rollback => Self::Rollback(serde_json::from_str(text)?),
            Request::Set { .. } => Self::Set(serde_json::from_str(text)?),
            Request::FaultReset => Self::FaultReset(serde_json::from_str(text)?),
            Request::RecordStart { .. } | Request::RecordStop => {
                Self::Record(serde_json::from_str(text)?)
            }
            Request::QuarantineList | Request::QuarantineClear { .. } => {
                Self::Quarantine(serde_json::from_str(text)?)
            }
            Request::ModelAdapt { .. } => Self::Adapt(serde_json::from_str(text)?),
            Request::ModelSave { .. } => Self::Save(serde_json::from_str(text)?),
        })
    }

    /// The answer as JSON text.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("answers are plain data")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refusal_kind_survives_its_status_and_its_name_and_an_unknown_one_reads_as_unknown() {
        for kind in Refusal::ALL {
            assert_eq!(Refusal::of_status(kind as u32), Some(kind));
            assert_eq!(Refusal::named(kind.name()), kind);
            let json = serde_json::to_string(&kind).unwrap();
            assert_eq!(json, format!("\"{}\"", kind.name()));
        }
        assert_eq!(Refusal::of_status(STATUS_OK), None);
        // A newer daemon's kind, or an older daemon's plain refusal.
        assert_eq!(Refusal::of_status(99), Some(Refusal::Unknown));
        assert_eq!(Refusal::of_status(1), Some(Refusal::Unknown));
        assert_eq!(Refusal::named("overheated"), Refusal::Unknown);
    }

    #[test]
    fn every_command_is_in_the_table_once() {
        let one_of_each = [
            Request::Status,
            Request::Brief,
            Request::Stats,
            Request::Swap {
                plugin: "/p.so".into(),
                params: None,
                sha256: None,
                handover: false,
                shadow_ticks: 0,
            },
            Request::SwapCancel,
            Request::Rollback,
            Request::Set {
                values: BTreeMap::new(),
            },
            Request::FaultReset,
            Request::RecordStart { path: "t".into() },
            Request::RecordStop,
            Request::QuarantineList,
            Request::QuarantineClear {
                sha256: String::new(),
            },
            Request::ModelAdapt { adapt: true },
            Request::ModelSave { path: "m".into() },
        ];
        assert_eq!(one_of_each.len(), Request::TABLE.len());
        for request in &one_of_each {
            let name = request.name();
            assert_eq!(
                Request::TABLE.iter().filter(|(n, _)| *n == name).count(),
                1,
                "{name}"
            );
            // The wire's tag is the table's name.
            let json = serde_json::to_value(request).unwrap();
            assert_eq!(json["command"], name);
        }
        let reading: Vec<_> = Request::reading().collect();
        assert_eq!(reading, ["status", "brief", "stats", "quarantine-list"]);
        assert!(!Request::Stats.changes_rig() && Request::Rollback.changes_rig());
        assert_eq!(
            Request::changing().count() + reading.len(),
            Request::TABLE.len()
        );
        for (command, with) in Request::COMES_WITH {
            assert!(Request::authority_of(command).is_some_and(|a| a != Authority::Read));
            assert!(Request::authority_of(with).is_some_and(|a| a != Authority::Read));
        }
    }

    #[test]
    fn every_field_out_of_range_is_refused_by_name() {
        let swap = |shadow_ticks, params: Option<String>, sha256: Option<String>, plugin: &str| {
            Request::Swap {
                plugin: plugin.into(),
                params,
                sha256,
                handover: false,
                shadow_ticks,
            }
        };
        assert!(swap(MAX_SHADOW_TICKS, None, None, "/p.so").check().is_ok());
        let cases = [
            (
                swap(1_000_000_000_000, None, None, "/p.so"),
                "shadow_ticks = 1000000000000",
            ),
            (
                swap(0, Some("x".repeat(MAX_PARAMS_BYTES + 1)), None, "/p.so"),
                "params",
            ),
            (swap(0, None, Some("abc".into()), "/p.so"), "sha256"),
            (swap(0, None, None, ""), "plugin"),
            (
                swap(0, None, None, &"p".repeat(MAX_PATH_BYTES + 1)),
                "plugin",
            ),
            (
                Request::Set {
                    values: BTreeMap::from([(LiveKey::KpNPerM, f64::NAN)]),
                },
                "kp_n_per_m = NaN",
            ),
            (
                Request::Set {
                    values: BTreeMap::new(),
                },
                "at least one",
            ),
            (Request::RecordStart { path: "".into() }, "path"),
            (Request::ModelSave { path: "".into() }, "path"),
            (
                Request::QuarantineClear {
                    sha256: "zz".into(),
                },
                "sha256",
            ),
        ];
        for (request, needle) in cases {
            let e = request.check().unwrap_err();
            assert!(e.contains(needle), "{request:?}: {e}");
        }
    }

    #[test]
    fn requests_keep_their_wire_form() {
        let set = Request::Set {
            values: [(LiveKey::KpNPerM, 900.0)].into(),
        };
        let text = serde_json::to_string(&set).unwrap();
        assert_eq!(text, r#"{"command":"set","values":{"kp_n_per_m":900.0}}"#);
        assert_eq!(serde_json::from_str::<Request>(&text).unwrap(), set);
        let swap: Request = serde_json::from_str(r#"{"command":"swap","plugin":"/p.so"}"#).unwrap();
        assert_eq!(swap.name(), "swap");
        for bad in [
            r#"{"command":"launch"}"#,
            r#"{"command":"swap","plugin":"/p.so","force":true}"#,
            r#"{"command":"set","values":{"kq":1.0}}"#,
        ] {
            assert!(
                serde_json::from_str::<Request>(bad).is_err(),
                "{bad} accepted"
            );
        }
    }

    #[test]
    fn live_keys_have_one_list() {
        for key in LiveKey::ALL {
            assert_eq!(LiveKey::from_name(key.name()), Some(key));
            assert_eq!(LiveKey::from_name(key.short_name()), Some(key));
            let json = serde_json::to_string(&key).unwrap();
            assert_eq!(json, format!("\"{}\"", key.name()));
        }
        assert_eq!(LiveKey::from_name("kq"), None);
        let mut v = LiveValues {
            x_ref_m: 0.0,
            kp_n_per_m: 1.0,
            kd_n_s_per_m: 2.0,
            u_max_n: 3.0,
        };
        v.set(LiveKey::UMaxN, 4.0);
        assert_eq!(v.get(LiveKey::UMaxN), 4.0);
    }

    #[test]
    fn answers_read_back_as_their_request_calls_for() {
        let record = Response::Record(RecordAnswer::Stopped {
            stopped: "/t.csv".into(),
            rows: 7,
        });
        let text = record.to_json();
        assert_eq!(text, r#"{"stopped":"/t.csv","rows":7}"#);
        assert_eq!(
            Response::parse(&Request::RecordStop, &text).unwrap(),
            record
        );
        let reset = Response::FaultReset(FaultResetAnswer {
            sensor_fault_cleared: true,
            model_fault_cleared: None,
        });
        assert_eq!(reset.to_json(), r#"{"sensor_fault_cleared":true}"#);
        assert!(Response::parse(&Request::Status, &reset.to_json()).is_err());
    }

    #[test]
    fn messages_hold_what_fits() {
        let m = ControlMessage::new(STATUS_OK, "{}").unwrap();
        assert_eq!(m.text().unwrap(), "{}");
        let long = "x".repeat(BODY_BYTES + 1);
        assert_eq!(
            ControlMessage::new(STATUS_OK, &long).unwrap_err(),
            MessageError::TooLong(BODY_BYTES + 1)
        );
    }
}
