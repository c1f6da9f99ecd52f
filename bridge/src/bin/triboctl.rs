//! `triboctl`: the operator's command line for a running `tribod`, on its machine (over
//! iceoryx2) or from another one (`--remote`, over zenoh through the rig's `tribo-bridge`).

#![forbid(unsafe_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use clap::{Parser, Subcommand};
use serde_json::Value;
use tribo_bridge::access::ANONYMOUS;
use tribo_bridge::keys;
use tribo_bridge::remote::{Remote, RemoteError};
use tribo_bridge::session::{Credentials, Tls};
use tribo_protocol::control::{LiveKey, Request, Response, StatsAnswer, StatusAnswer};
use tribo_protocol::{EventSample, TelemetrySample};
use tribo_rt::ExitCode;
use tribo_rt::control::ControlClient;
use tribo_rt::feed::{Feed, FeedSubscriber};

/// Talks to a running tribod over its control service (iceoryx2 request-response), or,
/// with `--remote`, to the tribo-bridge of its rig over zenoh: the same commands and the
/// same answers.
///
/// Exit codes (the same for every tribo binary): 0 done, 1 tribod (or the rig's bridge)
/// refused the request (nothing changed), 2 bad arguments, 4 no tribod on the instance (no
/// bridge serving it, or a session the endpoint refused), 5 no answer in time.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The tribod instance (`[ipc] instance` of its config).
    #[arg(long, default_value = "default")]
    instance: String,
    /// Go through the zenoh network: the rig's bridge's endpoint, for example
    /// tcp/rig1:7447 (bridges relay nothing: each rig is reached at its own). `fleet`
    /// takes it once per rig.
    #[arg(long, value_name = "ENDPOINT")]
    remote: Vec<String>,
    /// The rig (`[bridge] rig` of its bridge); with --remote, every command but fleet
    /// needs it.
    #[arg(long)]
    rig: Option<String>,
    /// Log in to the network as USER (zenoh user/password authentication); the password
    /// is read from --password-file.
    #[arg(long, requires = "password_file")]
    user: Option<String>,
    /// The file that holds USER's password (one line).
    #[arg(long, requires = "user")]
    password_file: Option<PathBuf>,
    /// With a tls/ endpoint: the lab's CA, which signed the bridge's certificate.
    #[arg(long, value_name = "FILE")]
    ca: Option<PathBuf>,
    /// With a tls/ endpoint whose bridge asks for one: this desk's certificate (mutual
    /// TLS), signed by the lab's CA.
    #[arg(long, value_name = "FILE", requires_all = ["ca", "key"])]
    cert: Option<PathBuf>,
    /// Its private key.
    #[arg(long, value_name = "FILE", requires = "cert")]
    key: Option<PathBuf>,
    /// Print the answer as JSON.
    #[arg(long)]
    json: bool,
    /// How long to wait for the answer, ms, at most ten minutes (a swap with a long
    /// shadow trial needs more than the default).
    #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..=600_000))]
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
        /// A name (or its absolute path) in the rig's `[paths] models`, replaced whole
        /// by tribod; an existing file that is not tribod's own is refused.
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
    /// Start writing the trace to NAME, a new file in the rig's `[paths] traces`.
    Start {
        /// The file: `.mcap` for MCAP, else CSV. A name (or its absolute path) in the
        /// rig's `[paths] traces`; an existing file is refused.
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
/// The request of `command`, its fields within their ranges.
fn request(command: &Command) -> Result<Request, String> {
    let request = unchecked_request(command)?;
    request
        .check()
        .map_err(|e| format!("{}: {e}", request.name()))?;
    Ok(request)
}

fn unchecked_request(command: &Command) -> Result<Request, String> {
    Ok(match command {
        Command::Status => Request::Status,
        Command::Stats => Request::Stats,
        Command::Swap { cancel: true, .. } => Request::SwapCancel,
        Command::Swap { plugin: None, .. } => {
            return Err("swap needs PLUGIN, or --cancel".into());
        }
        Command::Swap {
            plugin: Some(plugin),
            params,
            sha256,
            handover,
            shadow,
            ..
        } => {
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
            // A name in the rig's [paths] traces, as typed.
            path: path.clone(),
        },
        Command::Record {
            action: RecordAction::Stop,
        } => Request::RecordStop,
        Command::Quarantine {
            action: QuarantineAction::List,
        } => Request::QuarantineList,
        Command::Quarantine {
            action: QuarantineAction::Clear { sha256 },
        } => Request::QuarantineClear {
            sha256: sha256.clone(),
        },
        Command::Model {
            action: ModelAction::Adapt { state },
        } => Request::ModelAdapt {
            adapt: state == "on",
        },
        Command::Model {
            action: ModelAction::Save { path },
        } => Request::ModelSave {
            // A name in the rig's [paths] models, as typed.
            path: path.clone(),
        },
        Command::Fleet { .. } | Command::Watch { .. } => {
            return Err("fleet and watch are not requests to one tribod".into());
        }
    })
}

fn main() -> std::process::ExitCode {
    cli().into()
}

fn print_answer(answer: &Response, json: bool) {
    if json {
        println!("{}", answer.to_json());
    } else {
        let value = serde_json::to_value(answer).expect("answers are plain data");
        let mut out = String::new();
        human(&value, 0, &mut out);
        print!("{out}");
    }
}

fn cli() -> ExitCode {
    let args = Args::parse();
    if !args.remote.is_empty() {
        return remote(&args);
    }
    match &args.command {
        Command::Fleet { .. } => {
            eprintln!("triboctl: fleet lists the zenoh network: give --remote ENDPOINT");
            return ExitCode::Usage;
        }
        Command::Watch {
            feed,
            count,
            duration,
            latency,
        } => return watch_local(&args.instance, feed, *count, *duration, *latency),
        _ => {}
    }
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
            print_answer(&answer, args.json);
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

/// Latency figures of `watch --latency`, ns.
#[derive(Default)]
struct Latency(Vec<u64>);

impl Latency {
    fn add(&mut self, sample: &TelemetrySample) {
        self.0
            .push(tribo_rt::clock::now_ns().saturating_sub(sample.loop_timestamp_ns));
    }

    fn print(mut self) {
        if self.0.is_empty() {
            println!("latency: no samples");
            return;
        }
        self.0.sort_unstable();
        let at = |q: f64| self.0[((self.0.len() - 1) as f64 * q).round() as usize] as f64 * 1e-3;
        println!(
            "latency from the loop's send to this reader: {} samples, median {:.1} us, p99 {:.1} us, max {:.1} us",
            self.0.len(),
            at(0.5),
            at(0.99),
            at(1.0)
        );
    }
}

/// `watch` on this machine: the instance's own feed (iceoryx2).
fn watch_local(
    instance: &str,
    feed: &str,
    count: Option<u64>,
    duration: Option<f64>,
    latency: bool,
) -> ExitCode {
    let deadline = duration.map(|s| Instant::now() + Duration::from_secs_f64(s));
    let done =
        |n: u64| count.is_some_and(|c| n >= c) || deadline.is_some_and(|d| Instant::now() > d);
    let mut n = 0;
    let mut figures = Latency::default();
    let failed = |e: &dyn std::fmt::Display| {
        eprintln!("triboctl: watch {feed} on instance {instance:?}: {e}");
        ExitCode::Ipc
    };
    if feed == "telemetry" {
        let sub =
            match FeedSubscriber::<TelemetrySample>::open(instance, Feed::Telemetry, "triboctl") {
                Ok(s) => s,
                Err(e) => return failed(&e),
            };
        while !done(n) {
            match sub.receive() {
                Ok(Some(sample)) => {
                    n += 1;
                    if latency {
                        figures.add(&sample);
                    } else {
                        println!("{}", serde_json::to_string(&sample).expect("plain data"));
                    }
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(1)),
                Err(e) => return failed(&e),
            }
        }
    } else {
        let sub = match FeedSubscriber::<EventSample>::open(instance, Feed::Events, "triboctl") {
            Ok(s) => s,
            Err(e) => return failed(&e),
        };
        while !done(n) {
            match sub.receive() {
                Ok(Some(event)) => {
                    n += 1;
                    let json = tribo_bridge::serve::EventJson::of(&event);
                    println!("{}", serde_json::to_string(&json).expect("plain data"));
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(5)),
                Err(e) => return failed(&e),
            }
        }
    }
    if latency {
        figures.print();
    }
    ExitCode::Ok
}

fn remote_failed(e: &RemoteError) -> ExitCode {
    eprintln!("triboctl: {e}");
    match e {
        RemoteError::Timeout { .. } | RemoteError::Zenoh(_) => ExitCode::Failed,
        RemoteError::Session(_) | RemoteError::Unserved { .. } => ExitCode::Ipc,
    }
}

/// Everything with `--remote`.
fn remote(args: &Args) -> ExitCode {
    let endpoint = args.remote[0].as_str();
    if let Some(file) = &args.password_file
        && let Err(e) = tribo_bridge::access::check_private(file)
    {
        eprintln!("triboctl: --password-file {e}");
        return ExitCode::Usage;
    }
    let credentials = match (&args.user, &args.password_file) {
        (Some(user), Some(file)) => match std::fs::read_to_string(file) {
            Ok(text) => Some(Credentials {
                user: user.clone(),
                password: text.trim_end_matches(['\n', '\r']).to_owned(),
            }),
            Err(e) => {
                eprintln!("triboctl: --password-file {}: {e}", file.display());
                return ExitCode::Usage;
            }
        },
        _ => None,
    };
    let tls = args.ca.as_ref().map(|ca| Tls {
        root_ca_certificate: ca.clone(),
        mutual: args.cert.is_some(),
        connect_certificate: args.cert.clone(),
        connect_private_key: args.key.clone(),
        ..Tls::default()
    });
    if let Some(endpoint) = args.remote.iter().find(|e| e.starts_with("tls/"))
        && tls.is_none()
    {
        eprintln!("triboctl: --remote {endpoint}: a tls/ endpoint needs --ca (the lab's CA)");
        return ExitCode::Usage;
    }
    let open = || Remote::open(endpoint, credentials.clone(), tls.clone());
    let timeout = Duration::from_millis(args.timeout_ms);
    if let Command::Fleet { watch } = &args.command {
        let mut sessions = Vec::new();
        for endpoint in &args.remote {
            match Remote::open(endpoint, credentials.clone(), tls.clone()) {
                Ok(s) => sessions.push(s),
                Err(e) => return remote_failed(&e),
            }
        }
        return fleet(&sessions, *watch, timeout, args.json);
    }
    if args.remote.len() > 1 {
        eprintln!("triboctl: one --remote for a command to one rig; fleet takes several");
        return ExitCode::Usage;
    }
    let Some(rig) = &args.rig else {
        eprintln!(
            "triboctl: --remote needs --rig RIG (the rig's [bridge] rig); `fleet` lists them"
        );
        return ExitCode::Usage;
    };
    for (flag, name) in [
        ("--rig", rig.as_str()),
        ("--instance", args.instance.as_str()),
        ("--user", args.user.as_deref().unwrap_or(ANONYMOUS)),
    ] {
        if !keys::valid_rig(name) {
            eprintln!(
                "triboctl: {flag} {name:?} is not a name: use 1 to 64 characters of [A-Za-z0-9_.-]"
            );
            return ExitCode::Usage;
        }
    }
    // A command's key names its sender: zenoh lets a session use only its own.
    let user = args.user.as_deref().unwrap_or(ANONYMOUS);
    let key = |leaf| keys::of(rig, &args.instance, leaf);
    if let Command::Watch {
        feed,
        count,
        duration,
        latency,
    } = &args.command
    {
        let session = match open() {
            Ok(s) => s,
            Err(e) => return remote_failed(&e),
        };
        let deadline = duration.map(|s| Instant::now() + Duration::from_secs_f64(s));
        let mut n = 0u64;
        let mut figures = Latency::default();
        let watched = key(feed.as_str());
        let ready = || eprintln!("triboctl: watching {watched}");
        let followed = session.follow(&watched, &key(keys::STATUS), deadline, ready, |text| {
            n += 1;
            if *latency {
                if let Ok(sample) = serde_json::from_str::<TelemetrySample>(text) {
                    figures.add(&sample);
                }
            } else {
                println!("{text}");
            }
            count.is_none_or(|c| n < c)
        });
        if let Err(e) = followed {
            return remote_failed(&e);
        }
        if *latency {
            figures.print();
        }
        return ExitCode::Ok;
    }
    // Remote paths are the rig's: they are sent as given, never made absolute here.
    let request = match request(&args.command) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("triboctl: {e}");
            return ExitCode::Usage;
        }
    };
    let request = match as_remote(request, &args.command) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("triboctl: {e}");
            return ExitCode::Usage;
        }
    };
    let session = match open() {
        Ok(s) => s,
        Err(e) => return remote_failed(&e),
    };
    let text = serde_json::to_string(&request).expect("requests are plain data");
    let asked = match &request {
        Request::Status => session.ask(&key(keys::STATUS), None, timeout),
        Request::Stats => session.ask(&key(keys::STATS), None, timeout),
        _ => session.ask(
            &keys::command(rig, &args.instance, request.name(), user),
            Some(&text),
            timeout,
        ),
    };
    match asked {
        Ok(Ok(answer)) => match Response::parse(&request, &answer) {
            Ok(answer) => {
                print_answer(&answer, args.json);
                ExitCode::Ok
            }
            Err(e) => {
                eprintln!(
                    "triboctl: the answer to {} is not one this build reads: {e}",
                    request.name()
                );
                ExitCode::Failed
            }
        },
        Ok(Err(reason)) => {
            eprintln!("triboctl: rig {rig} refused {}: {reason}", request.name());
            ExitCode::Refused
        }
        Err(e) => remote_failed(&e),
    }
}

