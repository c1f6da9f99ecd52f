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
use tribo_protocol::{EventSample, TelemetrySample, WeightsSample};
use tribo_rt::feed::FeedPublisher;
use tribo_rt::recording::message;
use tribo_rt::recording::{Channel, McapFile};

use crate::cycle::figures::Figures;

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
    /// The tick's number (the actuator sample's sequence).
    pub tick: u64,
    /// `CLOCK_MONOTONIC` time the actuator sample was sent, ns.
    pub sent_ns: u64,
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

impl TraceRecord {
    /// The row as the recordings and the live view show it.
    pub fn telemetry(&self) -> message::Telemetry {
        message::Telemetry {
            time_s: self.time_s,
            position_m: self.position_m,
            velocity_m_per_s: self.velocity_m_per_s,
            error_m: self.error_m,
            force_n: self.force_n,
            estimate_n: self.estimate_n,
            measured_friction_n: self.measured_friction_n,
            belt_speed_m_per_s: self.belt_speed_m_per_s,
            sensor_sequence: self.sensor_sequence,
            tick: self.tick,
            model_generation: self.model_generation,
            flags: self.flags,
        }
    }
}

/// Most model values (weights) one [`WeightsRecord`] holds: what the weights feed carries.
pub const MAX_WEIGHTS: usize = tribo_protocol::WEIGHTS_VALUES;

/// A snapshot of the model's internal values (for the neuro-fuzzy model: its weights).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WeightsRecord {
    /// Plant time, s.
    pub time_s: f64,
    /// Generation of the model the values are of.
    pub model_generation: u64,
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
        kind: crate::cycle::samples::SampleRefusal,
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
    announce: std::sync::mpsc::Sender<EventSample>,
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

/// What a trace file is written as: CSV, or MCAP for a path ending in `.mcap`.
enum TraceOut {
    Csv(BufWriter<File>),
    Mcap(Box<McapFile>),
}

/// The MCAP channels of the daemon's trace, in [`McapFile::write`]'s order: the messages
/// the live view shows too ([`message`]), under `/tribo/<leaf>`.
mod channel {
    pub const TELEMETRY: usize = 0;
    pub const EVENTS: usize = 1;
    pub const WEIGHTS: usize = 2;
    pub const LOG: usize = 3;
}

