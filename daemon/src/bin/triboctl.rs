//! `triboctl`: the operator's command line for a running `tribod`.

#![forbid(unsafe_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::{Parser, Subcommand};
use serde_json::Value;
use tribo_protocol::control::{LiveKey, Request};
use tribo_rt::ExitCode;
use tribo_rt::control::ControlClient;

/// Talks to a running tribod over its control service (iceoryx2 request-response).
///
/// Exit codes (the same for every tribo binary): 0 done, 1 tribod refused the request
/// (nothing changed), 2 bad arguments, 4 no tribod on the instance, 5 no answer in time.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The tribod instance (`[ipc] instance` of its config).
    #[arg(long, default_value = "default")]
    instance: String,
    /// Print the answer as JSON.
    #[arg(long)]
    json: bool,
    /// How long to wait for the answer, ms (a swap with a long shadow trial needs more).
    #[arg(long, default_value_t = 10_000)]
    timeout_ms: u64,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Mode, rate, uptime, the active model and the fault state.
    Status,
    /// Tick count, deadline misses, faults by kind, latency so far.
    Stats,
    /// Hot-swap the friction model for the plugin library PLUGIN.
    Swap {
        /// The plugin library (.so).
        plugin: PathBuf,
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
}

#[derive(Debug, Subcommand)]
enum ModelAction {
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
        /// The file (replaced whole by tribod).
        path: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
enum QuarantineAction {
    /// List them, with what happened.
    List,
    /// Lift the quarantine of the library with this SHA-256: it may be loaded again.
    Clear {
        /// The library's SHA-256 (64 hex digits).
        sha256: String,
    },
}

#[derive(Debug, Subcommand)]
enum FaultAction {
    /// Clear a latched model fault: the model is called again, bumplessly.
    Reset,
}

#[derive(Debug, Subcommand)]
enum RecordAction {
    /// Start writing the trace to PATH.
    Start {
        /// The CSV file (created or truncated by tribod).
        path: PathBuf,
    },
    /// Stop the recording.
    Stop,
}

fn human(value: &Value, indent: usize, out: &mut String) {
    if let Some(map) = value.as_object() {
        for (k, v) in map {
            if v.is_object() {
                out.push_str(&format!("{:indent$}{k}:\n", ""));
                human(v, indent + 2, out);
            } else {
                let text = match v {
                    Value::String(s) => s.clone(),
                    Value::Null => "-".to_owned(),
                    other => other.to_string(),
                };
                out.push_str(&format!("{:indent$}{k:<22} {}\n", "", text.trim_end()));
            }
        }
    }
}

fn absolute(path: &Path, what: &str) -> Result<PathBuf, String> {
    std::path::absolute(path).map_err(|e| format!("{what} {}: {e}", path.display()))
}

/// The request for `command`, or why the arguments are wrong.
fn request(command: &Command) -> Result<Request, String> {
    Ok(match command {
        Command::Status => Request::Status,
        Command::Stats => Request::Stats,
        Command::Swap {
            plugin,
            params,
            sha256,
            handover,
            shadow,
        } => {
            if let Some(pin) = sha256
                && !(pin.len() == 64 && pin.chars().all(|c| c.is_ascii_hexdigit()))
            {
                return Err(format!("--sha256 must be 64 hex digits, got {pin:?}"));
            }
            let params = match params {
                Some(file) => {
                    let text = std::fs::read_to_string(file)
                        .map_err(|e| format!("--params {}: {e}", file.display()))?;
                    text.parse::<toml::Table>().map_err(|e| {
                        format!(
                            "--params {}: not a TOML table: {}",
                            file.display(),
                            e.message()
                        )
                    })?;
                    Some(text)
                }
                None => None,
            };
            Request::Swap {
                plugin: absolute(plugin, "plugin")?,
                params,
                sha256: sha256.clone(),
                handover: *handover,
                shadow_ticks: *shadow,
            }
        }
        Command::Rollback => Request::Rollback,
        Command::Set { values } => {
            let mut map = BTreeMap::new();
            for pair in values {
                let (key, value) = pair
                    .split_once('=')
                    .ok_or_else(|| format!("set: {pair:?} is not KEY=VALUE"))?;
                let key = LiveKey::from_name(key.trim()).ok_or_else(|| {
                    format!(
                        "set: {:?} is not a live value; they are {}",
                        key.trim(),
                        LiveKey::list()
                    )
                })?;
                let value: f64 = value
                    .trim()
                    .parse()
                    .map_err(|_| format!("set: {} = {value:?} is not a number", key.name()))?;
                if !value.is_finite() {
                    return Err(format!("set: {} = {value} is not finite", key.name()));
                }
                map.insert(key, value);
            }
            Request::Set { values: map }
        }
        Command::Fault {
            action: FaultAction::Reset,
        } => Request::FaultReset,
        Command::Record {
            action: RecordAction::Start { path },
        } => Request::RecordStart {
            path: absolute(path, "record")?,
        },
        Command::Record {
            action: RecordAction::Stop,
        } => Request::RecordStop,
        Command::Quarantine {
            action: QuarantineAction::List,
        } => Request::QuarantineList,
        Command::Quarantine {
            action: QuarantineAction::Clear { sha256 },
        } => {
            if !(sha256.len() == 64 && sha256.chars().all(|c| c.is_ascii_hexdigit())) {
                return Err(format!(
                    "quarantine clear: the SHA-256 must be 64 hex digits, got {sha256:?}"
                ));
            }
            Request::QuarantineClear {
                sha256: sha256.clone(),
            }
        }
        Command::Model {
            action: ModelAction::Adapt { state },
        } => Request::ModelAdapt {
            adapt: state == "on",
        },
        Command::Model {
            action: ModelAction::Save { path },
        } => Request::ModelSave {
            path: absolute(path, "model save")?,
        },
    })
}

fn main() -> std::process::ExitCode {
    cli().into()
}

fn cli() -> ExitCode {
    let args = Args::parse();
    let request = match request(&args.command) {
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
            if args.json {
                println!("{}", answer.to_json());
            } else {
                let value = serde_json::to_value(&answer).expect("answers are plain data");
                let mut out = String::new();
                human(&value, 0, &mut out);
                print!("{out}");
            }
            ExitCode::Ok
        }
        Ok(Err(reason)) => {
            eprintln!("triboctl: tribod refused {}: {reason}", request.name());
            ExitCode::Refused
        }
        Err(e) => {
            eprintln!("triboctl: {e}");
            ExitCode::Failed
        }
    }
}
