//! The measurement run behind `tribo-measure`: how late is the control loop, and whose
//! fault is it, the OS, the IPC, or the model?
//!
//! One after the other, on the same machine and with the same real-time settings:
//! 1. **timer**: `tribod` in `mode = "timer"`: the absolute-deadline loop alone;
//! 2. **ipc**: `tribo-plant` and `tribod` in realtime mode, PD only;
//! 3. **full-stribeck** and **full-neuro-fuzzy**: the same with a friction model;
//! 4. **sample-event**, **sample-spin** and **full-neuro-fuzzy-sample**: the loop released
//!    by the sample (`[loop] release = "sample"`), blocked on the plant's wake-up or
//!    spinning from just before the sample is due;
//! 5. **isolated-neuro-fuzzy-sample**: the last one with the model in its host
//!    (`[friction_model] isolation = "process"`), the rig's shipped way;
//! 6. **cyclictest** with matching interval, priority and affinity, when it is installed.
//!
//! The timer-released kinds are free-running, or phase-locked with
//! `--phase-lock-offset-us`.
//!
//! Writes `report.json` (percentiles, counts, host facts, the exact configs), a
//! cyclictest-style `histogram.txt`, and `latency.png` (when a TrueType font is installed),
//! and returns a one-screen summary.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::run::Run;
use serde::Serialize;
use tribo_rt::realtime::{HostFacts, Policy, RealtimeConfig};
use tribo_rt::stats::Percentiles;

/// What to measure and how.
#[derive(Debug, Clone)]
pub struct Options {
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Length of each run (each window of a round), s.
    pub duration_s: f64,
    /// Rounds of interleaved windows (timer baseline, IPC loop, full loops, in rotating
    /// order).
    pub rounds: u32,
    /// Output folder.
    pub out: PathBuf,
    /// Where `tribod`, `tribo-plant` and the plugins are.
    pub bin_dir: PathBuf,
    /// Ask for SCHED_FIFO, pinning, locked memory, timer slack and cpu_dma_latency.
    pub realtime: bool,
    /// FIFO priority of the daemon (the plant gets one less).
    pub priority: i32,
    /// CPU of the daemon's loop.
    pub daemon_cpu: Option<usize>,
    /// CPU of the plant's loop.
    pub plant_cpu: Option<usize>,
    /// Run cyclictest too when it is installed.
    pub cyclictest: bool,
    /// The daemon's `[loop] phase_lock_offset_us` in the runs with a plant.
    pub phase_lock_offset_us: Option<f64>,
    /// Instead of the latency runs: a run without swaps and one with this many.
    pub swaps: Option<u32>,
}

impl Options {
    /// What the bare event ping takes of these options.
    fn sides(&self) -> crate::ping::Sides {
        crate::ping::Sides {
            rate_hz: self.rate_hz,
            duration_s: self.duration_s,
            realtime: self.realtime,
            priority: self.priority,
            daemon_cpu: self.daemon_cpu,
            plant_cpu: self.plant_cpu,
        }
    }
}

/// One round of interleaved windows.
#[derive(Debug, Clone, Serialize)]
pub struct Round {
    /// From 0.
    pub round: u32,
    /// The kinds in the order they ran.
    pub order: Vec<String>,
    /// Each window's figures, in the plan's order (timer first).
    pub windows: Vec<Window>,
}

/// One window of a round.
#[derive(Debug, Clone, Serialize)]
pub struct Window {
    /// The kind of run.
    pub name: String,
    /// Ticks run.
    pub ticks: u64,
    /// Releases it held.
    pub expected_ticks: u64,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Wake-up p99, ns.
    pub wake_up_p99_ns: u64,
    /// Wake-up maximum, ns.
    pub wake_up_max_ns: u64,
}

/// A loop's wake-up p99 over the timer baseline's of the same round.
#[derive(Debug, Clone, Serialize)]
pub struct Ratio {
    /// The loop (`ipc`, `full-stribeck`, ...).
    pub name: String,
    /// The ratio in each round.
    pub per_round: Vec<f64>,
    /// Their median.
    pub median: f64,
    /// The 95 % bootstrap interval of the median.
    pub low: f64,
    /// See `low`.
    pub high: f64,
    /// The interval spans 1: the loop cannot be told from the host's own noise.
    pub within_noise: bool,
}

