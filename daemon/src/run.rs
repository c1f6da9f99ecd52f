//! Start-up, the two loop modes, and shutdown.
//!
//! Start-up order matters for "nothing left half-running": the plugin is loaded and
//! instantiated and the trace file created before any shared memory is touched, so a
//! refused plugin or an unwritable trace leaves no iceoryx2 resources behind.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tribo_plugin_api::TickInput;
use tribo_plugin_api::host::{CreateError, Instance, Library, LoadError};
use tribo_protocol::{ActuatorSample, SensorSample, actuator_flags, sensor_flags};
use tribo_rt::OpenError;
use tribo_rt::clock::{Pacer, now_ns};
use tribo_rt::ipc::{DaemonEndpoint, TransferError};
use tribo_rt::realtime;

use crate::config::SensorRecovery;
use crate::config::{DaemonConfig, LoopMode, Overrides, Wait};
use crate::control::{Controller, TickOutcome};
use crate::control_plane;
use crate::metrics::{Live, Stats, Summary};
use crate::models::{Models, Slot};
use crate::notify;
use crate::recorder::{self, Event, MAX_WEIGHTS, Recorder, TraceRecord, WeightsRecord};
use crate::samples::{Refusal, SampleGate, Verdict};

/// Why the friction-model plugin could not be used.
#[derive(Debug, thiserror::Error)]
pub enum PluginError {
    /// The library was refused.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The model refused to be created.
    #[error(transparent)]
    Create(#[from] CreateError),
    /// The file is not one `tribod` may load (see [`crate::policy`]).
    #[error("plugin {path}: {reason}")]
    Refused {
        /// The path configured.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// Why the daemon stopped with an error. [`DaemonError::exit_code`] maps each to the
/// documented exit code.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The plugin was refused.
    #[error(transparent)]
    Plugin(#[from] PluginError),
    /// The trace file could not be created or written.
    #[error("cannot write the trace {path}: {source}")]
    Trace {
        /// The trace path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The services could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// Exchanging samples failed.
    #[error(transparent)]
    Transfer(#[from] TransferError),
    /// No sensor sample arrived within the start-up timeout.
    #[error(
        "no sensor sample from instance {instance:?} within {timeout_ms} ms (is tribo-plant running with the same [ipc] instance?)"
    )]
    NoPlant {
        /// The instance.
        instance: String,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// A real-time setting was refused and `require_rt` is set.
    #[error(transparent)]
    NotGranted(realtime::NotGranted),
    /// The control service could not be opened.
    #[error(transparent)]
    Control(control_plane::StartError),
    /// Lockstep: the plant went silent mid-run.
    #[error(
        "lockstep: no sensor sample for {timeout_ms} ms after sample {last_sequence}; the plant stopped"
    )]
    PlantSilent {
        /// The last sample seen.
        last_sequence: u64,
        /// The timeout, ms.
        timeout_ms: u64,
    },
}

impl DaemonError {
    /// The process exit code for this error (see `docs/config.md`).
    pub fn exit_code(&self) -> tribo_rt::ExitCode {
        use tribo_rt::ExitCode;
        match self {
            Self::Plugin(_) => ExitCode::Plugin,
            Self::Open(_) | Self::Control(_) => ExitCode::Ipc,
            Self::NotGranted(_) => ExitCode::NotGranted,
            Self::Trace { .. }
            | Self::Transfer(_)
            | Self::NoPlant { .. }
            | Self::PlantSilent { .. } => ExitCode::Failed,
        }
    }
}

/// How long shutdown waits for the writer thread to flush.
const WRITER_TIMEOUT: Duration = Duration::from_secs(5);

/// What `--check` found.
#[derive(Debug, Clone)]
pub struct CheckReport {
    /// The loaded library, when a model is configured.
    pub library: Option<Library>,
    /// The model's estimate at the nominal belt speed, N.
    pub estimate_at_belt_speed_n: Option<f64>,
}

/// Loads the configured plugin (from a private copy, so that the file may be replaced on
/// disk while it runs) and creates its instance.
pub fn load_model(cfg: &DaemonConfig) -> Result<Option<Instance>, PluginError> {
    let Some(model) = &cfg.model else {
        return Ok(None);
    };
    let file = cfg
        .plugin_policy
        .check(&model.plugin)
        .map_err(|reason| PluginError::Refused {
            path: model.plugin.clone(),
            reason,
        })?;
    let library = Library::load_staged(&file, &cfg.swap.stage_dir, model.sha256.as_deref())?;
    let instance = library.instantiate(&model.params_toml, &cfg.context)?;
    for warning in instance.warnings() {
        tracing::warn!(model = library.name(), "{warning}");
    }
    tracing::info!(
        model = library.name(),
        version = library.version(),
        path = %library.path().display(),
        sha256 = library.sha256(),
        "friction model loaded"
    );
    Ok(Some(instance))
}

/// Validates everything short of starting the loop: loads the plugin, creates an instance
/// and evaluates it once at the nominal belt speed.
pub fn check(cfg: &DaemonConfig) -> Result<CheckReport, PluginError> {
    let Some(mut instance) = load_model(cfg)? else {
        return Ok(CheckReport {
            library: None,
            estimate_at_belt_speed_n: None,
        });
    };
    let v0 = cfg.context.belt_speed_m_per_s;
    let estimate = instance
        .estimate(&TickInput {
            period_s: cfg.period_s(),
            slip_velocity_m_per_s: v0,
            measured_friction_n: f64::NAN,
            ..TickInput::default()
        })
        .ok();
    Ok(CheckReport {
        library: Some(instance.library().clone()),
        estimate_at_belt_speed_n: estimate,
    })
}

/// The loop's working set: everything one tick touches, allocated before the first tick.
struct Loop<'a> {
    cfg: &'a DaemonConfig,
    ep: DaemonEndpoint,
    controller: Controller,
    recorder: Recorder,
    stats: Stats,
    actuator_sequence: u64,
    gate: SampleGate,
    /// The last accepted sensor sequence.
    last_sequence: Option<u64>,
    /// The last sample was refused (refusals are logged when they start).
    refusing: bool,
    /// The sensor fault is latched: zero force until fresh samples (and, with
    /// `sensor_recovery = "manual"`, `triboctl fault reset`).
    sensor_latched: bool,
    previous_plant_time: Option<f64>,
    weights: WeightsRecord,
    live: Arc<Live>,
}

impl Loop<'_> {
    /// Runs `sample` through the gate: counts what it finds and says whether to use it.
    fn admit(&mut self, sample: &SensorSample) -> bool {
        let verdict = self.gate.check(sample);
        // Samples a realtime tick drained unused (overtaken by a newer one) arrived: they
        // are counted as skipped, not as gaps.
        let c = &mut self.stats.counters;
        c.sequence_gaps = self.gate.lost().saturating_sub(c.skipped_samples);
        match verdict {
            Verdict::Accepted { restarted } => {
                if restarted {
                    self.stats.counters.plant_restarts += 1;
                    self.previous_plant_time = None;
                    self.recorder.event(Event::PlantRestarted {
                        sequence: sample.sequence,
                    });
                }
                self.last_sequence = Some(sample.sequence);
                self.refusing = false;
                true
            }
            Verdict::Refused(kind) => {
                let c = &mut self.stats.counters;
                c.invalid_samples += 1;
                match kind {
                    Refusal::NonFinite => c.refused_non_finite += 1,
                    Refusal::TimeNotAdvancing => c.refused_time += 1,
                    Refusal::BeltSpeedOutOfRange => c.refused_belt_speed += 1,
                }
                // Logged when refusals start, not for each of a run of them.
                if !self.refusing {
                    self.refusing = true;
                    self.recorder.event(Event::InvalidSample {
                        sequence: sample.sequence,
                        kind,
                    });
                }
                false
            }
        }
    }

