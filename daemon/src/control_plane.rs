//! The control thread: answers `triboctl` on the instance's control service and does all
//! the slow work of changing models and live values, off the real-time thread.
//!
//! It answers the request-response server between requests and never waits on a client,
//! so a slow or dead `triboctl` cannot stall anything. A swap is a job: while it waits for
//! the loop (its shadow trial), the reading requests are answered from within that wait
//! and the changing ones refused as busy; a stop ends the wait. A swap is prepared here entirely
//! (private copy of the library, load, ABI check, instance created with its parameters),
//! then handed to the loop as a [`Command`] on a lock-free queue; the loop's [`Report`]s
//! come back on another, and every instance the loop retires is destroyed here. The
//! bookkeeping `status` shows is this thread's: what it sent and what the loop reported.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tribo_plugin_api::host::{self, Library};
use tribo_protocol::control::{
    AdaptAnswer, CancelAnswer, FaultResetAnswer, FaultSince, JobStatus, LiveKey, ModelInfo,
    QuarantineAnswer, RecordAnswer, Request, Response, RollbackAnswer, RollbackRecord, SaveAnswer,
    SetAnswer, ShadowSummary, StageCosts, StatusAnswer, SwapAnswer, SwapCounts,
};
use tribo_protocol::{EventSample, event_kind};
use tribo_rt::clock::now_ns;
use tribo_rt::control::{ControlError, ControlServer};

use crate::config::{ControlParams, DaemonConfig, ModelConfig, Overrides};
use crate::crash::{ActiveModel, CrashMemory};
use crate::files::{Dirs, ModelFiles, Place};
use crate::metrics::Live;
use crate::models::{Command, Report, ShadowReport, Slot};
use crate::preflight;
use crate::recorder::Recording;
use crate::tick::LoopCommand;

/// Capacity of the command queue to the loop.
pub const COMMAND_QUEUE: usize = 16;
/// Capacity of the report queue from the loop.
pub const REPORT_QUEUE: usize = 256;
/// Rollbacks kept for `status`.
const ROLLBACKS_KEPT: usize = 16;

/// A model instance the daemon created, as `status` describes it.
#[derive(Debug, Clone)]
struct ModelRecord {
    library: Library,
    /// The parameters as given (its files named, not resolved).
    params_toml: String,
    /// How it came: `config`, `swap`, `set`, `reload`.
    origin: &'static str,
}

impl ModelRecord {
    fn info(&self, generation: u64) -> ModelInfo {
        let lib = &self.library;
        ModelInfo {
            generation,
            name: lib.name().to_owned(),
            version: lib.version().to_owned(),
            path: lib.path().display().to_string(),
            loaded_from: lib.loaded_from().display().to_string(),
            sha256: lib.sha256().to_owned(),
            state_format: lib.state_format().to_owned(),
            params: self.params_toml.clone(),
            origin: self.origin.to_owned(),
        }
    }
}

/// What the loop started with, from [`crate::run`].
pub struct Start {
    /// The config in force.
    pub cfg: DaemonConfig,
    /// How the command line overrode it (re-applied on reload).
    pub overrides: Overrides,
    /// The start-up model's library, if any (generation 1).
    pub library: Option<Library>,
    /// Why the configured model was not loaded: it is quarantined (a latched fault).
    pub quarantined: Option<String>,
    /// The crash memory: written before each switch, read by `quarantine`.
    pub crash: Arc<CrashMemory>,
    /// The loop's figures.
    pub live: Arc<Live>,
    /// Commands to the loop.
    pub commands: rtrb::Producer<LoopCommand>,
    /// Reports from the loop.
    pub reports: rtrb::Consumer<Report>,
    /// `record start|stop` to the writer thread.
    pub recording: mpsc::Sender<Recording>,
    /// Events for the observers' feed, to the writer thread.
    pub announce: mpsc::Sender<EventSample>,
    /// Set by SIGHUP: reload the config file.
    pub reload: Arc<AtomicBool>,
    /// The directories commands' files live in.
    pub dirs: Dirs,
}

/// A library that passed its pre-flight, and its instance.
struct Prepared {
    library: Library,
    /// The parameters as given.
    params_toml: String,
    save_to: Option<PathBuf>,
    instance: tribo_plugin_api::host::Instance,
    /// How long `create` took here.
    create: Duration,
    /// How long the trial took.
    trial: Duration,
}

/// The control thread's state.
struct Manager {
    cfg: DaemonConfig,
    overrides: Overrides,
    live: Arc<Live>,
    commands: rtrb::Producer<LoopCommand>,
    reports: rtrb::Consumer<Report>,
    recording: mpsc::Sender<Recording>,
    announce: mpsc::Sender<EventSample>,
    started: Instant,
    models: BTreeMap<u64, ModelRecord>,
    active: Option<u64>,
    previous: Option<u64>,
    next_generation: u64,
    params: ControlParams,
    /// The active model's latched fault: cause, generation, tick.
    fault: Option<(String, u64, u64)>,
    rollbacks: Vec<RollbackRecord>,
    swaps_done: u64,
    swaps_refused: u64,
    recording_path: Option<PathBuf>,
    crash: Arc<CrashMemory>,
    /// Why the configured model did not start (quarantined): a fault shown in `status`
    /// until a model is swapped in.
    quarantined: Option<String>,
    /// How libraries are tried before they are mapped (found once, at start).
    preflight: Result<preflight::Settings, preflight::TrialError>,
    /// Adaptation is held (`model adapt off`), as the loop last reported.
    adaptation_held: bool,
    /// Where commands' files live.
    dirs: Dirs,
    /// Set once the loop has ended and the thread is asked to stop: a wait ends at once.
    stopping: Arc<AtomicBool>,
    /// The control service: polled between requests, and again during a job's waits (so
    /// from within the handling of the job's own request: shared, not owned).
    server: std::rc::Rc<ControlServer>,
    /// The changing request in progress.
    job: Option<Job>,
}

