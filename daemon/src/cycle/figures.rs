//! Run statistics kept by the control loop and the end-of-run summary.
//!
//! [`Stats::on_tick`] is on the real-time path: it writes into ring buffers allocated when
//! the loop starts.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use serde::Serialize;
use tribo_plugin_api::host::EstimateError;
use tribo_protocol::control::{COMPUTE_BUCKETS_NS, LATENCY_BUCKETS_NS, StatsAnswer};
use tribo_protocol::figures::{LoopCells, LoopCounters, WriterCells};
use tribo_rt::stats::{Latency, Percentiles};

/// The loop's latency histograms, ns.
#[derive(Debug, Clone, Default)]
pub struct LoopLatency {
    /// Wake-up latency: actual minus scheduled release.
    pub wake_up: Latency,
    /// |actual interval between releases - nominal period|.
    pub period_error: Latency,
    /// Control compute time (PD + the model's estimate and update) of the active instance.
    pub compute: Latency,
    /// Age of the sensor sample when the tick used it.
    pub sensor_age: Latency,
    /// The worst wake-up latency of each slice of the run.
    pub wake_up_over_time: OverTime,
}

/// The worst value of each slice of a run, over the whole run in a fixed buffer: when the
/// buffer is full, neighbouring slices are merged (their maximum kept) and slices are twice
/// as long from then on. Recording is a compare and a store, and once in a while (each
/// doubling) a pass over the buffer; nothing is allocated after [`OverTime::default`].
#[derive(Debug, Clone)]
pub struct OverTime {
    slice_ticks: u64,
    max_ns: Box<[u64]>,
    len: usize,
    in_slice: u64,
    current: u64,
    first_ns: Option<u64>,
}

/// Slices an [`OverTime`] holds.
pub const OVER_TIME_SLICES: usize = 2048;

impl Default for OverTime {
    fn default() -> Self {
        Self {
            slice_ticks: 1,
            max_ns: vec![0; OVER_TIME_SLICES].into_boxed_slice(),
            len: 0,
            in_slice: 0,
            current: 0,
            first_ns: None,
        }
    }
}

/// An [`OverTime`] as the summary gives it.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct OverTimeSummary {
    /// `CLOCK_MONOTONIC` time the first slice began (its first release was due), ns.
    pub start_ns: u64,
    /// Releases in each slice.
    pub slice_ticks: u64,
    /// The worst value of each slice, ns (the last slice may be partly filled).
    pub max_ns: Vec<u64>,
}

impl OverTime {
    /// One release due at `scheduled_ns`, `value_ns` late.
    pub fn record(&mut self, scheduled_ns: u64, value_ns: u64) {
        self.first_ns.get_or_insert(scheduled_ns);
        self.current = self.current.max(value_ns);
        self.in_slice += 1;
        if self.in_slice < self.slice_ticks {
            return;
        }
        if self.len == self.max_ns.len() {
            let half = self.len / 2;
            for i in 0..half {
                self.max_ns[i] = self.max_ns[2 * i].max(self.max_ns[2 * i + 1]);
            }
            self.len = half;
            self.slice_ticks *= 2;
            // The slice just ended is half of a new one: it goes on.
            if self.in_slice < self.slice_ticks {
                return;
            }
        }
        self.max_ns[self.len] = self.current;
        self.len += 1;
        self.current = 0;
        self.in_slice = 0;
    }

    /// The slices so far, the one in progress last.
    pub fn summary(&self) -> OverTimeSummary {
        let mut max_ns = self.max_ns[..self.len].to_vec();
        if self.in_slice > 0 {
            max_ns.push(self.current);
        }
        OverTimeSummary {
            start_ns: self.first_ns.unwrap_or(0),
            slice_ticks: self.slice_ticks,
            max_ns,
        }
    }
}

/// Percentiles of the loop's histograms.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct LatencySummary {
    /// Wake-up latency.
    pub wake_up_ns: Percentiles,
    /// Period error.
    pub period_error_ns: Percentiles,
    /// Compute time.
    pub compute_ns: Percentiles,
    /// Sensor age at use.
    pub sensor_age_ns: Percentiles,
    /// Every recorded wake-up latency (value ns, count), for histograms and plots.
    pub wake_up_recorded: Vec<(u64, u64)>,
    /// The worst wake-up latency of each slice of the run, for plots over time.
    pub wake_up_over_time: OverTimeSummary,
}

