//! `tribod`: the control daemon. See `tribod --help` and `docs/config.md`.

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use clap::Parser;
use tribo_rt::ExitCode;

/// The loop thread's allocations are counted and reported in the summary
/// (`loop_allocations`); other threads only pass through.
#[global_allocator]
static ALLOCATOR: tribo_rt::audit::Counting = tribo_rt::audit::Counting;
use tribod::config::{DaemonConfig, Overrides};

/// tribo's control daemon: PD control plus friction compensation from a plugin, exchanging
/// samples with the plant over iceoryx2 shared memory.
///
/// Exit codes (the same for every tribo binary): 0 stopped cleanly (end of the plant's
/// run, SIGINT or SIGTERM), 2 bad arguments or config, 3 plugin refused, 4 shared-memory
/// services could not be opened or another tribod serves the instance, 5 the run failed
/// (no plant, plant silent, trace not writable), 6 a real-time setting was not granted and
/// `require_rt = true`, 7 the control loop stalled and the supervisor ended the process.
///
/// SIGHUP reloads the config file: a changed `[friction_model]` is hot-swapped in, changed
/// live values (`[control]` x_ref_m, kp_n_per_m, kd_n_s_per_m, u_max_n) are set; an invalid
/// file is refused and the running configuration stays.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Config file (TOML).
    #[arg(required_unless_present_any = ["probe", "model_host"])]
    config: Option<PathBuf>,
    /// Validate the config and load the plugin, then exit without starting the loop.
    #[arg(long)]
    check: bool,
    /// Report what matters for latency on this host and whether the config's real-time
    /// requests can be granted, then exit.
    #[arg(long)]
    doctor: bool,
    /// Override `[ipc] instance`.
    #[arg(long)]
    instance: Option<String>,
    /// Override `[trace] path`: write the daemon's trace (CSV) here.
    #[arg(long)]
    trace: Option<PathBuf>,
    /// Override `[trace] weights_path`: write the model's weights (CSV) here.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Override `[summary] json_path`: write the end-of-run summary as JSON here.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// The pre-flight's child: map this staged library and call every function of it
    /// (parameters on stdin). Run by tribod itself before it maps a library.
    #[arg(long, hide = true, requires = "probe_context")]
    probe: Option<PathBuf>,
    /// A model host (`[friction_model] isolation = "process"`): confine this process, map
    /// this staged library and serve one instance of it over the exchange on descriptor 3
    /// (orders and parameters on stdin). Run by tribod itself.
    #[arg(long, hide = true, requires = "probe_context")]
    model_host: Option<PathBuf>,
    /// The model context for `--probe` and `--model-host`: nine comma-separated numbers.
    #[arg(long, hide = true)]
    probe_context: Option<String>,
}

fn main() -> std::process::ExitCode {
    cli().into()
}

fn cli() -> ExitCode {
    tribod::installed::record_at_start();
    tribo_rt::init_logging();
    let args: Args = tribo_cli_docs::parse(tribo_cli_docs::Section::Daemon);
    if let (Some(file), Some(context)) = (&args.model_host, &args.probe_context) {
        return match tribod::guard::preflight::parse_context(context) {
            Ok(context) => tribod::guard::host::child::serve(file, &context),
            Err(e) => {
                tribo_rt::error_line!("tribod: --probe-context: {e}");
                ExitCode::Usage
            }
        };
    }
    if let (Some(file), Some(context)) = (&args.probe, &args.probe_context) {
        return match tribod::guard::preflight::parse_context(context) {
            Ok(context) => tribod::guard::preflight::probe(file, &context),
            Err(e) => {
                tribo_rt::error_line!("tribod: --probe-context: {e}");
                ExitCode::Usage
            }
        };
    }
    let config = args.config.expect("clap requires a config without --probe");
    let mut cfg = match DaemonConfig::load(&config) {
        Ok(cfg) => cfg,
        Err(e) => {
            tribo_rt::error_line!("tribod: invalid config: {e}");
            return ExitCode::Usage;
        }
    };
    if let Some(instance) = &args.instance
        && let Err(e) = tribo_protocol::ServiceNames::new(instance)
    {
        tribo_rt::error_line!("tribod: --instance: {e}");
        return ExitCode::Usage;
    }
    let overrides = Overrides {
        instance: args.instance,
        trace: args.trace,
        weights: args.weights,
        summary_json: args.summary_json,
    };
    overrides.apply(&mut cfg);
    tribo_rt::logging::set_instance(&cfg.instance);

    if args.doctor {
        return tribo_rt::realtime::doctor(&cfg.realtime);
    }
    if args.check {
        return check(&config, &cfg);
    }

    let stop = Arc::new(AtomicBool::new(false));
    let reload = Arc::new(AtomicBool::new(false));
    for (signal, flag) in [
        (signal_hook::consts::SIGINT, &stop),
        (signal_hook::consts::SIGTERM, &stop),
        (signal_hook::consts::SIGHUP, &reload),
    ] {
        if let Err(e) = signal_hook::flag::register(signal, Arc::clone(flag)) {
            tribo_rt::error_line!("tribod: cannot install the signal handler: {e}");
            return ExitCode::Failed;
        }
    }
    run(&cfg, &overrides, &stop, &reload)
}

/// `--check`: the config and its plugin, without running.
fn check(config: &std::path::Path, cfg: &DaemonConfig) -> ExitCode {
    let report = match tribod::run::check(cfg) {
        Ok(report) => report,
        Err(e) => {
            tribo_rt::error_line!("tribod: {e}");
            return ExitCode::Plugin;
        }
    };
    println!("{}: ok", config.display());
    println!(
        "  mode {:?}, law {:?}, rate {} Hz, instance {:?}",
        cfg.loop_.mode, cfg.control.law, cfg.loop_.rate_hz, cfg.instance
    );
    match report.library {
        Some(lib) => println!(
            "  plugin {} {} from {} (sha256 {}), F_hat(v0) = {}",
            lib.name(),
            lib.version(),
            lib.path().display(),
            lib.sha256(),
            report
                .estimate_at_belt_speed_n
                .map_or("not finite".to_owned(), |f| format!("{f:.6} N"))
        ),
        None => println!("  no friction model"),
    }
    ExitCode::Ok
}

/// The run, until it ends; its summary printed (and written, when so configured).
fn run(
    cfg: &DaemonConfig,
    overrides: &Overrides,
    stop: &AtomicBool,
    reload: &Arc<AtomicBool>,
) -> ExitCode {
    match tribod::run::run_with(cfg, overrides, stop, reload) {
        Ok(summary) => {
            println!("{summary}");
            if let Some(trace) = &cfg.trace.path {
                println!("  trace                    {}", trace.display());
            }
            if let Some(path) = &cfg.summary.json_path {
                let json = serde_json::to_string_pretty(&summary).expect("a summary serialises");
                if let Err(e) = std::fs::write(path, json) {
                    tribo_rt::error_line!(
                        "tribod: cannot write the summary {}: {e}",
                        path.display()
                    );
                    return ExitCode::Failed;
                }
            }
            ExitCode::Ok
        }
        Err(e) => {
            tribo_rt::error_line!("tribod: {e}");
            e.exit_code()
        }
    }
}
