//! `tribo-plant`: runs the simulated rig as a process. See `tribo-plant --help`.

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use clap::Parser;
use tribo_plant::config::PlantConfig;
use tribo_plant::run::{RunError, run};
use tribo_rt::ExitCode;

/// The tribo plant simulator: a mass on a spring on a moving belt, with true friction,
/// stick-slip and sensor noise, exchanging samples with tribod over iceoryx2.
///
/// Exit codes (the same for every tribo binary): 0 run finished (or stopped by
/// SIGINT/SIGTERM), 2 bad arguments or config, 4 shared-memory services could not be
/// opened, 5 the run failed (no daemon, timeout, trace not writable), 6 a real-time setting
/// was not granted and `require_rt = true` (also from `--doctor`).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Config file (TOML).
    config: PathBuf,
    /// Override `[ipc] instance`.
    #[arg(long)]
    instance: Option<String>,
    /// Override `[trace] path`: write the ground-truth trace (CSV) here.
    #[arg(long)]
    trace: Option<PathBuf>,
    /// Write the run's summary (counts, round-trip and wake-up latency) as JSON here.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Validate the config and exit.
    #[arg(long)]
    check: bool,
    /// Report what matters for latency on this host and whether the config's real-time
    /// requests can be granted, then exit.
    #[arg(long)]
    doctor: bool,
}

fn main() -> std::process::ExitCode {
    cli().into()
}

fn cli() -> ExitCode {
    tribo_rt::init_logging();
    let args: Args = tribo_cli_docs::parse(tribo_cli_docs::Section::Command);
    let mut cfg = match PlantConfig::load(&args.config) {
        Ok(cfg) => cfg,
        Err(e) => {
            tribo_rt::error_line!("tribo-plant: invalid config: {e}");
            return ExitCode::Usage;
        }
    };
    if let Some(instance) = args.instance {
        if let Err(e) = tribo_protocol::ServiceNames::new(&instance) {
            tribo_rt::error_line!("tribo-plant: --instance: {e}");
            return ExitCode::Usage;
        }
        cfg.instance = instance;
    }
    if let Some(trace) = args.trace {
        cfg.trace_path = Some(trace);
    }
    if args.doctor {
        return tribo_rt::realtime::doctor(&cfg.realtime);
    }
    if args.check {
        println!("{}: ok", args.config.display());
        return ExitCode::Ok;
    }

    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(signal, Arc::clone(&stop)) {
            tribo_rt::error_line!("tribo-plant: cannot install the signal handler: {e}");
            return ExitCode::Failed;
        }
    }
    tribo_rt::logging::set_instance(&cfg.instance);
    tracing::info!(instance = %cfg.instance, mode = ?cfg.mode, apply = ?cfg.apply, periods = cfg.steps, "plant starting");
    match run(&cfg, &stop) {
        Ok(s) => {
            println!(
                "tribo-plant: {} periods{}, {} stale, {} invalid and {} discarded commands, {} overruns",
                s.periods,
                if s.interrupted { " (interrupted)" } else { "" },
                s.stale_periods,
                s.invalid_commands,
                s.discarded_commands,
                s.overruns
            );
            if s.round_trip_ns.count > 0 {
                println!(
                    "tribo-plant: round trip p50 {:.1} us, p99 {:.1} us, max {:.1} us",
                    s.round_trip_ns.p50 as f64 / 1e3,
                    s.round_trip_ns.p99 as f64 / 1e3,
                    s.round_trip_ns.max as f64 / 1e3
                );
            }
            if let Some(path) = &args.summary_json {
                let json = serde_json::to_string_pretty(&s).expect("a summary serialises");
                if let Err(e) = std::fs::write(path, json) {
                    tribo_rt::error_line!(
                        "tribo-plant: cannot write the summary {}: {e}",
                        path.display()
                    );
                    return ExitCode::Failed;
                }
            }
            ExitCode::Ok
        }
        Err(e) => {
            tribo_rt::error_line!("tribo-plant: {e}");
            match e {
                RunError::Open(_) => ExitCode::Ipc,
                RunError::NotGranted(_) => ExitCode::NotGranted,
                _ => ExitCode::Failed,
            }
        }
    }
}