    /// One controlled tick on a valid sample; returns what was commanded.
    fn control(&mut self, sample: &SensorSample, period_s: f64) -> TickOutcome {
        let started = now_ns();
        let outcome = self.controller.tick(sample, sample.plant_time_s, period_s);
        let compute = now_ns().saturating_sub(started);
        self.stats.latency.compute.record(compute);
        self.live.compute.record(compute);
        if let Some(kind) = outcome.new_fault {
            self.recorder.event(Event::ModelFault {
                tick: self.stats.counters.ticks,
                kind,
            });
        }
        if outcome.flags & actuator_flags::SATURATED != 0 {
            self.stats.counters.saturated_ticks += 1;
        }
        self.stats.on_tick(sample.position_m, outcome.error_m);
        if self.recorder.records_weights()
            && self
                .stats
                .counters
                .ticks
                .is_multiple_of(self.cfg.weights_every_ticks)
            && let Some(model) = self.controller.model()
        {
            let n = model.diagnostics(&mut self.weights.values);
            self.weights.len = n.min(MAX_WEIGHTS);
            self.weights.time_s = sample.plant_time_s;
            self.recorder.weights(&self.weights);
        }
        outcome
    }

    fn zero_force(flags: u32) -> TickOutcome {
        TickOutcome {
            force_n: 0.0,
            estimate_n: 0.0,
            error_m: 0.0,
            flags,
            new_fault: None,
        }
    }

