//! Getting records off the real-time thread: a lock-free single-producer queue of fixed-size
//! rows and events, drained by a writer thread that does the file I/O and the logging.
//!
//! The control tick only pushes into preallocated ring buffers (`rtrb`); when a queue is
//! full the row is dropped and counted, never waited for.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use tribo_plugin_api::host::EstimateError;

use crate::metrics::Live;

/// One row of the daemon's trace.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRecord {
    /// Plant time of the sample used, s.
    pub time_s: f64,
    /// Measured position, m.
    pub position_m: f64,
    /// Measured velocity, m/s.
    pub velocity_m_per_s: f64,
    /// Position error, m.
    pub error_m: f64,
    /// Commanded force, N.
    pub force_n: f64,
    /// Friction estimate, N.
    pub estimate_n: f64,
    /// Belt speed of the sample, m/s.
    pub belt_speed_m_per_s: f64,
    /// Force-sensor reading of the sample, N (NaN without one).
    pub measured_friction_n: f64,
    /// Sequence of the sensor sample used.
    pub sensor_sequence: u64,
    /// Actuator flags.
    pub flags: u32,
    /// Generation of the model instance that made the estimate (0: none).
    pub model_generation: u64,
}

impl TraceRecord {
    /// CSV header matching [`TraceRecord::write_csv`].
    pub const CSV_HEADER: &'static str = "time_s,position_m,velocity_m_per_s,error_m,force_n,friction_estimate_n,belt_speed_m_per_s,measured_friction_n,sensor_sequence,flags,model_generation";

    /// Writes the row as CSV (shortest round-trip float formatting).
    pub fn write_csv(&self, w: &mut impl Write) -> std::io::Result<()> {
        writeln!(
            w,
            "{},{},{},{},{},{},{},{},{},{},{}",
            self.time_s,
            self.position_m,
            self.velocity_m_per_s,
            self.error_m,
            self.force_n,
            self.estimate_n,
            self.belt_speed_m_per_s,
            self.measured_friction_n,
            self.sensor_sequence,
            self.flags,
            self.model_generation
        )
    }
}

/// Most model values (weights) one [`WeightsRecord`] holds.
pub const MAX_WEIGHTS: usize = 128;

/// A snapshot of the model's internal values (for the neuro-fuzzy model: its weights).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WeightsRecord {
    /// Plant time, s.
    pub time_s: f64,
    /// How many of `values` are valid.
    pub len: usize,
    /// The values.
    pub values: [f64; MAX_WEIGHTS],
}

/// Something the operator must hear about, raised on the real-time thread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// The friction model failed; the loop runs PD only from this tick on.
    ModelFault {
        /// Tick number.
        tick: u64,
        /// How it failed.
        kind: EstimateError,
    },
    /// Realtime: the newest sensor sample is older than allowed; force is zero.
    SensorStale {
        /// Tick number.
        tick: u64,
    },
    /// Realtime: fresh sensor samples again.
    SensorRecovered {
        /// Tick number.
        tick: u64,
    },
    /// A sensor sample was refused (the first of a run of refusals).
    InvalidSample {
        /// Sequence of the refused sample.
        sequence: u64,
        /// Why.
        kind: crate::samples::Refusal,
    },
    /// The sensor sequence went back while time advanced: a new plant run.
    PlantRestarted {
        /// The new run's first sequence seen.
        sequence: u64,
    },
}

/// The real-time side: pushes rows and events, never blocks. Rows are always pushed, so
/// that `triboctl record start` can begin a recording at any time.
pub struct Recorder {
    rows: rtrb::Producer<TraceRecord>,
    weights: Option<rtrb::Producer<WeightsRecord>>,
    events: rtrb::Producer<Event>,
    /// Rows lost to a full queue.
    pub dropped_rows: u64,
    /// Events lost to a full queue.
    pub dropped_events: u64,
    /// Rows the writer gave up (a file that could not be written).
    lost: Arc<AtomicU64>,
}

