//! `triboctl`: the operator's command line for a running `tribod`, on its machine (over
//! iceoryx2) or, with the `remote` feature (on by default), from another one (`--remote`,
//! over zenoh through the rig's `tribo-bridge`).
//!
//! One module per concern: [`request`] makes a subcommand a control [`Request`](tribo_protocol::control::Request),
//! [`answer`] prints what came back, [`watch`] follows a feed; `remote` and `fleet` are
//! the zenoh side.

#![forbid(unsafe_code)]

mod answer;
#[cfg(feature = "remote")]
mod failed;
#[cfg(feature = "remote")]
mod fleet;
#[cfg(feature = "remote")]
mod remote;
#[cfg(not(feature = "remote"))]
#[path = "local_only.rs"]
mod remote;
mod request;
mod watch;

use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, Subcommand};
use tribo_rt::ExitCode;
use tribo_rt::control::ControlClient;

/// Talks to a running tribod over its control service (iceoryx2 request-response), or,
/// with `--remote`, to the tribo-bridge of its rig over zenoh: the same commands and the
/// same answers.
///
/// Exit codes (the same for every tribo binary): 0 done, 1 tribod (or the rig's bridge)
/// refused the request (nothing changed), 8 refused it for now (busy with a swap, not taken
/// in time, a full queue: ask again), 2 bad arguments, 4 no tribod on the instance (no
/// bridge serving it, or a session the endpoint refused), 5 no answer in time.
#[derive(Debug, Parser)]
#[command(version)]
pub(crate) struct Args {
    /// The tribod instance (`[ipc] instance` of its config).
    #[arg(long, default_value = "default")]
    pub(crate) instance: String,
    #[command(flatten)]
    net: remote::Net,
    /// Print the answer as JSON.
    #[arg(long)]
    pub(crate) json: bool,
    /// How long to wait for the answer, ms, at most ten minutes (a swap with a long
    /// shadow trial needs more than the default).
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..=600_000))]
    pub(crate) timeout_ms: u64,
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Debug, Subcommand)]
pub(crate) enum Command {
    /// Mode, rate, uptime, the active model and the fault state.
    Status {
        /// One line's worth: the model, its fault, ticks, misses and the job in progress.
        #[arg(long)]
        brief: bool,
    },
    /// Tick count, deadline misses, faults by kind, latency so far.
    Stats,
    /// Hot-swap the friction model for the plugin library PLUGIN (or, with --cancel, end
    /// the swap in progress).
    Swap {
        /// The plugin library (.so).
        #[arg(required_unless_present = "cancel")]
        plugin: Option<PathBuf>,
        /// End the swap in progress (its shadow trial): it is refused as cancelled.
        #[arg(long, conflicts_with_all = ["plugin", "params", "sha256", "handover", "shadow"])]
        cancel: bool,
        /// The model's parameters (a TOML table); without it a new build of the active
        /// model keeps the active parameters, another model gets its defaults.
        #[arg(long)]
        params: Option<PathBuf>,
        /// Refuse the library unless its SHA-256 is this (64 hex digits).
        #[arg(long, value_name = "HEX")]
        sha256: Option<String>,
        /// Hand the active instance's state (learnt weights) over to the new one.
        #[arg(long)]
        handover: bool,
        /// Run the new instance beside the active one for TICKS ticks first; it is swapped
        /// in only if it stayed finite and within its time budget.
        #[arg(long, value_name = "TICKS", default_value_t = 0)]
        shadow: u64,
    },
    /// Return to the previous model instance.
    Rollback,
    /// Set live values at one tick, all together: KEY=VALUE with KEY one of x_ref_m,
    /// kp_n_per_m, kd_n_s_per_m, u_max_n (or x_ref, kp, kd, u_max).
    Set {
        /// KEY=VALUE pairs.
        #[arg(required = true, value_name = "KEY=VALUE")]
        values: Vec<String>,
    },
    /// Fault handling.
    Fault {
        #[command(subcommand)]
        action: FaultAction,
    },
    /// Start or stop recording the loop's trace (CSV).
    Record {
        #[command(subcommand)]
        action: RecordAction,
    },
    /// Libraries refused because tribod died while they were active.
    Quarantine {
        #[command(subcommand)]
        action: QuarantineAction,
    },
    /// The active model's on-line learning, without a swap.
    Model {
        #[command(subcommand)]
        action: ModelAction,
    },
    /// Every rig and instance on the zenoh network, one line each (needs --remote).
    Fleet {
        /// Refresh in place every second, until interrupted.
        #[arg(long)]
        watch: bool,
    },
    /// Print the instance's telemetry or events as JSON lines, as they come.
    Watch {
        /// `telemetry` or `events`.
        #[arg(value_parser = ["telemetry", "events"])]
        feed: String,
        /// Stop after this many.
        #[arg(long)]
        count: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long, value_name = "SECONDS")]
        duration: Option<f64>,
        /// Print no samples; at the end, print the latency from the loop's send to this
        /// reader (median, p99, max; same host only: the clocks must be one).
        #[arg(long)]
        latency: bool,
    },
}