fn mcap_channels() -> [(String, String, &'static str); 4] {
    message::all().map(|(leaf, schema, json)| (json, format!("/tribo/{leaf}"), schema))
}

/// The trace file being written.
struct TraceFile {
    path: PathBuf,
    out: TraceOut,
    rows: u64,
    /// Plant time of the newest row, s: what an event is logged at.
    time_s: f64,
}

impl TraceFile {
    fn create(path: PathBuf) -> std::io::Result<Self> {
        let file = File::create(&path)?;
        Self::in_file(path, file)
    }

    /// A recording (`record start`): a new file, never one that exists.
    fn create_new(path: PathBuf) -> std::io::Result<Self> {
        let file = crate::files::create_new(&path)?;
        Self::in_file(path, file)
    }

    fn in_file(path: PathBuf, file: File) -> std::io::Result<Self> {
        let out = if tribo_rt::recording::is_mcap(&path) {
            let channels = mcap_channels();
            let list: Vec<Channel> = channels
                .iter()
                .map(|(json_schema, topic, schema)| Channel {
                    topic,
                    schema,
                    json_schema,
                })
                .collect();
            TraceOut::Mcap(Box::new(McapFile::in_file(file, &list)?))
        } else {
            let mut out = BufWriter::with_capacity(1 << 20, file);
            writeln!(out, "{}", TraceRecord::CSV_HEADER)?;
            TraceOut::Csv(out)
        };
        Ok(Self {
            path,
            out,
            rows: 0,
            time_s: 0.0,
        })
    }

    fn row(&mut self, r: &TraceRecord) -> std::io::Result<()> {
        self.time_s = r.time_s;
        match &mut self.out {
            TraceOut::Csv(out) => r.write_csv(out)?,
            TraceOut::Mcap(file) => file.write(
                channel::TELEMETRY,
                tribo_rt::recording::plant_ns(r.time_s),
                r.sent_ns,
                &r.telemetry(),
            )?,
        }
        self.rows += 1;
        Ok(())
    }

    fn weights(&mut self, r: &WeightsRecord) -> std::io::Result<()> {
        if let TraceOut::Mcap(file) = &mut self.out {
            let at = tribo_rt::recording::plant_ns(r.time_s);
            file.write(
                channel::WEIGHTS,
                at,
                tribo_rt::clock::now_ns(),
                &message::Weights {
                    time_s: r.time_s,
                    model_generation: r.model_generation,
                    weights: &r.values[..r.len],
                },
            )?;
        }
        Ok(())
    }

    fn event(&mut self, e: &EventSample) -> std::io::Result<()> {
        if let TraceOut::Mcap(file) = &mut self.out {
            let at = tribo_rt::recording::plant_ns(self.time_s);
            file.write(channel::EVENTS, at, e.timestamp_ns, &message::Event::of(e))?;
            file.write(
                channel::LOG,
                at,
                e.timestamp_ns,
                &message::Log::of(e, "tribod", at),
            )?;
        }
        Ok(())
    }

    /// Flushes a CSV file; writes an MCAP file's summary and footer.
    fn finish(self) -> std::io::Result<()> {
        match self.out {
            TraceOut::Csv(mut out) => out.flush(),
            TraceOut::Mcap(file) => file.finish(),
        }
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
                None => TraceFile::create_new(path.clone())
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
                Some(t) => {
                    let (path, rows) = (t.path.clone(), t.rows);
                    match t.finish() {
                        Ok(()) => {
                            tracing::info!(path = %path.display(), rows, "recording stopped");
                            Ok((path, rows))
                        }
                        Err(e) => Err(format!("finishing {}: {e}", path.display())),
                    }
                }
            };
            let _ = reply.send(result);
        }
    }
}

/// What the writer thread writes and publishes.
pub struct Setup {
    /// The trace file, if any.
    pub path: Option<PathBuf>,
    /// The weights file, if any.
    pub weights_path: Option<PathBuf>,
    /// The loop's figures.
    pub live: Arc<Figures>,
    /// Where the figures are rewritten every second, if anywhere.
    pub stats_path: Option<PathBuf>,
    /// Capacity of the trace queue, rows.
    pub capacity: usize,
    /// The loop's CPU, which the writer keeps off.
    pub loop_cpu: Option<usize>,
    /// The instance whose feeds (telemetry, events) the writer publishes; none: no feeds.
    pub feeds: Option<String>,
    /// Telemetry samples per second of plant time (0: none).
    pub telemetry_rate_hz: f64,
    /// The writer's longest pause between passes: [`PAUSE_PACED`] or [`PAUSE_LOCKSTEP`].
    pub max_pause: Duration,
}

impl Setup {
    /// A writer of no files and no feeds, with a trace queue of `capacity` rows.
    pub fn quiet(capacity: usize) -> Self {
        Self {
            path: None,
            weights_path: None,
            live: Arc::new(Figures::default()),
            stats_path: None,
            capacity,
            loop_cpu: None,
            feeds: None,
            telemetry_rate_hz: 0.0,
            max_pause: PAUSE_PACED,
        }
    }
}