impl Recorder {
    /// Queues a trace row.
    pub fn row(&mut self, record: TraceRecord) {
        if self.rows.push(record).is_err() {
            self.dropped_rows += 1;
        }
    }

    /// Trace rows lost so far: dropped from a full queue, or given up by the writer.
    pub fn lost_rows(&self) -> u64 {
        self.dropped_rows + self.lost.load(Ordering::Relaxed)
    }

    /// True when weight snapshots are recorded.
    pub fn records_weights(&self) -> bool {
        self.weights.is_some()
    }

    /// Queues a weight snapshot (if recording them).
    pub fn weights(&mut self, record: &WeightsRecord) {
        if let Some(weights) = &mut self.weights
            && weights.push(*record).is_err()
        {
            self.dropped_rows += 1;
        }
    }

    /// Queues an event.
    pub fn event(&mut self, event: Event) {
        if self.events.push(event).is_err() {
            self.dropped_events += 1;
        }
    }
}

/// What the writer thread did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct WriterReport {
    /// Trace rows written.
    pub rows_written: u64,
    /// Trace rows given up because the file could not be written.
    pub rows_lost: u64,
    /// The first write error, if any.
    pub error: Option<String>,
}

/// The writer thread.
pub struct Writer {
    done: Arc<AtomicBool>,
    report: std::sync::mpsc::Receiver<WriterReport>,
    path: Option<PathBuf>,
    control: std::sync::mpsc::Sender<Recording>,
}

/// `record start|stop`, sent to the writer thread; the answer comes back on `reply`.
#[derive(Debug)]
pub enum Recording {
    /// Start writing the trace to `path` (created, or truncated).
    Start {
        /// The file.
        path: PathBuf,
        /// Ok, or why not.
        reply: std::sync::mpsc::Sender<Result<(), String>>,
    },
    /// Stop the current recording; the answer gives its path and rows written.
    Stop {
        /// Ok((path, rows)), or why not.
        reply: std::sync::mpsc::Sender<Result<(PathBuf, u64), String>>,
    },
}

/// The trace file being written.
struct TraceFile {
    path: PathBuf,
    out: BufWriter<File>,
    rows: u64,
}

impl TraceFile {
    fn create(path: PathBuf) -> std::io::Result<Self> {
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&path)?);
        writeln!(out, "{}", TraceRecord::CSV_HEADER)?;
        Ok(Self { path, out, rows: 0 })
    }
}

fn handle_recording(request: Recording, trace: &mut Option<TraceFile>) {
    match request {
        Recording::Start { path, reply } => {
            let result = match trace {
                Some(t) => Err(format!(
                    "already recording to {}; record stop first",
                    t.path.display()
                )),
                None => TraceFile::create(path.clone())
                    .map(|t| {
                        tracing::info!(path = %path.display(), "recording the trace");
                        *trace = Some(t);
                    })
                    .map_err(|e| format!("cannot create {}: {e}", path.display())),
            };
            let _ = reply.send(result);
        }
        Recording::Stop { reply } => {
            let result = match trace.take() {
                None => Err("no recording is running".to_owned()),
                Some(mut t) => match t.out.flush() {
                    Ok(()) => {
                        tracing::info!(path = %t.path.display(), rows = t.rows, "recording stopped");
                        Ok((t.path, t.rows))
                    }
                    Err(e) => Err(format!("flushing {}: {e}", t.path.display())),
                },
            };
            let _ = reply.send(result);
        }
    }
}

