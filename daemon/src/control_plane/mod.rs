//! The control thread: answers `triboctl` on the instance's control service and does all
//! the slow work of changing models and live values, off the real-time thread.
//!
//! It is one loop: take in the loop's reports, move the job on, answer what is waiting on
//! the request-response service, sleep (a millisecond, or 100 µs while a job waits for the
//! loop). It never waits on a client, so a slow or dead `triboctl` cannot stall anything,
//! and no request is answered from inside another's handling. A short changing request is
//! one `Manager::ask` of the loop: a [`LoopCommand`] on a lock-free queue, and the loop's
//! [`Report`] that answers it, picked from the report queue within a few ticks. Every
//! report is taken in by the `ModelBook`, the one account of models and live values that
//! `status` shows.
//!
//! A swap is a `job`: state, not a wait. Its request is held until the loop's answer (its
//! shadow trial) comes; meanwhile the loop above goes on answering reading requests,
//! refuses changing ones as busy and passes `swap-cancel` on. A stop ends the job.
//!
//! The handlers, one module per family: `swap` (swap, cancel, rollback), `live` (set,
//! SIGHUP reload), `faults` (fault reset, quarantine), `model` (adaptation, saved
//! state) and `record` (trace recording).

mod book;
mod error;
mod faults;
mod job;
mod live;
mod model;
mod record;
mod swap;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tribo_plugin_api::host::{self, Library};
use tribo_protocol::EventSample;
use tribo_protocol::control::{BriefAnswer, FaultSince, Request, Response, StatusAnswer};
use tribo_rt::control::{ControlServer, Incoming, ServiceError};

use crate::config::{DaemonConfig, Overrides};
use crate::cycle::figures::Figures;
use crate::cycle::models::Report;
use crate::cycle::tick::LoopCommand;
use crate::files::Dirs;
use crate::guard::crash::CrashMemory;
use crate::guard::preflight;
use crate::writer::Recording;

use book::{ModelBook, ModelRecord};
pub use error::ControlError;
use job::{Job, Waiting};

/// Capacity of the command queue to the loop.
pub const COMMAND_QUEUE: usize = 16;
/// Capacity of the report queue from the loop.
pub const REPORT_QUEUE: usize = 256;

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
    pub live: Arc<Figures>,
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

/// The control thread's state.
struct Manager {
    /// The config as last loaded (a reload applies what changed in the file). The live
    /// values in force are the book's.
    cfg: DaemonConfig,
    overrides: Overrides,
    /// The loop's figures.
    figures: Arc<Figures>,
    commands: rtrb::Producer<LoopCommand>,
    reports: rtrb::Consumer<Report>,
    recording: mpsc::Sender<Recording>,
    announce: mpsc::Sender<EventSample>,
    book: ModelBook,
    recording_path: Option<PathBuf>,
    crash: Arc<CrashMemory>,
    /// How libraries are tried before they are mapped (found once, at start).
    preflight: Result<preflight::Settings, preflight::TrialError>,
    /// Where commands' files live.
    dirs: Dirs,
    /// Set once the loop has ended and the thread is asked to stop: a wait ends at once.
    stopping: Arc<AtomicBool>,
    /// The control service, polled once a pass.
    server: ControlServer,
    /// The changing request in progress.
    job: Option<Job>,
    /// When the last request came: the thread polls faster for a while after one.
    last_request: Instant,
}

type Answer = Result<String, ControlError>;

impl Manager {
    fn new(start: Start, stopping: Arc<AtomicBool>, server: ControlServer) -> Self {
        let first = start
            .library
            .zip(start.cfg.friction_model.as_ref())
            .map(|(library, model)| ModelRecord {
                library,
                params_toml: model.params_toml.clone(),
                origin: "config",
            });
        Self {
            book: ModelBook::new(first, start.cfg.control, start.quarantined),
            dirs: start.dirs,
            stopping,
            server,
            job: None,
            crash: start.crash,
            preflight: preflight::Settings::of(&start.cfg),
            cfg: start.cfg,
            overrides: start.overrides,
            figures: start.live,
            commands: start.commands,
            reports: start.reports,
            recording: start.recording,
            announce: start.announce,
            recording_path: None,
            last_request: Instant::now(),
        }
    }

    /// Tells the observers (through the writer thread's events feed). A writer that has
    /// gone is no error of the control thread's.
    fn announce(&self, event: EventSample) {
        let _ = self.announce.send(event);
    }