impl LoopLatency {
    /// Their percentiles.
    pub fn summary(&self) -> LatencySummary {
        LatencySummary {
            wake_up_ns: self.wake_up.percentiles(),
            period_error_ns: self.period_error.percentiles(),
            compute_ns: self.compute.percentiles(),
            sensor_age_ns: self.sensor_age.percentiles(),
            wake_up_recorded: self.wake_up.recorded(),
            wake_up_over_time: self.wake_up_over_time.summary(),
        }
    }
}

/// A histogram of fixed linear buckets of atomics, shared between the loop (which records
/// with one relaxed add) and the writer thread (which reads percentiles off the real-time
/// path). Values past the last bucket land in the last one.
#[derive(Debug)]
pub struct SharedHistogram {
    width_ns: u64,
    buckets: Box<[AtomicU64]>,
}

impl SharedHistogram {
    /// `count` buckets of `width_ns`.
    pub fn new(width_ns: u64, count: usize) -> Self {
        Self {
            width_ns,
            buckets: (0..count).map(|_| AtomicU64::new(0)).collect(),
        }
    }

    /// Records `ns`. Allocation- and lock-free.
    pub fn record(&self, ns: u64) {
        let i = ((ns / self.width_ns) as usize).min(self.buckets.len() - 1);
        self.buckets[i].fetch_add(1, Ordering::Relaxed);
    }

    /// The counts in the buckets bounded by `le_ns` (and one above them all), with the
    /// sum of the values at their buckets' upper edges.
    pub fn buckets(&self, le_ns: &[u64]) -> tribo_protocol::control::Buckets {
        let mut counts = vec![0; le_ns.len() + 1];
        let mut sum_ns = 0u64;
        for (i, b) in self.buckets.iter().enumerate() {
            let n = b.load(Ordering::Relaxed);
            if n == 0 {
                continue;
            }
            let upper = (i as u64 + 1) * self.width_ns;
            sum_ns = sum_ns.saturating_add(n.saturating_mul(upper));
            let at = le_ns.partition_point(|&le| le < upper);
            counts[at] += n;
        }
        tribo_protocol::control::Buckets {
            le_ns: le_ns.to_vec(),
            counts,
            sum_ns,
        }
    }

    /// The upper edge of the bucket holding quantile `q`, ns (0 when empty).
    pub fn quantile(&self, q: f64) -> u64 {
        let counts: Vec<u64> = self
            .buckets
            .iter()
            .map(|b| b.load(Ordering::Relaxed))
            .collect();
        let total: u64 = counts.iter().sum();
        if total == 0 {
            return 0;
        }
        let target = (q * total as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (i, c) in counts.iter().enumerate() {
            seen += c;
            if seen >= target {
                return (i as u64 + 1) * self.width_ns;
            }
        }
        counts.len() as u64 * self.width_ns
    }
}

/// Figures the loop publishes while it runs, read by the control thread (`stats`) and the
/// writer thread (the live stats file). The loop only does relaxed stores and adds; every
/// percentile is computed by the reader.
#[derive(Debug)]
pub struct Figures {
    /// What the loop counts, stored once per tick ([`Figures::publish`]).
    pub counted: LoopCells,
    /// What the writer thread counts.
    pub written: WriterCells,
    /// Bumped on every iteration of the loop, ticking or waiting: the watchdog's evidence
    /// that the loop is alive.
    pub heartbeat: AtomicU64,
    /// Microseconds since the heartbeat last moved, as the supervisor last saw it.
    pub heartbeat_age_us: AtomicU64,
    /// The active model's fault, written by the loop alone ([`Figures::publish_model_fault`]).
    model_fault: AtomicU64,
    /// The sensor fault is latched.
    pub sensor_fault: AtomicBool,
    /// Wake-up latency, 1 us buckets up to 10 ms.
    pub wake_up: SharedHistogram,
    /// Compute time, 10 ns buckets up to 100 us.
    pub compute: SharedHistogram,
    /// From the sensor sample's timestamp to the command's send, 1 us buckets up to 10 ms.
    pub sensor_to_command: SharedHistogram,
}

impl Default for Figures {
    fn default() -> Self {
        Self {
            counted: LoopCells::default(),
            written: WriterCells::default(),
            heartbeat: AtomicU64::new(0),
            heartbeat_age_us: AtomicU64::new(0),
            model_fault: AtomicU64::new(0),
            sensor_fault: AtomicBool::new(false),
            wake_up: SharedHistogram::new(1_000, 10_000),
            compute: SharedHistogram::new(10, 10_000),
            sensor_to_command: SharedHistogram::new(1_000, 10_000),
        }
    }
}

impl Figures {
    /// Milliseconds since the loop last moved (the supervisor's figure).
    pub fn heartbeat_age_ms(&self) -> f64 {
        self.heartbeat_age_us.load(Ordering::Relaxed) as f64 * 1e-3
    }

