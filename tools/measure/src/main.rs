//! `tribo-measure`: the latency and jitter measurement run. See `docs/performance.md`.

#![forbid(unsafe_code)]

use std::path::PathBuf;

use clap::Parser;
use tribo_rt::ExitCode;

mod measure;
mod ping;
mod plot;
mod run;
mod swap;

use measure::{Options, measure};

/// Measures the control loop's wake-up latency, compute time and round trip: the timer
/// baseline, the IPC loop, the full loop with Stribeck and with neuro-fuzzy, the loops
/// released by the sample (event and spin wait) and the bare iceoryx2 event ping,
/// interleaved in short windows over several rounds (each ratio a median over the rounds,
/// with its bootstrap interval), then cyclictest when installed; writes DIR/report.json,
/// DIR/histogram.txt and a plot.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Loop rate, Hz.
    #[arg(long, default_value_t = 1000.0)]
    rate: f64,
    /// Length of each window, s (default 2; with --swaps, of each run, default 10).
    #[arg(long)]
    duration: Option<f64>,
    /// Rounds of interleaved windows: each round runs every kind once, in rotating order;
    /// each ratio is a median over the rounds.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=1000))]
    rounds: u32,
    /// Output folder.
    #[arg(long, default_value = "out/measure")]
    out: PathBuf,
    /// Do not ask for SCHED_FIFO, pinning, locked memory, timer slack or cpu_dma_latency.
    #[arg(long)]
    no_rt: bool,
    /// SCHED_FIFO priority of the daemon (the plant gets one less).
    #[arg(long, default_value_t = 80)]
    priority: i32,
    /// CPU of the daemon's loop (and of cyclictest).
    #[arg(long)]
    daemon_cpu: Option<usize>,
    /// CPU of the plant's loop.
    #[arg(long)]
    plant_cpu: Option<usize>,
    /// Phase-lock the timer-released daemon's releases to this long after the plant's
    /// sample timestamps (`[loop] phase_lock_offset_us`); free-running without it.
    #[arg(long, value_name = "US")]
    phase_lock_offset_us: Option<f64>,
    /// Skip cyclictest even when it is installed.
    #[arg(long)]
    no_cyclictest: bool,
    /// Measure hot swaps instead: a run without swaps, then one with N swaps between
    /// Stribeck and Coulomb (each swap timed), side by side.
    #[arg(long, value_name = "N")]
    swaps: Option<u32>,
}

fn main() -> std::process::ExitCode {
    cli().into()
}

fn cli() -> ExitCode {
    let args: Args = tribo_cli_docs::parse(tribo_cli_docs::Section::Command);
    let duration = args
        .duration
        .unwrap_or(if args.swaps.is_some() { 10.0 } else { 2.0 });
    let valid = (1.0..=100_000.0).contains(&args.rate) && duration > 0.0 && duration.is_finite();
    if !valid {
        eprintln!("tribo-measure: --rate must be in [1, 100000] Hz and --duration > 0 s");
        return ExitCode::Usage;
    }
    let period_us = 1e6 / args.rate;
    if let Some(offset) = args.phase_lock_offset_us
        && !(offset.is_finite() && offset.abs() < period_us)
    {
        eprintln!(
            "tribo-measure: --phase-lock-offset-us {offset} must be within one period ({period_us} us at {} Hz)",
            args.rate
        );
        return ExitCode::Usage;
    }
    let bin_dir = match std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(PathBuf::from))
    {
        Some(d) => d,
        None => {
            eprintln!("tribo-measure: cannot find the directory of this binary");
            return ExitCode::Usage;
        }
    };
    let options = Options {
        rate_hz: args.rate,
        duration_s: duration,
        rounds: args.rounds,
        out: args.out.clone(),
        bin_dir,
        realtime: !args.no_rt,
        priority: args.priority,
        daemon_cpu: args.daemon_cpu,
        plant_cpu: args.plant_cpu,
        phase_lock_offset_us: args.phase_lock_offset_us,
        cyclictest: !args.no_cyclictest,
        swaps: args.swaps.filter(|&n| n > 0),
    };
    let progress = |step: &str| eprintln!("{step}");
    let result = std::fs::create_dir_all(&options.out)
        .map_err(anyhow::Error::from)
        .and_then(|()| {
            let host = measure::host_facts(&options);
            match options.swaps {
                Some(count) => {
                    swap::measure(&options, count, host, progress).map(|r| r.to_string())
                }
                None => measure(&options, host, progress).map(|r| r.to_string()),
            }
        });
    match result {
        Ok(report) => {
            println!("{report}");
            println!("report: {}", args.out.join("report.json").display());
            ExitCode::Ok
        }
        Err(e) => {
            eprintln!("tribo-measure: {e:#}");
            ExitCode::Failed
        }
    }
}
