//! Running as a service: systemd's notification protocol against a real socket, and the
//! faults a rig service must survive, each through real processes.

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::time::{Duration, Instant};

use tribo_tests::*;

/// A notify socket like systemd's: what `tribod` sends, with when it arrived.
struct NotifySocket {
    socket: UnixDatagram,
    path: String,
}

impl NotifySocket {
    fn bind(dir: &Path) -> Self {
        let path = dir.join("notify.sock");
        let socket = UnixDatagram::bind(&path).unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        Self {
            socket,
            path: path.display().to_string(),
        }
    }

    /// Every message received for `how_long`, with its arrival time.
    fn collect(&self, how_long: Duration) -> Vec<(Instant, String)> {
        let end = Instant::now() + how_long;
        let mut out = Vec::new();
        let mut buf = [0u8; 4096];
        while Instant::now() < end {
            if let Ok(n) = self.socket.recv(&mut buf) {
                out.push((
                    Instant::now(),
                    String::from_utf8_lossy(&buf[..n]).into_owned(),
                ));
            }
        }
        out
    }
}

#[test]
fn systemd_hears_ready_watchdog_pings_and_their_end_when_the_loop_stalls() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("notify");
    let notify = NotifySocket::bind(dir.path());
    let _plant = Proc::spawn(
        dir.path(),
        "plant",
        &tribo_plant(),
        &[&write(
            dir.path(),
            "plant.toml",
            &plant_config(&instance, 600.0, "mode = \"realtime\""),
        )],
    );
    // The model stalls the loop from its 1500th call on: 5 s inside one estimate.
    let so = plugin("test_misbehave").display().to_string();
    let daemon = Proc::spawn_env(
        dir.path(),
        "daemon",
        &tribod(),
        &[&write(
            dir.path(),
            "daemon.toml",
            &daemon_config(
                &instance,
                &format!(
                    "[loop]\nmode = \"realtime\"\nmax_sensor_age_ms = 50\n[friction_model]\nplugin = {so:?}\n[friction_model.params]\nsleep_after_calls = 1500\nsleep_us = 5000000"
                ),
            ),
        )],
        &[
            ("NOTIFY_SOCKET", notify.path.as_str()),
            ("WATCHDOG_USEC", "200000"),
        ],
    );
    let started = Instant::now();
    let messages = notify.collect(Duration::from_secs(6));
    let ready = messages
        .iter()
        .position(|(_, m)| m.contains("READY=1"))
        .unwrap_or_else(|| panic!("no READY=1 in {messages:?}"));
    // READY comes once the services exist: the control service answers by then.
    assert!(
        json(&triboctl(
            dir.path(),
            &["--instance", &instance, "--json", "status"]
        ))
        .is_object()
    );
    let pings: Vec<Instant> = messages
        .iter()
        .filter(|(_, m)| m.contains("WATCHDOG=1"))
        .map(|(t, _)| *t)
        .collect();
    assert!(
        messages[..ready]
            .iter()
            .all(|(_, m)| !m.contains("WATCHDOG=1")),
        "a ping before READY: {messages:?}"
    );
    // Pings every 100 ms while the loop runs (the first ~1.5 s)...
    assert!(pings.len() >= 5, "{} pings: {messages:?}", pings.len());
    // ...and none from a little after the stall began until the collection ended.
    let last = *pings.last().unwrap();
    assert!(
        last.duration_since(started) < Duration::from_secs(3),
        "pings went on for {:?}, into the stall",
        last.duration_since(started)
    );
    let statuses = messages
        .iter()
        .filter(|(_, m)| m.contains("STATUS=ticks "))
        .count();
    assert!(statuses >= 1, "no STATUS= line: {messages:?}");
    daemon.signal("KILL");
}

#[test]
fn stopping_is_sent_on_sigterm() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("notify-stop");
    let notify = NotifySocket::bind(dir.path());
    let _plant = Proc::spawn(
        dir.path(),
        "plant",
        &tribo_plant(),
        &[&write(
            dir.path(),
            "plant.toml",
            &plant_config(&instance, 600.0, "mode = \"realtime\""),
        )],
    );
    let daemon = Proc::spawn_env(
        dir.path(),
        "daemon",
        &tribod(),
        &[&write(
            dir.path(),
            "daemon.toml",
            &daemon_config(
                &instance,
                "[loop]\nmode = \"realtime\"\nmax_sensor_age_ms = 50",
            ),
        )],
        &[("NOTIFY_SOCKET", notify.path.as_str())],
    );
    let early = notify.collect(Duration::from_millis(1500));
    assert!(
        early.iter().any(|(_, m)| m.contains("READY=1")),
        "{early:?}"
    );
    // No WATCHDOG_USEC: no pings.
    assert!(early.iter().all(|(_, m)| !m.contains("WATCHDOG=1")));
    daemon.signal("TERM");
    let late = notify.collect(Duration::from_millis(1500));
    assert!(
        late.iter().any(|(_, m)| m.contains("STOPPING=1")),
        "{late:?}"
    );
    assert!(daemon.wait(Duration::from_secs(20)).status.success());
}