/// A changing request in progress: while it waits for the loop, reading requests are
/// answered and changing ones refused as busy.
#[derive(Debug, Clone)]
struct Job {
    command: &'static str,
    subject: String,
    started: Instant,
    shadow_ticks: u64,
    /// The loop's tick count when the trial began (the swap sent).
    ticks_at_send: Option<u64>,
    /// The generation on trial, once sent.
    generation: Option<u64>,
    /// `swap-cancel` asked for it.
    cancel: bool,
    /// The loop was told.
    cancel_sent: bool,
}

fn ms(ns: u64) -> f64 {
    ns as f64 * 1e-6
}

impl Manager {
    fn new(start: Start, stopping: Arc<AtomicBool>, server: ControlServer) -> Self {
        let mut models = BTreeMap::new();
        let mut active = None;
        if let (Some(library), Some(model)) = (start.library, &start.cfg.model) {
            models.insert(
                1,
                ModelRecord {
                    library,
                    params_toml: model.params_toml.clone(),
                    origin: "config",
                },
            );
            active = Some(1);
        }
        Self {
            fault: None,
            quarantined: start.quarantined,
            adaptation_held: false,
            dirs: start.dirs,
            stopping,
            server: std::rc::Rc::new(server),
            job: None,
            crash: start.crash,
            preflight: preflight::Settings::locate(start.cfg.swap.trial_step),
            params: start.cfg.control,
            cfg: start.cfg,
            overrides: start.overrides,
            live: start.live,
            commands: start.commands,
            reports: start.reports,
            recording: start.recording,
            announce: start.announce,
            started: Instant::now(),
            models,
            active,
            previous: None,
            next_generation: 2,
            rollbacks: Vec::new(),
            swaps_done: 0,
            swaps_refused: 0,
            recording_path: None,
        }
    }

    /// Tells the observers (through the writer thread's events feed). A writer that has
    /// gone is no error of the control thread's.
    fn announce(&self, kind: u32, tick: u64, generation: u64, text: &str) {
        let _ = self
            .announce
            .send(EventSample::new(kind, tick, generation, text));
    }

    /// Counts a refused swap and tells the observers why.
    fn swap_refused(&mut self, generation: u64, why: &str) {
        self.swaps_refused += 1;
        self.announce(event_kind::SWAP_REFUSED, 0, generation, why);
    }

    /// Tells the crash memory which model is active now.
    fn record_active(&self) {
        let active = self.active.and_then(|g| {
            self.models
                .get(&g)
                .map(|m| ActiveModel::of(&m.library, g, m.origin))
        });
        self.crash.activate(active);
    }

    /// Takes in one report from the loop: bookkeeping, logging, and destroying what the
    /// loop let go of.
    fn absorb(&mut self, report: Report) {
        // What changes (or confirms) the active model: the crash memory follows.
        let switches = matches!(
            report,
            Report::Activated { .. }
                | Report::ShadowRefused { .. }
                | Report::RolledBack { .. }
                | Report::SetApplied {
                    replaced_by: Some(_),
                    ..
                }
        ) || matches!(report, Report::Refused { generation, .. } if generation != 0);
        self.absorb_report(report);
        if switches {
            self.record_active();
        }
    }

    fn absorb_report(&mut self, report: Report) {
        match report {
            Report::Activated {
                generation,
                tick,
                handover,
                ..
            } => {
                if self.active != Some(generation) {
                    self.previous = self.active;
                }
                self.active = Some(generation);
                self.fault = None;
                self.quarantined = None;
                self.swaps_done += 1;
                tracing::info!(generation, tick, handover, "model swapped in");
                self.announce(
                    event_kind::SWAP,
                    tick,
                    generation,
                    &format!("model generation {generation} swapped in (handover: {handover})"),
                );
            }
            Report::ShadowRefused { generation, report } => {
                let why = format!(
                    "swap refused after its shadow trial: {}",
                    shadow_text(&report)
                );
                tracing::warn!(generation, "{why}");
                self.swap_refused(generation, &why);
            }
            Report::Refused { generation, why } => {
                tracing::warn!(generation, "the loop refused a command: {why}");
                if generation != 0 {
                    self.swap_refused(generation, &format!("the loop refused the swap: {why}"));
                }
            }
            Report::RolledBack {
                from,
                to,
                tick,
                cause,
                ..
            } => {
                self.active = Some(to);
                self.previous = if cause.is_some() { None } else { Some(from) };
                self.fault = None;
                let cause_text = cause.map(|c| c.to_string());
                match &cause_text {
                    Some(why) => tracing::error!(
                        from,
                        to,
                        tick,
                        "model generation {from} rolled back on probation: {why}"
                    ),
                    None => tracing::info!(from, to, tick, "rolled back on request"),
                }
                self.announce(
                    event_kind::ROLLBACK,
                    tick,
                    to,
                    &match &cause_text {
                        Some(why) => {
                            format!("generation {from} rolled back to {to} on probation: {why}")
                        }
                        None => format!("generation {from} rolled back to {to} on request"),
                    },
                );
                if self.rollbacks.len() == ROLLBACKS_KEPT {
                    self.rollbacks.remove(0);
                }
                self.rollbacks.push(RollbackRecord {
                    from_generation: from,
                    to_generation: to,
                    tick,
                    automatic: cause.is_some(),
                    cause: cause_text,
                    uptime_s: self.started.elapsed().as_secs_f64(),
                });
            }
            Report::Faulted {
                generation,
                tick,
                cause,
            } => {
                // The loop's event log (the writer thread) says it once, as it happens.
                tracing::debug!(generation, tick, "fault latched: {cause}");
                self.fault = Some((cause.to_string(), generation, tick));
            }
            Report::SetApplied {
                tick,
                params,
                replaced_by,
                ..
            } => {
                self.params = params;
                if let Some(generation) = replaced_by {
                    self.active = Some(generation);
                }
                tracing::info!(
                    tick,
                    x_ref_m = params.x_ref_m,
                    kp_n_per_m = params.kp_n_per_m,
                    kd_n_s_per_m = params.kd_n_s_per_m,
                    u_max_n = params.u_max_n,
                    "live values set"
                );
            }
            Report::FaultCleared { generation, tick } => {
                self.fault = None;
                tracing::info!(
                    generation,
                    tick,
                    "model fault cleared; compensation resumes"
                );
                self.announce(
                    event_kind::FAULT_RESET,
                    tick,
                    generation,
                    "model fault cleared; compensation resumes",
                );
            }
            Report::AdaptationSet { tick, hold } => {
                self.adaptation_held = hold;
                if hold {
                    tracing::info!(tick, "adaptation held");
                } else {
                    tracing::info!(tick, "adaptation resumed");
                }
            }
            // Answered where the reset waits for them; the buffer is freed here.
            Report::SensorCleared { .. } | Report::SensorStillStale { .. } => {}
            Report::Exported { .. } => {}
            // Destroyed here, off the real-time thread.
            Report::Retired(slot) => slot.retire(),
            Report::Buffer(buffer) => drop(buffer),
        }
    }