/// The request with the plugin path the operator typed, unresolved: it names a file on
/// the rig, which must be given absolute. (Recordings and saved models are names in the
/// rig's directories, sent as typed locally too.)
fn as_remote(request: Request, command: &Command) -> Result<Request, String> {
    let typed = |path: &Path, what: &str| {
        if path.is_absolute() {
            Ok(path.to_owned())
        } else {
            Err(format!(
                "{what} {}: with --remote the path is the rig's, and must be absolute",
                path.display()
            ))
        }
    };
    Ok(match (request, command) {
        (
            Request::Swap {
                params,
                sha256,
                handover,
                shadow_ticks,
                ..
            },
            Command::Swap {
                plugin: Some(plugin),
                ..
            },
        ) => Request::Swap {
            plugin: typed(plugin, "plugin")?,
            params,
            sha256,
            handover,
            shadow_ticks,
        },
        (other, _) => other,
    })
}

/// One instance as `fleet` shows it.
#[derive(Debug, serde::Serialize)]
struct FleetLine {
    rig: String,
    instance: String,
    model: Option<String>,
    generation: Option<u64>,
    ticks: Option<u64>,
    deadline_misses: Option<u64>,
    faults: Option<u64>,
    wake_up_p99_us: Option<f64>,
    heartbeat_age_ms: Option<f64>,
    error: Option<String>,
}

