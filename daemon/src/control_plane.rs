//! The control thread: answers `triboctl` on the instance's control service, off the
//! real-time thread.
//!
//! It polls the request-response server every millisecond and never waits on a client, so
//! a slow or dead `triboctl` cannot stall anything. What it reports comes from start-up
//! facts and from the loop's relaxed atomics ([`Live`]).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use tribo_protocol::control::{ControlError, ControlServer};

use crate::metrics::Live;

/// The running control thread.
pub struct ControlPlane {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<()>,
}

/// Answers one request text.
fn answer(request: &str, status: &Value, live: &Live, started: Instant) -> Result<String, String> {
    let request: Value =
        serde_json::from_str(request).map_err(|e| format!("the request is not JSON: {e}"))?;
    let command = request["command"]
        .as_str()
        .ok_or("the request has no \"command\"")?;
    match command {
        "status" => {
            let mut s = status.clone();
            s["uptime_s"] = json!(started.elapsed().as_secs_f64());
            s["fault"] = json!(live.model_fault());
            Ok(s.to_string())
        }
        "stats" => Ok(live.to_json()),
        other => Err(format!(
            "unknown command {other:?}; this tribod answers \"status\" and \"stats\""
        )),
    }
}

/// Starts the control thread on `instance`; fails when the service cannot be opened.
pub fn start(instance: &str, status: Value, live: Arc<Live>) -> Result<ControlPlane, ControlError> {
    let stop = Arc::new(AtomicBool::new(false));
    let thread_stop = Arc::clone(&stop);
    let instance = instance.to_owned();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let started = Instant::now();
    let handle = std::thread::Builder::new()
        .name("tribod-control".into())
        .spawn(move || {
            // The server's node lives on this thread: iceoryx2 ports are not shared.
            let server = match ControlServer::open(&instance) {
                Ok(server) => {
                    let _ = ready_tx.send(Ok(()));
                    server
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            while !thread_stop.load(Ordering::Relaxed) {
                if let Err(e) = server.poll(|text| answer(text, &status, &live, started)) {
                    tracing::warn!("control service: {e}");
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })
        .map_err(|e| ControlError::Transfer(e.to_string()))?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(ControlPlane { stop, handle }),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(e)
        }
        Err(_) => Err(ControlError::Transfer(
            "the control thread died at start".into(),
        )),
    }
}

impl ControlPlane {
    /// Stops and joins the thread; its service goes with it.
    pub fn finish(self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.handle.join();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_status_stats_and_refuses_the_rest() {
        let live = Live::default();
        live.ticks.store(42, Ordering::Relaxed);
        let status = json!({"mode": "realtime"});
        let now = Instant::now();
        let s: Value =
            serde_json::from_str(&answer(r#"{"command":"status"}"#, &status, &live, now).unwrap())
                .unwrap();
        assert_eq!(s["mode"], "realtime");
        assert!(s["fault"].is_null());
        let stats: Value =
            serde_json::from_str(&answer(r#"{"command":"stats"}"#, &status, &live, now).unwrap())
                .unwrap();
        assert_eq!(stats["ticks"], 42);
        assert!(
            answer(r#"{"command":"swap"}"#, &status, &live, now)
                .unwrap_err()
                .contains("unknown command")
        );
        assert!(
            answer("status", &status, &live, now)
                .unwrap_err()
                .contains("not JSON")
        );
    }
}