    /// Absorbs every pending report.
    fn drain(&mut self) {
        while let Ok(report) = self.reports.pop() {
            self.absorb(report);
        }
    }

    /// Absorbs reports until `pick` recognises one (returning what it made of it) or the
    /// timeout passes.
    fn wait_for<T>(
        &mut self,
        timeout: Duration,
        mut pick: impl FnMut(&Report) -> Option<T>,
    ) -> Option<T> {
        let deadline = Instant::now() + timeout;
        loop {
            while let Ok(report) = self.reports.pop() {
                let picked = pick(&report);
                self.absorb(report);
                if picked.is_some() {
                    return picked;
                }
            }
            // The loop has ended (a stop): nothing more will come.
            if Instant::now() > deadline || self.stopping.load(Ordering::Relaxed) {
                return None;
            }
            if self.job.is_some() {
                self.serve(Manager::answer_during_job);
                self.pass_on_cancel();
            }
            std::thread::sleep(Duration::from_micros(100));
        }
    }

    /// Answers every waiting request with `handle`.
    fn serve(&mut self, handle: fn(&mut Self, &str) -> Result<String, String>) {
        let server = std::rc::Rc::clone(&self.server);
        if let Err(e) = server.poll(|text| handle(self, text)) {
            tracing::warn!("control service: {e}");
        }
    }

    /// A request that came while a job waits: reading ones are answered, changing ones
    /// refused as busy.
    fn answer_during_job(&mut self, text: &str) -> Result<String, String> {
        match serde_json::from_str::<Request>(text) {
            Ok(Request::SwapCancel) => {
                let job = self.job.as_mut().ok_or("no job")?;
                job.cancel = true;
                tracing::info!(subject = %job.subject, "swap cancel requested");
                Ok(Response::Cancel(CancelAnswer {
                    cancelled: job.command.to_owned(),
                    subject: job.subject.clone(),
                })
                .to_json())
            }
            Ok(request) if request.changes_rig() => {
                let job = self
                    .job
                    .as_ref()
                    .map_or_else(String::new, |j| format!("{} of {}", j.command, j.subject));
                Err(format!(
                    "busy: {job} in progress; nothing changed ({} is refused until it ends; `status` shows its progress)",
                    request.name()
                ))
            }
            _ => self.answer(text),
        }
    }

    /// Sends a cancel the job was asked for to the loop, once, when its trial runs.
    fn pass_on_cancel(&mut self) {
        let Some(job) = &self.job else { return };
        let (true, false, Some(generation)) = (job.cancel, job.cancel_sent, job.generation) else {
            return;
        };
        if self.send(Command::CancelShadow { generation }).is_ok()
            && let Some(job) = &mut self.job
        {
            job.cancel_sent = true;
        }
    }

    fn job_status(&self) -> Option<JobStatus> {
        self.job.as_ref().map(|j| {
            let done = j.ticks_at_send.map_or(0, |at| {
                self.live
                    .ticks
                    .load(Ordering::Relaxed)
                    .saturating_sub(at)
                    .min(j.shadow_ticks)
            });
            JobStatus {
                command: j.command.to_owned(),
                subject: j.subject.clone(),
                running_s: j.started.elapsed().as_secs_f64(),
                shadow_ticks: j.shadow_ticks,
                shadow_ticks_done: done,
            }
        })
    }

    fn send(&mut self, command: Command) -> Result<(), String> {
        self.send_loop(LoopCommand::Model(command))
    }

    fn send_loop(&mut self, command: LoopCommand) -> Result<(), String> {
        self.commands.push(command).map_err(|_| {
            "the loop's command queue is full (is the loop running?); nothing was changed"
                .to_owned()
        })
    }