/// Starts the writer thread, kept off `loop_cpu` when given; the trace files are created
/// before this returns, so a bad path fails start-up rather than the run.
pub fn start(setup: Setup) -> std::io::Result<(Recorder, Writer)> {
    let Setup {
        path,
        weights_path,
        live,
        stats_path,
        capacity,
        loop_cpu,
        feeds,
        telemetry_rate_hz,
        max_pause,
    } = setup;
    let has_feeds = feeds.is_some();
    let (announce, announced) = std::sync::mpsc::channel::<EventSample>();
    let (control, requests) = std::sync::mpsc::channel::<Recording>();
    let (weights_tx, weights) = rtrb::RingBuffer::<WeightsRecord>::new(1024);
    let (row_tx, rows) = rtrb::RingBuffer::<TraceRecord>::new(capacity);
    let (event_tx, events) = rtrb::RingBuffer::<Event>::new(256);
    let done = Arc::new(AtomicBool::new(false));
    let lost = Arc::new(AtomicU64::new(0));
    let (report_tx, report_rx) = std::sync::mpsc::channel();
    let trace = path
        .as_ref()
        .map(|p| TraceFile::create(p.clone()))
        .transpose()?;
    let weights_out = weights_path
        .as_ref()
        .map(|p| File::create(p).map(|f| BufWriter::with_capacity(1 << 18, f)))
        .transpose()?;
    let (thread_done, thread_lost) = (Arc::clone(&done), Arc::clone(&lost));
    std::thread::Builder::new()
        .name("tribod-writer".into())
        .spawn(move || {
            if let Err(e) = tribo_rt::realtime::housekeeping_thread(loop_cpu) {
                tracing::warn!("trace writer: cannot run as a housekeeping thread: {e}");
            }
            // The feeds' ports live on this thread: iceoryx2 ports are not shared.
            let thread = WriterThread {
                max_pause,
                trace,
                weights_out,
                weights_header: false,
                live_stats: stats_path.map(|p| (p, Arc::clone(&live))),
                feeds: feeds.and_then(|instance| Feeds::open(&instance, telemetry_rate_hz, live)),
                rows,
                weights,
                events,
                announced,
                requests,
                done: thread_done,
                lost: thread_lost,
                broken: false,
                report: WriterReport::default(),
            };
            let _ = report_tx.send(thread.run());
        })?;
    Ok((
        Recorder {
            rows: row_tx,
            // An MCAP trace and the weights feed take snapshots too.
            weights: (weights_path.is_some()
                || path.as_deref().is_some_and(tribo_rt::recording::is_mcap)
                || (has_feeds && telemetry_rate_hz > 0.0))
                .then_some(weights_tx),
            events: event_tx,
            dropped_rows: 0,
            dropped_events: 0,
            lost,
        },
        Writer {
            done,
            report: report_rx,
            path,
            control,
            announce,
        },
    ))
}

/// The writer's longest pause in a paced loop: what the live feeds' latency allows
/// (`docs/performance.md`, the bridge's telemetry latency).
pub const PAUSE_PACED: Duration = Duration::from_millis(2);
/// ... and in lockstep, where plant time runs hundreds of times faster than the wall's
/// and nobody watches the feeds live: what an event waits at most to be logged.
pub const PAUSE_LOCKSTEP: Duration = Duration::from_millis(10);
/// Its shortest.
const PAUSE_MIN: Duration = Duration::from_millis(1);

/// How long the writer pauses after a pass: as long as its queues take to fill a quarter
/// at the rate they filled during the last pause (`slept`), from 1 ms to `max`. Each
/// wake-up preempts whatever runs on its CPU (in lockstep, the plant): a spin lockstep of
/// 400 000 steps a second wakes it about every 10 ms, as its 65 536 rows allow.
fn pause(slept: Duration, max: Duration, queues: [(usize, usize); 3]) -> Duration {
    queues
        .iter()
        .filter(|(pending, _)| *pending > 0)
        .map(|&(pending, capacity)| slept.mul_f64(capacity as f64 / 4.0 / pending as f64))
        .fold(max, Duration::min)
        .clamp(PAUSE_MIN.min(max), max)
}

