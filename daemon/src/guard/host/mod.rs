//! The model host: with `[friction_model] isolation = "process"`, every model instance runs
//! in a confined process of its own, beside the loop, and `tribod` never maps a model's
//! library.
//!
//! - [`Spawner`] starts a host per instance (`tribod --model-host FILE`, [`child::serve`])
//!   on the staged copy the pre-flight tried. The host confines itself first
//!   ([`tribo_rt::sandbox`]), then maps the library and creates the instance, on the CPU the
//!   control thread runs on; only once it is ready does `tribod` move it to the loop's
//!   CPU, one priority below the loop ([`Placement`]).
//! - [`HostedModel`] is the loop's side of the instance: one exchange per call through
//!   shared memory ([`tribo_rt::exchange`]), waited for within the budget (realtime) or for as long
//!   as it takes (lockstep, which stays deterministic). A late answer is
//!   [`EstimateError::Late`]: the loop falls back for that tick.
//! - A watcher thread per host holds a pidfd and learns the host's exact end from the
//!   kernel (`waitid`: the signal, `si_code`, the exit status). From that moment every call
//!   answers [`EstimateError::HostEnded`], and the end is logged as the evidence.

pub mod child;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tribo_plugin_api::host::remote::{self, Facts, Remote};
use tribo_plugin_api::host::{CreateError, EstimateError, Library, Staged, StateTransferError};
use tribo_plugin_api::{ModelContext, TickInput};

use tribo_rt::exchange::{self, Answer, Caller, INPUT_WORDS, Mapping, Missing};
use tribo_rt::process::{ChildEnd, Pidfd};

/// What a call asks of a host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Op {
    /// One tick: the input in, the estimate in `value`.
    Estimate = 1,
    /// `reset`.
    Reset = 2,
    /// Up to `len` diagnostics values into the data; their count in `value`.
    Diagnostics = 3,
    /// The state into the data (at most `len` bytes); its length in `len`.
    Export = 4,
    /// The state of `len` bytes from the data.
    Import = 5,
    /// The model's last error into the data, `len` bytes.
    LastError = 6,
    /// The document of the state of `len` bytes in the data, into the data.
    Render = 7,
    /// Destroy the instance and end the host.
    Exit = 8,
}

impl Op {
    /// The operation of a call's word, if it is one.
    pub fn of(word: u32) -> Option<Self> {
        use Op::*;
        [
            Estimate,
            Reset,
            Diagnostics,
            Export,
            Import,
            LastError,
            Render,
            Exit,
        ]
        .into_iter()
        .find(|op| *op as u32 == word)
    }
}

/// An answer's status.
pub mod status {
    /// Done.
    pub const OK: u32 = tribo_rt::exchange::OK;
    /// The model reported an error.
    pub const FAILED: u32 = 1;
    /// The model panicked; the instance is poisoned.
    pub const PANICKED: u32 = 2;
    /// The estimate was not finite.
    pub const NON_FINITE: u32 = 3;
    /// The caller's buffer is too small; what is needed is in `len`.
    pub const TOO_SMALL: u32 = 4;
    /// Refused, the reason as text in the data.
    pub const REFUSED: u32 = 5;
    /// The host does not know the operation, or has no instance for it.
    pub const UNKNOWN: u32 = 6;
}

/// Where in the data area the weights of [`Op::Diagnostics`] go: its second half, apart
/// from a state hand-over's bytes (a late answer of weights may still be written while a
/// hand-over uses the first half).
pub const DIAGNOSTICS_AT: usize = exchange::DATA_BYTES / 2;

/// The largest state a host exchange carries.
pub const MAX_STATE_BYTES: usize = DIAGNOSTICS_AT;

/// A tick's input as the exchange's words.
pub fn input_words(i: &TickInput) -> [u64; INPUT_WORDS] {
    let f = f64::to_bits;
    [
        f(i.time_s),
        f(i.period_s),
        f(i.slip_velocity_m_per_s),
        f(i.position_m),
        f(i.velocity_m_per_s),
        f(i.error_m),
        f(i.error_rate_m_per_s),
        f(i.measured_friction_n),
        f(i.previous_force_n),
        u64::from(i.flags),
    ]
}