    /// Publishes the command answering `sample` and records it.
    fn answer(
        &mut self,
        sample: &SensorSample,
        outcome: &TickOutcome,
    ) -> Result<(), TransferError> {
        self.ep.send(ActuatorSample {
            sequence: self.actuator_sequence,
            sensor_sequence: sample.sequence,
            sensor_timestamp_ns: sample.timestamp_ns,
            send_timestamp_ns: now_ns(),
            force_n: outcome.force_n,
            friction_estimate_n: outcome.estimate_n,
            model_instance: self.controller.model_id(),
            flags: outcome.flags,
            reserved: 0,
        })?;
        self.actuator_sequence += 1;
        self.stats.counters.ticks += 1;
        self.recorder.row(TraceRecord {
            time_s: sample.plant_time_s,
            position_m: sample.position_m,
            velocity_m_per_s: sample.velocity_m_per_s,
            error_m: outcome.error_m,
            force_n: outcome.force_n,
            estimate_n: outcome.estimate_n,
            belt_speed_m_per_s: sample.belt_speed_m_per_s,
            measured_friction_n: sample.measured_friction_n,
            sensor_sequence: sample.sequence,
            flags: outcome.flags,
            model_generation: self.controller.model_id(),
        });
        Ok(())
    }

    /// The period to hand the law: the plant-time difference when known, else nominal.
    fn period_for(&mut self, sample: &SensorSample) -> f64 {
        let period = match self.previous_plant_time {
            Some(prev) if sample.plant_time_s > prev => sample.plant_time_s - prev,
            _ => self.cfg.period_s(),
        };
        self.previous_plant_time = Some(sample.plant_time_s);
        period
    }

    /// True when the configured duration has passed.
    fn past_duration(&self, start_ns: u64, now: u64) -> bool {
        self.cfg
            .duration_s
            .is_some_and(|d| now.saturating_sub(start_ns) as f64 * 1e-9 >= d)
    }

    /// The next sensor sample, busy-polling or blocking on the wake-up event; `None` when
    /// `stop` was set or the duration passed.
    fn next_sample(
        &mut self,
        stop: &AtomicBool,
        start_ns: u64,
        started: bool,
    ) -> Result<Option<SensorSample>, DaemonError> {
        let waiting_since = now_ns();
        let mut spins = 0u32;
        loop {
            if let Some(sample) = self.ep.receive()? {
                return Ok(Some(sample));
            }
            spins = spins.wrapping_add(1);
            // Spinning checks the clock only now and then; blocking after every wait.
            if self.cfg.wait == Wait::Spin && !spins.is_multiple_of(1024) {
                std::hint::spin_loop();
                continue;
            }
            let now = now_ns();
            self.live.beat();
            if stop.load(Ordering::Relaxed) || self.past_duration(start_ns, now) {
                return Ok(None);
            }
            let limit_ms = if started {
                self.cfg.sensor_timeout_ms
            } else {
                self.cfg.startup_timeout_ms
            };
            if (now - waiting_since) / 1_000_000 > limit_ms {
                return Err(match self.last_sequence {
                    Some(last) if started => DaemonError::PlantSilent {
                        last_sequence: last,
                        timeout_ms: limit_ms,
                    },
                    _ => DaemonError::NoPlant {
                        instance: self.cfg.instance.clone(),
                        timeout_ms: limit_ms,
                    },
                });
            }
            if self.cfg.wait == Wait::Event {
                self.ep.wait(Duration::from_millis(10))?;
            }
        }
    }

