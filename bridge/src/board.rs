//! What the bridge saw of each instance (the board), written by the instances' request
//! threads and the live view, read by `/metrics` and by queries the daemon is too busy to
//! answer.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tribo_protocol::control::{LiveViewStats, StatsAnswer, StatusAnswer};

/// What the bridge last saw of one instance: `/metrics` and the logs read it.
#[derive(Debug, Clone, Default)]
pub struct Seen {
    /// The newest status answer.
    pub status: Option<StatusAnswer>,
    /// The newest stats answer.
    pub stats: Option<StatsAnswer>,
    /// The newest status and stats answers as the daemon sent them: what a query gets
    /// while the daemon is busy with a command.
    pub texts: Option<(String, String)>,
    /// Why the instance did not answer last time, if it did not.
    pub unreachable: Option<String>,
    /// Telemetry samples forwarded.
    pub telemetry_forwarded: u64,
    /// Telemetry samples the bridge saw missing (gaps in their sequence).
    pub telemetry_gaps: u64,
    /// Events forwarded.
    pub events_forwarded: u64,
    /// Remote requests answered, by command.
    pub requests: BTreeMap<String, u64>,
    /// Remote requests refused by the bridge (`[remote] allow`), by command.
    pub refused: BTreeMap<String, u64>,
    /// The live view's figures, when it is served.
    pub live_view: Option<LiveViewStats>,
}

/// Every served instance's [`Seen`], by instance.
pub type Board = Arc<Mutex<BTreeMap<String, Seen>>>;

/// Runs `f` on what the bridge saw of `instance`.
pub fn with_seen(board: &Board, instance: &str, f: impl FnOnce(&mut Seen)) {
    let mut map = board.lock().unwrap_or_else(|p| p.into_inner());
    f(map.entry(instance.to_owned()).or_default());
}

/// Counts a request for `command` the bridge passed on (`served`) or refused itself.
pub fn count_request(board: &Board, instance: &str, command: &str, served: bool) {
    with_seen(board, instance, |s| {
        let counts = if served {
            &mut s.requests
        } else {
            &mut s.refused
        };
        *counts.entry(command.to_owned()).or_default() += 1;
    });
}

/// How long a status or stats query waits for the daemon before it is answered with the
/// bridge's latest look (the daemon's control thread answers one request at a time, and a
/// swap with a shadow trial holds it).
pub const LOOK_WAIT: Duration = Duration::from_secs(1);