fn fleet_lines(session: &Remote, timeout: Duration) -> Result<Vec<FleetLine>, RemoteError> {
    let settle = Duration::from_secs(1);
    let mut lines: BTreeMap<(String, String), FleetLine> = BTreeMap::new();
    let statuses = session.gather("tribo/*/*/status", timeout, settle)?;
    let stats = session.gather("tribo/*/*/stats", timeout, Duration::ZERO)?;
    for (key, answer) in statuses {
        let Some((rig, instance, _)) = keys::split(&key) else {
            continue;
        };
        let entry = fleet_entry(&mut lines, rig, instance);
        match answer.map(|t| serde_json::from_str::<StatusAnswer>(&t)) {
            Ok(Ok(s)) => {
                entry.model = Some(s.model.map_or_else(|| "PD only".to_owned(), |m| m.name));
                entry.generation = Some(s.generation);
                entry.heartbeat_age_ms = Some(s.heartbeat_age_ms);
            }
            Ok(Err(e)) => entry.error = Some(format!("status unreadable: {e}")),
            Err(why) => entry.error = Some(why),
        }
    }
    for (key, answer) in stats {
        let Some((rig, instance, _)) = keys::split(&key) else {
            continue;
        };
        let entry = fleet_entry(&mut lines, rig, instance);
        if let Ok(Ok(s)) = answer.map(|t| serde_json::from_str::<StatsAnswer>(&t)) {
            entry.ticks = Some(s.ticks);
            entry.deadline_misses = Some(s.deadline_misses);
            entry.faults =
                Some(s.sensor_faults + s.model_overruns + u64::from(s.model_fault.is_some()));
            entry.wake_up_p99_us = Some(s.wake_up_p99_ns as f64 * 1e-3);
        }
    }
    Ok(lines.into_values().collect())
}