    fn lockstep(&mut self, stop: &AtomicBool) -> Result<(), DaemonError> {
        let start = now_ns();
        let mut started = false;
        while let Some(sample) = self.next_sample(stop, start, started)? {
            self.live.beat();
            started = true;
            if sample.flags & sensor_flags::END_OF_RUN != 0 {
                if self.cfg.exit_on_end_of_run {
                    tracing::info!(sequence = sample.sequence, "the plant finished its run");
                    return Ok(());
                }
                continue;
            }
            let outcome = if self.admit(&sample) {
                let period = self.period_for(&sample);
                self.stats
                    .latency
                    .sensor_age
                    .record(now_ns().saturating_sub(sample.timestamp_ns));
                self.control(&sample, period)
            } else {
                // Lockstep answers every sample: a refused one gets zero force.
                Self::zero_force(actuator_flags::SENSOR_STALE)
            };
            self.answer(&sample, &outcome)?;
            self.controller.after_tick();
            if self.cfg.wait == Wait::Event {
                self.ep.notify()?;
            }
            self.publish();
        }
        Ok(())
    }

    /// The sensor fault: latched when the newest good sample gets too old (logged once),
    /// cleared when samples are fresh again, by itself or, with `sensor_recovery =
    /// "manual"`, once `triboctl fault reset` asked for it.
    fn sensor_fault(&mut self, fresh: bool) {
        let tick = self.stats.counters.ticks;
        if !fresh && !self.sensor_latched {
            self.sensor_latched = true;
            self.stats.counters.sensor_faults += 1;
            self.live.sensor_fault.store(true, Ordering::Relaxed);
            self.recorder.event(Event::SensorStale { tick });
        }
        let reset = self.live.sensor_reset.swap(false, Ordering::Relaxed);
        if fresh
            && self.sensor_latched
            && (self.cfg.faults.sensor_recovery == SensorRecovery::Automatic || reset)
        {
            self.sensor_latched = false;
            self.live.sensor_fault.store(false, Ordering::Relaxed);
            self.recorder.event(Event::SensorRecovered { tick });
        }
    }

    /// Publishes the live figures, the model's fault among them: the loop is the only
    /// writer of what it holds (a swap, rollback or reset clears a fault by changing what
    /// the loop holds, never by a write from another thread).
    fn publish(&self) {
        self.live.publish(&self.stats);
        self.live.publish_model_fault(self.controller.model_fault());
        self.live
            .lost_trace_rows
            .store(self.recorder.lost_rows(), Ordering::Relaxed);
        self.live
            .model_overruns
            .store(self.controller.models().overruns, Ordering::Relaxed);
    }

    fn realtime(&mut self, stop: &AtomicBool) -> Result<(), DaemonError> {
        let period_ns = (1e9 / self.cfg.rate_hz).round() as u64;
        let start = now_ns();
        let mut pacer = Pacer::new(period_ns, self.cfg.overrun, start);
        let mut latest: Option<SensorSample> = None;
        let mut fresh_sequence: Option<u64> = None;
        while !stop.load(Ordering::Relaxed) {
            let previous_end = now_ns();
            let release = pacer.wait();
            self.live.beat();
            if self.past_duration(start, release.wake_ns) {
                break;
            }
            self.stats.counters.deadline_misses = pacer.missed;
            self.stats.count_miss_cause(&release, previous_end);
            let period_s = release.interval_ns.unwrap_or(period_ns) as f64 * 1e-9;

            if let Some(sample) = self
                .ep
                .receive_latest(&mut self.stats.counters.skipped_samples)?
            {
                if sample.flags & sensor_flags::END_OF_RUN != 0 && self.cfg.exit_on_end_of_run {
                    tracing::info!(sequence = sample.sequence, "the plant finished its run");
                    return Ok(());
                }
                if self.admit(&sample) {
                    latest = Some(sample);
                }
            }
            let Some(sample) = latest else {
                if release.wake_ns - start > self.cfg.startup_timeout_ms * 1_000_000 {
                    return Err(DaemonError::NoPlant {
                        instance: self.cfg.instance.clone(),
                        timeout_ms: self.cfg.startup_timeout_ms,
                    });
                }
                continue;
            };
            // Every release from the first sample on is a tick and is measured.
            self.stats.latency.wake_up.record(release.latency_ns);
            self.live.wake_up.record(release.latency_ns);
            if let Some(interval) = release.interval_ns {
                self.stats
                    .latency
                    .period_error
                    .record(interval.abs_diff(period_ns));
            }
            let now = now_ns();
            let age = now.saturating_sub(sample.timestamp_ns);
            let fresh = age <= self.cfg.max_sensor_age_ns;
            self.sensor_fault(fresh);
            let outcome = if fresh && !self.sensor_latched {
                self.stats.latency.sensor_age.record(age);
                self.control(&sample, period_s)
            } else {
                self.stats.counters.stale_ticks += 1;
                Self::zero_force(actuator_flags::SENSOR_STALE)
            };
            self.answer(&sample, &outcome)?;
            self.controller.after_tick();
            // Phase lock: move the releases so that each falls `offset` after the plant's
            // sample time, correcting an eighth of the phase error per new sample.
            if let Some(offset) = self.cfg.phase_lock_offset_ns
                && fresh
                && fresh_sequence != Some(sample.sequence)
            {
                fresh_sequence = Some(sample.sequence);
                let target = sample.timestamp_ns as i64 + offset;
                let p = period_ns as i64;
                let error = (release.scheduled_ns as i64 - target).rem_euclid(p);
                let error = if error > p / 2 { error - p } else { error };
                pacer.shift(-error / 8);
            }
            self.publish();
        }
        Ok(())
    }
}

