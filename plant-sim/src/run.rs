//! The plant as a process: the lockstep and realtime loops over iceoryx2.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tribo_protocol::{LOCKSTEP_TIMED_EVERY, SensorSample, sensor_flags};
use tribo_rt::OpenError;
use tribo_rt::clock::{Pacer, now_ns};
use tribo_rt::ipc::{IpcError, PlantEndpoint};
use tribo_rt::stats::{Latency, Percentiles};

use crate::config::{Apply, Mode, PlantConfig, Wait};
use crate::sim::{Simulation, TraceRow};

/// What a run did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RunSummary {
    /// Periods simulated.
    pub periods: u64,
    /// Periods with zero force because no fresh actuator sample had arrived (realtime).
    pub stale_periods: u64,
    /// Actuator samples with a non-finite force, replaced by zero force.
    pub invalid_commands: u64,
    /// Actuator samples that answered an older sensor sample or were overtaken.
    pub discarded_commands: u64,
    /// Realtime releases missed under the overrun policy.
    pub overruns: u64,
    /// True when a signal ended the run early.
    pub interrupted: bool,
    /// Sensor timestamp to the arrival (lockstep), the read at the next release (realtime,
    /// `apply = "at_release"`) or the arrival and application (realtime, `apply =
    /// "on_arrival"`: sensor-to-actuator) of the actuator sample that answers it, ns.
    pub round_trip_ns: Percentiles,
    /// Realtime: when actuator samples were applied.
    pub apply: Option<Apply>,
    /// Realtime: wake-up latency of the plant's own loop, ns.
    pub wake_up_ns: Percentiles,
    /// Every recorded round trip (value ns, count).
    pub round_trip_recorded: Vec<(u64, u64)>,
    /// Real-time settings and whether each was granted.
    pub realtime: Vec<tribo_rt::realtime::Granted>,
    /// From the first sample sent to the last period stepped, s: the steady run, without
    /// the start-up (lockstep: `periods / run_s` is the steps per second).
    pub run_s: f64,
}