/// The writer thread's state: what it drains and where it writes.
struct WriterThread {
    /// The longest pause between passes.
    max_pause: Duration,
    trace: Option<TraceFile>,
    weights_out: Option<BufWriter<File>>,
    weights_header: bool,
    live_stats: Option<(PathBuf, Arc<Figures>)>,
    feeds: Option<Feeds>,
    rows: rtrb::Consumer<TraceRecord>,
    weights: rtrb::Consumer<WeightsRecord>,
    events: rtrb::Consumer<Event>,
    announced: std::sync::mpsc::Receiver<EventSample>,
    requests: std::sync::mpsc::Receiver<Recording>,
    done: Arc<AtomicBool>,
    lost: Arc<AtomicU64>,
    /// The trace file failed and was given up: its rows are counted as lost from then on,
    /// and the loop never notices (full disk, removed medium).
    broken: bool,
    report: WriterReport,
}

impl WriterThread {
    /// Drains until told to finish, pausing as [`pause`] says; then flushes and reports.
    fn run(mut self) -> WriterReport {
        let mut last_stats = std::time::Instant::now();
        let mut slept = self.max_pause;
        loop {
            let wait = pause(
                slept,
                self.max_pause,
                [
                    (self.rows.slots(), self.rows.buffer().capacity()),
                    (self.weights.slots(), self.weights.buffer().capacity()),
                    (self.events.slots(), self.events.buffer().capacity()),
                ],
            );
            if let Some((stats_path, live)) = &self.live_stats
                && last_stats.elapsed() >= Duration::from_secs(1)
            {
                last_stats = std::time::Instant::now();
                write_atomically(stats_path, &live.to_json());
            }
            // Read `done` before draining so nothing pushed before it was set is missed.
            let finishing = self.done.load(Ordering::Acquire);
            self.drain_events();
            while let Ok(request) = self.requests.try_recv() {
                if matches!(request, Recording::Start { .. }) {
                    self.broken = false;
                }
                handle_recording(request, &mut self.trace);
            }
            self.drain_rows();
            self.drain_weights();
            if finishing {
                return self.finish();
            }
            std::thread::sleep(wait);
            slept = wait;
        }
    }

    fn fail(&mut self, what: &str, e: std::io::Error) {
        let message = format!("cannot write {what}: {e}; its rows are lost from now on");
        tracing::error!("{message}");
        self.report.error.get_or_insert(message);
    }

    /// The loop's events and the control thread's announcements: logged, fed, recorded.
    fn drain_events(&mut self) {
        let mut events = Vec::new();
        while let Ok(event) = self.events.pop() {
            log_event(event);
            events.push(loop_event(event));
        }
        events.extend(self.announced.try_iter());
        for mut event in events {
            if let Some(f) = &mut self.feeds {
                f.event(&mut event);
            }
            if let Some(t) = &mut self.trace
                && let Err(e) = t.event(&event)
            {
                tracing::warn!(path = %t.path.display(), "cannot record an event: {e}");
            }
        }
    }

