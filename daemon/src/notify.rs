//! systemd's service notification protocol (`Type=notify`), through the `sd-notify` crate.
//!
//! - `READY=1` once the services exist and the real-time settings are in force;
//! - `WATCHDOG=1` every half `WATCHDOG_USEC`, but only while the control loop makes
//!   progress: the loop bumps a heartbeat counter on every iteration (each release in
//!   realtime mode, each sample or wait slice in lockstep), and the watchdog thread pings
//!   only when it moved since the last ping. A hung loop (a model stuck in its estimate,
//!   a deadlock) stops the pings, and systemd restarts the service;
//! - `STATUS=` a one-line live summary, every second;
//! - `STOPPING=1` on shutdown.
//!
//! Without `NOTIFY_SOCKET` every call does nothing.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use sd_notify::NotifyState;

use crate::metrics::Live;

/// The watchdog interval systemd asks for, if any: `WATCHDOG_USEC`, for this process
/// (`WATCHDOG_PID` unset or ours, as `sd_watchdog_enabled` reads them).
pub fn watchdog_interval() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
    match std::env::var("WATCHDOG_PID") {
        Ok(pid) if pid.parse() != Ok(std::process::id()) => None,
        _ => (usec > 0).then(|| Duration::from_micros(usec)),
    }
}

fn send(state: &[NotifyState]) {
    if let Err(e) = sd_notify::notify(false, state) {
        tracing::warn!("cannot notify systemd: {e}");
    }
}

/// `READY=1`, with a first status line.
pub fn ready(status: &str) {
    send(&[NotifyState::Ready, NotifyState::Status(status)]);
}

/// `STOPPING=1`.
pub fn stopping() {
    send(&[NotifyState::Stopping, NotifyState::Status("stopping")]);
}

/// The watchdog and status thread.
pub struct Watchdog {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Watchdog {
    /// Starts the thread when systemd listens (`NOTIFY_SOCKET` set); `status` makes the
    /// `STATUS=` line from the live figures.
    pub fn start(live: Arc<Live>, status: impl Fn(&Live) -> String + Send + 'static) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        if std::env::var_os("NOTIFY_SOCKET").is_none() {
            return Self { stop, handle: None };
        }
        let interval = watchdog_interval();
        let thread_stop = Arc::clone(&stop);
        let handle = std::thread::Builder::new()
            .name("tribod-watchdog".into())
            .spawn(move || {
                let ping_every = interval.map(|i| i / 2);
                let mut last_beat = live.heartbeat.load(Ordering::Relaxed);
                let mut last_ping = Instant::now();
                let mut last_status = Instant::now();
                let mut withheld = false;
                while !thread_stop.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(10));
                    if let Some(every) = ping_every
                        && last_ping.elapsed() >= every
                    {
                        last_ping = Instant::now();
                        let beat = live.heartbeat.load(Ordering::Relaxed);
                        if beat != last_beat {
                            last_beat = beat;
                            withheld = false;
                            send(&[NotifyState::Watchdog]);
                        } else if !withheld {
                            withheld = true;
                            tracing::error!(
                                "the control loop made no progress for {every:?}; watchdog pings withheld"
                            );
                        }
                    }
                    if last_status.elapsed() >= Duration::from_secs(1) {
                        last_status = Instant::now();
                        let line = status(&live);
                        send(&[NotifyState::Status(&line)]);
                    }
                }
            })
            .ok();
        Self { stop, handle }
    }

    /// Stops the thread.
    pub fn finish(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