#[derive(Debug, Subcommand)]
pub(crate) enum ModelAction {
    /// Hold (off) or resume (on) adaptation at one tick: the weights stay as they are
    /// while it is off.
    Adapt {
        /// `on` or `off`.
        #[arg(value_parser = ["on", "off"])]
        state: String,
    },
    /// Write the learnt state as its document to PATH (for the neuro-fuzzy model the
    /// rulebase file its `rulebase` parameter loads); the loop does not wait for it.
    Save {
        /// A name (or its absolute path) in the rig's `[paths] models`, replaced whole
        /// by tribod; an existing file that is not tribod's own is refused.
        path: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
pub(crate) enum QuarantineAction {
    /// List them, with what happened.
    List,
    /// Lift the quarantine of the library with this SHA-256: it may be loaded again.
    Clear {
        /// The library's SHA-256 (64 hex digits).
        sha256: String,
    },
}

#[derive(Debug, Subcommand)]
pub(crate) enum FaultAction {
    /// Clear a latched model fault: the model is called again, bumplessly.
    Reset,
}

#[derive(Debug, Subcommand)]
pub(crate) enum RecordAction {
    /// Start writing the trace to NAME, a new file in the rig's `[paths] traces`.
    Start {
        /// The file: `.mcap` for MCAP, else CSV. A name (or its absolute path) in the
        /// rig's `[paths] traces`; an existing file is refused.
        path: PathBuf,
    },
    /// Stop the recording.
    Stop,
}

fn main() -> std::process::ExitCode {
    cli().into()
}

fn cli() -> ExitCode {
    let args: Args = tribo_cli_docs::parse(tribo_cli_docs::Section::Command);
    if args.net.given() {
        return remote::run(&args);
    }
    match &args.command {
        Command::Fleet { .. } => {
            eprintln!(
                "triboctl: fleet lists the zenoh network: {}",
                remote::FLEET_NEEDS
            );
            return ExitCode::Usage;
        }
        Command::Watch {
            feed,
            count,
            duration,
            latency,
        } => return watch::local(&args.instance, feed, *count, *duration, *latency),
        _ => {}
    }
    let request = match request::of(&args.command, request::Paths::Local) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("triboctl: {e}");
            return ExitCode::Usage;
        }
    };
    let client = match ControlClient::connect(&args.instance) {
        Ok(c) => c,
        Err(e) => {
            eprintln!(
                "triboctl: no tribod answers on instance {:?}: {e}",
                args.instance
            );
            return ExitCode::Ipc;
        }
    };
    match client.call(&request, Duration::from_millis(args.timeout_ms)) {
        Ok(Ok(answer)) => {
            answer::print(&answer, args.json);
            ExitCode::Ok
        }
        Ok(Err(refused)) => {
            eprintln!(
                "triboctl: tribod refused {} ({}): {refused}",
                request.name(),
                refused.kind
            );
            ExitCode::of_refusal(refused.kind)
        }
        Err(e) => {
            eprintln!("triboctl: {e}");
            ExitCode::Failed
        }
    }
}
