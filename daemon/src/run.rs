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
use tribo_protocol::{SensorSample, sensor_flags};
use tribo_rt::OpenError;
use tribo_rt::clock::{Overrun, Pacer, Release, now_ns, sleep_until_ns};
use tribo_rt::ipc::{DaemonEndpoint, Drained, IpcError};
use tribo_rt::realtime;

use crate::config::{DaemonConfig, LoopMode, Overrides, ReleasedBy, Wait};
use crate::control_plane;
use crate::cycle::figures::{Figures, Stats, Summary};
use crate::cycle::law::Controller;
use crate::cycle::models::{Models, Slot};
use crate::cycle::tick::{Arrival, Tick};
use crate::files::{Dirs, ModelFiles};
use crate::guard::crash::{ActiveModel, CrashMemory, InstanceLock, Quarantine};
use crate::guard::preflight;
use crate::guard::supervisor;
use crate::notify;
use crate::writer;

/// Why the friction-model plugin could not be used.
#[derive(Debug, thiserror::Error)]
pub enum PluginError {
    /// The library was refused.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The model refused to be created.
    #[error(transparent)]
    Create(#[from] CreateError),
    /// A directory of `[paths]` cannot be made or read.
    #[error(transparent)]
    Files(crate::files::FileError),
    /// The pre-flight refused the library (see [`crate::guard::preflight`]).
    #[error(transparent)]
    Preflight(#[from] crate::guard::preflight::PreflightError),
    /// The file is not one `tribod` may load (see [`crate::policy`]).
    #[error("plugin {path}: {reason}")]
    Refused {
        /// The path configured.
        path: PathBuf,
        /// Why.
        reason: crate::policy::PolicyRefusal,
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
    Transfer(#[from] IpcError),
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
    Control(#[from] control_plane::StartError),
    /// Another daemon serves the instance (it holds the instance lock).
    #[error("{0}")]
    Busy(String),
    /// The crash memory in `[faults] state_dir` cannot be read or written.
    #[error("crash memory: {0}")]
    CrashMemory(String),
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
            Self::Open(_) | Self::Control(_) | Self::Busy(_) => ExitCode::Ipc,
            Self::NotGranted(_) => ExitCode::NotGranted,
            Self::Trace { .. }
            | Self::CrashMemory(_)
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
/// disk while it runs, after its pre-flight, unless it is quarantined) and creates its
/// instance.
pub fn load_model(cfg: &DaemonConfig, dirs: &Dirs) -> Result<Option<Loaded>, PluginError> {
    let Some(model) = &cfg.friction_model else {
        return Ok(None);
    };
    let file = cfg
        .security
        .check(&model.plugin)
        .map_err(|reason| PluginError::Refused {
            path: model.plugin.clone(),
            reason,
        })?;
    let settings =
        preflight::Settings::of(cfg).map_err(|reason| preflight::PreflightError::Trial {
            path: file.clone(),
            reason,
        })?;
    let (library, trial) = preflight::load(
        &settings,
        &file,
        &cfg.swap.stage_dir,
        model.sha256.as_deref(),
        |_| ModelFiles::resolve(&model.params_toml, dirs),
        &cfg.plant,
        |staged| Quarantine::in_dir(&cfg.faults.state_dir).gate(staged.sha256()),
    )?;
    let instance = library.instantiate(&trial.files.params, &cfg.plant)?;
    for warning in instance.warnings() {
        tracing::warn!(model = library.name(), "{warning}");
    }
    tracing::info!(
        model = library.name(),
        version = library.version(),
        path = %library.path().display(),
        sha256 = library.sha256(),
        preflight_ms = trial.cost.as_secs_f64() * 1e3,
        "friction model loaded"
    );
    Ok(Some(Loaded {
        instance,
        save_to: trial.files.save_to,
    }))
}

/// The configured model, loaded.
#[derive(Debug)]
pub struct Loaded {
    /// Its instance.
    pub instance: Instance,
    /// Where its state is saved when it retires.
    pub save_to: Option<PathBuf>,
}

/// Validates everything short of starting the loop: loads the plugin, creates an instance
/// and evaluates it once at the nominal belt speed.
pub fn check(cfg: &DaemonConfig) -> Result<CheckReport, PluginError> {
    let dirs = cfg.dirs().map_err(PluginError::Files)?;
    let Some(Loaded { mut instance, .. }) = load_model(cfg, &dirs)? else {
        return Ok(CheckReport {
            library: None,
            estimate_at_belt_speed_n: None,
        });
    };
    let v0 = cfg.plant.belt_speed_m_per_s;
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

/// A loop mode: the endpoint, the config, and the one [`Tick`] both modes run.
struct Loop<'a> {
    cfg: &'a DaemonConfig,
    ep: DaemonEndpoint,
    tick: Tick,
    /// The last admitted sensor sequence (for the "plant went silent" error).
    last_sequence: Option<u64>,
}

impl Loop<'_> {
    /// True when the configured duration has passed.
    fn past_duration(&self, start_ns: u64, now: u64) -> bool {
        past_duration(self.cfg, start_ns, now)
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
            let spinning = self.cfg.loop_.wait == Wait::Spin;
            if spinning && !spins.is_multiple_of(1024) {
                std::hint::spin_loop();
                continue;
            }
            let now = now_ns();
            self.tick.beat();
            if stop.load(Ordering::Relaxed) || self.past_duration(start_ns, now) {
                return Ok(None);
            }
            let limit_ms = if started {
                self.cfg.loop_.sensor_timeout_ms
            } else {
                self.cfg.loop_.startup_timeout_ms
            };
            if (now - waiting_since) / 1_000_000 > limit_ms {
                // The loop ends here: naming a failed connection is no tick's work.
                self.ep.log_failed_connections();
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
            if !spinning {
                self.ep.wait(Duration::from_millis(10))?;
            }
        }
    }

    /// Lockstep: every sample is answered as it comes, a refused one with zero force.
    /// Returns the plant's end-of-run sequence when that ended it.
    fn lockstep(&mut self, stop: &AtomicBool) -> Result<Option<u64>, DaemonError> {
        let start = now_ns();
        let mut started = false;
        while let Some(sample) = self.next_sample(stop, start, started)? {
            self.tick.beat();
            started = true;
            if sample.flags & sensor_flags::END_OF_RUN != 0 {
                if self.cfg.loop_.exit_on_end_of_run {
                    return Ok(Some(sample.sequence));
                }
                continue;
            }
            let admitted = self.tick.admit(&sample, 0);
            if admitted {
                self.last_sequence = Some(sample.sequence);
            }
            let period_s = if admitted {
                self.tick.plant_period(&sample)
            } else {
                self.cfg.period_s()
            };
            let command = self.tick.run(&Arrival {
                sample,
                admitted,
                age_ns: None,
                period_s,
            });
            self.ep.send(command)?;
            self.tick.finish();
            if self.cfg.loop_.wait.notifies() {
                self.ep.notify()?;
            }
        }
        Ok(None)
    }

    /// Realtime: the pacer releases each tick, which answers the newest admitted sample
    /// (zero force once it is older than `max_sensor_age_ms`). Returns the plant's
    /// end-of-run sequence when that ended it.
    fn realtime(&mut self, stop: &AtomicBool) -> Result<Option<u64>, DaemonError> {
        let period_ns = self.cfg.loop_.period_ns();
        let start = now_ns();
        let mut pacer = Pacer::new(period_ns, self.cfg.loop_.overrun, start);
        let mut latest: Option<SensorSample> = None;
        let mut fresh_sequence: Option<u64> = None;
        while !stop.load(Ordering::Relaxed) {
            let previous_end = now_ns();
            let release = pacer.wait();
            self.tick.beat();
            if self.past_duration(start, release.wake_ns) {
                break;
            }
            self.tick.release(&release, pacer.missed, previous_end);
            let mut skipped = 0;
            let received = self.ep.receive_latest(&mut skipped)?;
            self.tick.skipped(skipped);
            if let Some(sample) = received {
                if sample.flags & sensor_flags::END_OF_RUN != 0 && self.cfg.loop_.exit_on_end_of_run
                {
                    return Ok(Some(sample.sequence));
                }
                if self.tick.admit(&sample, skipped) {
                    latest = Some(sample);
                }
            }
            let Some(sample) = latest else {
                if release.wake_ns - start > self.cfg.loop_.startup_timeout_ms * 1_000_000 {
                    return Err(DaemonError::NoPlant {
                        instance: self.cfg.instance.clone(),
                        timeout_ms: self.cfg.loop_.startup_timeout_ms,
                    });
                }
                continue;
            };
            // Every release from the first sample on is a tick and is measured.
            self.tick.measure_release(&release, period_ns);
            let age_ns = now_ns().saturating_sub(sample.timestamp_ns);
            let command = self.tick.run(&Arrival {
                sample,
                admitted: true,
                age_ns: Some(age_ns),
                period_s: release.interval_ns.unwrap_or(period_ns) as f64 * 1e-9,
            });
            self.ep.send(command)?;
            self.tick.finish();
            if let Some(offset) = self.cfg.loop_.phase_lock_offset_ns
                && age_ns <= self.cfg.loop_.max_sensor_age_ns
                && fresh_sequence != Some(sample.sequence)
            {
                fresh_sequence = Some(sample.sequence);
                pacer.shift(phase_correction(
                    release.scheduled_ns,
                    sample.timestamp_ns,
                    offset,
                    period_ns,
                ));
            }
        }
        Ok(None)
    }
}

/// What waiting for the next sample found.
enum Awaited {
    /// Samples arrived, every unread one drained.
    Samples(Drained<SensorSample>),
    /// The deadline passed first.
    Deadline,
    /// `stop` was set or the duration passed.
    Stopped,
}

impl Loop<'_> {
    /// Waits for the next sample until `deadline_ns`: blocked on the plant's wake-up, or,
    /// with a spin window `(from, until)`, asleep until `from`, spinning on the subscriber
    /// (the clock read every 64th turn) until `until`, and blocked on the wake-up after it:
    /// a sample that is late keeps no CPU busy.
    fn await_sample(
        &mut self,
        stop: &AtomicBool,
        start_ns: u64,
        deadline_ns: u64,
        spin_ns: Option<(u64, u64)>,
    ) -> Result<Awaited, DaemonError> {
        let mut spins = 0u32;
        let mut spinning = false;
        loop {
            if let Some(drained) = self.ep.drain()? {
                return Ok(Awaited::Samples(drained));
            }
            spins = spins.wrapping_add(1);
            if spinning && !spins.is_multiple_of(64) {
                std::hint::spin_loop();
                continue;
            }
            let now = now_ns();
            if now >= deadline_ns {
                return Ok(Awaited::Deadline);
            }
            if stop.load(Ordering::Relaxed) || self.past_duration(start_ns, now) {
                return Ok(Awaited::Stopped);
            }
            spinning = spin_ns.is_some_and(|(from, until)| (from..until).contains(&now));
            if spinning {
                continue;
            }
            // Short slices: the heartbeat moves and `stop` is seen while the plant is
            // silent.
            self.tick.beat();
            const SLICE_NS: u64 = 10_000_000;
            match spin_ns {
                // Before the window, asleep: the sample is not due yet.
                Some((from, _)) if now < from => {
                    sleep_until_ns(from.min(deadline_ns).min(now + SLICE_NS));
                }
                _ => self.ep.wait_until(deadline_ns.min(now + SLICE_NS))?,
            }
        }
    }

    /// Realtime, released by the sample: each new sensor sample releases a tick that
    /// computes at once and publishes its command. The timer is the deadline: with no
    /// sample within the period plus `max_sensor_age_ms` of the last one, a tick answers
    /// with the fail-safe command (stale, counted, the sensor fault latched), and again a
    /// period later while none comes, never in a burst. Blocked on the plant's wake-up, the
    /// loop polls the listener's descriptor with a high-resolution timeout: the deadline
    /// is a timer's, to the microsecond. Samples no tick answered, read unused behind a
    /// newer one or lost in a full buffer, are misses under the overrun policy: each one
    /// (`skip`), or one per tick that found any (`late`). Returns the plant's end-of-run sequence when that
    /// ended it.
    fn sample_released(&mut self, stop: &AtomicBool) -> Result<Option<u64>, DaemonError> {
        let l = &self.cfg.loop_;
        let period_ns = l.period_ns();
        let stale_after_ns = period_ns + l.max_sensor_age_ns;
        let (spin, margin_ns, overrun) = (l.wait == Wait::Spin, l.spin_margin_ns, l.overrun);
        let start = now_ns();
        let mut deadline = start + l.startup_timeout_ms * 1_000_000;
        let mut latest: Option<SensorSample> = None;
        let (mut previous_wake, mut previous_end, mut missed) = (None, start, 0u64);
        loop {
            // The next sample is due a period after the last; spin the margin either side.
            let spin_window = latest.filter(|_| spin).map(|s| {
                let due = s.timestamp_ns + period_ns;
                (due.saturating_sub(margin_ns), due + margin_ns)
            });
            let awaited = self.await_sample(stop, start, deadline, spin_window)?;
            let wake = now_ns();
            self.tick.beat();
            let interval_ns = previous_wake.map(|p| wake - p);
            let arrival = match awaited {
                Awaited::Stopped => return Ok(None),
                Awaited::Samples(Drained {
                    oldest,
                    newest: sample,
                    skipped,
                }) => {
                    self.tick.skipped(skipped);
                    if sample.flags & sensor_flags::END_OF_RUN != 0
                        && self.cfg.loop_.exit_on_end_of_run
                    {
                        return Ok(Some(sample.sequence));
                    }
                    // A refused sample releases nothing: the deadline stands.
                    if !self.tick.admit(&sample, skipped) {
                        continue;
                    }
                    // The first drain holds what the plant sent before the loop began:
                    // skipped, but no tick of the loop was late for them. Later, every
                    // sample this one came after unanswered is a miss, read unused or
                    // lost on the way (a stall longer than the subscriber's buffer).
                    let first = latest.is_none();
                    let unanswered = self.tick.passed_over();
                    let late = match overrun {
                        _ if first => 0,
                        Overrun::Skip => unanswered,
                        Overrun::Late => u64::from(unanswered > 0),
                    };
                    missed += late;
                    let release = Release {
                        scheduled_ns: oldest.timestamp_ns,
                        wake_ns: wake,
                        latency_ns: wake.saturating_sub(oldest.timestamp_ns),
                        interval_ns,
                        missed: late,
                    };
                    self.tick.release(&release, missed, previous_end);
                    if !first {
                        self.tick.measure_release(&release, period_ns);
                    }
                    latest = Some(sample);
                    deadline = sample.timestamp_ns + stale_after_ns;
                    Arrival {
                        sample,
                        admitted: true,
                        age_ns: Some(wake.saturating_sub(sample.timestamp_ns)),
                        period_s: self.tick.plant_period(&sample),
                    }
                }
                Awaited::Deadline => {
                    let Some(sample) = latest else {
                        return Err(DaemonError::NoPlant {
                            instance: self.cfg.instance.clone(),
                            timeout_ms: self.cfg.loop_.startup_timeout_ms,
                        });
                    };
                    let release = Release {
                        scheduled_ns: deadline,
                        wake_ns: wake,
                        latency_ns: wake.saturating_sub(deadline),
                        interval_ns,
                        missed: 0,
                    };
                    self.tick.release(&release, missed, previous_end);
                    deadline += period_ns;
                    if deadline <= wake {
                        deadline = wake + period_ns;
                    }
                    Arrival {
                        sample,
                        admitted: true,
                        age_ns: Some(wake.saturating_sub(sample.timestamp_ns)),
                        period_s: period_ns as f64 * 1e-9,
                    }
                }
            };
            previous_wake = Some(wake);
            let command = self.tick.run(&arrival);
            self.ep.send(command)?;
            self.tick.finish();
            previous_end = now_ns();
        }
    }
}

/// Phase lock: the shift that moves the releases toward `offset_ns` after the plant's
/// sample time, an eighth of the phase error per new sample (the error taken modulo the
/// period, into (-period/2, period/2]).
fn phase_correction(scheduled_ns: u64, sample_ns: u64, offset_ns: i64, period_ns: u64) -> i64 {
    let target = sample_ns as i64 + offset_ns;
    let p = period_ns as i64;
    let error = (scheduled_ns as i64 - target).rem_euclid(p);
    let error = if error > p / 2 { error - p } else { error };
    -error / 8
}

/// True when `cfg`'s duration has passed since `start_ns`.
fn past_duration(cfg: &DaemonConfig, start_ns: u64, now: u64) -> bool {
    cfg.loop_
        .duration_s
        .is_some_and(|d| now.saturating_sub(start_ns) as f64 * 1e-9 >= d)
}

/// The one-line `STATUS=` for systemd.
fn status_line(live: &Figures) -> String {
    let c = live.counted.load();
    format!(
        "ticks {}, misses {}, stale {}, invalid samples {}, model fault: {}",
        c.ticks,
        c.deadline_misses,
        c.stale_ticks,
        c.invalid_samples,
        live.model_fault()
            .map_or_else(|| "none".to_owned(), |e| e.to_string())
    )
}

/// The timer baseline: the realtime loop's pacing with no IPC and no model.
fn timer_baseline(cfg: &DaemonConfig, tick: &mut Tick, stop: &AtomicBool) {
    let period_ns = cfg.loop_.period_ns();
    let start = now_ns();
    let mut pacer = Pacer::new(period_ns, cfg.loop_.overrun, start);
    while !stop.load(Ordering::Relaxed) {
        let previous_end = now_ns();
        let release = pacer.wait();
        tick.beat();
        if past_duration(cfg, start, release.wake_ns) {
            break;
        }
        tick.release(&release, pacer.missed, previous_end);
        tick.measure_release(&release, period_ns);
        tick.idle();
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
    // One daemon per instance, decided before anything of the instance is touched.
    let lock =
        InstanceLock::take(&cfg.faults.state_dir, &cfg.instance).map_err(DaemonError::Busy)?;
    let crash = Arc::new(
        CrashMemory::open(lock, &cfg.faults.state_dir, &cfg.instance)
            .map_err(DaemonError::CrashMemory)?,
    );
    if let Err(e) = crash.record_ends() {
        tracing::warn!("crash memory: cannot record how this process ends: {e}");
    }
    // A quarantined configured model: PD only, the fault latched and saying why; never a
    // restart loop.
    let dirs = match cfg.dirs() {
        Ok(dirs) => dirs,
        Err(e) => {
            crash.ended_cleanly();
            return Err(PluginError::Files(e).into());
        }
    };
    let (model, quarantined) = match load_model(cfg, &dirs) {
        Ok(model) => (model, None),
        Err(PluginError::Preflight(e @ preflight::PreflightError::Gate { .. })) => {
            let why = format!("{e}; running PD only");
            tracing::error!("{why}");
            (None, Some(why))
        }
        Err(e) => {
            crash.ended_cleanly();
            return Err(e.into());
        }
    };
    crash.activate(
        model
            .as_ref()
            .map(|m| ActiveModel::of(m.instance.library(), 1, "config")),
    );
    let result = run_loaded(
        cfg,
        overrides,
        stop,
        reload,
        Boot {
            model,
            quarantined,
            dirs,
        },
        &crash,
    );
    // Every return is of the daemon's own making; only a death skips this.
    crash.ended_cleanly();
    result
}

/// What the start found: the configured model (or why it is quarantined), and the
/// directories of `[paths]`.
struct Boot {
    model: Option<Loaded>,
    quarantined: Option<String>,
    dirs: Dirs,
}

fn run_loaded(
    cfg: &DaemonConfig,
    overrides: &Overrides,
    stop: &AtomicBool,
    reload: &Arc<AtomicBool>,
    boot: Boot,
    crash: &Arc<CrashMemory>,
) -> Result<Summary, DaemonError> {
    let Boot {
        model,
        quarantined,
        dirs,
    } = boot;
    if cfg.loop_.mode != LoopMode::Timer {
        // Before the writer opens the feeds: what a dead predecessor left goes first.
        tribo_rt::cleanup::remove_stale_and_log(&cfg.instance);
    }
    let live = Arc::new(Figures::default());
    let (recorder, writer) = start_writer(cfg, &live)?;
    let window_ticks = (cfg.summary.window_s * cfg.loop_.rate_hz).round() as usize;
    let stats = Stats::new(window_ticks);

    // Each part started from here on is torn down by its `Drop`, in reverse order, when a
    // later step fails: the control thread, then the endpoint, then the writer.
    let ep = if cfg.loop_.mode == LoopMode::Timer {
        None
    } else {
        Some(DaemonEndpoint::open_daemon(&cfg.instance)?)
    };
    let (commands, command_queue) = rtrb::RingBuffer::new(control_plane::COMMAND_QUEUE);
    let (report_queue, reports) = rtrb::RingBuffer::new(control_plane::REPORT_QUEUE);
    let control = match &ep {
        None => None,
        Some(_) => Some(control_plane::start(control_plane::Start {
            cfg: cfg.clone(),
            overrides: overrides.clone(),
            library: model.as_ref().map(|m| m.instance.library().clone()),
            dirs,
            quarantined,
            crash: Arc::clone(crash),
            live: Arc::clone(&live),
            commands,
            reports,
            recording: writer.recording(),
            announce: writer.announcements(),
            reload: Arc::clone(reload),
        })?),
    };
    let controller = controller(cfg, model, report_queue);
    let tick = Tick::new(
        cfg,
        controller,
        Some(command_queue),
        recorder,
        stats,
        Arc::clone(&live),
    );
    let (result, loop_allocations, tick, granted) = supervised(cfg, stop, crash, &live, ep, tick);
    tribo_rt::process::expect_exit();
    if let Ok(Some(sequence)) = result {
        tracing::info!(sequence, "the plant finished its run");
    }
    let (mut stats, model_fault, dropped, slots) = tick.into_parts();
    stats.allocations.loop_allocations = loop_allocations.map(|a| a.tribo);
    stats.allocations.ipc_allocations = loop_allocations.map(|a| a.ipc);
    // Symbolised here, off the loop, which has ended.
    if let Some(first) = loop_allocations.and_then(|a| a.first) {
        tracing::warn!(
            allocations = loop_allocations.map_or(0, |a| a.tribo),
            "the control loop allocated; the first: {first}"
        );
        stats.allocations.first_loop_allocation = Some(first.to_string());
    }
    notify::stopping();
    if let Some(control) = control {
        control.finish();
    }
    // Off the loop, which has ended: what it held is destroyed here, its state saved.
    slots.into_iter().for_each(Slot::retire);
    live.publish(&stats);
    // A trace that could not be written mid-run costs rows, never the run: the summary
    // and the log say how many and why.
    let report = writer.finish(WRITER_TIMEOUT);
    stats.counters.lost_trace_rows = dropped + report.rows_lost;
    let mut summary = stats.summary(cfg.summary.window_s, model_fault);
    summary.realtime = granted;
    summary.trace_error = report.error;
    result?;
    Ok(summary)
}

/// The writer thread, with the trace files created and (unless a timer run, which has no
/// plant and no services) the observers' feeds.
fn start_writer(
    cfg: &DaemonConfig,
    live: &Arc<Figures>,
) -> Result<(writer::Recorder, writer::Writer), DaemonError> {
    writer::start(writer::Setup {
        path: cfg.trace.path.clone(),
        weights_path: cfg.trace.weights_path.clone(),
        live: Arc::clone(live),
        stats_path: cfg.summary.stats_path.clone(),
        capacity: cfg.trace.queue_rows,
        loop_cpu: cfg.realtime.cpu,
        feeds: (cfg.loop_.mode != LoopMode::Timer).then(|| cfg.instance.clone()),
        telemetry_rate_hz: cfg.telemetry.rate_hz,
        max_pause: if cfg.loop_.mode == LoopMode::Lockstep {
            writer::PAUSE_LOCKSTEP
        } else {
            writer::PAUSE_PACED
        },
    })
    .map_err(|source| DaemonError::Trace {
        path: cfg.trace.path.clone().unwrap_or_default(),
        source,
    })
}

/// The controller, with the configured model (generation 1) as the active one.
fn controller(
    cfg: &DaemonConfig,
    model: Option<Loaded>,
    reports: rtrb::Producer<crate::cycle::models::Report>,
) -> Controller {
    Controller::with_models(
        cfg.control,
        Models::new(
            model.map(|m| {
                let mut slot = Slot::new(m.instance, 1).saving_to(m.save_to);
                slot.served = true;
                slot
            }),
            Some(reports),
            cfg.swap.slew_ticks,
            cfg.swap.probation_ticks,
            cfg.swap.budget_ns,
        ),
    )
}

/// Runs the loop under the supervisor. The supervisor starts first, from this thread
/// before the loop takes its real-time settings: a thread inherits its creator's policy
/// and CPU, and one at the loop's priority on the loop's CPU would never run while the
/// loop does. The control and writer threads exist already. No endpoint: the timer
/// baseline.
fn supervised(
    cfg: &DaemonConfig,
    stop: &AtomicBool,
    crash: &Arc<CrashMemory>,
    live: &Arc<Figures>,
    ep: Option<DaemonEndpoint>,
    tick: Tick,
) -> Ended {
    let watch = supervisor::Watch {
        live,
        stop,
        stall: cfg.faults.loop_stall,
        crash: Some(crash),
        loop_cpu: cfg.realtime.cpu,
        status: status_line,
    };
    supervisor::supervise(watch, move || run_loop(cfg, ep, tick, stop))
}

/// What the loop thread hands back: how it ended, what it allocated, its tick state and
/// the real-time settings it was granted.
type Ended = (
    Result<Option<u64>, DaemonError>,
    Option<tribo_rt::audit::Allocations>,
    Tick,
    Vec<realtime::Granted>,
);

/// The loop thread: takes its real-time settings, says it is ready, and runs the
/// configured mode until it ends.
fn run_loop(
    cfg: &DaemonConfig,
    ep: Option<DaemonEndpoint>,
    tick: Tick,
    stop: &AtomicBool,
) -> Ended {
    let (_rt_guard, granted) = match realtime::apply(&cfg.realtime) {
        Ok(applied) => applied,
        Err(e) => return (Err(DaemonError::NotGranted(e)), None, tick, Vec::new()),
    };
    realtime::log_granted(&granted);
    tracing::info!(instance = %cfg.instance, mode = ?cfg.loop_.mode, release = ?cfg.loop_.release, rate_hz = cfg.loop_.rate_hz, "control loop starting");
    if let Some(watchdog) = notify::watchdog_interval()
        && cfg.faults.loop_stall >= watchdog
    {
        tracing::warn!(
            "[faults] loop_stall_ms = {} is not below the watchdog's {} ms: systemd will kill a stuck loop before the supervisor can name its model",
            cfg.faults.loop_stall.as_millis(),
            watchdog.as_millis()
        );
    }
    // Services exist and the real-time settings are in force: systemd may call it ready.
    notify::ready(&format!(
        "{:?} at {} Hz on instance {}",
        cfg.loop_.mode, cfg.loop_.rate_hz, cfg.instance
    ));
    tribo_rt::process::warn_on_exit(
        "tribod: the process is ending while its control loop runs: a library it loaded called exit(); the crash memory records whether a model call made it\n",
    );
    let mut tick = tick;
    // The audit covers the loop: not the real-time setup before it, nor the
    // endpoint's teardown after it.
    let audit = tribo_rt::audit::Scope::begin();
    match ep {
        None => {
            timer_baseline(cfg, &mut tick, stop);
            (Ok(None), audit.end(), tick, granted)
        }
        Some(ep) => {
            let mut mode = Loop {
                cfg,
                ep,
                tick,
                last_sequence: None,
            };
            let result = match (cfg.loop_.mode, cfg.loop_.release) {
                (LoopMode::Lockstep, _) => mode.lockstep(stop),
                (_, ReleasedBy::Sample) => mode.sample_released(stop),
                (_, ReleasedBy::Timer) => mode.realtime(stop),
            };
            (result, audit.end(), mode.tick, granted)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::phase_correction;

    #[test]
    fn phase_lock_moves_an_eighth_of_the_error_the_short_way() {
        // Release 80 us after the wanted phase: pull it 10 us earlier.
        assert_eq!(
            phase_correction(1_000_080_000, 1_000_000_000, 0, 1_000_000),
            -10_000
        );
        // 900 us late is 100 us early, modulo the period: push it 12.5 us later.
        assert_eq!(
            phase_correction(1_000_900_000, 1_000_000_000, 0, 1_000_000),
            12_500
        );
        // On phase (with the offset): no shift.
        assert_eq!(
            phase_correction(1_000_200_000, 1_000_000_000, 200_000, 1_000_000),
            0
        );
    }
}