    fn timeout(&self, extra_ticks: u64) -> Duration {
        Duration::from_millis(self.cfg.swap.activation_timeout_ms)
            + Duration::from_secs_f64(extra_ticks as f64 * 2.0 / self.cfg.loop_.rate_hz)
    }

    fn not_taken(&self) -> String {
        if self.stopping.load(Ordering::Relaxed) {
            return "the daemon is stopping: the loop has ended and took nothing more".into();
        }
        format!(
            "the loop did not take the command within {} ms (it takes commands on controlled ticks only: is the plant running?); it stays queued and takes effect at the loop's next controlled tick",
            self.cfg.swap.activation_timeout_ms
        )
    }

    fn status(&self) -> StatusAnswer {
        let model = |g: Option<u64>| g.and_then(|g| self.models.get(&g).map(|m| m.info(g)));
        // Whether a fault is latched is the loop's word, read once; the report gives its
        // cause and since when.
        let latched = self.live.model_fault();
        let name = |v: serde_json::Value| v.as_str().unwrap_or_default().to_owned();
        StatusAnswer {
            instance: self.cfg.instance.clone(),
            mode: name(serde_json::json!(self.cfg.loop_.mode)),
            rate_hz: self.cfg.loop_.rate_hz,
            law: name(serde_json::json!(self.cfg.control.law)),
            uptime_s: self.started.elapsed().as_secs_f64(),
            generation: self.active.unwrap_or(0),
            model: model(self.active),
            previous_model: model(self.previous),
            libraries_mapped: host::mapped_libraries(),
            fault: latched
                .map(|kind| {
                    self.fault
                        .as_ref()
                        .map_or_else(|| kind.to_string(), |f| f.0.clone())
                })
                .or_else(|| self.quarantined.clone()),
            sensor_fault: self.live.sensor_fault.load(Ordering::Relaxed),
            fault_since: latched
                .and(self.fault.as_ref())
                .map(|&(_, generation, tick)| FaultSince { generation, tick }),
            live: self.params.live(),
            limits: self.cfg.limits.by_key(),
            swaps: SwapCounts {
                done: self.swaps_done,
                refused: self.swaps_refused,
            },
            last_rollback: self.rollbacks.last().cloned(),
            rollbacks: self.rollbacks.clone(),
            recording: self
                .recording_path
                .as_ref()
                .map(|p| p.display().to_string()),
            heartbeat_age_ms: self.live.heartbeat_age_ms(),
            previous_crash: self.crash.previous_crash().cloned(),
            quarantined: self.crash.quarantine().list().map_or(0, |q| q.len()),
            adaptation_held: self.adaptation_held,
            job: self.job_status(),
        }
    }

    /// Loads `plugin` from a private copy and creates an instance for the live values.
    fn prepare(
        &self,
        plugin: &Path,
        params: Option<String>,
        pin: Option<&str>,
    ) -> Result<Prepared, String> {
        if !plugin.is_absolute() {
            return Err(format!(
                "the plugin path {} is not absolute (triboctl makes it so)",
                plugin.display()
            ));
        }
        let file = self.cfg.plugin_policy.check(plugin).map_err(|reason| {
            format!(
                "refused before anything changed: plugin {}: {reason}",
                plugin.display()
            )
        })?;
        // Without --params a new build of the active model keeps the active parameters.
        let active_params = self
            .active
            .and_then(|g| self.models.get(&g))
            .map(|m| (m.library.name().to_owned(), m.params_toml.clone()));
        let params_for = |name: &str| {
            params.unwrap_or_else(|| {
                active_params
                    .filter(|(active, _)| active == name)
                    .map(|(_, p)| p)
                    .unwrap_or_default()
            })
        };
        let context = self.params.context(&self.cfg.context);
        let settings = self
            .preflight
            .as_ref()
            .map_err(|e| format!("refused before anything changed: {e}"))?;
        let mut given = String::new();
        let dirs = &self.dirs;
        let (library, trial) = preflight::load(
            settings,
            &file,
            &self.cfg.swap.stage_dir,
            pin,
            |name| {
                given = params_for(name);
                ModelFiles::resolve(&given, dirs)
            },
            &context,
            |staged| self.crash.quarantine().gate(staged.sha256()),
        )
        .map_err(|e| format!("refused before anything changed: {e}"))?;
        // Its code is mapped: a fault in it from now on (in create, a shadow trial, a live
        // tick) is evidence the next start can read.
        self.crash.note_mapped();
        let created = Instant::now();
        let instance = library
            .instantiate(&trial.files.params, &context)
            .map_err(|e| format!("refused before anything changed: {e}"))?;
        let create = created.elapsed();
        for warning in instance.warnings() {
            tracing::warn!(model = library.name(), "{warning}");
        }
        Ok(Prepared {
            library,
            params_toml: given,
            save_to: trial.files.save_to,
            instance,
            create,
            trial: trial.cost,
        })
    }

    /// A swap, as a job: while it waits for the loop (its shadow trial), `status` and the
    /// other reading requests are answered.
    fn swap(
        &mut self,
        plugin: &Path,
        params: Option<String>,
        pin: Option<&str>,
        handover: bool,
        shadow_ticks: u64,
        origin: &'static str,
    ) -> Result<SwapAnswer, String> {
        self.job = Some(Job {
            command: if origin == "reload" { "reload" } else { "swap" },
            subject: plugin.display().to_string(),
            started: Instant::now(),
            shadow_ticks,
            ticks_at_send: None,
            generation: None,
            cancel: false,
            cancel_sent: false,
        });
        let answer = self.swap_job(plugin, params, pin, handover, shadow_ticks, origin);
        self.job = None;
        answer
    }

