//! `tribo-bridge`: serves one rig PC's tribod instances over zenoh (status, stats and
//! commands as queryables, events and telemetry as publications) and their figures as
//! Prometheus text at `/metrics`. One process per rig PC, as its own systemd unit, never
//! inside tribod and never on the loop's CPU.

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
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
    // Before any thread exists, so zenoh's threads inherit it too.
    if let Err(e) = tribo_rt::realtime::housekeeping_thread(cfg.loop_cpu) {
        tracing::warn!("cannot keep off the loop's CPU: {e}");
    }
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(signal, Arc::clone(&stop)) {
            tribo_rt::error_line!("tribo-bridge: cannot handle signal {signal}: {e}");
            return ExitCode::Failed;
        }
    }
    let listener = match cfg.metrics.map(metrics::bind).transpose() {
        Ok(l) => l,
        Err(e) => {
            tribo_rt::error_line!("tribo-bridge: {e}");
            return ExitCode::Failed;
        }
    };
    let live_listener = match cfg
        .foxglove
        .as_ref()
        .map(|f| live::bind(f.listen))
        .transpose()
    {
        Ok(l) => l,
        Err(e) => {
            tribo_rt::error_line!("tribo-bridge: {e}");
            return ExitCode::Failed;
        }
    };
    let hub = live_listener
        .as_ref()
        .map(|_| Arc::new(live::Hub::new(&cfg.instances)));
    let session = match cfg.session.open() {
        Ok(s) => s,
        Err(e) => {
            tribo_rt::error_line!("tribo-bridge: {e}");
            return ExitCode::Failed;
        }
    };
    let board = tribo_bridge::board::Board::default();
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
            board: Arc::clone(&board),
            stop: Arc::clone(&stop),
            live: hub.as_ref().map(|h| (Arc::clone(h), index)),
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
    if let Some(listener) = listener {
        let addr = listener.local_addr().ok();
        let registry = metrics::registry(metrics::Figures::new(&cfg.rig, Arc::clone(&board)));
        let stop = Arc::clone(&stop);
        match std::thread::Builder::new()
            .name("metrics".into())
            .spawn(move || metrics::serve(listener, registry, stop))
        {
            Ok(handle) => threads.push(handle),
            Err(e) => tracing::error!("cannot start the metrics thread: {e}"),
        }
        if let Some(addr) = addr {
            tracing::info!("metrics at http://{addr}/metrics");
        }
    }
    if let (Some(listener), Some(hub), Some(config)) = (live_listener, hub, cfg.foxglove.clone()) {
        let addr = listener.local_addr().ok();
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
        match std::thread::Builder::new()
            .name("live-view".into())
            .spawn(move || live::serve(listener, ctx))
        {
            Ok(handle) => threads.push(handle),
            Err(e) => tracing::error!("cannot start the live view's thread: {e}"),
        }
        if let Some(addr) = addr {
            tracing::info!(
                "live view at ws://{addr} (Foxglove: open connection, Foxglove WebSocket)"
            );
        }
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
    ExitCode::Ok
}
