//! `tribo-measure --swaps N`: what a hot swap costs, beside what the host costs anyway.
//!
//! Three realtime runs of the same length, one after the other: the timer baseline (the
//! host's own noise: its miss rate and wake-up p99), the loop with the Stribeck model left
//! alone, and the same loop taking a burst of N swaps back and forth between Stribeck and
//! Coulomb. In the burst each swap is preceded by a quiet window as long as the previous
//! swap took, so misses are counted in windows with and without a swap in the same run.
//!
//! The burst never aborts: a swap that is refused, or that the loop takes later than the
//! daemon's activation timeout, is recorded with its reason and the burst goes on.

use std::path::Path;
use std::time::{Duration, Instant};

use serde::Serialize;
use tribo_protocol::control::{Refusal, Request, Response};
use tribo_rt::control::ControlClient;
use tribo_rt::realtime::HostFacts;

use crate::measure::{Kind, Options, Report, one_run, one_run_with, write_runs};
use crate::run::Run;

/// The swap measurement: the host and run settings of a latency report, and the burst's
/// verdict (the runs are the verdict's).
#[derive(Debug, Clone, Serialize)]
pub struct SwapReport {
    /// Host facts and settings.
    #[serde(flatten)]
    pub report: Report,
    /// Hot-swap timings.
    pub swaps: SwapTimes,
}

impl std::fmt::Display for SwapReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.report.write_header(f)?;
        write!(f, "{}", self.swaps)
    }
}

/// Median, 90th percentile and maximum of one figure.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct Spread {
    /// Median.
    pub median: f64,
    /// 90th percentile.
    pub p90: f64,
    /// Largest.
    pub max: f64,
}

impl Spread {
    fn of(mut values: Vec<f64>) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        values.sort_by(f64::total_cmp);
        let at = |q: f64| values[((values.len() - 1) as f64 * q).round() as usize];
        Self {
            median: at(0.5),
            p90: at(0.9),
            max: values[values.len() - 1],
        }
    }
}

/// How one swap of the burst ended.
#[derive(Debug, Clone, Serialize)]
#[serde(rename_all = "snake_case", tag = "outcome")]
pub enum Outcome {
    /// The new model went active within the activation timeout.
    Done,
    /// The daemon refused it; the active model stayed.
    Refused {
        /// The daemon's reason.
        reason: String,
    },
    /// The loop had not taken it when the answer came (or no answer came); the swap may
    /// still have gone active later.
    Late {
        /// The daemon's (or the client's) reason.
        reason: String,
        /// The generation asked for went active within 10 s after all.
        active_later: bool,
    },
}

/// One swap of the burst.
#[derive(Debug, Clone, Serialize)]
pub struct SwapRecord {
    /// The library asked for.
    pub plugin: String,
    /// How it ended.
    #[serde(flatten)]
    pub outcome: Outcome,
    /// The daemon's timings, ms (`prepare_ms`, `switch_ms`, `total_ms`, `stages_ms`), when
    /// it was done.
    pub daemon_ms: Option<serde_json::Value>,
    /// Request to answer, seen by the client, ms.
    pub client_ms: f64,
    /// `CLOCK_MONOTONIC` time the request was sent, ns (where the plot marks it).
    pub sent_ns: u64,
    /// Deadline misses during the swap (request to answer).
    pub misses: u64,
    /// Deadline misses in the quiet window just before it, as long as the previous swap.
    pub quiet_misses: u64,
    /// Stale sensor ticks during the swap.
    pub stale: u64,
    /// Stale sensor ticks in the quiet window before it.
    pub quiet_stale: u64,
}