    fn swap_job(
        &mut self,
        plugin: &Path,
        params: Option<String>,
        pin: Option<&str>,
        handover: bool,
        shadow_ticks: u64,
        origin: &'static str,
    ) -> Result<SwapAnswer, String> {
        let received = now_ns();
        tracing::info!(
            plugin = %plugin.display(),
            handover,
            shadow_ticks,
            origin,
            "swap requested"
        );
        self.drain();
        let refuse = |this: &mut Self, why: String| {
            this.swap_refused(0, &why);
            Err(why)
        };
        let Prepared {
            library,
            params_toml,
            save_to,
            instance,
            create,
            trial,
        } = match self.prepare(plugin, params, pin) {
            Ok(prepared) => prepared,
            Err(why) => return refuse(self, why),
        };
        let expect_active = self.active.unwrap_or(0);
        if handover {
            let Some(active) = self.active.and_then(|g| self.models.get(&g)) else {
                return refuse(
                    self,
                    "--handover: there is no active model to take state from".into(),
                );
            };
            let (from, to) = (active.library.state_format(), library.state_format());
            if from != to {
                return refuse(
                    self,
                    format!(
                        "--handover: the active {} exports state format {from:?}, the new {} reads {to:?}; they differ, so the state cannot be handed over (swap without --handover)",
                        active.library.name(),
                        library.name()
                    ),
                );
            }
        }
        let generation = self.next_generation;
        self.next_generation += 1;
        let warnings = instance.warnings().to_vec();
        let cost = library.load_cost();
        self.models.insert(
            generation,
            ModelRecord {
                library,
                params_toml,
                origin,
            },
        );
        // Before the switching tick: a death from here on is blamed on the new model.
        self.crash.activate(Some(ActiveModel::of(
            &self.models[&generation].library,
            generation,
            origin,
        )));
        let prepared = now_ns();
        let sent = self.send(Command::Swap {
            model: Slot::new(instance, generation).saving_to(save_to),
            handover,
            shadow_ticks,
            expect_active,
            state_buffer: if handover {
                vec![0; self.cfg.swap.state_buffer_bytes]
            } else {
                Vec::new()
            },
        });
        if let Err(why) = sent {
            self.record_active();
            return Err(why);
        }
        let sent = now_ns();
        if let Some(job) = &mut self.job {
            job.ticks_at_send = Some(self.live.ticks.load(Ordering::Relaxed));
            job.generation = Some(generation);
        }
        enum Outcome {
            Active(u64, Option<ShadowReport>),
            Shadow(ShadowReport),
            Refused(String),
        }
        let outcome = self.wait_for(self.timeout(shadow_ticks), |r| match r {
            Report::Activated {
                generation: g,
                at_ns,
                shadow,
                ..
            } if *g == generation => Some(Outcome::Active(*at_ns, *shadow)),
            Report::ShadowRefused {
                generation: g,
                report,
            } if *g == generation => Some(Outcome::Shadow(*report)),
            Report::Refused { generation: g, why } if *g == generation => {
                Some(Outcome::Refused(why.to_string()))
            }
            _ => None,
        });
        let shadow_summary = |s: ShadowReport| ShadowSummary {
            ticks: s.ticks,
            max_difference_n: s.max_difference_n,
            mean_difference_n: s.mean_difference_n,
            max_estimate_us: s.max_estimate_ns as f64 * 1e-3,
        };
        match outcome {
            None => Err(self.not_taken()),
            Some(Outcome::Refused(why)) => Err(format!("the loop refused the swap: {why}")),
            Some(Outcome::Shadow(report)) => Err(format!(
                "refused after its shadow trial; the active model is unchanged: {}",
                shadow_text(&report)
            )),
            Some(Outcome::Active(at_ns, shadow)) => Ok(SwapAnswer {
                generation,
                model: self.models[&generation].info(generation),
                handover,
                shadow: shadow.map(shadow_summary),
                prepare_ms: ms(prepared - received),
                stages_ms: StageCosts {
                    copy_and_hash: cost.copy_and_hash.as_secs_f64() * 1e3,
                    preflight: trial.as_secs_f64() * 1e3,
                    map_and_check: cost.map_and_check.as_secs_f64() * 1e3,
                    create: create.as_secs_f64() * 1e3,
                },
                switch_ms: ms(at_ns.saturating_sub(sent)),
                total_ms: ms(at_ns.saturating_sub(received)),
                warnings,
            }),
        }
    }

    fn rollback(&mut self) -> Result<RollbackAnswer, String> {
        let received = now_ns();
        self.drain();
        self.send(Command::Rollback)?;
        let outcome = self.wait_for(self.timeout(0), |r| match r {
            Report::RolledBack {
                from,
                to,
                at_ns,
                cause: None,
                ..
            } => Some(Ok((*from, *to, *at_ns))),
            Report::Refused { generation: 0, why } => Some(Err(why.to_string())),
            _ => None,
        });
        match outcome {
            None => Err(self.not_taken()),
            Some(Err(why)) => Err(why),
            Some(Ok((from, to, at_ns))) => Ok(RollbackAnswer {
                from_generation: from,
                generation: to,
                model: self.models.get(&to).map(|m| m.info(to)),
                total_ms: ms(at_ns.saturating_sub(received)),
            }),
        }
    }

    /// Validates new live values against `[limits]`: every problem is named.
    fn merge(&self, values: &BTreeMap<LiveKey, f64>) -> Result<ControlParams, String> {
        if values.is_empty() {
            return Err(format!(
                "refused, nothing changed: nothing to set; the live values are {}",
                LiveKey::list()
            ));
        }
        let mut live = self.params.live();
        for (&key, &value) in values {
            live.set(key, value);
        }
        let params = self.params.with_live(live);
        let problems = self.cfg.limits.violations(&params);
        if problems.is_empty() {
            Ok(params)
        } else {
            Err(format!("refused, nothing changed: {}", problems.join("; ")))
        }
    }

