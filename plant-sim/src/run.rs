//! The plant as a process: the lockstep and realtime loops over iceoryx2.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tribo_protocol::clock::{now_ns, sleep_until_ns};
use tribo_protocol::ipc::{PlantEndpoint, TransferError};
use tribo_protocol::{OpenError, SensorSample, sensor_flags};

use crate::config::{Mode, PlantConfig};
use crate::sim::{Simulation, TraceRow};

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunSummary {
    /// Periods simulated.
    pub periods: u64,
    /// Periods with zero force because no fresh actuator sample had arrived (realtime).
    pub stale_periods: u64,
    /// Actuator samples with a non-finite force, replaced by zero force.
    pub invalid_commands: u64,
    /// Actuator samples that answered an older sensor sample or were overtaken.
    pub discarded_commands: u64,
    /// Realtime periods that started more than one period late.
    pub overruns: u64,
    /// True when a signal ended the run early.
    pub interrupted: bool,
}

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The services could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// Exchanging samples failed.
    #[error(transparent)]
    Transfer(#[from] TransferError),
    /// No daemon subscribed within the start-up timeout.
    #[error(
        "no daemon connected to instance {instance:?} within {timeout_ms} ms (is tribod running with the same [ipc] instance?)"
    )]
    NoDaemon {
        /// The instance prefix.
        instance: String,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// Lockstep: the daemon did not answer a sample in time.
    #[error("the daemon did not answer sensor sample {sequence} within {timeout_ms} ms")]
    AnswerTimeout {
        /// The unanswered sample.
        sequence: u64,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// The trace file could not be written.
    #[error("cannot write the trace {path}: {source}")]
    Trace {
        /// The trace path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

struct Trace {
    path: PathBuf,
    out: Option<BufWriter<File>>,
}

impl Trace {
    fn open(path: Option<&PathBuf>) -> Result<Self, RunError> {
        let Some(path) = path else {
            return Ok(Self {
                path: PathBuf::new(),
                out: None,
            });
        };
        let err = |source| RunError::Trace {
            path: path.clone(),
            source,
        };
        let mut out = BufWriter::with_capacity(1 << 20, File::create(path).map_err(err)?);
        writeln!(out, "{}", TraceRow::CSV_HEADER).map_err(err)?;
        Ok(Self {
            path: path.clone(),
            out: Some(out),
        })
    }

    fn row(&mut self, row: &TraceRow) -> Result<(), RunError> {
        if let Some(out) = &mut self.out {
            row.write_csv(out).map_err(|source| RunError::Trace {
                path: self.path.clone(),
                source,
            })?;
        }
        Ok(())
    }

    fn finish(mut self) -> Result<(), RunError> {
        if let Some(out) = &mut self.out {
            out.flush().map_err(|source| RunError::Trace {
                path: self.path.clone(),
                source,
            })?;
        }
        Ok(())
    }
}

fn wait_for_daemon(
    ep: &PlantEndpoint,
    cfg: &PlantConfig,
    stop: &AtomicBool,
) -> Result<bool, RunError> {
    let deadline = now_ns() + cfg.startup_timeout_ms * 1_000_000;
    while !ep.peer_connected() {
        if stop.load(Ordering::Relaxed) {
            return Ok(false);
        }
        if now_ns() > deadline {
            return Err(RunError::NoDaemon {
                instance: cfg.instance.clone(),
                timeout_ms: cfg.startup_timeout_ms,
            });
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(true)
}

fn end_of_run(ep: &PlantEndpoint, sim: &mut Simulation) -> Result<(), RunError> {
    let mut last = sim.measure(now_ns());
    last.flags |= sensor_flags::END_OF_RUN;
    ep.send(last)?;
    ep.notify()?;
    Ok(())
}

/// Runs the plant until its duration has passed or `stop` is set.
pub fn run(cfg: &PlantConfig, stop: &AtomicBool) -> Result<RunSummary, RunError> {
    let mut trace = Trace::open(cfg.trace_path.as_ref())?;
    let ep = PlantEndpoint::open_plant(&cfg.instance)?;
    let mut sim = cfg.simulation();
    let mut summary = RunSummary::default();
    if !wait_for_daemon(&ep, cfg, stop)? {
        summary.interrupted = true;
        return Ok(summary);
    }
    match cfg.mode {
        Mode::Lockstep => lockstep(cfg, &ep, &mut sim, &mut trace, &mut summary, stop)?,
        Mode::Realtime => realtime(cfg, &ep, &mut sim, &mut trace, &mut summary, stop)?,
    }
    end_of_run(&ep, &mut sim)?;
    trace.finish()?;
    Ok(summary)
}

fn lockstep(
    cfg: &PlantConfig,
    ep: &PlantEndpoint,
    sim: &mut Simulation,
    trace: &mut Trace,
    summary: &mut RunSummary,
    stop: &AtomicBool,
) -> Result<(), RunError> {
    for n in 0..cfg.steps {
        ep.send(sim.measure(now_ns()))?;
        ep.notify()?;
        let deadline = now_ns() + cfg.answer_timeout_ms * 1_000_000;
        let answer = 'wait: loop {
            while let Some(a) = ep.receive()? {
                if a.sensor_sequence == n {
                    break 'wait a;
                }
                summary.discarded_commands += 1;
            }
            if stop.load(Ordering::Relaxed) {
                summary.interrupted = true;
                return Ok(());
            }
            if now_ns() > deadline {
                return Err(RunError::AnswerTimeout {
                    sequence: n,
                    timeout_ms: cfg.answer_timeout_ms,
                });
            }
            // Short slices: a lost wake-up costs at most this much, and stop is seen.
            ep.wait(Duration::from_millis(10))?;
        };
        let force = if answer.force_n.is_finite() {
            answer.force_n
        } else {
            summary.invalid_commands += 1;
            0.0
        };
        trace.row(&sim.advance(force, false))?;
        summary.periods += 1;
    }
    Ok(())
}

fn realtime(
    cfg: &PlantConfig,
    ep: &PlantEndpoint,
    sim: &mut Simulation,
    trace: &mut Trace,
    summary: &mut RunSummary,
    stop: &AtomicBool,
) -> Result<(), RunError> {
    let period_ns = (cfg.period_s * 1e9).round() as u64;
    let publish = |sim: &mut Simulation, stale: bool| -> Result<(), TransferError> {
        let mut sample: SensorSample = sim.measure(now_ns());
        if stale {
            sample.flags |= sensor_flags::ACTUATOR_STALE;
        }
        ep.send(sample)
    };
    publish(sim, true)?;
    let mut next = now_ns();
    let mut held_force = 0.0;
    let mut last_fresh: Option<u64> = None;
    for n in 0..cfg.steps {
        if stop.load(Ordering::Relaxed) {
            summary.interrupted = true;
            return Ok(());
        }
        next += period_ns;
        sleep_until_ns(next);
        if now_ns() > next + period_ns {
            summary.overruns += 1;
        }
        if let Some(a) = ep.receive_latest(&mut summary.discarded_commands)? {
            if a.force_n.is_finite() {
                held_force = a.force_n;
                last_fresh = Some(n);
            } else {
                summary.invalid_commands += 1;
            }
        }
        let stale = last_fresh.is_none_or(|fresh| n - fresh >= cfg.stale_after_periods);
        let force = if stale {
            summary.stale_periods += 1;
            0.0
        } else {
            held_force
        };
        trace.row(&sim.advance(force, stale))?;
        summary.periods += 1;
        publish(sim, stale)?;
    }
    Ok(())
}