/// The whole measurement.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Host facts (the preflight).
    pub host: HostFacts,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Length of each run, s.
    pub duration_s: f64,
    /// One run per kind, its windows merged: ticks and misses summed, the wake-up
    /// histogram added up (its percentiles are the whole run's); the figures a histogram
    /// does not carry are the median window's (by wake-up p99). Then cyclictest.
    pub runs: Vec<Run>,
    /// Each round: its order and every window's figures.
    pub rounds: Vec<Round>,
    /// Each loop's wake-up p99 over the timer baseline's, round by round.
    pub ratios: Vec<Ratio>,
    /// Each loop's sensor-to-actuator p50 over the timer-released IPC loop's (`ipc`).
    pub sensor_to_actuator: Vec<Ratio>,
    /// Each sample-released loop's sensor-to-actuator p50 minus the timer baseline's
    /// wake-up p50, us.
    pub released_over_wake_up: Vec<Difference>,
    /// The same minus the bare event ping's wake-up p50 between the same CPUs, us.
    pub released_over_ping: Vec<Difference>,
    /// The share of its deadlines the timer baseline missed over all rounds: the host's own.
    pub host_miss_fraction: f64,
    /// Full loop (Stribeck) wake-up p99 over the timer baseline's: the median over rounds.
    pub full_over_timer_p99: Option<f64>,
    /// Timer baseline wake-up p99 over cyclictest's.
    pub timer_over_cyclictest_p99: Option<f64>,
    /// The plot file, if one was written.
    pub plot: Option<String>,
}

pub fn realtime_toml(opts: &Options, priority: i32, cpu: Option<usize>) -> String {
    if !opts.realtime {
        return String::new();
    }
    let mut s = format!(
        "[realtime]\npolicy = \"fifo\"\npriority = {priority}\nlock_memory = true\ntimer_slack_ns = 1\ncpu_dma_latency_us = 0\n"
    );
    if let Some(cpu) = cpu {
        let _ = writeln!(s, "cpu = {cpu}");
    }
    s
}

