//! The supervisor: a thread off the loop's CPU that watches the loop's heartbeat.
//!
//! The loop bumps a counter on every iteration (each release in realtime mode, each
//! sample or 10 ms wait slice in lockstep); the supervisor samples it every 10 ms and
//! publishes how long ago it last moved (`heartbeat_age_ms` in `status` and `stats`).
//! When the loop has not moved for `[faults] loop_stall_ms`, or has not stopped within
//! [`STOP_GRACE`] of a SIGTERM, the loop is stuck inside a model's call, which nothing
//! can interrupt: the supervisor logs the model and generation it is stuck in, marks the
//! crash memory (with whether a model call was in progress), and ends the process with
//! exit code 7 ([`ExitCode::Stalled`]). The next start quarantines that model when a call
//! into it was in progress, and only then.
//!
//! The thread is started before the loop takes its real-time settings and makes itself a
//! housekeeping thread (SCHED_OTHER, off the loop's CPU), so a loop spinning at SCHED_FIFO
//! on its CPU never starves it.
//!
//! With systemd listening it also sends `WATCHDOG=1` while the loop moves (see
//! [`crate::notify`]) and a `STATUS=` line every second.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use sd_notify::NotifyState;
use tribo_rt::ExitCode;

use crate::cycle::figures::Figures;
use crate::guard::crash::CrashMemory;
use crate::notify;

/// How long a stop request may wait for the loop to end before the supervisor ends the
/// process itself.
pub const STOP_GRACE: Duration = Duration::from_millis(750);

/// How often the heartbeat is sampled.
const SAMPLE: Duration = Duration::from_millis(10);

/// What the supervisor watches.
pub struct Watch<'a> {
    /// The loop's live figures (its heartbeat, and where the age is published).
    pub live: &'a Figures,
    /// Set by SIGTERM or SIGINT.
    pub stop: &'a AtomicBool,
    /// The longest the loop may stand still; zero: never ended for it.
    pub stall: Duration,
    /// Names the model the loop is in, and is marked when the process is ended.
    pub crash: Option<&'a CrashMemory>,
    /// The loop's CPU, which the supervisor keeps off.
    pub loop_cpu: Option<usize>,
    /// The `STATUS=` line for systemd.
    pub status: fn(&Figures) -> String,
}

/// Runs `body` (the loop) on this thread while the supervisor watches it from another;
/// returns what `body` returned.
pub fn supervise<R>(watch: Watch<'_>, body: impl FnOnce() -> R) -> R {
    let done = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let watching = std::thread::Builder::new()
            .name("tribod-supervisor".into())
            .spawn_scoped(scope, || watch_loop(&watch, &done));
        if let Err(e) = &watching {
            tracing::error!("cannot start the supervisor thread: {e}; the loop runs unwatched");
        }
        let result = body();
        done.store(true, Ordering::Relaxed);
        result
    })
}

fn watch_loop(watch: &Watch<'_>, done: &AtomicBool) {
    if let Err(e) = tribo_rt::realtime::housekeeping_thread(watch.loop_cpu) {
        tracing::warn!("supervisor: cannot run as a housekeeping thread: {e}");
    }
    let systemd = std::env::var_os("NOTIFY_SOCKET").is_some();
    let ping_every = notify::watchdog_interval()
        .filter(|_| systemd)
        .map(|i| i / 2);
    let mut beat = watch.live.heartbeat.load(Ordering::Relaxed);
    let mut moved = Instant::now();
    // A stall is judged from the loop's first beat on: the real-time setup before it
    // (locking the process's memory) is not the loop standing still.
    let mut armed = false;
    let mut pinged = (Instant::now(), beat);
    let mut withheld = false;
    let mut last_status = Instant::now();
    let mut stop_seen: Option<Instant> = None;
    while !done.load(Ordering::Relaxed) {
        std::thread::sleep(SAMPLE);
        let now = watch.live.heartbeat.load(Ordering::Relaxed);
        if now != beat {
            beat = now;
            moved = Instant::now();
            armed = true;
        }
        let age = moved.elapsed();
        watch
            .live
            .heartbeat_age_us
            .store(age.as_micros() as u64, Ordering::Relaxed);
        if armed && !watch.stall.is_zero() && age >= watch.stall {
            end_stuck(
                watch,
                &format!("the control loop has not moved for {age:?}"),
            );
        }
        if watch.stop.load(Ordering::Relaxed) {
            let since = *stop_seen.get_or_insert_with(Instant::now);
            if since.elapsed() >= STOP_GRACE {
                end_stuck(
                    watch,
                    &format!(
                        "the control loop did not stop within {STOP_GRACE:?} of the stop signal"
                    ),
                );
            }
        }
        if let Some(every) = ping_every
            && pinged.0.elapsed() >= every
        {
            if beat != pinged.1 {
                withheld = false;
                notify::send(&[NotifyState::Watchdog]);
            } else if !withheld {
                withheld = true;
                tracing::error!(
                    "the control loop made no progress for {every:?}; watchdog pings withheld"
                );
            }
            pinged = (Instant::now(), beat);
        }
        if systemd && last_status.elapsed() >= Duration::from_secs(1) {
            last_status = Instant::now();
            let line = (watch.status)(watch.live);
            notify::send(&[NotifyState::Status(&line)]);
        }
    }
}

/// Logs where the loop is stuck, marks the crash memory (with whether a model call is in
/// progress: only then is the model to blame), and ends the process.
fn end_stuck(watch: &Watch<'_>, what: &str) -> ! {
    let in_model = tribo_plugin_api::calls::in_progress() > 0;
    let model = watch.crash.and_then(CrashMemory::active);
    match &model {
        Some(m) if in_model => tracing::error!(
            model = %m.name,
            generation = m.generation,
            path = %m.path.display(),
            sha256 = %m.sha256,
            "{what}: it is stuck in this model; ending the process (exit code {})",
            ExitCode::Stalled as u8
        ),
        _ => tracing::error!(
            "{what}, outside any model call; ending the process (exit code {})",
            ExitCode::Stalled as u8
        ),
    }
    if let Some(crash) = watch.crash {
        crash.stalled(in_model);
    }
    notify::send(&[NotifyState::Status("the control loop stalled; ending")]);
    tribo_rt::process::exit_now(ExitCode::Stalled as i32)
}