/// The tick's input back from the exchange's words.
pub fn input_of(w: &[u64; INPUT_WORDS]) -> TickInput {
    let f = |k: usize| f64::from_bits(w[k]);
    TickInput {
        time_s: f(0),
        period_s: f(1),
        slip_velocity_m_per_s: f(2),
        position_m: f(3),
        velocity_m_per_s: f(4),
        error_m: f(5),
        error_rate_m_per_s: f(6),
        measured_friction_n: f(7),
        previous_force_n: f(8),
        flags: w[9] as u32,
        reserved: 0,
    }
}

/// Where and how hosts run, from the daemon's config.
#[derive(Debug, Clone)]
pub struct Settings {
    /// `tribod` itself.
    pub program: PathBuf,
    /// The longest a host may take to confine itself, map the library and create the
    /// instance.
    pub start_limit: Duration,
    /// The longest the loop waits for an estimate; `None` in lockstep (no wall-clock
    /// budget: the loop waits, and lockstep stays deterministic).
    pub budget: Option<Duration>,
    /// The longest any call off the loop's tick waits (export for a save, render).
    pub call_limit: Duration,
    /// In lockstep, the longest the loop waits for a call of its tick before it ends the
    /// host as hung (below `[faults] loop_stall_ms`, so that the daemon is not ended for
    /// it).
    pub hang_limit: Duration,
    /// Where the host runs once ready.
    pub placement: Placement,
    /// Lock the host's memory (`mlockall`) before it maps the library.
    pub lock_memory: bool,
    /// The state directory whose quarantine a host's end on evidence adds to.
    pub state_dir: PathBuf,
}

impl Settings {
    /// Hosts as `cfg` asks for them, running `program`; `None` without isolation.
    pub fn of(cfg: &crate::config::DaemonConfig, program: &Path) -> Option<Self> {
        use crate::config::{Isolation, LoopMode};
        use tribo_rt::realtime::Policy;
        let model = cfg.friction_model.as_ref()?;
        if model.isolation != Isolation::Process {
            return None;
        }
        let rt = &cfg.realtime;
        Some(Self {
            program: program.to_owned(),
            start_limit: cfg.swap.trial_step.max(Duration::from_secs(10)),
            budget: (cfg.loop_.mode != LoopMode::Lockstep)
                .then(|| Duration::from_nanos(model.host_budget_ns)),
            call_limit: Duration::from_secs(2),
            hang_limit: match cfg.faults.loop_stall {
                Duration::ZERO => Duration::from_secs(10),
                stall => stall / 2,
            },
            placement: Placement {
                cpu: rt.cpu,
                loop_fifo_priority: (rt.policy == Policy::Fifo).then_some(rt.priority),
            },
            lock_memory: rt.lock_memory,
            state_dir: cfg.faults.state_dir.clone(),
        })
    }
}

/// The host's CPU and scheduling once it is ready: the loop's CPU, one priority below the
/// loop under SCHED_FIFO (so that a spinning model never keeps the loop from waking), or
/// a lower priority than the loop's under SCHED_OTHER.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Placement {
    /// The loop's CPU.
    pub cpu: Option<usize>,
    /// The loop's SCHED_FIFO priority (`None`: the loop is not FIFO).
    pub loop_fifo_priority: Option<i32>,
}

/// What a host read of the library's descriptor (the pre-flight child says the same).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Described {
    /// The model's name.
    pub name: String,
    /// Its version.
    pub version: String,
    /// Its state format.
    pub state_format: String,
    /// Its flags, with `remote::RENDERS_STATE`.
    pub flags: u32,
}

impl Described {
    /// What `library`'s descriptor says.
    pub fn of(library: &Library) -> Self {
        let facts = library.facts();
        Self {
            name: facts.name,
            version: facts.version,
            state_format: facts.state_format,
            flags: facts.flags,
        }
    }
}