/// The one-line `STATUS=` for systemd.
fn status_line(live: &Live) -> String {
    let r = Ordering::Relaxed;
    format!(
        "ticks {}, misses {}, stale {}, invalid samples {}, model fault: {}",
        live.ticks.load(r),
        live.deadline_misses.load(r),
        live.stale_ticks.load(r),
        live.invalid_samples.load(r),
        live.model_fault()
            .map_or_else(|| "none".to_owned(), |e| e.to_string())
    )
}

/// The timer baseline: the realtime loop's pacing with no IPC and no model.
fn timer_baseline(cfg: &DaemonConfig, stats: &mut Stats, stop: &AtomicBool, live: &Live) {
    let period_ns = (1e9 / cfg.rate_hz).round() as u64;
    let start = now_ns();
    let mut pacer = Pacer::new(period_ns, cfg.overrun, start);
    while !stop.load(Ordering::Relaxed) {
        let previous_end = now_ns();
        let release = pacer.wait();
        live.beat();
        if cfg
            .duration_s
            .is_some_and(|d| (release.wake_ns - start) as f64 * 1e-9 >= d)
        {
            break;
        }
        stats.counters.ticks += 1;
        stats.counters.deadline_misses = pacer.missed;
        stats.count_miss_cause(&release, previous_end);
        stats.latency.wake_up.record(release.latency_ns);
        live.wake_up.record(release.latency_ns);
        if let Some(interval) = release.interval_ns {
            stats
                .latency
                .period_error
                .record(interval.abs_diff(period_ns));
        }
        live.publish(stats);
    }
}

/// Runs the daemon until the plant ends its run (when so configured), the duration passes,
/// `stop` is set, or an error occurs. Prints nothing; returns the summary.
pub fn run(cfg: &DaemonConfig, stop: &AtomicBool) -> Result<Summary, DaemonError> {
    run_with(
        cfg,
        &Overrides::default(),
        stop,
        &Arc::new(AtomicBool::new(false)),
    )
}