/// Histograms kept while running.
#[derive(Default)]
struct Histograms {
    round_trip: Latency,
    wake_up: Latency,
}

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The services could not be opened.
    #[error(transparent)]
    Open(#[from] OpenError),
    /// Exchanging samples failed.
    #[error(transparent)]
    Transfer(#[from] IpcError),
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
    /// A real-time setting was refused and `require_rt` is set.
    #[error(transparent)]
    NotGranted(#[from] tribo_rt::realtime::NotGranted),
    /// The trace file could not be written.
    #[error("cannot write the trace {path}: {source}")]
    Trace {
        /// The trace path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// The ground-truth trace: CSV, or MCAP (one channel, `/plant/truth`) for a path ending
/// in `.mcap`.
enum TraceOut {
    None,
    Csv(BufWriter<File>),
    Mcap(Box<tribo_rt::recording::McapFile>),
}

struct Trace {
    path: PathBuf,
    out: TraceOut,
}

impl Trace {
    fn open(path: Option<&PathBuf>) -> Result<Self, RunError> {
        let Some(path) = path else {
            return Ok(Self {
                path: PathBuf::new(),
                out: TraceOut::None,
            });
        };
        let err = |source| RunError::Trace {
            path: path.clone(),
            source,
        };
        let out = if tribo_rt::recording::is_mcap(path) {
            let schema = tribo_rt::recording::json_schema::<TraceRow>();
            let channel = tribo_rt::recording::Channel {
                topic: "/plant/truth",
                schema: "tribo.PlantTruth",
                json_schema: &schema,
            };
            TraceOut::Mcap(Box::new(
                tribo_rt::recording::McapFile::create(path, &[channel]).map_err(err)?,
            ))
        } else {
            let mut out = BufWriter::with_capacity(1 << 20, File::create(path).map_err(err)?);
            writeln!(out, "{}", TraceRow::CSV_HEADER).map_err(err)?;
            TraceOut::Csv(out)
        };
        Ok(Self {
            path: path.clone(),
            out,
        })
    }

    fn row(&mut self, row: &TraceRow) -> Result<(), RunError> {
        let written = match &mut self.out {
            TraceOut::None => Ok(()),
            TraceOut::Csv(out) => row.write_csv(out),
            TraceOut::Mcap(file) => file.write(
                0,
                tribo_rt::recording::plant_ns(row.time_s),
                tribo_rt::clock::now_ns(),
                row,
            ),
        };
        written.map_err(|source| RunError::Trace {
            path: self.path.clone(),
            source,
        })
    }

    fn finish(self) -> Result<(), RunError> {
        let finished = match self.out {
            TraceOut::None => Ok(()),
            TraceOut::Csv(mut out) => out.flush(),
            TraceOut::Mcap(file) => file.finish(),
        };
        finished.map_err(|source| RunError::Trace {
            path: self.path.clone(),
            source,
        })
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
    tribo_rt::cleanup::remove_stale_and_log(&cfg.instance);
    let ep = PlantEndpoint::open_plant(&cfg.instance)?;
    let mut sim = cfg.simulation();
    let mut summary = RunSummary::default();
    let (_rt_guard, granted) = tribo_rt::realtime::apply(&cfg.realtime)?;
    tribo_rt::realtime::log_granted(&granted);
    summary.realtime = granted;
    summary.apply = (cfg.mode == Mode::Realtime).then_some(cfg.apply);
    if !wait_for_daemon(&ep, cfg, stop)? {
        summary.interrupted = true;
        return Ok(summary);
    }
    let mut hist = Histograms::default();
    let started_ns = now_ns();
    let pace = match (cfg.mode, cfg.apply) {
        (Mode::Lockstep, _) => lockstep,
        (Mode::Realtime, Apply::AtRelease) => realtime,
        (Mode::Realtime, Apply::OnArrival | Apply::OnArrivalPolled) => realtime_on_arrival,
    };
    pace(
        cfg,
        &ep,
        &mut sim,
        &mut trace,
        &mut summary,
        &mut hist,
        stop,
    )?;
    summary.run_s = now_ns().saturating_sub(started_ns) as f64 * 1e-9;
    summary.round_trip_ns = hist.round_trip.percentiles();
    summary.round_trip_recorded = hist.round_trip.recorded();
    summary.wake_up_ns = hist.wake_up.percentiles();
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
    hist: &mut Histograms,
    stop: &AtomicBool,
) -> Result<(), RunError> {
    let mut last_row: Option<TraceRow> = None;
    let mut read_ns = 0;
    for n in 0..cfg.steps {
        // A timed sample reads the clock; the others carry that read plus their distance
        // from it (tribo_protocol::LOCKSTEP_TIMED_EVERY).
        let mut sample = sim.measure(0);
        let since_read = sample.sequence % LOCKSTEP_TIMED_EVERY;
        if since_read == 0 {
            read_ns = now_ns();
        }
        sample.timestamp_ns = read_ns + since_read;
        ep.send(sample)?;
        if cfg.wait.notifies() {
            ep.notify()?;
        }
        // The period just stepped is written while the daemon computes the next command:
        // off the round trip's critical path.
        if let Some(row) = last_row.take() {
            trace.row(&row)?;
        }
        let Some(answer) = answer_to(n, cfg, ep, summary, hist, stop)? else {
            summary.interrupted = true;
            break;
        };
        let force = if answer.force_n.is_finite() {
            answer.force_n
        } else {
            summary.invalid_commands += 1;
            0.0
        };
        last_row = Some(sim.advance(force, false));
        summary.periods += 1;
    }
    if let Some(row) = last_row {
        trace.row(&row)?;
    }
    Ok(())
}

/// Lockstep: waits for the daemon's answer to sample `n` (`None` when `stop` is set
/// first), counting the answers to older samples it passes over.
fn answer_to(
    n: u64,
    cfg: &PlantConfig,
    ep: &PlantEndpoint,
    summary: &mut RunSummary,
    hist: &mut Histograms,
    stop: &AtomicBool,
) -> Result<Option<tribo_protocol::ActuatorSample>, RunError> {
    let spinning = cfg.wait == Wait::Spin;
    let deadline = now_ns() + cfg.answer_timeout_ms * 1_000_000;
    let mut spins = 0u32;
    loop {
        while let Some(a) = ep.receive()? {
            if a.sensor_sequence == n {
                // Timed from a timed sample's clock read only.
                if a.sensor_sequence.is_multiple_of(LOCKSTEP_TIMED_EVERY) {
                    hist.round_trip
                        .record(now_ns().saturating_sub(a.sensor_timestamp_ns));
                }
                return Ok(Some(a));
            }
            summary.discarded_commands += 1;
        }
        spins = spins.wrapping_add(1);
        // Spinning checks the clock only now and then; blocking after every wait.
        if spinning && !spins.is_multiple_of(1024) {
            std::hint::spin_loop();
            continue;
        }
        if stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        if now_ns() > deadline {
            ep.log_failed_connections();
            return Err(RunError::AnswerTimeout {
                sequence: n,
                timeout_ms: cfg.answer_timeout_ms,
            });
        }
        // Short slices: a lost wake-up costs at most this much, and stop is seen.
        if !spinning {
            ep.wait(Duration::from_millis(10))?;
        }
    }
}

/// Realtime: publishes the sample of this instant (flagged when the actuator is stale) and
/// notifies it, as rig I/O should: a daemon released by the sample wakes on it
/// (docs/protocol.md). Returns its timestamp.
fn publish(ep: &PlantEndpoint, sim: &mut Simulation, stale: bool) -> Result<u64, IpcError> {
    let mut sample: SensorSample = sim.measure(now_ns());
    if stale {
        sample.flags |= sensor_flags::ACTUATOR_STALE;
    }
    ep.send(sample)?;
    ep.notify()?;
    Ok(sample.timestamp_ns)
}

fn realtime(
    cfg: &PlantConfig,
    ep: &PlantEndpoint,
    sim: &mut Simulation,
    trace: &mut Trace,
    summary: &mut RunSummary,
    hist: &mut Histograms,
    stop: &AtomicBool,
) -> Result<(), RunError> {
    let period_ns = (cfg.period_s * 1e9).round() as u64;
    publish(ep, sim, true)?;
    let mut pacer = Pacer::new(period_ns, cfg.overrun, now_ns());
    let mut held_force = 0.0;
    let mut last_fresh: Option<u64> = None;
    let mut last_answered: Option<u64> = None;
    for n in 0..cfg.steps {
        if stop.load(Ordering::Relaxed) {
            summary.interrupted = true;
            return Ok(());
        }
        let release = pacer.wait();
        summary.overruns = pacer.missed;
        hist.wake_up.record(release.latency_ns);
        if let Some(a) = ep.receive_latest(&mut summary.discarded_commands)? {
            if last_answered != Some(a.sensor_sequence) {
                last_answered = Some(a.sensor_sequence);
                hist.round_trip
                    .record(release.wake_ns.saturating_sub(a.sensor_timestamp_ns));
            }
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
        publish(ep, sim, stale)?;
    }
    Ok(())
}

/// The commands that arrived within one period, in order: (arrival ns, force N). A
/// period holds a few at most; past [`Arrivals::CAPACITY`] the newest replaces the last.
#[derive(Default)]
struct Arrivals {
    taken: [(u64, f64); Arrivals::CAPACITY],
    len: usize,
}

impl Arrivals {
    const CAPACITY: usize = 8;

    /// Takes a command's `force_n`, arrived at `at_ns`; false when the period was full and
    /// it replaced the newest one taken (which then never acted).
    fn push(&mut self, at_ns: u64, force_n: f64) -> bool {
        let room = self.len < Self::CAPACITY;
        let slot = self.len.min(Self::CAPACITY - 1);
        self.taken[slot] = (at_ns, force_n);
        self.len = slot + 1;
        room
    }

    /// The switches of a period that started at `start_ns`: (seconds into it, force).
    fn switches(&self, start_ns: u64) -> impl Iterator<Item = (f64, f64)> + Clone + '_ {
        self.taken[..self.len]
            .iter()
            .map(move |&(at, f)| (at.saturating_sub(start_ns) as f64 * 1e-9, f))
    }

    fn last_force(&self) -> Option<f64> {
        self.taken[..self.len].last().map(|&(_, f)| f)
    }
}

/// Realtime, `apply = "on_arrival"` or `"on_arrival_polled"`: each release steps the
/// period that just ended, applying every command from the instant it arrived, records
/// each one's sensor-to-actuator time (whichever sample it answers), then publishes the
/// sample of that instant. Allocates nothing.
fn realtime_on_arrival(
    cfg: &PlantConfig,
    ep: &PlantEndpoint,
    sim: &mut Simulation,
    trace: &mut Trace,
    summary: &mut RunSummary,
    hist: &mut Histograms,
    stop: &AtomicBool,
) -> Result<(), RunError> {
    let polled = cfg.apply == Apply::OnArrivalPolled;
    let period_ns = (cfg.period_s * 1e9).round() as u64;
    let mut pacer = Pacer::new(period_ns, cfg.overrun, now_ns());
    let mut published_ns = publish(ep, sim, true)?;
    let mut next_release = pacer.next_release_ns();
    let mut held_force = 0.0;
    let mut last_fresh: Option<u64> = None;
    for n in 0..cfg.steps {
        if stop.load(Ordering::Relaxed) {
            summary.interrupted = true;
            return Ok(());
        }
        let mut arrivals = Arrivals::default();
        let mut take = |a: tribo_protocol::ActuatorSample, at_ns: u64| {
            hist.round_trip
                .record(at_ns.saturating_sub(a.sensor_timestamp_ns));
            if !a.force_n.is_finite() {
                summary.invalid_commands += 1;
            } else if !arrivals.push(at_ns, a.force_n) {
                summary.discarded_commands += 1;
            }
        };
        if polled {
            while now_ns() < next_release {
                match ep.receive()? {
                    Some(a) => take(a, now_ns()),
                    None => std::hint::spin_loop(),
                }
            }
        }
        let release = pacer.wait();
        summary.overruns = pacer.missed;
        hist.wake_up.record(release.latency_ns);
        next_release = pacer.next_release_ns();
        while let Some(a) = ep.receive()? {
            let at_ns = if polled {
                now_ns()
            } else {
                a.send_timestamp_ns
            };
            take(a, at_ns);
        }
        if arrivals.len > 0 {
            last_fresh = Some(n);
        }
        let stale = last_fresh.is_none_or(|fresh| n - fresh >= cfg.stale_after_periods);
        let row = if stale {
            summary.stale_periods += 1;
            held_force = 0.0;
            sim.advance(0.0, true)
        } else {
            let row = sim.advance_switching(held_force, arrivals.switches(published_ns), false);
            held_force = arrivals.last_force().unwrap_or(held_force);
            row
        };
        trace.row(&row)?;
        summary.periods += 1;
        published_ns = publish(ep, sim, stale)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_period_keeps_its_first_commands_and_the_newest() {
        let mut arrivals = Arrivals::default();
        for k in 0..Arrivals::CAPACITY as u64 {
            assert!(arrivals.push(1_000 + k, k as f64));
        }
        assert!(!arrivals.push(9_000, 99.0));
        let switches: Vec<(f64, f64)> = arrivals.switches(1_000).collect();
        assert_eq!(switches.len(), Arrivals::CAPACITY);
        assert_eq!(switches[0], (0.0, 0.0));
        let (at_s, force) = *switches.last().unwrap();
        assert!(
            (at_s - 8e-6).abs() < 1e-15 && force == 99.0,
            "{at_s} {force}"
        );
        assert_eq!(arrivals.last_force(), Some(99.0));
        // An arrival before the period began counts from its start.
        assert_eq!(arrivals.switches(5_000).next(), Some((0.0, 0.0)));
    }
}