/// What the parent tells a host on its stdin, before the parameters.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Orders {
    /// Create an instance (`false`: only render states).
    pub create: bool,
    /// `mlockall` before mapping.
    pub lock_memory: bool,
    /// The model's own files it may read (a rulebase).
    pub reads: Vec<PathBuf>,
}

/// The library under isolation: starts hosts on its staged copy, which lives as long as
/// the library may still create instances.
#[derive(Debug)]
pub struct Spawner {
    settings: Settings,
    staged: Staged,
    name: String,
    path: PathBuf,
}

/// What the watcher of an instance's host quarantines when the host ends on evidence
/// against the model.
#[derive(Debug, Clone)]
struct Blame {
    state_dir: PathBuf,
    sha256: String,
    model: String,
    path: String,
}

impl Spawner {
    /// The library at `staged` (tried by the pre-flight, which described it), mapped only
    /// in hosts.
    pub fn library(
        settings: Settings,
        staged: Staged,
        path: &Path,
        described: Described,
    ) -> Library {
        let facts = Facts {
            path: path.to_owned(),
            loaded_from: staged.file().to_owned(),
            sha256: staged.sha256().to_owned(),
            name: described.name.clone(),
            version: described.version,
            state_format: described.state_format,
            flags: described.flags,
        };
        let spawner = Self {
            settings,
            staged,
            name: described.name,
            path: path.to_owned(),
        };
        Library::elsewhere(facts, Arc::new(spawner))
    }

    fn refused(&self, message: String) -> CreateError {
        CreateError::Refused {
            model: self.name.clone(),
            message,
        }
    }
}

impl remote::Spawner for Spawner {
    fn instantiate(
        &self,
        params_toml: &str,
        context: &ModelContext,
    ) -> Result<(Box<dyn Remote>, Vec<String>), CreateError> {
        let blame = Blame {
            state_dir: self.settings.state_dir.clone(),
            sha256: self.staged.sha256().to_owned(),
            model: self.name.clone(),
            path: self.path.display().to_string(),
        };
        let started = Host::start(
            &self.settings,
            self.staged.file(),
            true,
            params_toml,
            context,
            Some(blame),
        )
        .map_err(|e| self.refused(e))?;
        let warnings = started.warnings.clone();
        Ok((Box::new(started.into_model(&self.settings)), warnings))
    }

    fn render_state(&self, state: &[u8]) -> Result<String, String> {
        if state.len() > exchange::DATA_BYTES {
            return Err(format!(
                "the state is {} bytes, more than the {} a host exchange holds",
                state.len(),
                exchange::DATA_BYTES
            ));
        }
        let started = Host::start(
            &self.settings,
            self.staged.file(),
            false,
            "",
            &tribo_plugin_api::conformance::default_context(),
            None,
        )?;
        let host = started.into_model(&self.settings);
        let limit = Some(self.settings.call_limit);
        let answer = host.call(Op::Render, None, state.len() as u64, limit, |data| {
            data[..state.len()].copy_from_slice(state)
        });
        match answer {
            Ok(a) if a.status == status::OK => String::from_utf8(host.bytes(a.len).to_vec())
                .map_err(|_| "the document is not UTF-8".into()),
            Ok(a) => Err(String::from_utf8_lossy(host.bytes(a.len)).into_owned()),
            Err(missing) => Err(host.missing(missing)),
        }
    }
}

/// Missed answers in a row after which the loop ends a host (in realtime; each one a tick
/// of fallback): its fault then latches.
pub const LATE_ANSWERS_TO_END: u32 = 10;

/// Why `tribod` killed a host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kill {
    /// It did not exit when asked.
    WouldNotExit = 1,
    /// It missed [`LATE_ANSWERS_TO_END`] answers in a row.
    Late = 2,
    /// In lockstep, it did not answer within the hang limit.
    Hung = 3,
}

impl Kill {
    fn of(code: u8) -> Option<Self> {
        [Kill::WouldNotExit, Kill::Late, Kill::Hung]
            .into_iter()
            .find(|k| *k as u8 == code)
    }
}