    /// Counts a refused swap and tells the observers why.
    fn swap_refused(&mut self, generation: u64, why: &str) {
        let event = self.book.swap_refused(generation, why);
        self.announce(event);
    }

    /// Tells the crash memory which model is active now.
    fn record_active(&self) {
        self.crash.activate(self.book.active_model());
    }

    /// Takes in one report from the loop: the book's account, the observers, the crash
    /// memory, and destroying what the loop let go of.
    fn absorb(&mut self, report: Report) {
        if let Some(job) = &mut self.job
            && job.outcome.is_none()
        {
            job.offer(&report);
        }
        let absorbed = self.book.absorb(&report);
        if let Some(event) = absorbed.event {
            self.announce(event);
        }
        if absorbed.switched {
            self.record_active();
        }
        match report {
            // Destroyed here, off the real-time thread.
            Report::Retired(slot) => slot.retire(),
            Report::Buffer(buffer) => drop(buffer),
            _ => {}
        }
    }

    /// Absorbs every pending report.
    fn drain(&mut self) {
        while let Ok(report) = self.reports.pop() {
            self.absorb(report);
        }
    }

    /// Asks the loop: sends `command` (after taking in what is pending) and waits for the
    /// report `pick` recognises, `extra_ticks` ticks longer than the activation timeout.
    fn ask<T>(
        &mut self,
        command: impl Into<LoopCommand>,
        extra_ticks: u64,
        pick: impl FnMut(&Report) -> Option<T>,
    ) -> Result<T, ControlError> {
        self.drain();
        self.commands
            .push(command.into())
            .map_err(|_| ControlError::QueueFull)?;
        let timeout = self.timeout(extra_ticks);
        self.wait_for(timeout, pick).ok_or_else(|| self.not_taken())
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
            std::thread::sleep(Duration::from_micros(100));
        }
    }

    /// One pass of the thread's loop: reports in, the job moved on, a reload begun when no
    /// job is in the way, every waiting request answered.
    fn pass(&mut self, reload: &AtomicBool) {
        self.drain();
        self.advance_job(false);
        if self.job.is_none() && reload.swap(false, Ordering::Relaxed) {
            self.reload();
        }
        self.serve();
    }

    /// Answers every waiting request, or (a swap) makes it the job's.
    fn serve(&mut self) {
        loop {
            match self.server.receive() {
                Ok(Some(incoming)) => self.take(incoming),
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!("control service: {e}");
                    return;
                }
            }
        }
    }

    /// One request: answered now, refused, or (a swap) held as the job until it ends.
    fn take(&mut self, incoming: Incoming) {
        self.last_request = Instant::now();
        let request = match incoming
            .text()
            .map_err(|e| e.to_string())
            .and_then(|text| serde_json::from_str::<Request>(text).map_err(|e| e.to_string()))
        {
            Ok(request) => request,
            Err(why) => return incoming.answer(Err(ControlError::BadRequest(why).into())),
        };
        if let Err(e) = request.check() {
            let refused = ControlError::OutOfRange {
                command: request.name(),
                why: e.to_string(),
            };
            return incoming.answer(Err(refused.into()));
        }
        let cancel = matches!(request, Request::SwapCancel);
        let changes = request.changes_rig().then(|| request.name());
        if let Some(answer) = self.during_job(cancel, changes) {
            return incoming.answer(answer.map_err(Into::into));
        }
        match request {
            Request::Swap {
                plugin,
                params,
                sha256,
                handover,
                shadow_ticks,
            } => {
                let order = swap::Order {
                    plugin,
                    params,
                    pin: sha256,
                    handover,
                    shadow_ticks,
                };
                self.swap(order, "swap", Waiting::Client(incoming));
            }
            request => {
                let answer = self.answer(request);
                incoming.answer(answer.map_err(Into::into));
            }
        }
    }

    fn timeout(&self, extra_ticks: u64) -> Duration {
        Duration::from_millis(self.cfg.swap.activation_timeout_ms)
            + Duration::from_secs_f64(extra_ticks as f64 * 2.0 / self.cfg.loop_.rate_hz)
    }

    fn not_taken(&self) -> ControlError {
        if self.stopping.load(Ordering::Relaxed) {
            return ControlError::Stopping;
        }
        ControlError::NotTaken {
            timeout_ms: self.cfg.swap.activation_timeout_ms,
        }
    }

    /// The model's fault, or why the configured model did not start, and since when.
    fn fault(&self) -> (Option<String>, Option<FaultSince>) {
        // Whether a fault is latched is the loop's word, read once; the report gives its
        // cause and since when.
        let latched = self.figures.model_fault();
        let fault = self.book.fault.as_ref();
        let text = latched
            .map(|kind| fault.map_or_else(|| kind.to_string(), |f| f.cause.clone()))
            .or_else(|| self.book.quarantined.clone());
        (text, latched.and(fault).map(|f| f.since()))
    }

    fn status(&self) -> StatusAnswer {
        let book = &self.book;
        let (fault, fault_since) = self.fault();
        let name = |v: serde_json::Value| v.as_str().unwrap_or_default().to_owned();
        StatusAnswer {
            instance: self.cfg.instance.clone(),
            version: crate::installed::running().to_owned(),
            installed_version: crate::installed::newer(),
            mode: name(serde_json::json!(self.cfg.loop_.mode)),
            rate_hz: self.cfg.loop_.rate_hz,
            law: name(serde_json::json!(self.cfg.control.law)),
            uptime_s: book.uptime_s(),
            generation: book.active().unwrap_or(0),
            model: book.active_info(),
            previous_model: book.previous_info(),
            libraries_mapped: host::mapped_libraries(),
            fault,
            sensor_fault: self.figures.sensor_fault.load(Ordering::Relaxed),
            fault_since,
            live: book.live.live(),
            limits: self.cfg.limits.by_key(),
            swaps: book.swaps,
            last_rollback: book.rollbacks.last().cloned(),
            rollbacks: book.rollbacks.clone(),
            recording: self
                .recording_path
                .as_ref()
                .map(|p| p.display().to_string()),
            heartbeat_age_ms: self.figures.heartbeat_age_ms(),
            previous_crash: self.crash.previous_crash().cloned(),
            quarantined: self.crash.quarantine().list().map_or(0, |q| q.len()),
            adaptation_held: book.adaptation_held,
            job: self.job_status(),
        }
    }

    /// `status --brief`: read from the book and the loop's figures, nothing else.
    fn brief(&self) -> BriefAnswer {
        let book = &self.book;
        let (fault, _) = self.fault();
        BriefAnswer {
            instance: self.cfg.instance.clone(),
            uptime_s: book.uptime_s(),
            generation: book.active().unwrap_or(0),
            model: book.active_record().map(|m| m.library.name().to_owned()),
            fault,
            sensor_fault: self.figures.sensor_fault.load(Ordering::Relaxed),
            ticks: self.figures.counted.ticks.load(Ordering::Relaxed),
            deadline_misses: self.figures.counted.deadline_misses.load(Ordering::Relaxed),
            job: self.job_status(),
        }
    }

    /// Answers one request that is not a swap.
    fn answer(&mut self, request: Request) -> Answer {
        let answer = match request {
            Request::Status => Response::Status(Box::new(self.status())),
            Request::Brief => Response::Brief(self.brief()),
            Request::Stats => Response::Stats(Box::new(self.figures.snapshot())),
            Request::Swap { .. } => unreachable!("a swap is a job, taken by `take`"),
            // A swap in progress took its cancel in `during_job`.
            Request::SwapCancel => return Err(ControlError::NoJob),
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
}

fn ms(ns: u64) -> f64 {
    ns as f64 * 1e-6
}

/// The running control thread. Dropping it stops and joins it.
pub struct ControlPlane {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

/// Why the control thread did not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// Its service could not be opened.
    #[error("control service: {0}")]
    Service(ServiceError),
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
                manager.pass(&reload);
                std::thread::sleep(job::idle(
                    manager.job.as_ref(),
                    manager.last_request.elapsed(),
                ));
            }
            manager.drain();
            manager.advance_job(true);
        })
        .map_err(StartError::Thread)?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(ControlPlane {
            stop,
            handle: Some(handle),
        }),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(StartError::Service(e))
        }
        Err(_) => Err(StartError::Died),
    }
}

impl ControlPlane {
    /// Stops and joins the thread; its service goes with it.
    pub fn finish(mut self) {
        self.stop_and_join();
    }

    fn stop_and_join(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
    }
}

impl Drop for ControlPlane {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}