/// The burst's verdict.
#[derive(Debug, Clone, Serialize)]
pub struct SwapTimes {
    /// Swaps asked for.
    pub count: u32,
    /// Swaps not tried: the run ended first (a longer `--duration` fits them all).
    pub not_tried: u32,
    /// Swaps done within the activation timeout.
    pub done: u32,
    /// Swaps refused.
    pub refused: u32,
    /// Swaps the loop took late (or never).
    pub late: u32,
    /// Request received to instance ready (copy, load, create), ms, of the swaps done.
    pub prepare_ms: Spread,
    /// Reading, hashing and copying the library, ms.
    pub copy_and_hash_ms: Spread,
    /// The pre-flight: the staged copy tried in a child process, ms.
    pub preflight_ms: Spread,
    /// Mapping the copy and checking it, ms.
    pub map_and_check_ms: Spread,
    /// Creating the instance, ms.
    pub create_ms: Spread,
    /// Command queued to the loop taking it at a tick boundary, ms.
    pub switch_ms: Spread,
    /// Request received to the new model active, ms.
    pub total_ms: Spread,
    /// Round trip seen by the client, ms.
    pub client_ms: Spread,
    /// Deadline misses per window: around each swap, and in as many equally long quiet
    /// windows of the same run.
    pub misses_per_window: [Vec<u64>; 2],
    /// Stale sensor ticks per window, the same way.
    pub stale_per_window: [Vec<u64>; 2],
    /// Every swap, in order.
    pub swaps: Vec<SwapRecord>,
    /// The timer baseline, the run without swaps and the run with them.
    pub runs: [Run; 3],
}

impl std::fmt::Display for SwapTimes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} swaps: {} done, {} refused, {} late, {} not tried (the run ended first)",
            self.count, self.done, self.refused, self.late, self.not_tried
        )?;
        writeln!(f, "swaps done (ms)    median      p90      max")?;
        for (name, s) in [
            ("prepare", self.prepare_ms),
            ("  copy+hash", self.copy_and_hash_ms),
            ("  preflight", self.preflight_ms),
            ("  map+check", self.map_and_check_ms),
            ("  create", self.create_ms),
            ("switch", self.switch_ms),
            ("total", self.total_ms),
            ("client", self.client_ms),
        ] {
            writeln!(
                f,
                "  {name:<14} {:>9.3} {:>8.3} {:>8.3}",
                s.median, s.p90, s.max
            )?;
        }
        write_runs(f, &self.runs)?;
        let [timer, quiet, busy] = &self.runs;
        let rate = |r: &Run| 100.0 * r.deadline_misses as f64 / r.expected_ticks.max(1) as f64;
        writeln!(
            f,
            "host noise (timer baseline): {:.2} % of deadlines missed, wake-up p99 {:.1} us",
            rate(timer),
            timer.wake_up_ns.p99 as f64 / 1e3
        )?;
        let ratio = |x: u64, y: u64| if y > 0 { x as f64 / y as f64 } else { f64::NAN };
        writeln!(
            f,
            "with swaps / without: wake-up p50 {:.2}, p99 {:.2}; misses {:.2} % / {:.2} %; stale ticks {} / {}",
            ratio(busy.wake_up_ns.p50, quiet.wake_up_ns.p50),
            ratio(busy.wake_up_ns.p99, quiet.wake_up_ns.p99),
            rate(busy),
            rate(quiet),
            busy.stale_ticks,
            quiet.stale_ticks
        )?;
        let [around, without] = &self.misses_per_window;
        let [stale_around, stale_without] = &self.stale_per_window;
        let hit = |w: &[u64]| w.iter().filter(|&&m| m > 0).count();
        let sum = |w: &[u64]| w.iter().sum::<u64>();
        write!(
            f,
            "windows around swaps / quiet windows: {} / {} with misses ({} / {} misses), {} / {} with stale ticks ({} / {})",
            hit(around),
            hit(without),
            sum(around),
            sum(without),
            hit(stale_around),
            hit(stale_without),
            sum(stale_around),
            sum(stale_without)
        )
    }
}

/// The loop's deadline misses and stale ticks so far.
fn counts(client: &ControlClient) -> (u64, u64) {
    match client.call(&Request::Stats, Duration::from_secs(5)) {
        Ok(Ok(Response::Stats(stats))) => {
            (stats.counted.deadline_misses, stats.counted.stale_ticks)
        }
        _ => (0, 0),
    }
}

/// The active generation, when the daemon answers.
fn generation(client: &ControlClient) -> Option<u64> {
    match client.call(&Request::Status, Duration::from_secs(5)) {
        Ok(Ok(Response::Status(status))) => Some(status.generation),
        _ => None,
    }
}