/// How a host ended, as the kernel said through its pidfd.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct End {
    /// What `waitid` said.
    pub end: ChildEnd,
    /// `tribod` sent the SIGKILL itself, and why.
    pub killed_by_tribod: Option<Kill>,
}

impl std::fmt::Display for End {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let killed = !self.end.exited() && self.end.status == libc::SIGKILL;
        match (killed, self.killed_by_tribod) {
            (true, None) => write!(
                f,
                "was killed by SIGKILL from outside tribod (the model cannot signal other processes)"
            ),
            (true, Some(Kill::WouldNotExit)) => {
                write!(f, "was killed by tribod, since it would not exit")
            }
            (true, Some(Kill::Late)) => write!(
                f,
                "was killed by tribod after {LATE_ANSWERS_TO_END} late answers in a row"
            ),
            (true, Some(Kill::Hung)) => {
                write!(f, "was killed by tribod, since it did not answer (hung)")
            }
            _ => write!(f, "{}", self.end),
        }
    }
}

impl End {
    /// True when the end is evidence against the model (`docs/hot-swap.md`'s rules): a
    /// fault signal or an abort, an exit (nothing in a host exits but the model, or a
    /// host that cannot go on), or a kill by `tribod` for late or missing answers. Not a
    /// signal from outside (an operator's kill, the OOM killer).
    pub fn blames_the_model(&self) -> bool {
        // The signals of a fault in code, and those of the host's own filter and limit.
        let signal = self.end.status;
        self.end.exited()
            || tribo_rt::process::FATAL.contains(&signal)
            || [libc::SIGSYS, libc::SIGXCPU].contains(&signal)
            || matches!(self.killed_by_tribod, Some(Kill::Late | Kill::Hung))
    }
}

impl Blame {
    fn quarantine(&self, pid: u32, end: End) {
        let reason = format!("its model host (pid {pid}) {end} while it was live");
        match crate::guard::crash::Quarantine::in_dir(&self.state_dir).blame(
            &self.sha256,
            &self.model,
            &self.path,
            reason,
        ) {
            Ok(()) => tracing::error!(
                sha256 = %self.sha256,
                "{} is quarantined: its model host {end}",
                self.model
            ),
            Err(e) => tracing::error!("cannot quarantine {}: {e}", self.model),
        }
    }
}

/// A running host's handle, shared with its watcher thread.
#[derive(Debug)]
struct Watch {
    pidfd: Pidfd,
    end: Mutex<Option<End>>,
    /// The parent asked it to exit: its end is no fault.
    leaving: AtomicBool,
    /// Why `tribod` killed it ([`Kill`]), 0 if it did not.
    killed: AtomicU8,
}