    fn set(&mut self, values: &BTreeMap<LiveKey, f64>) -> Result<SetAnswer, String> {
        let received = now_ns();
        self.drain();
        let params = self.merge(values)?;
        // A model whose law depends on the values is re-created for them here, and takes
        // over the active instance's state at the same tick.
        let mut replacement = None;
        let expect_active = self.active.unwrap_or(0);
        if let Some(record) = self
            .active
            .and_then(|g| self.models.get(&g))
            .filter(|m| m.library.uses_gains())
            .cloned()
        {
            let context = params.context(&self.cfg.context);
            let files = ModelFiles::resolve(&record.params_toml, &self.dirs).map_err(|e| {
                format!("refused, nothing changed: re-creating the model for the new values: {e}")
            })?;
            let instance = record
                .library
                .instantiate(&files.params, &context)
                .map_err(|e| format!("refused, nothing changed: re-creating the model for the new values failed: {e}"))?;
            let generation = self.next_generation;
            self.next_generation += 1;
            self.models.insert(
                generation,
                ModelRecord {
                    origin: "set",
                    ..record
                },
            );
            replacement = Some(Slot::new(instance, generation).saving_to(files.save_to));
        }
        let replaced = replacement.as_ref().map(|s| s.generation);
        self.send(Command::Set {
            params,
            state_buffer: if replacement.is_some() {
                vec![0; self.cfg.swap.state_buffer_bytes]
            } else {
                Vec::new()
            },
            replacement,
            expect_active,
        })?;
        let outcome = self.wait_for(self.timeout(0), |r| match r {
            Report::SetApplied { tick, at_ns, .. } => Some(Ok((*tick, *at_ns))),
            Report::Refused { generation, why } if *generation == replaced.unwrap_or(0) => {
                Some(Err(why.to_string()))
            }
            _ => None,
        });
        match outcome {
            None => Err(self.not_taken()),
            Some(Err(why)) => Err(format!("the loop refused the set: {why}")),
            Some(Ok((tick, at_ns))) => Ok(SetAnswer {
                tick,
                live: params.live(),
                model_recreated_as_generation: replaced,
                total_ms: ms(at_ns.saturating_sub(received)),
            }),
        }
    }

    fn fault_reset(&mut self) -> Result<FaultResetAnswer, String> {
        self.drain();
        let sensor = self.live.sensor_fault.load(Ordering::Relaxed);
        if !sensor && self.fault.is_none() {
            return Err("fault reset refused: no fault is latched".into());
        }
        let mut answer = FaultResetAnswer::default();
        if sensor {
            self.send_loop(LoopCommand::SensorReset)?;
            let outcome = self.wait_for(self.timeout(0), |r| match r {
                Report::SensorCleared { .. } => Some(true),
                Report::SensorStillStale { .. } => Some(false),
                _ => None,
            });
            match outcome {
                // The loop takes it on every tick, controlled or not: no answer means no
                // tick.
                None => return Err(self.not_taken()),
                // Not left pending: a reset applies when asked, not whenever samples return.
                Some(false) => {
                    return Err(
                        "fault reset refused: the sensor samples are still stale (is the plant running?); the sensor fault stays latched"
                            .into(),
                    );
                }
                Some(true) => {}
            }
            answer.sensor_fault_cleared = true;
            tracing::info!("sensor fault cleared by fault reset");
        }
        if self.fault.is_none() {
            return Ok(answer);
        }
        self.send(Command::FaultReset)?;
        let outcome = self.wait_for(self.timeout(0), |r| match r {
            Report::FaultCleared { generation, tick } => Some(Ok((*generation, *tick))),
            Report::Refused { generation: 0, why } => Some(Err(why.to_string())),
            _ => None,
        });
        match outcome {
            None => Err(self.not_taken()),
            Some(Err(why)) => Err(format!("fault reset refused: {why}")),
            Some(Ok((generation, tick))) => {
                answer.model_fault_cleared = Some(FaultSince { generation, tick });
                Ok(answer)
            }
        }
    }

    fn record(&mut self, path: Option<PathBuf>) -> Result<RecordAnswer, String> {
        let gone = || "the trace writer is gone".to_owned();
        match path {
            Some(given) => {
                let path = self
                    .dirs
                    .name(Place::Traces, &given)
                    .map_err(|e| format!("record start {e}"))?;
                let (reply, answer) = mpsc::channel();
                self.recording
                    .send(Recording::Start {
                        path: path.clone(),
                        reply,
                    })
                    .map_err(|_| gone())?;
                answer
                    .recv_timeout(Duration::from_secs(5))
                    .map_err(|_| gone())??;
                self.recording_path = Some(path.clone());
                Ok(RecordAnswer::Started {
                    recording: path.display().to_string(),
                })
            }
            None => {
                let (reply, answer) = mpsc::channel();
                self.recording
                    .send(Recording::Stop { reply })
                    .map_err(|_| gone())?;
                let (path, rows) = answer
                    .recv_timeout(Duration::from_secs(5))
                    .map_err(|_| gone())??;
                self.recording_path = None;
                Ok(RecordAnswer::Stopped {
                    stopped: path.display().to_string(),
                    rows,
                })
            }
        }
    }