fn wait_process(
    child: &mut std::process::Child,
    what: &str,
    watchdog: Duration,
) -> anyhow::Result<()> {
    let start = Instant::now();
    let mut reported = 0;
    loop {
        // Long runs show progress every 5 s.
        let elapsed = start.elapsed().as_secs();
        if elapsed >= reported + 5 {
            reported = elapsed;
            eprintln!("    ... {elapsed} s");
        }
        if let Some(status) = child.try_wait()? {
            anyhow::ensure!(status.success(), "{what} failed: {status}");
            return Ok(());
        }
        if start.elapsed() > watchdog {
            let _ = child.kill();
            let _ = child.wait();
            anyhow::bail!("{what} did not finish within {watchdog:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn log(dir: &Path, name: &str) -> anyhow::Result<Stdio> {
    Ok(std::fs::File::create(dir.join(name))?.into())
}

/// What releases the daemon's ticks in a kind of run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Released {
    /// Its timer (free-running, or phase-locked with `--phase-lock-offset-us`).
    Timer,
    /// Each sample, waited for with this `[loop] wait`.
    Sample(&'static str),
    /// No loop: the bare iceoryx2 event ping between the two CPUs ([`crate::ping`]).
    Ping,
}

/// A kind of run: its name, its friction model, and what releases its ticks.
#[derive(Debug, Clone, Copy)]
pub struct Kind {
    /// The run's name (`timer` is the timer baseline, with no plant).
    pub name: &'static str,
    /// The plugin file, if any.
    pub model: Option<&'static str>,
    /// Timer or sample.
    pub released: Released,
    /// The model in a model host (`isolation = "process"`).
    pub isolated: bool,
}

impl Kind {
    /// A timer-released kind.
    pub const fn timer(name: &'static str, model: Option<&'static str>) -> Self {
        Self {
            name,
            model,
            released: Released::Timer,
            isolated: false,
        }
    }
}

pub fn one_run(opts: &Options, kind: Kind) -> anyhow::Result<Run> {
    one_window(opts, kind, None)
}

/// One run as window `round` of a round (its folder `NAME/round-N`).
fn one_window(opts: &Options, kind: Kind, round: Option<u32>) -> anyhow::Result<Run> {
    one_run_in(opts, kind, round, |_| Ok(())).map(|(run, ())| run)
}

/// One run, with `during(instance)` called while the daemon runs.
pub fn one_run_with<T>(
    opts: &Options,
    kind: Kind,
    during: impl FnOnce(&str) -> anyhow::Result<T>,
) -> anyhow::Result<(Run, T)> {
    one_run_in(opts, kind, None, during)
}

fn one_run_in<T>(
    opts: &Options,
    kind: Kind,
    round: Option<u32>,
    during: impl FnOnce(&str) -> anyhow::Result<T>,
) -> anyhow::Result<(Run, T)> {
    let Kind { name, model, .. } = kind;
    let (dir, instance) = match round {
        None => (
            opts.out.join(name),
            format!("measure-{}-{name}", std::process::id()),
        ),
        Some(r) => (
            opts.out.join(name).join(format!("round-{r}")),
            format!("measure-{}-{name}-{r}", std::process::id()),
        ),
    };
    std::fs::create_dir_all(&dir)?;
    let mode = if model.is_none() && name == "timer" {
        "timer"
    } else {
        "realtime"
    };
    let daemon_cfg = daemon_config(opts, &instance, mode, kind);
    std::fs::write(dir.join("daemon.toml"), &daemon_cfg)?;
    let plant = if mode == "realtime" {
        Some(start_plant(opts, &dir, &instance)?)
    } else {
        None
    };
    let watchdog = Duration::from_secs_f64(opts.duration_s + 60.0);
    let mut daemon_child = Command::new(opts.bin_dir.join("tribod"))
        .arg("daemon.toml")
        .current_dir(&dir)
        // The crash memory beside the run's other files, as systemd's StateDirectory=
        // (absolute: the daemon runs in `dir`, so a relative --out would name another).
        .env("STATE_DIRECTORY", std::path::absolute(&dir)?)
        .stdin(Stdio::null())
        .stdout(log(&dir, "daemon.log")?)
        .stderr(log(&dir, "daemon.stderr")?)
        .spawn()
        .map_err(|e| anyhow::anyhow!("cannot start tribod: {e}"))?;
    let during = during(&instance);
    let daemon = wait_process(&mut daemon_child, "tribod", watchdog);
    let plant_cfg = match plant {
        Some((mut plant, cfg)) => {
            let start = Instant::now();
            while plant.try_wait()?.is_none() {
                if start.elapsed() > watchdog {
                    let _ = plant.kill();
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            Some(cfg)
        }
        None => None,
    };
    daemon.map_err(|e| anyhow::anyhow!("{e} (logs in {})", dir.display()))?;
    let during = during.map_err(|e| anyhow::anyhow!("{e:#} (logs in {})", dir.display()))?;
    let run = read_run(opts, name, &dir, daemon_cfg, plant_cfg)?;
    Ok((run, during))
}

/// The daemon's config for one run of `mode` (`timer` or `realtime`) of `kind`.
fn daemon_config(opts: &Options, instance: &str, mode: &str, kind: Kind) -> String {
    let period_ms = 1e3 / opts.rate_hz;
    let release = match (opts.phase_lock_offset_us, mode, kind.released) {
        (_, "realtime", Released::Sample(wait)) => {
            format!("release = \"sample\"\nwait = \"{wait}\"\n")
        }
        (Some(offset), "realtime", Released::Timer) => {
            format!("phase_lock_offset_us = {offset:?}\n")
        }
        _ => String::new(),
    };
    let mut daemon_cfg = format!(
        "[ipc]\ninstance = \"{instance}\"\n[loop]\nmode = \"{mode}\"\nrate_hz = {:?}\nduration_s = {:?}\nmax_sensor_age_ms = {:?}\nexit_on_end_of_run = false\n{release}[summary]\njson_path = \"summary.json\"\n{}",
        opts.rate_hz,
        opts.duration_s,
        (3.0 * period_ms).max(0.2),
        realtime_toml(opts, opts.priority, opts.daemon_cpu)
    );
    if let Some(model) = kind.model {
        let _ = write!(
            daemon_cfg,
            "[friction_model]\nplugin = {:?}\nisolation = {:?}\n",
            opts.bin_dir.join(model).display().to_string(),
            if kind.isolated { "process" } else { "none" }
        );
    }
    daemon_cfg
}

/// Starts the realtime plant of a run in `dir`: the process, and its config.
fn start_plant(
    opts: &Options,
    dir: &Path,
    instance: &str,
) -> anyhow::Result<(std::process::Child, String)> {
    let cfg = format!(
        "[ipc]\ninstance = \"{instance}\"\n[run]\nmode = \"realtime\"\napply = \"on_arrival\"\nrate_hz = {:?}\nduration_s = {:?}\n{}",
        opts.rate_hz,
        opts.duration_s + 1.0,
        realtime_toml(opts, opts.priority - 1, opts.plant_cpu)
    );
    std::fs::write(dir.join("plant.toml"), &cfg)?;
    let plant = Command::new(opts.bin_dir.join("tribo-plant"))
        .arg("plant.toml")
        .args(["--summary-json", "plant-summary.json"])
        .current_dir(dir)
        .stdout(log(dir, "plant.log")?)
        .stderr(log(dir, "plant.stderr")?)
        .spawn()?;
    Ok((plant, cfg))
}

/// A finished run's figures, from the summaries in `dir` (the plant's, when it ran), with
/// the configs it ran with.
fn read_run(
    opts: &Options,
    name: &str,
    dir: &Path,
    daemon_config: String,
    plant_config: Option<String>,
) -> anyhow::Result<Run> {
    let with_plant = plant_config.is_some();
    let period_ms = 1e3 / opts.rate_hz;
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json"))?)?;
    let pct = |v: &serde_json::Value| {
        serde_json::from_value::<Percentiles>(v.clone()).unwrap_or_default()
    };
    let latency = &summary["latency"];
    let plant_summary = with_plant
        .then(|| std::fs::read_to_string(dir.join("plant-summary.json")).ok())
        .flatten()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    let sensor_to_actuator = plant_summary.as_ref().map(|p| pct(&p["round_trip_ns"]));
    let sensor_to_actuator_recorded = plant_summary
        .and_then(|p| serde_json::from_value(p["round_trip_recorded"].clone()).ok())
        .unwrap_or_default();
    Ok(Run {
        name: name.to_owned(),
        ticks: summary["ticks"].as_u64().unwrap_or(0),
        expected_ticks: (opts.duration_s * opts.rate_hz).round() as u64,
        deadline_misses: summary["deadline_misses"].as_u64().unwrap_or(0),
        stale_ticks: summary["stale_ticks"].as_u64().unwrap_or(0),
        wake_up_ns: pct(&latency["wake_up_ns"]),
        period_error_ns: pct(&latency["period_error_ns"]),
        compute_ns: pct(&latency["compute_ns"]),
        sensor_age_ns: pct(&latency["sensor_age_ns"]),
        sensor_to_actuator_ns: sensor_to_actuator,
        sensor_to_actuator_recorded,
        wake_up_recorded: serde_json::from_value(latency["wake_up_recorded"].clone())
            .unwrap_or_default(),
        wake_up_over_time: over_time(&latency["wake_up_over_time"], period_ms * 1e6),
        over_time_slice_s: latency["wake_up_over_time"]["slice_ticks"]
            .as_u64()
            .unwrap_or(1) as f64
            * period_ms
            / 1e3,
        daemon_config,
        plant_config,
        realtime_granted: summary["realtime"].clone(),
    })
}

/// The daemon's `wake_up_over_time` as (slice start ns, worst ns), at `period_ns` a release.
fn over_time(series: &serde_json::Value, period_ns: f64) -> Vec<(u64, u64)> {
    let start = series["start_ns"].as_u64().unwrap_or(0);
    let slice_ns = series["slice_ticks"].as_u64().unwrap_or(1) as f64 * period_ns;
    series["max_ns"]
        .as_array()
        .into_iter()
        .flatten()
        .enumerate()
        .filter_map(|(i, v)| Some((start + (i as f64 * slice_ns) as u64, v.as_u64()?)))
        .collect()
}

const NEURO_FUZZY: Option<&str> = Some("libtribo_plugin_neuro_fuzzy.so");

/// The kinds of run a measurement interleaves: the timer baseline first (the ratios'
/// denominator), the timer-released IPC loop second (the sensor-to-actuator ratios'), then
/// the full loops and the loops released by the sample.
const PLAN: [Kind; 9] = [
    Kind::timer("timer", None),
    Kind::timer("ipc", None),
    Kind::timer("full-stribeck", Some("libtribo_plugin_stribeck.so")),
    Kind::timer("full-neuro-fuzzy", NEURO_FUZZY),
    Kind {
        name: "sample-event",
        model: None,
        released: Released::Sample("event"),
        isolated: false,
    },
    Kind {
        name: "sample-spin",
        model: None,
        released: Released::Sample("spin"),
        isolated: false,
    },
    Kind {
        name: "full-neuro-fuzzy-sample",
        model: NEURO_FUZZY,
        released: Released::Sample("event"),
        isolated: false,
    },
    Kind {
        name: "isolated-neuro-fuzzy-sample",
        model: NEURO_FUZZY,
        released: Released::Sample("event"),
        isolated: true,
    },
    Kind {
        name: "event-ping",
        model: None,
        released: Released::Ping,
        isolated: false,
    },
];

/// Where in [`PLAN`] the kinds are whose `released` `pick` takes.
fn kinds(pick: impl Fn(Released) -> bool) -> impl Iterator<Item = usize> {
    (0..PLAN.len()).filter(move |&k| pick(PLAN[k].released))
}

/// A kind's windows as one run: counts summed, wake-up histograms added; the rest is the
/// median window's (by wake-up p99).
fn merged(windows: &[Run]) -> Run {
    let sum_histograms = |of: fn(&Run) -> &[(u64, u64)]| {
        let mut histogram = std::collections::BTreeMap::<u64, u64>::new();
        for w in windows {
            for &(ns, count) in of(w) {
                *histogram.entry(ns).or_default() += count;
            }
        }
        histogram.into_iter().collect::<Vec<(u64, u64)>>()
    };
    let recorded = sum_histograms(|w| &w.wake_up_recorded);
    let s2a = sum_histograms(|w| &w.sensor_to_actuator_recorded);
    let mut by_p99: Vec<&Run> = windows.iter().collect();
    by_p99.sort_by_key(|w| w.wake_up_ns.p99);
    let typical = by_p99[by_p99.len() / 2];
    let sum = |f: fn(&Run) -> u64| windows.iter().map(f).sum::<u64>();
    Run {
        name: typical.name.clone(),
        ticks: sum(|w| w.ticks),
        expected_ticks: sum(|w| w.expected_ticks),
        deadline_misses: sum(|w| w.deadline_misses),
        stale_ticks: sum(|w| w.stale_ticks),
        wake_up_ns: percentiles_of(&recorded),
        wake_up_recorded: recorded,
        sensor_to_actuator_ns: typical.sensor_to_actuator_ns.map(|_| percentiles_of(&s2a)),
        sensor_to_actuator_recorded: s2a,
        wake_up_over_time: {
            let mut all: Vec<(u64, u64)> = windows
                .iter()
                .flat_map(|w| w.wake_up_over_time.iter().copied())
                .collect();
            all.sort_unstable();
            all
        },
        ..typical.clone()
    }
}

impl Window {
    fn of(run: &Run) -> Self {
        Self {
            name: run.name.clone(),
            ticks: run.ticks,
            expected_ticks: run.expected_ticks,
            deadline_misses: run.deadline_misses,
            wake_up_p99_ns: run.wake_up_ns.p99,
            wake_up_max_ns: run.wake_up_ns.max,
        }
    }
}

impl Ratio {
    /// `windows`' figure over `baseline`'s, round by round.
    fn of(name: &str, windows: &[Run], baseline: &[Run], figure: fn(&Run) -> u64) -> Self {
        let per_round: Vec<f64> = windows
            .iter()
            .zip(baseline)
            .map(|(w, b)| figure(w) as f64 / (figure(b) as f64).max(1.0))
            .collect();
        let (low, high) = bootstrap_median_interval(&per_round, 0.95);
        Self {
            name: name.to_owned(),
            median: median(&per_round),
            within_noise: low <= 1.0 && 1.0 <= high,
            low,
            high,
            per_round,
        }
    }
}

/// A loop's figure minus a baseline's wake-up p50, round by round, us.
#[derive(Debug, Clone, Serialize)]
pub struct Difference {
    /// The loop.
    pub name: String,
    /// The difference in each round, us.
    pub per_round: Vec<f64>,
    /// Their median, us.
    pub median: f64,
    /// The 95 % bootstrap interval of the median, us.
    pub low: f64,
    /// See `low`.
    pub high: f64,
}

impl Difference {
    fn of(name: &str, windows: &[Run], baseline: &[Run], figure: fn(&Run) -> u64) -> Self {
        let per_round: Vec<f64> = windows
            .iter()
            .zip(baseline)
            .map(|(w, t)| (figure(w) as f64 - t.wake_up_ns.p50 as f64) / 1e3)
            .collect();
        let (low, high) = bootstrap_median_interval(&per_round, 0.95);
        Self {
            name: name.to_owned(),
            median: median(&per_round),
            low,
            high,
            per_round,
        }
    }
}

fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// The `level` interval of the median of `values` by the percentile bootstrap: the
/// medians of 4000 resamples with replacement, their `(1 - level) / 2` and
/// `(1 + level) / 2` quantiles. The resampling is seeded: the same rounds give the same
/// interval.
fn bootstrap_median_interval(values: &[f64], level: f64) -> (f64, f64) {
    const RESAMPLES: usize = 4000;
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    // SplitMix64: enough for resampling indices.
    let mut next = || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let n = values.len();
    let mut sample = vec![0.0; n];
    let mut medians: Vec<f64> = (0..RESAMPLES)
        .map(|_| {
            for s in sample.iter_mut() {
                *s = values[(next() % n as u64) as usize];
            }
            median(&sample)
        })
        .collect();
    medians.sort_by(f64::total_cmp);
    let at = |q: f64| medians[((RESAMPLES - 1) as f64 * q).round() as usize];
    (at((1.0 - level) / 2.0), at((1.0 + level) / 2.0))
}

/// Percentiles from a histogram of (value ns, count) pairs.
fn percentiles_of(hist: &[(u64, u64)]) -> Percentiles {
    let count: u64 = hist.iter().map(|h| h.1).sum();
    if count == 0 {
        return Percentiles::default();
    }
    let at = |q: f64| {
        let target = (q * count as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for &(v, c) in hist {
            seen += c;
            if seen >= target {
                return v;
            }
        }
        hist.last().map(|h| h.0).unwrap_or(0)
    };
    Percentiles {
        count,
        min: hist.iter().find(|h| h.1 > 0).map(|h| h.0).unwrap_or(0),
        mean: hist.iter().map(|&(v, c)| v as f64 * c as f64).sum::<f64>() / count as f64,
        p50: at(0.5),
        p90: at(0.9),
        p99: at(0.99),
        p99_9: at(0.999),
        p99_99: at(0.9999),
        max: hist
            .iter()
            .rev()
            .find(|h| h.1 > 0)
            .map(|h| h.0)
            .unwrap_or(0),
    }
}

/// cyclictest for `seconds` (as long as the timer baseline's windows together).
fn cyclictest(opts: &Options, seconds: f64) -> Option<Run> {
    let interval_us = (1e6 / opts.rate_hz).round() as u64;
    let loops = (seconds * opts.rate_hz).round() as u64;
    let mut cmd = Command::new("cyclictest");
    cmd.args(["-m", "-q", "-t", "1", "-h", "5000"])
        .args(["-p", &opts.priority.to_string()])
        .args(["-i", &interval_us.to_string()])
        .args(["-l", &loops.to_string()]);
    if let Some(cpu) = opts.daemon_cpu {
        cmd.args(["-a", &cpu.to_string()]);
    }
    let output = cmd.output().ok()?;
    if !output.status.success() {
        return None;
    }
    let text = String::from_utf8_lossy(&output.stdout);
    // Histogram lines are "<us> <count>"; the overflow count comes in "# Histogram Overflows".
    let hist: Vec<(u64, u64)> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            Some((
                it.next()?.parse::<u64>().ok()? * 1000,
                it.next()?.parse::<u64>().ok()?,
            ))
        })
        .filter(|h| h.1 > 0)
        .collect();
    let p = percentiles_of(&hist);
    Some(Run {
        name: "cyclictest".into(),
        ticks: p.count,
        expected_ticks: loops,
        deadline_misses: 0,
        stale_ticks: 0,
        wake_up_ns: p,
        period_error_ns: Percentiles::default(),
        compute_ns: Percentiles::default(),
        sensor_age_ns: Percentiles::default(),
        sensor_to_actuator_ns: None,
        sensor_to_actuator_recorded: Vec::new(),
        wake_up_recorded: hist,
        wake_up_over_time: Vec::new(),
        over_time_slice_s: 0.0,
        daemon_config: format!("{cmd:?}"),
        plant_config: None,
        realtime_granted: serde_json::Value::Null,
    })
}

/// A cyclictest-style histogram: one row per microsecond, one column per run.
fn text_histogram(runs: &[Run]) -> String {
    let mut rows = std::collections::BTreeMap::<u64, Vec<u64>>::new();
    for (i, run) in runs.iter().enumerate() {
        for &(ns, count) in &run.wake_up_recorded {
            rows.entry(ns / 1000).or_insert_with(|| vec![0; runs.len()])[i] += count;
        }
    }
    let mut s = String::from("# Histogram of wake-up latency, 1 us buckets\n# us");
    for run in runs {
        let _ = write!(s, " {:>16}", run.name);
    }
    s.push('\n');
    for (us, counts) in &rows {
        let _ = write!(s, "{us:06}");
        for c in counts {
            let _ = write!(s, " {c:>16}");
        }
        s.push('\n');
    }
    for run in runs {
        let p = &run.wake_up_ns;
        let _ = writeln!(
            s,
            "# {:<28} count {:>9}  min {:>7} us  p50 {:>7} us  p99 {:>7} us  p99.9 {:>7} us  max {:>7} us",
            run.name,
            p.count,
            p.min / 1000,
            p.p50 / 1000,
            p.p99 / 1000,
            p.p99_9 / 1000,
            p.max / 1000
        );
    }
    s
}

/// Runs the whole measurement; `progress` is told each step.
/// The host's facts for the real-time settings `opts` asks for.
pub fn host_facts(opts: &Options) -> HostFacts {
    let request = RealtimeConfig {
        policy: if opts.realtime {
            Policy::Fifo
        } else {
            Policy::Other
        },
        priority: opts.priority,
        cpu: opts.daemon_cpu,
        lock_memory: opts.realtime,
        stack_prefault_bytes: 256 * 1024,
        timer_slack_ns: opts.realtime.then_some(1),
        cpu_dma_latency_us: opts.realtime.then_some(0),
        require_rt: false,
    };
    HostFacts::gather(&request)
}

/// The windows of each kind of run (in plan order), and the order each round ran them in.
type Rounds = (Vec<Vec<Run>>, Vec<Vec<String>>);

/// Every round of the plan, in an order rotated each round.
fn run_rounds(
    opts: &Options,
    rounds: u32,
    progress: &mut impl FnMut(&str),
) -> anyhow::Result<Rounds> {
    let mut windows: Vec<Vec<Run>> = vec![Vec::new(); PLAN.len()];
    let mut orders = Vec::new();
    for round in 0..rounds {
        // Rotating order: each kind runs first in some round and last in another, so a
        // drift of the host over the measurement is spread over all of them.
        let order: Vec<usize> = (0..PLAN.len())
            .map(|i| (i + round as usize) % PLAN.len())
            .collect();
        for (step, &kind) in order.iter().enumerate() {
            let name = PLAN[kind].name;
            progress(&format!(
                "[round {}/{rounds}, {}/{}] {name}: {} s at {} Hz",
                round + 1,
                step + 1,
                PLAN.len(),
                opts.duration_s,
                opts.rate_hz
            ));
            windows[kind].push(match PLAN[kind].released {
                Released::Ping => crate::ping::event_ping(&opts.sides(), name, round)?,
                _ => one_window(opts, PLAN[kind], Some(round))?,
            });
        }
        orders.push(
            order
                .iter()
                .map(|&k| PLAN[k].name.to_owned())
                .collect::<Vec<_>>(),
        );
    }
    Ok((windows, orders))
}

/// The latency measurement: the runs one after the other on `host`.
pub fn measure(
    opts: &Options,
    host: HostFacts,
    mut progress: impl FnMut(&str),
) -> anyhow::Result<Report> {
    let rounds = opts.rounds.max(1);
    let (windows, orders) = run_rounds(opts, rounds, &mut progress)?;
    let mut runs: Vec<Run> = windows.iter().map(|w| merged(w)).collect();
    let rounds_recorded = orders
        .into_iter()
        .enumerate()
        .map(|(r, order)| Round {
            round: r as u32,
            order,
            windows: windows.iter().map(|w| Window::of(&w[r])).collect(),
        })
        .collect();
    let ratios: Vec<Ratio> = (1..PLAN.len())
        .map(|k| Ratio::of(PLAN[k].name, &windows[k], &windows[0], |r| r.wake_up_ns.p99))
        .collect();
    let s2a_p50 = |r: &Run| r.sensor_to_actuator_ns.map_or(0, |p| p.p50);
    // Every loop with a plant after the timer-released IPC loop (index 1), over it.
    let sensor_to_actuator: Vec<Ratio> = kinds(|r| r != Released::Ping)
        .filter(|&k| k > 1)
        .map(|k| Ratio::of(PLAN[k].name, &windows[k], &windows[1], s2a_p50))
        .collect();
    // The goal of the sample-released loop: its sensor-to-actuator median against the
    // timer baseline's wake-up median and against the bare event ping's, round by round.
    let by_sample = || kinds(|r| matches!(r, Released::Sample(_)));
    let ping = kinds(|r| r == Released::Ping)
        .next()
        .expect("the plan holds the ping");
    let released_over_wake_up: Vec<Difference> = by_sample()
        .map(|k| Difference::of(PLAN[k].name, &windows[k], &windows[0], s2a_p50))
        .collect();
    let released_over_ping: Vec<Difference> = by_sample()
        .map(|k| Difference::of(PLAN[k].name, &windows[k], &windows[ping], s2a_p50))
        .collect();
    let (timer_misses, timer_expected) = windows[0].iter().fold((0, 0), |(m, e), w| {
        (m + w.deadline_misses, e + w.expected_ticks)
    });
    if opts.cyclictest {
        let seconds = opts.duration_s * f64::from(rounds);
        progress(&format!(
            "cyclictest: {seconds} s at {} Hz (the timer baseline's windows together)",
            opts.rate_hz
        ));
        if let Some(run) = cyclictest(opts, seconds) {
            runs.push(run);
        } else {
            progress("cyclictest is not installed or failed; skipped");
        }
    }
    let p99 = |name: &str| {
        runs.iter()
            .find(|r| r.name == name)
            .map(|r| r.wake_up_ns.p99 as f64)
    };
    let median_ratio = |name: &str| ratios.iter().find(|r| r.name == name).map(|r| r.median);
    let ratio = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        _ => None,
    };
    std::fs::write(opts.out.join("histogram.txt"), text_histogram(&runs))?;
    // Text in the plot needs a TrueType font (Debian: fonts-dejavu-core); without one the
    // report says so instead of failing.
    let title = format!(
        "tribo-measure: {} Hz, {rounds} rounds of {} s windows",
        opts.rate_hz, opts.duration_s
    );
    let plot_file = if crate::plot::latency_png(&opts.out.join("latency.png"), &title, &runs, &[])?
    {
        Some("latency.png".to_owned())
    } else {
        progress("no TrueType font found (install fonts-dejavu-core): no plot written");
        None
    };
    let report = Report {
        host,
        rate_hz: opts.rate_hz,
        duration_s: opts.duration_s,
        full_over_timer_p99: median_ratio("full-stribeck"),
        rounds: rounds_recorded,
        host_miss_fraction: timer_misses as f64 / timer_expected.max(1) as f64,
        ratios,
        sensor_to_actuator,
        released_over_wake_up,
        released_over_ping,
        timer_over_cyclictest_p99: ratio(p99("timer"), p99("cyclictest")),
        plot: plot_file,
        runs,
    };
    std::fs::write(
        opts.out.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(report)
}

/// The table of runs: ticks, misses, wake-up latency, compute p99, then a second table
/// of the sensor-to-actuator latency of the runs with a plant.
pub fn write_runs(f: &mut std::fmt::Formatter<'_>, runs: &[Run]) -> std::fmt::Result {
    writeln!(
        f,
        "{:<28} {:>9} {:>7} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "wake-up", "ticks", "misses", "p50 us", "p99 us", "p99.9 us", "max us", "compute99"
    )?;
    for r in runs {
        let w = &r.wake_up_ns;
        writeln!(
            f,
            "{:<28} {:>9} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10.2}",
            r.name,
            r.ticks,
            r.deadline_misses,
            w.p50 as f64 / 1e3,
            w.p99 as f64 / 1e3,
            w.p99_9 as f64 / 1e3,
            w.max as f64 / 1e3,
            r.compute_ns.p99 as f64 / 1e3,
        )?;
    }
    let with_plant: Vec<(&Run, &Percentiles)> = runs
        .iter()
        .filter_map(|r| r.sensor_to_actuator_ns.as_ref().map(|p| (r, p)))
        .collect();
    if with_plant.is_empty() {
        return Ok(());
    }
    writeln!(
        f,
        "{:<28} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "sensor-to-actuator", "commands", "min us", "p50 us", "p99 us", "p99.9 us", "max us"
    )?;
    for (r, p) in with_plant {
        writeln!(
            f,
            "{:<28} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            r.name,
            p.count,
            p.min as f64 / 1e3,
            p.p50 as f64 / 1e3,
            p.p99 as f64 / 1e3,
            p.p99_9 as f64 / 1e3,
            p.max as f64 / 1e3,
        )?;
    }
    Ok(())
}

/// One line a ratio: its median, interval, and whether it is within the host's noise.
fn write_ratios(f: &mut std::fmt::Formatter<'_>, ratios: &[Ratio]) -> std::fmt::Result {
    for r in ratios {
        let noise = if r.within_noise {
            "  within the host's noise"
        } else {
            ""
        };
        writeln!(
            f,
            "  {:<28} {:.2} [{:.2}, {:.2}]{noise}",
            r.name, r.median, r.low, r.high
        )?;
    }
    Ok(())
}

/// One line a difference: its median and interval, us.
fn write_differences(
    f: &mut std::fmt::Formatter<'_>,
    differences: &[Difference],
) -> std::fmt::Result {
    for d in differences {
        writeln!(
            f,
            "  {:<28} {:+.1} [{:+.1}, {:+.1}]",
            d.name, d.median, d.low, d.high
        )?;
    }
    Ok(())
}

impl Report {
    /// The first line: rate, run length, preemption model.
    pub fn write_header(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} Hz, {} s per window; preemption {}",
            self.rate_hz, self.duration_s, self.host.preemption
        )
    }
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.write_header(f)?;
        write_runs(f, &self.runs)?;
        let fmt_ratio = |r: Option<f64>| r.map_or("n/a".to_owned(), |r| format!("{r:.2}"));
        writeln!(
            f,
            "wake-up p99 over the timer baseline's, median of {} interleaved rounds [95 % bootstrap interval]:",
            self.rounds.len()
        )?;
        write_ratios(f, &self.ratios)?;
        writeln!(
            f,
            "sensor-to-actuator p50 over the timer-released ipc loop's [95 % interval]:"
        )?;
        write_ratios(f, &self.sensor_to_actuator)?;
        writeln!(
            f,
            "released by the sample: sensor-to-actuator p50 minus the timer baseline's wake-up p50, us [95 % interval]:"
        )?;
        write_differences(f, &self.released_over_wake_up)?;
        writeln!(
            f,
            "released by the sample: sensor-to-actuator p50 minus the bare event ping's wake-up p50, us [95 % interval]:"
        )?;
        write_differences(f, &self.released_over_ping)?;
        let timer = self.rounds.iter().flat_map(|r| r.windows.first());
        let (misses, expected) = timer.fold((0, 0), |(m, e), w| {
            (m + w.deadline_misses, e + w.expected_ticks)
        });
        writeln!(
            f,
            "the host itself (timer baseline) missed {:.3} % of its deadlines ({misses} of {expected})",
            self.host_miss_fraction * 100.0
        )?;
        writeln!(
            f,
            "full loop / timer baseline, wake-up p99: {} (median over rounds)",
            fmt_ratio(self.full_over_timer_p99)
        )?;
        write!(
            f,
            "timer baseline / cyclictest, wake-up p99: {}",
            fmt_ratio(self.timer_over_cyclictest_p99)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bootstrap_interval_holds_the_median_and_spans_one_only_when_it_should() {
        let clear = [1.8, 1.9, 2.0, 2.1, 2.2];
        let (low, high) = bootstrap_median_interval(&clear, 0.95);
        assert!(low <= 2.0 && 2.0 <= high && low > 1.0, "{low} {high}");
        let noisy = [0.6, 0.9, 1.1, 1.4, 2.5];
        let (low, high) = bootstrap_median_interval(&noisy, 0.95);
        assert!(low <= 1.0 && 1.0 <= high, "{low} {high}");
        // Seeded: the same rounds, the same interval.
        assert_eq!(bootstrap_median_interval(&noisy, 0.95), (low, high));
        assert_eq!(median(&[3.0, 1.0, 2.0, 4.0]), 2.5);
    }

    #[test]
    fn percentiles_from_a_histogram() {
        let hist = [(1000, 50), (2000, 40), (9000, 9), (50_000, 1)];
        let p = percentiles_of(&hist);
        assert_eq!(
            (p.count, p.min, p.p50, p.p90, p.p99, p.max),
            (100, 1000, 1000, 2000, 9000, 50_000)
        );
    }
}