impl Watch {
    fn end(&self) -> Option<End> {
        *self.end.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A host that has started and is ready.
struct Host {
    caller: Caller,
    watch: Arc<Watch>,
    warnings: Vec<String>,
}

impl std::fmt::Debug for Host {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Host")
            .field("pid", &self.watch.pidfd.pid())
            .finish()
    }
}

impl Host {
    /// Starts a host on `file`; ready, or why not (its words or its end).
    fn start(
        settings: &Settings,
        file: &Path,
        create: bool,
        params: &str,
        context: &ModelContext,
        blame: Option<Blame>,
    ) -> Result<Self, String> {
        let map =
            Mapping::create().map_err(|e| format!("cannot create the host's exchange: {e}"))?;
        let orders = Orders {
            create,
            lock_memory: settings.lock_memory,
            reads: crate::files::read_paths(params),
        };
        let mut command =
            super::preflight::child_command(&settings.program, "--model-host", file, context);
        let memfd = map.fd().expect("created here");
        tribo_rt::process::hand_over_fd(&mut command, memfd, child::EXCHANGE_FD);
        let mut child = command.spawn().map_err(|e| {
            format!(
                "cannot start the model host {}: {e}",
                settings.program.display()
            )
        })?;
        let pidfd = match Pidfd::open(child.id()) {
            Ok(pidfd) => pidfd,
            Err(e) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!("pidfd_open of the model host: {e}"));
            }
        };
        let stdin = child.stdin.take().expect("piped");
        let stdout = child.stdout.take().expect("piped");
        // The Child is never waited for: the watcher reaps the host through its pidfd.
        drop(child);
        let watch = Arc::new(Watch {
            pidfd,
            end: Mutex::new(None),
            leaving: AtomicBool::new(false),
            killed: AtomicU8::new(0),
        });
        let mut host = Self {
            caller: Caller::new(map),
            watch,
            warnings: Vec::new(),
        };
        host.watch_end(blame)?;
        host.handshake(settings, stdin, stdout, &orders, params)?;
        let placement = settings.placement;
        let priority = placement.loop_fifo_priority.map(|p| (p - 1).max(1));
        if let Err(e) = tribo_rt::process::place(host.pid(), placement.cpu, priority) {
            tracing::warn!(
                pid = host.pid(),
                "model host: not placed beside the loop, below its priority: {e}"
            );
        }
        Ok(host)
    }

    fn pid(&self) -> u32 {
        self.watch.pidfd.pid()
    }

    /// The watcher thread: reaps the host through its pidfd and flags its end.
    fn watch_end(&self, blame: Option<Blame>) -> Result<(), String> {
        let watch = Arc::clone(&self.watch);
        // The end flag is set through a mapping of its own: the watcher never touches the
        // caller's.
        let fd = self.caller.mapping().fd().expect("created here");
        let flag = Mapping::map(fd).map_err(|e| format!("cannot map the host's exchange: {e}"))?;
        std::thread::Builder::new()
            .name(format!("tribod-host-{}", watch.pidfd.pid()))
            .spawn(move || {
                let end = watch.pidfd.wait().unwrap_or(ChildEnd {
                    code: libc::CLD_KILLED,
                    status: libc::SIGKILL,
                });
                let end = End {
                    end,
                    killed_by_tribod: Kill::of(watch.killed.load(Ordering::Acquire)),
                };
                *watch.end.lock().unwrap_or_else(|p| p.into_inner()) = Some(end);
                flag.mark_ended();
                if !watch.leaving.load(Ordering::Acquire) {
                    let pid = watch.pidfd.pid();
                    tracing::error!(pid, "the model host {end}");
                    if let Some(blame) = blame.as_ref().filter(|_| end.blames_the_model()) {
                        blame.quarantine(pid, end);
                    }
                }
            })
            .map(|_| ())
            .map_err(|e| format!("cannot start the host's watcher thread: {e}"))
    }

    /// Sends the orders and the parameters, and reads the host's words until it is ready
    /// or refuses (or ends, or outlasts the start limit: then it is killed).
    fn handshake(
        &mut self,
        settings: &Settings,
        mut stdin: std::process::ChildStdin,
        stdout: std::process::ChildStdout,
        orders: &Orders,
        params: &str,
    ) -> Result<(), String> {
        let head = serde_json::to_string(orders).expect("plain data");
        let _ = writeln!(stdin, "{head}").and_then(|()| stdin.write_all(params.as_bytes()));
        drop(stdin);
        let from_host = super::preflight::read_lines(stdout, "tribod-host-words")
            .map_err(|e| format!("cannot start the host's reader thread: {e}"))?;
        let deadline = Instant::now() + settings.start_limit;
        let pid = self.pid();
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match from_host.recv_timeout(left) {
                Ok(line) => {
                    let (word, rest) = line.split_once(' ').unwrap_or((&line, ""));
                    match word {
                        "granted" => tracing::debug!(pid, "model host: {rest} granted"),
                        "not-granted" => tracing::warn!(pid, "model host: not granted: {rest}"),
                        "warning" => self.warnings.push(rest.to_owned()),
                        "refused" => {
                            self.leave();
                            return Err(rest.to_owned());
                        }
                        "ready" => return Ok(()),
                        _ => {}
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    self.leave();
                    return Err(format!(
                        "the model host was not ready within {} ms",
                        settings.start_limit.as_millis()
                    ));
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    self.watch.leaving.store(true, Ordering::Release);
                    return Err(match self.wait_end(Duration::from_secs(5)) {
                        Some(end) => format!("the model host {end} before it was ready"),
                        None => "the model host closed its stdout before it was ready".into(),
                    });
                }
            }
        }
    }

    fn wait_end(&self, limit: Duration) -> Option<End> {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(end) = self.watch.end() {
                return Some(end);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Ends the host: asks it to exit, and kills it if it has not within a second.
    fn leave(&mut self) {
        self.watch.leaving.store(true, Ordering::Release);
        if !self.caller.mapping().has_ended() {
            let n = self.caller.post(Op::Exit as u32, None, 0, |_| {});
            let _ = self.caller.wait(n, Some(Duration::from_millis(500)));
        }
        if self.wait_end(Duration::from_secs(1)).is_none() {
            self.kill(Kill::WouldNotExit);
            let _ = self.wait_end(Duration::from_secs(5));
        }
    }

    /// Kills the host for `why`: one syscall, no wait (the watcher sees the end).
    fn kill(&self, why: Kill) {
        let _ =
            self.watch
                .killed
                .compare_exchange(0, why as u8, Ordering::AcqRel, Ordering::Acquire);
        let _ = self.watch.pidfd.kill();
    }

    fn into_model(self, settings: &Settings) -> HostedModel {
        HostedModel {
            host: self,
            tick_limit: settings.budget.unwrap_or(settings.hang_limit),
            lockstep: settings.budget.is_none(),
            call_limit: settings.call_limit,
            late_in_row: 0,
            lost: core::cell::Cell::new(None),
        }
    }
}

/// The loop's side of an instance in a host.
#[derive(Debug)]
pub struct HostedModel {
    host: Host,
    /// The longest a call of the loop's tick waits: the budget (realtime) or the hang
    /// limit (lockstep).
    tick_limit: Duration,
    /// No budget: a call of the tick that outlasts the limit is a hung host.
    lockstep: bool,
    call_limit: Duration,
    /// Estimates missed in a row.
    late_in_row: u32,
    /// Set once a call other than an estimate went unanswered: the exchange may be out of
    /// step, so nothing more is asked.
    lost: core::cell::Cell<Option<&'static str>>,
}

impl HostedModel {
    /// One call and its answer.
    fn call(
        &self,
        op: Op,
        input: Option<&[u64; INPUT_WORDS]>,
        len: u64,
        limit: Option<Duration>,
        write: impl FnOnce(&mut [u8]),
    ) -> Result<Answer, Missing> {
        if self.lost.get().is_some() {
            return Err(Missing::Ended);
        }
        let n = self.host.caller.post(op as u32, input, len, write);
        let answer = self.host.caller.wait(n, limit);
        // A late estimate in realtime is the caller's to count, and late weights are
        // only missing (they go to the data area's second half, which no state transfer
        // uses); anything else late leaves a host that is hung or out of step with its
        // exchange: it is ended.
        let tolerated = matches!(op, Op::Estimate | Op::Diagnostics) && !self.lockstep;
        if answer == Err(Missing::Late) && !tolerated {
            self.host.kill(Kill::Hung);
            self.lost
                .set(Some("the model host did not answer and was ended"));
            return Err(Missing::Ended);
        }
        answer
    }

    fn bytes(&self, len: u64) -> &[u8] {
        let data = self.host.caller.data();
        &data[..(len as usize).min(data.len())]
    }

    /// Why a call has no answer, as text.
    fn missing(&self, missing: Missing) -> String {
        match (missing, self.host.watch.end()) {
            (Missing::Late, _) => "the model host did not answer in time".into(),
            (Missing::Ended, Some(end)) => format!("the model host {end}"),
            (Missing::Ended, None) => self.lost.get().unwrap_or("the model host has ended").into(),
        }
    }

    /// The limit of a call on the loop's tick (an estimate, a hand-over's export or
    /// import, the weights).
    fn tick_limit(&self) -> Option<Duration> {
        Some(self.tick_limit)
    }
}

fn estimate_status(answer: Result<Answer, Missing>) -> Result<Answer, EstimateError> {
    match answer {
        Ok(a) => match a.status {
            status::OK => Ok(a),
            status::PANICKED => Err(EstimateError::Panicked),
            status::NON_FINITE => Err(EstimateError::NonFinite),
            _ => Err(EstimateError::Failed),
        },
        Err(Missing::Late) => Err(EstimateError::Late),
        Err(Missing::Ended) => Err(EstimateError::HostEnded),
    }
}

fn transfer_status(
    answer: Result<Answer, Missing>,
    capacity: usize,
) -> Result<usize, StateTransferError> {
    match answer {
        Ok(a) => match a.status {
            status::OK => Ok(a.len as usize),
            status::TOO_SMALL => Err(StateTransferError::TooSmall {
                needed: a.len as usize,
                capacity,
            }),
            status::PANICKED => Err(StateTransferError::Panicked),
            _ => Err(StateTransferError::Refused),
        },
        Err(_) => Err(StateTransferError::Refused),
    }
}

impl Remote for HostedModel {
    fn estimate(&mut self, input: &TickInput) -> Result<f64, EstimateError> {
        let limit = self.tick_limit();
        let answer = self.call(Op::Estimate, Some(&input_words(input)), 0, limit, |_| {});
        if answer == Err(Missing::Late) {
            self.late_in_row += 1;
            if self.late_in_row >= LATE_ANSWERS_TO_END {
                self.host.kill(Kill::Late);
                self.lost
                    .set(Some("the model host was ended for late answers"));
                return Err(EstimateError::HostEnded);
            }
        } else {
            self.late_in_row = 0;
        }
        let answer = estimate_status(answer)?;
        let value = f64::from_bits(answer.value);
        if value.is_finite() {
            Ok(value)
        } else {
            Err(EstimateError::NonFinite)
        }
    }

    fn reset(&mut self) -> Result<(), EstimateError> {
        let limit = Some(self.call_limit);
        estimate_status(self.call(Op::Reset, None, 0, limit, |_| {})).map(|_| ())
    }

    fn diagnostics(&self, out: &mut [f64]) -> usize {
        let wanted = out.len().min((exchange::DATA_BYTES - DIAGNOSTICS_AT) / 8);
        let limit = self.tick_limit();
        let Ok(answer) =
            estimate_status(self.call(Op::Diagnostics, None, wanted as u64, limit, |_| {}))
        else {
            return 0;
        };
        let data = &self.host.caller.data()[DIAGNOSTICS_AT..];
        let given = (answer.value as usize).min(wanted);
        for (x, bytes) in out[..given].iter_mut().zip(data.chunks_exact(8)) {
            *x = f64::from_le_bytes(bytes.try_into().expect("chunks of 8"));
        }
        answer.value as usize
    }

    fn export_state_into(&mut self, buf: &mut [u8]) -> Result<usize, StateTransferError> {
        let capacity = buf.len().min(MAX_STATE_BYTES);
        let limit = self.tick_limit();
        let len = transfer_status(
            self.call(Op::Export, None, capacity as u64, limit, |_| {}),
            buf.len(),
        )?;
        let len = len.min(capacity);
        buf[..len].copy_from_slice(self.bytes(len as u64));
        Ok(len)
    }

    fn import_state_from(&mut self, state: &[u8]) -> Result<(), StateTransferError> {
        if state.len() > MAX_STATE_BYTES {
            return Err(StateTransferError::Refused);
        }
        let limit = self.tick_limit();
        transfer_status(
            self.call(Op::Import, None, state.len() as u64, limit, |data| {
                data[..state.len()].copy_from_slice(state)
            }),
            0,
        )
        .map(|_| ())
    }

    fn last_error(&self) -> String {
        match self.call(Op::LastError, None, 0, Some(self.call_limit), |_| {}) {
            Ok(a) => String::from_utf8_lossy(self.bytes(a.len)).into_owned(),
            Err(missing) => self.missing(missing),
        }
    }
}

impl Drop for HostedModel {
    fn drop(&mut self) {
        self.host.leave();
    }
}