    /// Bumps the heartbeat.
    pub fn beat(&self) {
        self.heartbeat.fetch_add(1, Ordering::Relaxed);
    }

    /// Publishes the counters of `stats`.
    pub fn publish(&self, stats: &Stats) {
        self.counted.store(&stats.counters);
    }

    /// The active model's latched fault, as the loop last published it.
    pub fn model_fault(&self) -> Option<EstimateError> {
        match self.model_fault.load(Ordering::Relaxed) {
            1 => Some(EstimateError::Panicked),
            2 => Some(EstimateError::Failed),
            3 => Some(EstimateError::NonFinite),
            4 => Some(EstimateError::Late),
            5 => Some(EstimateError::HostEnded),
            _ => None,
        }
    }

    /// Publishes the active model's fault: the loop's alone to call, once per tick (one
    /// relaxed store), so that what others read is what the loop holds.
    pub fn publish_model_fault(&self, fault: Option<EstimateError>) {
        let code = match fault {
            None => 0,
            Some(EstimateError::Panicked) => 1,
            Some(EstimateError::Failed) => 2,
            Some(EstimateError::NonFinite) => 3,
            Some(EstimateError::Late) => 4,
            Some(EstimateError::HostEnded) => 5,
        };
        self.model_fault.store(code, Ordering::Relaxed);
    }

    /// The figures, as `stats` answers them (off the real-time thread).
    pub fn snapshot(&self) -> StatsAnswer {
        let r = Ordering::Relaxed;
        StatsAnswer {
            counted: self.counted.load(),
            written: self.written.load(),
            sensor_fault: self.sensor_fault.load(r),
            model_fault: self.model_fault().map(|e| e.to_string()),
            wake_up_p50_ns: self.wake_up.quantile(0.5),
            wake_up_p99_ns: self.wake_up.quantile(0.99),
            wake_up_p99_9_ns: self.wake_up.quantile(0.999),
            compute_p50_ns: self.compute.quantile(0.5),
            compute_p99_ns: self.compute.quantile(0.99),
            sensor_to_command_p50_ns: self.sensor_to_command.quantile(0.5),
            sensor_to_command_p99_ns: self.sensor_to_command.quantile(0.99),
            heartbeat_age_ms: self.heartbeat_age_ms(),
            histograms: Some(tribo_protocol::control::Histograms {
                wake_up: self.wake_up.buckets(&LATENCY_BUCKETS_NS),
                compute: self.compute.buckets(&COMPUTE_BUCKETS_NS),
                sensor_to_command: self.sensor_to_command.buckets(&LATENCY_BUCKETS_NS),
            }),
            live_view: None,
        }
    }

    /// [`Figures::snapshot`] as one line of JSON.
    pub fn to_json(&self) -> String {
        let mut line = serde_json::to_string(&self.snapshot()).expect("stats are plain data");
        line.push('\n');
        line
    }
}

/// The counts of one run, kept by the loop and reported in the summary.
pub type Counters = LoopCounters;

/// What the allocation audit counted on the loop thread while the loop ran.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct Allocations {
    /// Allocations of tribo's code (none is the claim; `None` when the binary does not
    /// audit them).
    pub loop_allocations: Option<u64>,
    /// Allocations inside iceoryx2's calls (one per sent sample with iceoryx2 0.10, and
    /// connection set-ups).
    pub ipc_allocations: Option<u64>,
    /// The first of `loop_allocations`: its size and its caller, symbolised after the
    /// loop ended (`None` when there was none).
    pub first_loop_allocation: Option<String>,
}