    fn drain_rows(&mut self) {
        while let Ok(r) = self.rows.pop() {
            if let Some(f) = &mut self.feeds {
                f.row(&r);
            }
            let written = match &mut self.trace {
                Some(t) => t
                    .row(&r)
                    .map_err(|e| (format!("the trace {}", t.path.display()), e)),
                None if self.broken => {
                    self.lost.fetch_add(1, Ordering::Relaxed);
                    continue;
                }
                None => continue,
            };
            match written {
                Ok(()) => self.report.rows_written += 1,
                Err((what, e)) => {
                    self.fail(&what, e);
                    self.trace = None;
                    self.broken = true;
                    self.lost.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }

    fn drain_weights(&mut self) {
        while let Ok(r) = self.weights.pop() {
            if let Some(f) = &mut self.feeds {
                f.weights(&r);
            }
            if let Some(t) = &mut self.trace
                && let Err(e) = t.weights(&r)
            {
                tracing::warn!(path = %t.path.display(), "cannot record weights: {e}");
            }
            if let Some(w) = &mut self.weights_out
                && let Err(e) = write_weights(w, &r, &mut self.weights_header)
            {
                self.fail("the weights file", e);
                self.weights_out = None;
            }
        }
    }

    fn finish(mut self) -> WriterReport {
        // The feeds' services go before the report does: the daemon may exit as soon as it
        // has the report, and a service dropped after that is left behind in shared memory.
        drop(self.feeds.take());
        if let Some((stats_path, live)) = &self.live_stats {
            write_atomically(stats_path, &live.to_json());
        }
        if let Some(t) = self.trace.take() {
            let what = format!("the trace {}", t.path.display());
            if let Err(e) = t.finish() {
                self.fail(&what, e);
            }
        }
        if let Some(w) = &mut self.weights_out
            && let Err(e) = w.flush()
        {
            self.fail("the weights file", e);
        }
        self.report.rows_lost = self.lost.load(Ordering::Relaxed);
        self.report
    }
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

/// The loop's event as the events feed carries it.
fn loop_event(event: Event) -> EventSample {
    use tribo_protocol::event_kind as kind;
    match event {
        Event::ModelFault { tick, kind: why } => EventSample::new(
            kind::MODEL_FAULT,
            tick,
            0,
            &format!("friction model failed ({why}); PD only"),
        ),
        Event::SensorStale { tick } => EventSample::new(
            kind::SENSOR_STALE,
            tick,
            0,
            "sensor samples are stale: commanding zero force",
        ),
        Event::SensorRecovered { tick } => EventSample::new(
            kind::SENSOR_RECOVERED,
            tick,
            0,
            "sensor samples are fresh again",
        ),
        Event::InvalidSample {
            sequence,
            kind: why,
        } => EventSample::new(
            kind::INVALID_SAMPLE,
            0,
            0,
            &format!(
                "refusing sensor samples from sequence {sequence}: {}",
                why.name()
            ),
        ),
        Event::PlantRestarted { sequence } => EventSample::new(
            kind::PLANT_RESTARTED,
            0,
            0,
            &format!("a new plant run, from sequence {sequence}"),
        ),
    }
}

/// Which trace rows become telemetry samples: one per interval of plant time, on a grid
/// that does not drift.
#[derive(Debug, Clone, Copy)]
struct Decimation {
    /// Plant time between samples, s.
    interval_s: f64,
    /// Plant time of the next sample, s.
    next_s: f64,
    /// Plant time of the last sample sent, s.
    last_s: f64,
}

impl Decimation {
    fn new(rate_hz: f64) -> Self {
        Self {
            interval_s: if rate_hz > 0.0 {
                1.0 / rate_hz
            } else {
                f64::INFINITY
            },
            next_s: f64::NEG_INFINITY,
            last_s: f64::NEG_INFINITY,
        }
    }

    /// Whether the row at plant time `time_s` is sent.
    fn take(&mut self, time_s: f64) -> bool {
        let interval = self.interval_s;
        // A new plant run starts its time over: so does the decimation.
        if time_s + interval < self.last_s {
            self.next_s = f64::NEG_INFINITY;
        }
        // A microsecond early is on time: plant times are sums of floats, and the grid of
        // the next times never lands on them exactly. The next time is an interval after
        // the last one sent, at least, so a row of the same sample (a tick that answered no
        // new one) is never sent twice.
        if time_s < self.next_s - (0.5 * interval).min(1e-6) {
            return false;
        }
        self.next_s = (self.next_s + interval).max(time_s + interval);
        self.last_s = time_s;
        true
    }
}

/// The feeds the writer publishes: decimated telemetry and events. Nothing here waits for
/// a subscriber; what a full subscriber queue missed is counted in [`Figures`].
struct Feeds {
    telemetry: Option<FeedPublisher<TelemetrySample>>,
    events: FeedPublisher<EventSample>,
    /// Published with telemetry, at most at its rate.
    weights: Option<FeedPublisher<WeightsSample>>,
    /// Plant time of the next weights sample, s.
    next_weights_s: f64,
    weights_sequence: u64,
    /// Which rows become telemetry samples.
    decimation: Decimation,
    telemetry_sequence: u64,
    event_sequence: u64,
    generation: u64,
    live: Arc<Figures>,
}

impl Feeds {
    fn open(instance: &str, rate_hz: f64, live: Arc<Figures>) -> Option<Self> {
        let opened = (|| {
            let (telemetry, weights) = if rate_hz > 0.0 {
                (
                    Some(FeedPublisher::telemetry(instance)?),
                    Some(FeedPublisher::weights(instance)?),
                )
            } else {
                (None, None)
            };
            Ok::<_, tribo_rt::OpenError>((telemetry, weights, FeedPublisher::events(instance)?))
        })();
        match opened {
            Ok((telemetry, weights, events)) => Some(Self {
                telemetry,
                events,
                weights,
                next_weights_s: f64::NEG_INFINITY,
                weights_sequence: 0,
                decimation: Decimation::new(rate_hz),
                telemetry_sequence: 0,
                event_sequence: 0,
                generation: 0,
                live,
            }),
            Err(e) => {
                tracing::error!("no telemetry or events for observers: {e}");
                None
            }
        }
    }

    fn row(&mut self, r: &TraceRecord) {
        self.generation = r.model_generation;
        let Some(telemetry) = &self.telemetry else {
            return;
        };
        if !self.decimation.take(r.time_s) {
            return;
        }
        let dropped = &self.live.written.telemetry_dropped;
        let sample = TelemetrySample {
            sequence: self.telemetry_sequence,
            loop_timestamp_ns: r.sent_ns,
            publish_timestamp_ns: tribo_rt::clock::now_ns(),
            plant_time_s: r.time_s,
            position_m: r.position_m,
            velocity_m_per_s: r.velocity_m_per_s,
            error_m: r.error_m,
            force_n: r.force_n,
            estimate_n: r.estimate_n,
            measured_friction_n: r.measured_friction_n,
            belt_speed_m_per_s: r.belt_speed_m_per_s,
            sensor_sequence: r.sensor_sequence,
            model_generation: r.model_generation,
            tick: r.tick,
            dropped: dropped.load(Ordering::Relaxed),
            flags: r.flags,
            reserved: 0,
        };
        self.telemetry_sequence += 1;
        match telemetry.publish(sample) {
            Ok(delivery) => {
                self.live
                    .written
                    .telemetry_published
                    .fetch_add(1, Ordering::Relaxed);
                dropped.fetch_add(delivery.dropped as u64, Ordering::Relaxed);
            }
            Err(e) => {
                dropped.fetch_add(1, Ordering::Relaxed);
                tracing::debug!("telemetry: {e}");
            }
        }
    }

    /// A weights snapshot, passed on at most at the telemetry's rate of plant time.
    fn weights(&mut self, r: &WeightsRecord) {
        let Some(weights) = &self.weights else {
            return;
        };
        // A new plant run starts its time over.
        if r.time_s + self.decimation.interval_s < self.next_weights_s {
            self.next_weights_s = f64::NEG_INFINITY;
        }
        if r.time_s < self.next_weights_s {
            return;
        }
        self.next_weights_s = r.time_s + self.decimation.interval_s;
        let len = r.len.min(tribo_protocol::WEIGHTS_VALUES);
        let mut sample = WeightsSample {
            sequence: self.weights_sequence,
            plant_time_s: r.time_s,
            model_generation: r.model_generation,
            len: len as u32,
            reserved: 0,
            values: [0.0; tribo_protocol::WEIGHTS_VALUES],
        };
        sample.values[..len].copy_from_slice(&r.values[..len]);
        self.weights_sequence += 1;
        if let Err(e) = weights.publish(sample) {
            tracing::debug!("weights: {e}");
        }
    }

    fn event(&mut self, event: &mut EventSample) {
        event.sequence = self.event_sequence;
        event.timestamp_ns = tribo_rt::clock::now_ns();
        if event.model_generation == 0 {
            event.model_generation = self.generation;
        }
        self.event_sequence += 1;
        match self.events.publish(*event) {
            Ok(delivery) => {
                self.live
                    .written
                    .events_dropped
                    .fetch_add(delivery.dropped as u64, Ordering::Relaxed);
            }
            Err(e) => {
                self.live
                    .written
                    .events_dropped
                    .fetch_add(1, Ordering::Relaxed);
                tracing::debug!("events: {e}");
            }
        }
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

    /// The channel for the control thread's events (swaps, rollbacks, quarantines), which
    /// the writer publishes on the events feed.
    pub fn announcements(&self) -> std::sync::mpsc::Sender<EventSample> {
        self.announce.clone()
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

/// A writer dropped without [`Writer::finish`] (a start-up step after it failed) is
/// finished all the same: its queued rows written, its files closed.
impl Drop for Writer {
    fn drop(&mut self) {
        if !self.done.swap(true, Ordering::AcqRel) {
            let _ = self.report.recv_timeout(DROP_TIMEOUT);
        }
    }
}

/// How long a dropped writer is waited for.
const DROP_TIMEOUT: Duration = Duration::from_secs(5);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn telemetry_takes_each_new_sample_once_and_decimates_on_a_grid() {
        // At the loop's rate: every sample, though plant times are sums of floats, and
        // never a sample twice (a stale tick repeats the last one).
        let mut every = Decimation::new(1000.0);
        let mut t = 0.0;
        let mut sent = 0;
        for n in 0..10_000 {
            t += 1e-3;
            assert!(every.take(t), "sample {n} at {t}");
            assert!(!every.take(t), "sample {n} sent twice");
            sent += 1;
        }
        assert_eq!(sent, 10_000);
        // At a tenth of it: one in ten, whatever the float error.
        let mut tenth = Decimation::new(100.0);
        let taken = (1..=10_000)
            .filter(|&n| tenth.take(n as f64 * 1e-3))
            .count();
        assert_eq!(taken, 1000);
        // A new run starts over.
        assert!(tenth.take(0.001));
    }

    #[test]
    fn the_writer_pauses_as_long_as_its_queues_take_to_fill_a_quarter() {
        let ms = Duration::from_millis;
        let max = PAUSE_LOCKSTEP;
        let idle = [(0, 65_536), (0, 1024), (0, 256)];
        assert_eq!(pause(ms(10), max, idle), max);
        // 10 rows in 10 ms, far from a quarter.
        let slow = [(10, 65_536), (1, 1024), (0, 256)];
        assert_eq!(pause(ms(10), max, slow), max);
        // A quarter of the rows filled in 10 ms: 10 ms again; half: 5 ms.
        let quarter = [(16_384, 65_536), (0, 1024), (0, 256)];
        assert_eq!(pause(ms(10), max, quarter), ms(10));
        let half = [(32_768, 65_536), (0, 1024), (0, 256)];
        assert_eq!(pause(ms(10), max, half), ms(5));
        // The fullest queue decides, never below 1 ms; a paced loop's never above 2 ms.
        let weights = [(10, 65_536), (512, 1024), (0, 256)];
        assert_eq!(pause(ms(10), max, weights), ms(5));
        assert_eq!(
            pause(ms(1), max, [(16, 16), (0, 1024), (0, 256)]),
            PAUSE_MIN
        );
        assert_eq!(pause(ms(10), PAUSE_PACED, slow), PAUSE_PACED);
    }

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
            tick: 9,
            sent_ns: 1,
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
