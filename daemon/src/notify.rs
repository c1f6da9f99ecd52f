//! systemd's service notification protocol (`Type=notify`), through the `sd-notify` crate.
//!
//! - `READY=1` once the services exist and the real-time settings are in force;
//! - `WATCHDOG=1` every half `WATCHDOG_USEC`, but only while the control loop makes
//!   progress (the supervisor sends it: [`crate::guard::supervisor`]). A hung loop stops the
//!   pings; the supervisor ends the process first, after `[faults] loop_stall_ms`, which
//!   must be shorter than `WatchdogSec=`;
//! - `STATUS=` a one-line live summary, every second;
//! - `STOPPING=1` on shutdown.
//!
//! Without `NOTIFY_SOCKET` every call does nothing.

use std::time::Duration;

use sd_notify::NotifyState;

/// The watchdog interval systemd asks for, if any: `WATCHDOG_USEC`, for this process
/// (`WATCHDOG_PID` unset or ours, as `sd_watchdog_enabled` reads them).
pub fn watchdog_interval() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
    match std::env::var("WATCHDOG_PID") {
        Ok(pid) if pid.parse() != Ok(std::process::id()) => None,
        _ => (usec > 0).then(|| Duration::from_micros(usec)),
    }
}

/// Sends `state` to systemd (nothing without `NOTIFY_SOCKET`).
pub fn send(state: &[NotifyState]) {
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