/// [`run`], with the command line's `overrides` (re-applied when the config is reloaded)
/// and a `reload` flag that SIGHUP sets.
pub fn run_with(
    cfg: &DaemonConfig,
    overrides: &Overrides,
    stop: &AtomicBool,
    reload: &Arc<AtomicBool>,
) -> Result<Summary, DaemonError> {
    let model = load_model(cfg)?;
    let trace_err = |source| DaemonError::Trace {
        path: cfg.trace_path.clone().unwrap_or_default(),
        source,
    };
    let live = Arc::new(Live::default());
    let (recorder, writer) = recorder::start(
        cfg.trace_path.clone(),
        cfg.weights_path.clone(),
        cfg.stats_path.clone().map(|p| (p, Arc::clone(&live))),
        cfg.trace_queue_rows,
        cfg.realtime.cpu,
    )
    .map_err(trace_err)?;
    let window_ticks = (cfg.summary_window_s * cfg.rate_hz).round() as usize;
    let mut stats = Stats::new(window_ticks);

    let ep = if cfg.mode == LoopMode::Timer {
        None
    } else {
        tribo_rt::cleanup::remove_stale_and_log(&cfg.instance);
        match DaemonEndpoint::open_daemon(&cfg.instance) {
            Ok(ep) => Some(ep),
            Err(e) => {
                let _ = writer.finish(WRITER_TIMEOUT);
                return Err(e.into());
            }
        }
    };
    let (commands, command_queue) = rtrb::RingBuffer::new(control_plane::COMMAND_QUEUE);
    let (report_queue, reports) = rtrb::RingBuffer::new(control_plane::REPORT_QUEUE);
    let control = match &ep {
        None => None,
        Some(_) => match control_plane::start(control_plane::Start {
            cfg: cfg.clone(),
            overrides: overrides.clone(),
            library: model.as_ref().map(|m| m.library().clone()),
            live: Arc::clone(&live),
            commands,
            reports,
            recording: writer.recording(),
            reload: Arc::clone(reload),
        }) {
            Ok(control) => Some(control),
            Err(e) => {
                drop(ep);
                let _ = writer.finish(WRITER_TIMEOUT);
                return Err(DaemonError::Control(e));
            }
        },
    };
    // Real-time settings last, on the loop thread itself: the writer and control threads
    // keep the default policy.
    let (_rt_guard, granted) = match realtime::apply(&cfg.realtime) {
        Ok(applied) => applied,
        Err(e) => {
            drop(ep);
            if let Some(control) = control {
                control.finish();
            }
            let _ = writer.finish(WRITER_TIMEOUT);
            return Err(DaemonError::NotGranted(e));
        }
    };
    realtime::log_granted(&granted);
    tracing::info!(instance = %cfg.instance, mode = ?cfg.mode, rate_hz = cfg.rate_hz, "control loop starting");
    // Services exist and the real-time settings are in force: systemd may call it ready.
    let watchdog = notify::Watchdog::start(Arc::clone(&live), status_line);
    notify::ready(&format!(
        "{:?} at {} Hz on instance {}",
        cfg.mode, cfg.rate_hz, cfg.instance
    ));

    let (result, model_fault, dropped) = match ep {
        None => {
            timer_baseline(cfg, &mut stats, stop, &live);
            (Ok(()), None, 0)
        }
        Some(ep) => {
            let mut state = Loop {
                cfg,
                ep,
                controller: Controller::with_models(
                    cfg.control,
                    Models::new(
                        model.map(|m| Slot::new(m, 1)),
                        Some(report_queue),
                        cfg.swap.slew_ticks,
                        cfg.swap.probation_ticks,
                        cfg.swap.budget_ns,
                    ),
                    Some(command_queue),
                ),
                recorder,
                stats,
                actuator_sequence: 0,
                gate: SampleGate::new(cfg.faults.max_belt_speed_m_per_s),
                last_sequence: None,
                refusing: false,
                sensor_latched: false,
                previous_plant_time: None,
                weights: WeightsRecord {
                    time_s: 0.0,
                    len: 0,
                    values: [0.0; MAX_WEIGHTS],
                },
                live: Arc::clone(&live),
            };
            let result = match cfg.mode {
                LoopMode::Lockstep => state.lockstep(stop),
                LoopMode::Realtime | LoopMode::Timer => state.realtime(stop),
            };
            let model_fault = state.controller.model_fault().map(|kind| {
                let detail = state
                    .controller
                    .model()
                    .map(Instance::last_error)
                    .unwrap_or_default();
                if detail.is_empty() {
                    kind.to_string()
                } else {
                    format!("{kind}: {detail}")
                }
            });
            stats = state.stats;
            (result, model_fault, state.recorder.dropped_rows)
        }
    };
    notify::stopping();
    watchdog.finish();
    if let Some(control) = control {
        control.finish();
    }
    live.publish(&stats);
    // A trace that could not be written mid-run costs rows, never the run: the summary
    // and the log say how many and why.
    let report = writer.finish(WRITER_TIMEOUT);
    let mut summary = stats.summary(
        cfg.summary_window_s,
        dropped + report.rows_lost,
        model_fault,
    );
    summary.realtime = granted;
    summary.trace_error = report.error;
    result?;
    Ok(summary)
}