/// One swap and what it ended with.
fn one_swap(client: &ControlClient, plugin: &Path) -> (Outcome, Option<serde_json::Value>) {
    let before = generation(client);
    let request = Request::Swap {
        plugin: plugin.to_owned(),
        params: None,
        sha256: None,
        handover: false,
        shadow_ticks: 0,
    };
    let (reason, late) = match client.call(&request, Duration::from_secs(20)) {
        Ok(Ok(Response::Swap(answer))) => {
            let times = serde_json::json!({
                "prepare_ms": answer.prepare_ms,
                "switch_ms": answer.switch_ms,
                "total_ms": answer.total_ms,
                "stages_ms": answer.stages_ms,
            });
            return (Outcome::Done, Some(times));
        }
        Ok(Ok(other)) => (
            format!("an answer of another kind: {}", other.to_json()),
            false,
        ),
        // A command the loop has not taken yet.
        Ok(Err(why)) => {
            let late = why.kind == Refusal::NotTaken;
            (why.reason, late)
        }
        Err(e) => (format!("no answer: {e}"), true),
    };
    if !late {
        return (Outcome::Refused { reason }, None);
    }
    // Late: did it go active after all? (Any newer generation than before means it did:
    // nothing else swaps during the burst.)
    let deadline = Instant::now() + Duration::from_secs(10);
    let active_later = loop {
        if generation(client)
            .zip(before)
            .is_some_and(|(now, b)| now > b)
        {
            break true;
        }
        if Instant::now() > deadline {
            break false;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    (
        Outcome::Late {
            reason,
            active_later,
        },
        None,
    )
}

/// The burst: `count` swaps alternating between two models, each after a quiet window.
fn burst(opts: &Options, instance: &str, count: u32) -> anyhow::Result<Vec<SwapRecord>> {
    let deadline = Instant::now() + Duration::from_secs(20);
    let client = loop {
        match ControlClient::connect(instance) {
            Ok(c) => break c,
            Err(e) if Instant::now() > deadline => anyhow::bail!("tribod never answered: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    // The run ends at its duration: swaps stop half a second before.
    let run_end = Instant::now() + Duration::from_secs_f64(opts.duration_s - 0.5);
    // Let the loop settle first.
    std::thread::sleep(Duration::from_secs(1));
    let mut records = Vec::new();
    let mut window = Duration::from_millis(20);
    for i in 0..count {
        if Instant::now() + 2 * window > run_end {
            break;
        }
        let so = if i % 2 == 0 {
            "libtribo_plugin_coulomb.so"
        } else {
            "libtribo_plugin_stribeck.so"
        };
        let plugin = std::path::absolute(opts.bin_dir.join(so))?;
        let quiet_start = counts(&client);
        std::thread::sleep(window);
        let start = counts(&client);
        let sent = Instant::now();
        let sent_ns = tribo_rt::clock::now_ns();
        let (outcome, daemon_ms) = one_swap(&client, &plugin);
        let took = sent.elapsed();
        let end = counts(&client);
        records.push(SwapRecord {
            plugin: plugin.display().to_string(),
            outcome,
            daemon_ms,
            client_ms: took.as_secs_f64() * 1e3,
            sent_ns,
            misses: end.0.saturating_sub(start.0),
            quiet_misses: start.0.saturating_sub(quiet_start.0),
            stale: end.1.saturating_sub(start.1),
            quiet_stale: start.1.saturating_sub(quiet_start.1),
        });
        window = took.clamp(Duration::from_millis(1), Duration::from_secs(2));
        // A gap, so the windows of one swap do not overlap the next's.
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(records)
}

impl SwapTimes {
    /// The figures of `swaps` (`count` asked for), beside the three runs they came from.
    fn of(count: u32, swaps: Vec<SwapRecord>, runs: [Run; 3]) -> Self {
        let done: Vec<&SwapRecord> = swaps
            .iter()
            .filter(|s| matches!(s.outcome, Outcome::Done))
            .collect();
        let spread = |f: &dyn Fn(&serde_json::Value) -> Option<f64>| {
            Spread::of(
                done.iter()
                    .filter_map(|s| s.daemon_ms.as_ref().and_then(f))
                    .collect(),
            )
        };
        SwapTimes {
            count,
            not_tried: count - swaps.len() as u32,
            done: done.len() as u32,
            refused: swaps
                .iter()
                .filter(|s| matches!(s.outcome, Outcome::Refused { .. }))
                .count() as u32,
            late: swaps
                .iter()
                .filter(|s| matches!(s.outcome, Outcome::Late { .. }))
                .count() as u32,
            prepare_ms: spread(&|t| t["prepare_ms"].as_f64()),
            copy_and_hash_ms: spread(&|t| t["stages_ms"]["copy_and_hash"].as_f64()),
            preflight_ms: spread(&|t| t["stages_ms"]["preflight"].as_f64()),
            map_and_check_ms: spread(&|t| t["stages_ms"]["map_and_check"].as_f64()),
            create_ms: spread(&|t| t["stages_ms"]["create"].as_f64()),
            switch_ms: spread(&|t| t["switch_ms"].as_f64()),
            total_ms: spread(&|t| t["total_ms"].as_f64()),
            client_ms: Spread::of(done.iter().map(|s| s.client_ms).collect()),
            misses_per_window: [
                swaps.iter().map(|s| s.misses).collect(),
                swaps.iter().map(|s| s.quiet_misses).collect(),
            ],
            stale_per_window: [
                swaps.iter().map(|s| s.stale).collect(),
                swaps.iter().map(|s| s.quiet_stale).collect(),
            ],
            swaps,
            runs,
        }
    }
}

/// The three runs and the report.
pub fn measure(
    opts: &Options,
    count: u32,
    host: HostFacts,
    mut progress: impl FnMut(&str),
) -> anyhow::Result<SwapReport> {
    let model = Some("libtribo_plugin_stribeck.so");
    progress(&format!(
        "[1/3] timer baseline: {} s at {} Hz",
        opts.duration_s, opts.rate_hz
    ));
    let timer = one_run(opts, Kind::timer("timer", None))?;
    let timer_miss_fraction = timer.deadline_misses as f64 / timer.expected_ticks.max(1) as f64;
    progress(&format!(
        "[2/3] no-swaps: {} s at {} Hz",
        opts.duration_s, opts.rate_hz
    ));
    let quiet = one_run(opts, Kind::timer("no-swaps", model))?;
    progress(&format!(
        "[3/3] swaps: {} s at {} Hz, {count} swaps after 1 s",
        opts.duration_s, opts.rate_hz
    ));
    let (busy, swaps) = one_run_with(opts, Kind::timer("swaps", model), |instance| {
        burst(opts, instance, count)
    })?;
    let times = SwapTimes::of(count, swaps, [timer, quiet, busy]);
    let marks: Vec<crate::plot::Mark> = times
        .swaps
        .iter()
        .map(|s| crate::plot::Mark {
            at_ns: s.sent_ns,
            label: "a swap requested",
        })
        .collect();
    let title = format!(
        "tribo-measure --swaps {count}: {} Hz, runs of {} s one after the other",
        opts.rate_hz, opts.duration_s
    );
    let plot =
        if crate::plot::latency_png(&opts.out.join("latency.png"), &title, &times.runs, &marks)? {
            Some("latency.png".to_owned())
        } else {
            progress("no TrueType font found (install fonts-dejavu-core): no plot written");
            None
        };
    let report = SwapReport {
        report: Report {
            host,
            rate_hz: opts.rate_hz,
            duration_s: opts.duration_s,
            runs: Vec::new(),
            rounds: Vec::new(),
            ratios: Vec::new(),
            sensor_to_actuator: Vec::new(),
            released_over_wake_up: Vec::new(),
            released_over_ping: Vec::new(),
            host_miss_fraction: timer_miss_fraction,
            full_over_timer_p99: None,
            timer_over_cyclictest_p99: None,
            plot,
        },
        swaps: times,
    };
    std::fs::write(
        opts.out.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(report)
}
