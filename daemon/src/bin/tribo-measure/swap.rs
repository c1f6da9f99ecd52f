//! `tribo-measure --swaps N`: what a hot swap costs. Two realtime runs of the same length
//! with the Stribeck model, one after the other: the first left alone, the second taking a
//! burst of N swaps back and forth between Stribeck and Coulomb, each timed from request to
//! the new model being active (the daemon's own clock). Jitter and misses are compared
//! side by side.

use std::time::{Duration, Instant};

use serde::Serialize;
use tribo_protocol::control::ControlClient;
use tribo_protocol::rt::HostFacts;

use crate::measure::{Options, Report, Run, one_run_with, write_runs};

/// Median, 90th percentile and maximum of one swap phase, ms.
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

/// The swaps' timings.
#[derive(Debug, Clone, Serialize)]
pub struct SwapTimes {
    /// Swaps done.
    pub count: u32,
    /// Request received to instance ready (copy, load, create), ms.
    pub prepare_ms: Spread,
    /// Command queued to the loop taking it at a tick boundary, ms.
    pub switch_ms: Spread,
    /// Request received to the new model active, ms.
    pub total_ms: Spread,
    /// Round trip seen by the client (triboctl's view), ms.
    pub client_ms: Spread,
    /// The run without swaps and the run with them.
    pub runs: [Run; 2],
}

impl std::fmt::Display for SwapTimes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "{} swaps (ms)      median      p90      max", self.count)?;
        for (name, s) in [
            ("prepare", self.prepare_ms),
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
        let [a, b] = &self.runs;
        let ratio = |x: u64, y: u64| if y > 0 { x as f64 / y as f64 } else { f64::NAN };
        write!(
            f,
            "with swaps / without, wake-up p50 {:.2}, p99 {:.2}",
            ratio(b.wake_up_ns.p50, a.wake_up_ns.p50),
            ratio(b.wake_up_ns.p99, a.wake_up_ns.p99)
        )
    }
}

/// The burst: `count` swaps, alternating models, each answer parsed.
fn burst(opts: &Options, instance: &str, count: u32) -> anyhow::Result<[Vec<f64>; 4]> {
    let deadline = Instant::now() + Duration::from_secs(20);
    let client = loop {
        match ControlClient::connect(instance) {
            Ok(c) => break c,
            Err(e) if Instant::now() > deadline => anyhow::bail!("tribod never answered: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    // Let the loop settle first.
    std::thread::sleep(Duration::from_secs(1));
    let mut times: [Vec<f64>; 4] = Default::default();
    for i in 0..count {
        let so = if i % 2 == 0 {
            "libtribo_plugin_coulomb.so"
        } else {
            "libtribo_plugin_stribeck.so"
        };
        let request = serde_json::json!({
            "command": "swap",
            "plugin": std::path::absolute(opts.bin_dir.join(so))?,
        });
        let sent = Instant::now();
        let answer = client
            .request(&request.to_string(), Duration::from_secs(10))?
            .map_err(|why| anyhow::anyhow!("swap {i} refused: {why}"))?;
        let client_ms = sent.elapsed().as_secs_f64() * 1e3;
        let answer: serde_json::Value = serde_json::from_str(&answer)?;
        for (slot, key) in times
            .iter_mut()
            .zip(["prepare_ms", "switch_ms", "total_ms"])
        {
            slot.push(
                answer[key]
                    .as_f64()
                    .ok_or_else(|| anyhow::anyhow!("no {key} in {answer}"))?,
            );
        }
        times[3].push(client_ms);
    }
    Ok(times)
}

/// Both runs and the report.
pub fn measure(
    opts: &Options,
    count: u32,
    host: HostFacts,
    mut progress: impl FnMut(&str),
) -> anyhow::Result<Report> {
    let model = Some("libtribo_plugin_stribeck.so");
    progress(&format!(
        "[1/2] no-swaps: {} s at {} Hz",
        opts.duration_s, opts.rate_hz
    ));
    let (quiet, ()) = one_run_with(opts, "no-swaps", model, |_| Ok(()))?;
    progress(&format!(
        "[2/2] swaps: {} s at {} Hz, {count} swaps after 1 s",
        opts.duration_s, opts.rate_hz
    ));
    let (busy, [prepare, switch, total, client]) =
        one_run_with(opts, "swaps", model, |instance| {
            burst(opts, instance, count)
        })?;
    let swaps = SwapTimes {
        count,
        prepare_ms: Spread::of(prepare),
        switch_ms: Spread::of(switch),
        total_ms: Spread::of(total),
        client_ms: Spread::of(client),
        runs: [quiet, busy],
    };
    let report = Report {
        host,
        rate_hz: opts.rate_hz,
        duration_s: opts.duration_s,
        runs: Vec::new(),
        full_over_timer_p99: None,
        timer_over_cyclictest_p99: None,
        plot: None,
        swaps: Some(swaps),
    };
    std::fs::write(
        opts.out.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    Ok(report)
}