    /// `model adapt on|off`: holds or resumes adaptation at one tick.
    fn adapt(&mut self, adapt: bool) -> Result<AdaptAnswer, String> {
        self.drain();
        self.send(Command::Adaptation { hold: !adapt })?;
        let tick = self
            .wait_for(self.timeout(0), |r| match r {
                Report::AdaptationSet { tick, .. } => Some(*tick),
                _ => None,
            })
            .ok_or_else(|| self.not_taken())?;
        Ok(AdaptAnswer {
            tick,
            adapting: adapt,
        })
    }

    /// `model save PATH`: the active state, exported on the loop into a buffer allocated
    /// here, rendered by its library here, and written whole (a temporary file renamed).
    fn save(&mut self, given: &Path) -> Result<SaveAnswer, String> {
        let path = self
            .dirs
            .to_write(Place::Models, given)
            .map_err(|e| format!("model save {e}"))?;
        let path = path.as_path();
        let refused = |why: String| format!("model save {}: {why}", path.display());
        self.drain();
        if self.active.is_none() {
            return Err(refused("there is no active model".into()));
        }
        self.send(Command::Export {
            buffer: vec![0; self.cfg.swap.state_buffer_bytes],
        })?;
        let exported = self
            .wait_for(self.timeout(0), |r| match r {
                Report::Exported {
                    generation,
                    tick,
                    buffer,
                    len,
                } => Some(Ok((*generation, *tick, buffer[..*len].to_vec()))),
                Report::Refused { generation: 0, why } => Some(Err(why.to_string())),
                _ => None,
            })
            .ok_or_else(|| self.not_taken())?;
        // The generation the loop exported (a probation rollback may have changed it):
        // every generation keeps its record.
        let (generation, tick, state) = exported.map_err(refused)?;
        let library = &self.models[&generation].library;
        let document = library
            .render_state(&state)
            .map_err(|e| refused(e.to_string()))?;
        crate::files::write_whole(path, document.as_bytes())
            .map_err(|e| refused(format!("cannot write it: {e}")))?;
        tracing::info!(
            path = %path.display(),
            generation,
            tick,
            "learnt state of {} saved",
            library.name()
        );
        Ok(SaveAnswer {
            saved: path.display().to_string(),
            model: library.name().to_owned(),
            generation,
            tick,
            bytes: document.len(),
        })
    }

    /// `quarantine list` (`None`) or `quarantine clear SHA`.
    fn quarantine(&self, clear: Option<&str>) -> Result<QuarantineAnswer, String> {
        let quarantine = self.crash.quarantine();
        let cleared = clear.map(|sha| quarantine.clear(sha)).transpose()?;
        if let Some(sha) = clear {
            self.announce(
                event_kind::QUARANTINE,
                0,
                0,
                &format!("quarantine of library {sha} lifted by an operator"),
            );
        }
        Ok(QuarantineAnswer {
            cleared,
            quarantined: quarantine.list()?,
        })
    }

    /// Answers one request text.
    fn answer(&mut self, text: &str) -> Result<String, String> {
        let request: Request = serde_json::from_str(text).map_err(|e| {
            format!(
                "bad request: {e}; this tribod answers {}",
                Request::COMMANDS
            )
        })?;
        request
            .check()
            .map_err(|e| format!("refused, nothing changed: {} {e}", request.name()))?;
        let answer = match request {
            Request::Status => Response::Status(Box::new(self.status())),
            Request::Stats => Response::Stats(Box::new(self.live.snapshot())),
            Request::Swap {
                plugin,
                params,
                sha256,
                handover,
                shadow_ticks,
            } => Response::Swap(Box::new(self.swap(
                &plugin,
                params,
                sha256.as_deref(),
                handover,
                shadow_ticks,
                "swap",
            )?)),
            // A swap in progress takes its cancel from within its wait.
            Request::SwapCancel => {
                return Err("swap-cancel: no swap is in progress; nothing to cancel".into());
            }
            Request::Rollback => Response::Rollback(Box::new(self.rollback()?)),
            Request::Set { values } => Response::Set(self.set(&values)?),
            Request::FaultReset => Response::FaultReset(self.fault_reset()?),
            Request::RecordStart { path } => Response::Record(self.record(Some(path))?),
            Request::RecordStop => Response::Record(self.record(None)?),
            Request::QuarantineList => Response::Quarantine(self.quarantine(None)?),
            Request::QuarantineClear { sha256 } => {
                Response::Quarantine(self.quarantine(Some(&sha256))?)
            }
            Request::ModelAdapt { adapt } => Response::Adapt(self.adapt(adapt)?),
            Request::ModelSave { path } => Response::Save(self.save(&path)?),
        };
        Ok(answer.to_json())
    }