/// Counters and the recent-history window of one run.
#[derive(Debug, Clone)]
pub struct Stats {
    /// The counts.
    pub counters: Counters,
    /// The allocation audit's counts, known when the loop has ended.
    pub allocations: Allocations,
    /// Latency histograms.
    pub latency: LoopLatency,
    sum_e2: f64,
    n_e: u64,
    x: Box<[f64]>,
    e: Box<[f64]>,
    next: usize,
    filled: usize,
}

/// The summary printed when the daemon stops.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// The counts (flattened into the JSON).
    #[serde(flatten)]
    pub counters: Counters,
    /// The allocation audit's counts (flattened too).
    #[serde(flatten)]
    pub allocations: Allocations,
    /// Trace rows lost: dropped from a full queue, or given up when the file could not be
    /// written (the counters' `lost_trace_rows`, once the writer has finished).
    pub dropped_trace_rows: u64,
    /// Why the trace could not be written, if it could not.
    pub trace_error: Option<String>,
    /// The model's failure, if it failed.
    pub model_fault: Option<String>,
    /// Length of the window the next three figures cover, s.
    pub window_s: f64,
    /// Peak-to-peak position over the window: the limit-cycle amplitude, m.
    pub limit_cycle_p2p_m: f64,
    /// Mean position error over the window: the steady-state error, m.
    pub steady_state_error_m: f64,
    /// Largest |e| over the window, m.
    pub max_abs_error_in_window_m: f64,
    /// RMS position error over the whole run, m.
    pub rms_error_m: f64,
    /// Latency figures.
    pub latency: LatencySummary,
    /// Real-time settings and whether each was granted.
    pub realtime: Vec<tribo_rt::realtime::Granted>,
}

impl Stats {
    /// Stats with a window of `window_ticks` ticks.
    pub fn new(window_ticks: usize) -> Self {
        let n = window_ticks.max(1);
        Self {
            counters: Counters::default(),
            allocations: Allocations::default(),
            latency: LoopLatency::default(),
            sum_e2: 0.0,
            n_e: 0,
            x: vec![0.0; n].into_boxed_slice(),
            e: vec![0.0; n].into_boxed_slice(),
            next: 0,
            filled: 0,
        }
    }

    /// Attributes the misses of `release` to their cause: the previous tick, which ended at
    /// `previous_end_ns`, ran past the release, or the wake-up itself was late.
    pub fn count_miss_cause(&mut self, release: &tribo_rt::clock::Release, previous_end_ns: u64) {
        if release.missed == 0 {
            return;
        }
        if previous_end_ns > release.scheduled_ns {
            self.counters.misses_after_long_tick += release.missed;
        } else {
            self.counters.misses_late_wake_up += release.missed;
        }
    }

    /// Records one controlled tick's position and error.
    pub fn on_tick(&mut self, x: f64, e: f64) {
        self.sum_e2 += e * e;
        self.n_e += 1;
        self.x[self.next] = x;
        self.e[self.next] = e;
        self.next = (self.next + 1) % self.x.len();
        self.filled = (self.filled + 1).min(self.x.len());
    }

