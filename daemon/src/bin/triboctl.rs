//! `triboctl`: the operator's command line for a running `tribod`.

#![forbid(unsafe_code)]

use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use tribo_protocol::control::ControlClient;

/// Talks to a running tribod over its control service (iceoryx2 request-response).
///
/// Exit codes: 0 answered, 1 tribod refused the request, 2 bad arguments, 3 no tribod on
/// the instance or no answer in time.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The tribod instance (`[ipc] instance` of its config).
    #[arg(long, default_value = "default")]
    instance: String,
    /// Print the answer as JSON.
    #[arg(long)]
    json: bool,
    /// How long to wait for the answer, ms.
    #[arg(long, default_value_t = 2000)]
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
}

fn human(value: &serde_json::Value, indent: usize, out: &mut String) {
    if let Some(map) = value.as_object() {
        for (k, v) in map {
            if v.is_object() {
                out.push_str(&format!("{:indent$}{k}:\n", ""));
                human(v, indent + 2, out);
            } else {
                let text = match v {
                    serde_json::Value::String(s) => s.clone(),
                    serde_json::Value::Null => "-".to_owned(),
                    other => other.to_string(),
                };
                out.push_str(&format!("{:indent$}{k:<18} {text}\n", ""));
            }
        }
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    let command = match args.command {
        Command::Status => "status",
        Command::Stats => "stats",
    };
    let client = match ControlClient::connect(&args.instance) {
        Ok(c) => c,
        Err(e) => {
            eprintln!(
                "triboctl: no tribod answers on instance {:?}: {e}",
                args.instance
            );
            return ExitCode::from(3);
        }
    };
    let request = serde_json::json!({ "command": command }).to_string();
    match client.request(&request, Duration::from_millis(args.timeout_ms)) {
        Ok(Ok(answer)) => {
            if args.json {
                println!("{answer}");
            } else {
                let value: serde_json::Value =
                    serde_json::from_str(&answer).unwrap_or(serde_json::Value::String(answer));
                let mut out = String::new();
                human(&value, 0, &mut out);
                print!("{out}");
            }
            ExitCode::SUCCESS
        }
        Ok(Err(reason)) => {
            eprintln!("triboctl: tribod refused {command}: {reason}");
            ExitCode::from(1)
        }
        Err(e) => {
            eprintln!("triboctl: {e}");
            ExitCode::from(3)
        }
    }
}