    /// SIGHUP: re-reads the config file. A changed `[friction_model]` is swapped in, changed
    /// live values are set; an invalid file is refused and the running configuration stays.
    fn reload(&mut self) {
        let file = self.cfg.file.clone();
        let mut new = match DaemonConfig::load(&file) {
            Ok(new) => new,
            Err(e) => {
                tracing::error!(
                    file = %file.display(),
                    "SIGHUP: the config is invalid; the running configuration stays: {e}"
                );
                return;
            }
        };
        self.overrides.apply(&mut new);
        tracing::info!(file = %file.display(), "SIGHUP: reloading the config");
        let restart_only = needs_restart(&self.cfg, &new);
        if !restart_only.is_empty() {
            tracing::warn!(
                "SIGHUP: {} changed; that takes a restart, not applied",
                restart_only.join(", ")
            );
        }
        if new.plugin_policy != self.cfg.plugin_policy {
            self.cfg.plugin_policy = new.plugin_policy.clone();
            tracing::info!(
                "SIGHUP: [security] applied: every later swap and reload is checked against it"
            );
        }
        let (old, wanted) = (self.cfg.control.live(), new.control.live());
        let live_changed = LiveKey::ALL
            .into_iter()
            .filter(|&k| wanted.get(k) != old.get(k))
            .map(|k| (k, wanted.get(k)))
            .collect::<BTreeMap<_, _>>();
        if !live_changed.is_empty() {
            match self.set(&live_changed) {
                Ok(_) => self.cfg.control = new.control,
                Err(why) => tracing::error!("SIGHUP: [control] not applied: {why}"),
            }
        }
        if new.model != self.cfg.model {
            match &new.model {
                None => tracing::warn!(
                    "SIGHUP: [friction_model] was removed; running without a model takes a restart, not applied"
                ),
                Some(ModelConfig {
                    plugin,
                    params_toml,
                    sha256,
                }) => {
                    let plugin = std::path::absolute(plugin).unwrap_or_else(|_| plugin.clone());
                    match self.swap(
                        &plugin,
                        Some(params_toml.clone()),
                        sha256.as_deref(),
                        false,
                        0,
                        "reload",
                    ) {
                        Ok(answer) => {
                            tracing::info!(
                                "SIGHUP: [friction_model] swapped in: {}",
                                Response::Swap(Box::new(answer)).to_json()
                            );
                            self.cfg.model = new.model.clone();
                        }
                        Err(why) => {
                            tracing::error!("SIGHUP: [friction_model] not swapped in: {why}")
                        }
                    }
                }
            }
        }
    }
}

/// The sections of `new` that differ from `old` and take a restart: every section but the
/// live values of `[control]`, `[friction_model]` and `[security]`, which a reload applies.
/// Each section is one value compared whole; the destructuring is exhaustive, so a new
/// section cannot be left out of a reload without a word.
fn needs_restart(old: &DaemonConfig, new: &DaemonConfig) -> Vec<&'static str> {
    let DaemonConfig {
        file: _,
        instance,
        loop_,
        realtime,
        context,
        control,
        model: _,
        trace,
        telemetry,
        summary,
        swap,
        limits,
        faults,
        paths,
        plugin_policy: _,
    } = new;
    [
        ("[ipc]", *instance == old.instance),
        ("[loop]", *loop_ == old.loop_),
        ("[realtime]", *realtime == old.realtime),
        ("[plant]", *context == old.context),
        // Its other values are live; its stiffness is [plant]'s.
        ("[control] law", control.law == old.control.law),
        ("[trace]", *trace == old.trace),
        ("[telemetry]", *telemetry == old.telemetry),
        ("[summary]", *summary == old.summary),
        ("[swap]", *swap == old.swap),
        ("[limits]", *limits == old.limits),
        ("[faults]", *faults == old.faults),
        ("[paths]", *paths == old.paths),
    ]
    .into_iter()
    .filter(|(_, same)| !same)
    .map(|(name, _)| name)
    .collect()
}

fn shadow_text(report: &ShadowReport) -> String {
    let cause = report
        .refused
        .map_or_else(|| "replaced by another swap".to_owned(), |c| c.to_string());
    format!(
        "{cause} (after {} ticks; largest difference to the active estimate {:.4} N, mean {:.4} N, slowest estimate {:.1} us)",
        report.ticks,
        report.max_difference_n,
        report.mean_difference_n,
        report.max_estimate_ns as f64 * 1e-3
    )
}

/// The running control thread.
pub struct ControlPlane {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<()>,
}

/// Why the control thread did not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// Its service could not be opened.
    #[error("control service: {0}")]
    Service(ControlError),
    /// The thread could not be created.
    #[error("cannot start the control thread: {0}")]
    Thread(std::io::Error),
    /// It ended before it said it was ready.
    #[error("the control thread died at start")]
    Died,
}

/// Starts the control thread; fails when the service cannot be opened.
pub fn start(start: Start) -> Result<ControlPlane, StartError> {
    let stop = Arc::new(AtomicBool::new(false));
    let thread_stop = Arc::clone(&stop);
    let (ready_tx, ready_rx) = mpsc::channel();
    let handle = std::thread::Builder::new()
        .name("tribod-control".into())
        .spawn(move || {
            // The server's node lives on this thread: iceoryx2 ports are not shared.
            let server = match ControlServer::open(&start.cfg.instance) {
                Ok(server) => {
                    let _ = ready_tx.send(Ok(()));
                    server
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            if let Err(e) = tribo_rt::realtime::housekeeping_thread(start.cfg.realtime.cpu) {
                tracing::warn!("control thread: cannot run as a housekeeping thread: {e}");
            }
            // Its bursts (hashing, copying and loading a library) must yield to the loop.
            if let Err(e) = tribo_rt::realtime::lower_this_thread(10) {
                tracing::warn!("control thread: cannot lower its priority: {e}");
            }
            let reload = Arc::clone(&start.reload);
            let mut manager = Manager::new(start, Arc::clone(&thread_stop), server);
            while !thread_stop.load(Ordering::Relaxed) {
                manager.drain();
                if reload.swap(false, Ordering::Relaxed) {
                    manager.reload();
                }
                manager.serve(Manager::answer);
                std::thread::sleep(Duration::from_millis(1));
            }
            manager.drain();
        })
        .map_err(StartError::Thread)?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(ControlPlane { stop, handle }),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(StartError::Service(e))
        }
        Err(_) => Err(StartError::Died),
    }
}

impl ControlPlane {
    /// Stops and joins the thread; its service goes with it.
    pub fn finish(self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.handle.join();
    }
}