    /// The summary so far.
    pub fn summary(&self, window_s: f64, model_fault: Option<String>) -> Summary {
        let x = &self.x[..self.filled];
        let e = &self.e[..self.filled];
        let (lo, hi) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        let n = e.len().max(1) as f64;
        Summary {
            counters: self.counters,
            allocations: self.allocations.clone(),
            dropped_trace_rows: self.counters.lost_trace_rows,
            trace_error: None,
            model_fault,
            window_s,
            limit_cycle_p2p_m: if x.is_empty() { 0.0 } else { hi - lo },
            steady_state_error_m: e.iter().sum::<f64>() / n,
            max_abs_error_in_window_m: e.iter().fold(0.0, |m: f64, v| m.max(v.abs())),
            rms_error_m: (self.sum_e2 / self.n_e.max(1) as f64).sqrt(),
            latency: self.latency.summary(),
            realtime: Vec::new(),
        }
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "tribod summary")?;
        writeln!(f, "  ticks                    {}", self.counters.ticks)?;
        writeln!(
            f,
            "  faults                   {} stale, {} invalid samples, {} sequence gaps",
            self.counters.stale_ticks, self.counters.invalid_samples, self.counters.sequence_gaps
        )?;
        writeln!(
            f,
            "  deadline misses          {} ({} after a long tick, {} late wake-ups)",
            self.counters.deadline_misses,
            self.counters.misses_after_long_tick,
            self.counters.misses_late_wake_up
        )?;
        writeln!(
            f,
            "  friction model           {}",
            self.model_fault.as_deref().unwrap_or("ok")
        )?;
        writeln!(
            f,
            "  saturated ticks          {}",
            self.counters.saturated_ticks
        )?;
        writeln!(f, "  dropped trace rows       {}", self.dropped_trace_rows)?;
        if self.counters.lost_events > 0 {
            writeln!(
                f,
                "  lost events              {}",
                self.counters.lost_events
            )?;
        }
        if let (Some(ours), Some(ipc)) = (
            self.allocations.loop_allocations,
            self.allocations.ipc_allocations,
        ) {
            writeln!(
                f,
                "  loop allocations         {ours} (iceoryx2's calls: {ipc})"
            )?;
        }
        if let Some(first) = &self.allocations.first_loop_allocation {
            writeln!(f, "  first loop allocation    {first}")?;
        }
        if let Some(e) = &self.trace_error {
            writeln!(f, "  trace error              {e}")?;
        }
        writeln!(f, "  over the last {:.1} s:", self.window_s)?;
        writeln!(
            f,
            "    limit cycle (p-p x)    {:.6e} m",
            self.limit_cycle_p2p_m
        )?;
        writeln!(
            f,
            "    steady-state error     {:.6e} m",
            self.steady_state_error_m
        )?;
        writeln!(
            f,
            "    max |e|                {:.6e} m",
            self.max_abs_error_in_window_m
        )?;
        writeln!(f, "  RMS error (whole run)    {:.6e} m", self.rms_error_m)?;
        let us = |p: &Percentiles| {
            format!(
                "p50 {:.1} us, p99 {:.1} us, max {:.1} us",
                p.p50 as f64 / 1e3,
                p.p99 as f64 / 1e3,
                p.max as f64 / 1e3
            )
        };
        writeln!(
            f,
            "  wake-up latency          {}",
            us(&self.latency.wake_up_ns)
        )?;
        writeln!(
            f,
            "  compute time             {}",
            us(&self.latency.compute_ns)
        )?;
        write!(
            f,
            "  sensor age at use        {}",
            us(&self.latency.sensor_age_ns)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn over_time_keeps_every_slices_worst_value_in_a_fixed_buffer() {
        let mut series = OverTime::default();
        let n = 3 * OVER_TIME_SLICES as u64 + 5;
        for i in 0..n {
            // One spike, at release 5000; the rest grow slowly.
            let value = if i == 5000 { 1_000_000 } else { i };
            series.record(1_000 + i * 10, value);
        }
        let s = series.summary();
        assert_eq!(s.start_ns, 1_000);
        // Merged at 2048 releases (to slices of 2) and at 4096 (to slices of 4).
        assert_eq!(s.slice_ticks, 4);
        assert_eq!(s.max_ns.len() as u64, n.div_ceil(4));
        assert_eq!(s.max_ns[1250], 1_000_000, "the spike stays in its slice");
        assert_eq!(s.max_ns[1249], 4999);
        assert_eq!(s.max_ns[10], 43);
        assert_eq!(*s.max_ns.last().unwrap(), n - 1);
        assert_eq!(series.max_ns.len(), OVER_TIME_SLICES, "never grown");
    }

    #[test]
    fn window_keeps_only_the_most_recent_ticks() {
        let mut s = Stats::new(4);
        for (i, x) in [10.0, -10.0, 1.0, 2.0, 3.0, 1.5].into_iter().enumerate() {
            s.on_tick(x, x * 0.5);
            s.counters.ticks = i as u64 + 1;
        }
        let sum = s.summary(0.004, None);
        assert_eq!(sum.limit_cycle_p2p_m, 2.0);
        assert_eq!(
            sum.steady_state_error_m,
            (1.0 + 2.0 + 3.0 + 1.5) * 0.5 / 4.0
        );
        assert_eq!(sum.max_abs_error_in_window_m, 1.5);
        assert!(
            sum.rms_error_m > 2.0,
            "whole-run RMS includes the early ticks"
        );
    }
}