/// Starts the writer thread, kept off `loop_cpu` when given; the trace files are created
/// before this returns, so a bad path fails start-up rather than the run.
pub fn start(
    path: Option<PathBuf>,
    weights_path: Option<PathBuf>,
    live_stats: Option<(PathBuf, Arc<Live>)>,
    capacity: usize,
    loop_cpu: Option<usize>,
) -> std::io::Result<(Recorder, Writer)> {
    let mut trace = match &path {
        Some(p) => Some(TraceFile::create(p.clone())?),
        None => None,
    };
    let (control, control_rx) = std::sync::mpsc::channel::<Recording>();
    let mut weights_out = match &weights_path {
        Some(p) => Some(BufWriter::with_capacity(1 << 18, File::create(p)?)),
        None => None,
    };
    let (weights_tx, mut weights_rx) = rtrb::RingBuffer::<WeightsRecord>::new(1024);
    let mut weights_header = false;
    let (row_tx, mut row_rx) = rtrb::RingBuffer::<TraceRecord>::new(capacity);
    let (event_tx, mut event_rx) = rtrb::RingBuffer::<Event>::new(256);
    let done = Arc::new(AtomicBool::new(false));
    let done_flag = Arc::clone(&done);
    let lost = Arc::new(AtomicU64::new(0));
    let thread_lost = Arc::clone(&lost);
    let (report_tx, report_rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("tribod-writer".into())
        .spawn(move || {
            if let Some(cpu) = loop_cpu
                && let Err(e) = tribo_rt::realtime::avoid_cpu(cpu)
            {
                tracing::warn!("trace writer: cannot keep off the loop's CPU {cpu}: {e}");
            }
            let mut report = WriterReport::default();
            // A file that failed is given up: its rows are counted as lost from then on,
            // and the loop never notices (full disk, removed medium).
            let mut broken = false;
            let fail = |what: &str, e: std::io::Error, report: &mut WriterReport| {
                let message = format!("cannot write {what}: {e}; its rows are lost from now on");
                tracing::error!("{message}");
                report.error.get_or_insert(message);
            };
            let mut last_stats = std::time::Instant::now();
            loop {
                if let Some((stats_path, live)) = &live_stats
                    && last_stats.elapsed() >= Duration::from_secs(1)
                {
                    last_stats = std::time::Instant::now();
                    write_atomically(stats_path, &live.to_json());
                }
                // Read `done` before draining so nothing pushed before it was set is missed.
                let finishing = done_flag.load(Ordering::Acquire);
                while let Ok(event) = event_rx.pop() {
                    log_event(event);
                }
                while let Ok(request) = control_rx.try_recv() {
                    if matches!(request, Recording::Start { .. }) {
                        broken = false;
                    }
                    handle_recording(request, &mut trace);
                }
                while let Ok(r) = row_rx.pop() {
                    match &mut trace {
                        Some(t) => match r.write_csv(&mut t.out) {
                            Ok(()) => {
                                t.rows += 1;
                                report.rows_written += 1;
                            }
                            Err(e) => {
                                let what = format!("the trace {}", t.path.display());
                                fail(&what, e, &mut report);
                                trace = None;
                                broken = true;
                                thread_lost.fetch_add(1, Ordering::Relaxed);
                            }
                        },
                        None if broken => {
                            thread_lost.fetch_add(1, Ordering::Relaxed);
                        }
                        None => {}
                    }
                }
                while let Ok(r) = weights_rx.pop() {
                    if let Some(w) = &mut weights_out
                        && let Err(e) = write_weights(w, &r, &mut weights_header)
                    {
                        fail("the weights file", e, &mut report);
                        weights_out = None;
                    }
                }
                if finishing {
                    if let Some((stats_path, live)) = &live_stats {
                        write_atomically(stats_path, &live.to_json());
                    }
                    if let Some(t) = &mut trace
                        && let Err(e) = t.out.flush()
                    {
                        let what = format!("the trace {}", t.path.display());
                        fail(&what, e, &mut report);
                    }
                    if let Some(w) = &mut weights_out
                        && let Err(e) = w.flush()
                    {
                        fail("the weights file", e, &mut report);
                    }
                    report.rows_lost = thread_lost.load(Ordering::Relaxed);
                    let _ = report_tx.send(report);
                    return;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        })?;
    Ok((
        Recorder {
            rows: row_tx,
            weights: weights_path.is_some().then_some(weights_tx),
            events: event_tx,
            dropped_rows: 0,
            dropped_events: 0,
            lost: Arc::clone(&lost),
        },
        Writer {
            done,
            report: report_rx,
            path,
            control,
        },
    ))
}

fn write_weights(
    w: &mut BufWriter<File>,
    r: &WeightsRecord,
    header: &mut bool,
) -> std::io::Result<()> {
    if !*header {
        write!(w, "time_s")?;
        for l in 0..r.len {
            write!(w, ",theta_{l}")?;
        }
        writeln!(w)?;
        *header = true;
    }
    write!(w, "{}", r.time_s)?;
    for v in &r.values[..r.len] {
        write!(w, ",{v}")?;
    }
    writeln!(w)
}

/// Replaces `path` by writing a sibling and renaming it, so a reader never sees half a
/// file. A failure is logged, not fatal: the loop must not depend on the stats file.
fn write_atomically(path: &std::path::Path, text: &str) {
    let tmp = path.with_extension("tmp");
    if let Err(e) = std::fs::write(&tmp, text).and_then(|()| std::fs::rename(&tmp, path)) {
        tracing::warn!(path = %path.display(), "cannot write the stats file: {e}");
    }
}

fn log_event(event: Event) {
    match event {
        Event::ModelFault { tick, kind } => {
            tracing::error!(
                tick,
                "friction model failed ({kind}); PD only until `triboctl fault reset` or a swap"
            )
        }
        Event::SensorStale { tick } => {
            tracing::error!(
                tick,
                "sensor samples are stale: sensor fault latched, commanding zero force"
            )
        }
        Event::SensorRecovered { tick } => {
            tracing::info!(tick, "sensor samples are fresh again: sensor fault cleared")
        }
        Event::InvalidSample { sequence, kind } => {
            tracing::warn!(
                sequence,
                "refusing sensor samples: {} (counted by kind in stats)",
                kind.name()
            )
        }
        Event::PlantRestarted { sequence } => {
            tracing::warn!(
                sequence,
                "the sensor sequence started over: a new plant run"
            )
        }
    }
}

impl Writer {
    /// The channel for `record start|stop`.
    pub fn recording(&self) -> std::sync::mpsc::Sender<Recording> {
        self.control.clone()
    }

    /// Drains what is queued, flushes and stops the thread, waiting at most `timeout`: a
    /// writer stuck in a blocked file is left behind (it goes with the process), and the
    /// report says so.
    pub fn finish(self, timeout: Duration) -> WriterReport {
        self.done.store(true, Ordering::Release);
        match self.report.recv_timeout(timeout) {
            Ok(report) => report,
            Err(_) => WriterReport {
                rows_written: 0,
                rows_lost: 0,
                error: Some(format!(
                    "the trace writer for {:?} did not finish within {timeout:?} (a blocked file?); rows still queued are lost",
                    self.path
                )),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trace_row_has_a_value_for_every_header_column() {
        let record = TraceRecord {
            time_s: 0.5,
            position_m: 1e-3,
            velocity_m_per_s: 0.1,
            error_m: 1e-3,
            force_n: -2.0,
            estimate_n: 3.9,
            belt_speed_m_per_s: 0.3,
            measured_friction_n: f64::NAN,
            sensor_sequence: 7,
            flags: 1,
            model_generation: 2,
        };
        let mut out = Vec::new();
        record.write_csv(&mut out).unwrap();
        let row = String::from_utf8(out).unwrap();
        assert_eq!(
            row.trim_end().split(',').count(),
            TraceRecord::CSV_HEADER.split(',').count()
        );
        assert_eq!(row, "0.5,0.001,0.1,0.001,-2,3.9,0.3,NaN,7,1,2\n");
    }
}
