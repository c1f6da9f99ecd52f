//! `tribo-bridge`: serves one rig PC's tribod instances over zenoh (status, stats and
//! commands as queryables, events and telemetry as publications) and their figures as
//! Prometheus text at `/metrics`. One process per rig PC, as its own systemd unit, never
//! inside tribod and never on the loop's CPU.

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use clap::Parser;
use tribo_bridge::config::BridgeConfig;
use tribo_bridge::{live, metrics, serve};
use tribo_rt::ExitCode;

/// Serves a rig's tribod instances over zenoh.
///
/// Exit codes: 0 stopped by SIGINT or SIGTERM, 2 a bad config, 5 the session or the
/// metrics listener could not be opened.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The bridge's config file (TOML).
    config: PathBuf,
    /// Check the config and exit.
    #[arg(long)]
    check: bool,
}

fn main() -> std::process::ExitCode {
    run().into()
}

fn run() -> ExitCode {
    let args: Args = tribo_cli_docs::parse(tribo_cli_docs::Section::Daemon);
    tribo_rt::init_logging();
    // Before the config's secrets are read: tribod runs as the same user (iceoryx2's files
    // are their owner's alone), and a model inside it must not read them from our memory.
    if let Err(e) = tribo_rt::process::forbid_dumping() {
        tribo_rt::error_line!(
            "tribo-bridge: cannot keep its secrets from its user's other processes: {e}"
        );
        return ExitCode::Failed;
    }
    let cfg = match BridgeConfig::load(&args.config) {
        Ok(cfg) => cfg,
        Err(e) => {
            tribo_rt::error_line!("tribo-bridge: {e}");
            return ExitCode::Usage;
        }
    };
    if args.check {
        println!(
            "{}: rig {} serving {} ({} remote commands allowed)",
            args.config.display(),
            cfg.rig,
            cfg.instances.join(", "),
            cfg.allow.len()
        );
        return ExitCode::Ok;
    }
    match serve_until_stopped(&cfg) {
        Ok(()) => ExitCode::Ok,
        Err(e) => {
            tribo_rt::error_line!("tribo-bridge: {e}");
            ExitCode::Failed
        }
    }
}

/// What a bridge opens before it serves: the stop flag its signals set, the listeners
/// and the session. Any of them failing ends the start, before a thread is started.
struct Opened {
    stop: Arc<AtomicBool>,
    metrics: Option<std::net::TcpListener>,
    live: Option<std::net::TcpListener>,
    session: zenoh::Session,
}

fn open(cfg: &BridgeConfig) -> Result<Opened, String> {
    // Before any thread exists, so zenoh's threads inherit it too.
    if let Err(e) = tribo_rt::realtime::housekeeping_thread(cfg.loop_cpu) {
        tracing::warn!("cannot keep off the loop's CPU: {e}");
    }
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&stop))
            .map_err(|e| format!("cannot handle signal {signal}: {e}"))?;
    }
    let metrics = cfg.metrics.map(metrics::bind).transpose()?;
    let live = cfg
        .foxglove
        .as_ref()
        .map(|f| live::bind(f.listen))
        .transpose()?;
    let session = cfg.session.open()?;
    Ok(Opened {
        stop,
        metrics,
        live,
        session,
    })
}

/// Serves until SIGINT or SIGTERM, then joins every thread and closes the session.
fn serve_until_stopped(cfg: &BridgeConfig) -> Result<(), String> {
    let Opened {
        stop,
        metrics,
        live,
        session,
    } = open(cfg)?;
    let hub = live
        .as_ref()
        .map(|_| Arc::new(live::Hub::new(&cfg.instances)));
    let board = tribo_bridge::board::Board::default();
    let mut threads = serve_instances(cfg, &session, &board, &stop, hub.as_ref());
    if let Some(listener) = metrics {
        threads.extend(serve_metrics(cfg, listener, &board, &stop));
    }
    if let (Some(listener), Some(hub), Some(config)) = (live, hub, cfg.foxglove.clone()) {
        let ctx = live::Context {
            hub,
            config,
            rig: cfg.rig.clone(),
            board: Arc::clone(&board),
            roles: cfg.roles.clone(),
            allow: cfg.allow.clone(),
            request_timeout: cfg.request_timeout,
            stop: Arc::clone(&stop),
        };
        threads.extend(serve_live_view(listener, ctx));
    }
    tracing::info!(
        rig = %cfg.rig,
        instances = %cfg.instances.join(", "),
        zid = %session.zid(),
        listen = %cfg.session.listen.join(", "),
        "bridge serving"
    );
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
    }
    tracing::info!("stopping");
    for thread in threads {
        let _ = thread.join();
    }
    if let Err(e) = zenoh::Wait::wait(session.close()) {
        tracing::warn!("closing the zenoh session: {e}");
    }
    Ok(())
}

/// Each instance's threads; a failure to start one stops the bridge (the ones started
/// see the stop flag and end).
fn serve_instances(
    cfg: &BridgeConfig,
    session: &zenoh::Session,
    board: &tribo_bridge::board::Board,
    stop: &Arc<AtomicBool>,
    hub: Option<&Arc<live::Hub>>,
) -> Vec<JoinHandle<()>> {
    let mut threads = Vec::new();
    for (index, instance) in cfg.instances.iter().enumerate() {
        let started = serve::start(serve::Instance {
            rig: cfg.rig.clone(),
            instance: instance.clone(),
            allow: cfg.allow.clone(),
            roles: cfg.roles.clone(),
            poll: cfg.poll,
            request_timeout: cfg.request_timeout,
            session: session.clone(),
            board: Arc::clone(board),
            stop: Arc::clone(stop),
            live: hub.map(|h| (Arc::clone(h), index)),
        });
        match started {
            Ok(handles) => threads.extend(handles),
            Err(e) => {
                tribo_rt::error_line!("tribo-bridge: cannot start the threads of {instance}: {e}");
                stop.store(true, Ordering::Relaxed);
                break;
            }
        }
    }
    threads
}

/// The `/metrics` thread.
fn serve_metrics(
    cfg: &BridgeConfig,
    listener: std::net::TcpListener,
    board: &tribo_bridge::board::Board,
    stop: &Arc<AtomicBool>,
) -> Option<JoinHandle<()>> {
    let addr = listener.local_addr().ok();
    let registry = metrics::registry(metrics::Figures::new(&cfg.rig, Arc::clone(board)));
    let stop = Arc::clone(stop);
    let handle = std::thread::Builder::new()
        .name("metrics".into())
        .spawn(move || metrics::serve(listener, registry, stop))
        .map_err(|e| tracing::error!("cannot start the metrics thread: {e}"))
        .ok()?;
    if let Some(addr) = addr {
        tracing::info!("metrics at http://{addr}/metrics");
    }
    Some(handle)
}

/// The live view's thread.
fn serve_live_view(listener: std::net::TcpListener, ctx: live::Context) -> Option<JoinHandle<()>> {
    let addr = listener.local_addr().ok();
    let handle = std::thread::Builder::new()
        .name("live-view".into())
        .spawn(move || live::serve(listener, ctx))
        .map_err(|e| tracing::error!("cannot start the live view's thread: {e}"))
        .ok()?;
    if let Some(addr) = addr {
        tracing::info!("live view at ws://{addr} (Foxglove: open connection, Foxglove WebSocket)");
    }
    Some(handle)
}