fn fleet_entry<'a>(
    lines: &'a mut BTreeMap<(String, String), FleetLine>,
    rig: &str,
    instance: &str,
) -> &'a mut FleetLine {
    lines
        .entry((rig.to_owned(), instance.to_owned()))
        .or_insert_with(|| FleetLine {
            rig: rig.to_owned(),
            instance: instance.to_owned(),
            model: None,
            generation: None,
            ticks: None,
            deadline_misses: None,
            faults: None,
            wake_up_p99_us: None,
            heartbeat_age_ms: None,
            error: None,
        })
}

fn fleet_table(lines: &[FleetLine]) -> String {
    let dash = || "-".to_owned();
    let mut out = format!(
        "{:<12} {:<20} {:<14} {:>4} {:>12} {:>8} {:>6} {:>12} {:>10}\n",
        "rig", "instance", "model", "gen", "ticks", "misses", "faults", "wake p99 us", "beat ms"
    );
    for l in lines {
        out.push_str(&format!(
            "{:<12} {:<20} {:<14} {:>4} {:>12} {:>8} {:>6} {:>12} {:>10}",
            l.rig,
            l.instance,
            l.model.clone().unwrap_or_else(dash),
            l.generation.map_or_else(dash, |g| g.to_string()),
            l.ticks.map_or_else(dash, |t| t.to_string()),
            l.deadline_misses.map_or_else(dash, |m| m.to_string()),
            l.faults.map_or_else(dash, |f| f.to_string()),
            l.wake_up_p99_us.map_or_else(dash, |w| format!("{w:.1}")),
            l.heartbeat_age_ms.map_or_else(dash, |h| format!("{h:.0}")),
        ));
        if let Some(e) = &l.error {
            out.push_str(&format!("  ({e})"));
        }
        out.push('\n');
    }
    out
}

fn fleet(sessions: &[Remote], watch: bool, timeout: Duration, json: bool) -> ExitCode {
    let timeout = timeout.min(Duration::from_secs(5));
    loop {
        let mut lines = Vec::new();
        for session in sessions {
            match fleet_lines(session, timeout) {
                Ok(more) => lines.extend(more),
                Err(e) => return remote_failed(&e),
            }
        }
        let text = if json {
            lines
                .iter()
                .map(|l| serde_json::to_string(l).expect("plain data") + "\n")
                .collect()
        } else {
            fleet_table(&lines)
        };
        if !watch {
            print!("{text}");
            return if lines.is_empty() {
                eprintln!("triboctl: no bridge answered on the network");
                ExitCode::Ipc
            } else {
                ExitCode::Ok
            };
        }
        // In place: home, the table, then clear what an older, longer table left.
        print!("\x1b[H{text}\x1b[J");
        let _ = std::io::Write::flush(&mut std::io::stdout());
        std::thread::sleep(Duration::from_secs(1));
    }
}
