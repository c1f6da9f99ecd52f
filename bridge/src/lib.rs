//! tribo beyond one rig PC, over zenoh: `tribo-bridge`, one process per rig PC beside the
//! rig's `tribod` instances, and the remote side of `triboctl`.
//!
//! The loop and its machine stay as they are: the bridge reads each instance's local
//! feeds (`tribo/<instance>/telemetry` and `tribo/<instance>/events`, iceoryx2) and talks
//! to its control service like a local `triboctl`; it serves them to the network under
//! the key expressions of [`keys`]. Nothing the network does reaches the loop's thread:
//! a slow, dead or hostile remote peer meets the bridge, a separate process, whose only
//! ways into `tribod` are the feeds' subscriber queues (which drop what they cannot hold)
//! and the control service's requests (which `tribod` answers between ticks, as it does
//! for a local operator).
//!
//! - [`config`]: the bridge's config file (`[bridge]`, `[zenoh]`, `[metrics]`, `[remote]`).
//! - [`session`]: zenoh session settings, shared by the bridge and `triboctl --remote`.
//! - [`serve`]: what the bridge does for one instance.
//! - [`metrics`]: the Prometheus text the bridge serves at `/metrics`.
//! - [`remote`]: `triboctl --remote`'s client.

#![forbid(unsafe_code)]

pub mod config;
pub mod metrics;
pub mod remote;
pub mod serve;
pub mod session;

/// The key expressions of one instance on the zenoh network.
pub mod keys {
    /// `tribo/<rig>/<instance>/<leaf>`.
    pub fn of(rig: &str, instance: &str, leaf: &str) -> String {
        format!("tribo/{rig}/{instance}/{leaf}")
    }

    /// The status queryable: the daemon's `status` answer, as JSON.
    pub const STATUS: &str = "status";
    /// The stats queryable: the daemon's `stats` answer, as JSON.
    pub const STATS: &str = "stats";
    /// The command queryable: a request's JSON in, the daemon's answer (or a refusal) out.
    pub const COMMAND: &str = "command";
    /// Events, published as they come (JSON).
    pub const EVENTS: &str = "events";
    /// Decimated telemetry, published as it comes (JSON).
    pub const TELEMETRY: &str = "telemetry";

    /// `(rig, instance, leaf)` of a key `tribo/<rig>/<instance...>/<leaf>`; an instance
    /// name may hold `/`.
    pub fn split(key: &str) -> Option<(&str, &str, &str)> {
        let rest = key.strip_prefix("tribo/")?;
        let (rig, rest) = rest.split_once('/')?;
        let (instance, leaf) = rest.rsplit_once('/')?;
        (!rig.is_empty() && !instance.is_empty()).then_some((rig, instance, leaf))
    }

    /// A rig name names one key chunk: 1 to 64 characters of `[A-Za-z0-9_.-]`.
    pub fn valid_rig(rig: &str) -> bool {
        !rig.is_empty()
            && rig.len() <= 64
            && rig
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'))
    }
}

/// The commands that change a rig: refused remotely unless `[remote] allow` lists them.
/// Every other command only reads.
pub const CHANGING_COMMANDS: [&str; 9] = [
    "swap",
    "rollback",
    "set",
    "fault-reset",
    "record-start",
    "record-stop",
    "quarantine-clear",
    "model-adapt",
    "model-save",
];

/// The commands that only read: always served remotely.
pub const READING_COMMANDS: [&str; 3] = ["status", "stats", "quarantine-list"];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_split_back_into_rig_instance_and_leaf() {
        let key = keys::of("rig1", "lab/a", keys::STATUS);
        assert_eq!(key, "tribo/rig1/lab/a/status");
        assert_eq!(keys::split(&key), Some(("rig1", "lab/a", "status")));
        assert_eq!(keys::split("tribo/rig1/status"), None);
        assert_eq!(keys::split("other/rig1/a/status"), None);
    }

    #[test]
    fn every_command_is_either_changing_or_reading() {
        let all: Vec<&str> = tribo_protocol::control::Request::COMMANDS
            .split(", ")
            .collect();
        for command in &all {
            assert!(
                CHANGING_COMMANDS.contains(command) != READING_COMMANDS.contains(command),
                "{command} must be in exactly one list"
            );
        }
        assert_eq!(all.len(), CHANGING_COMMANDS.len() + READING_COMMANDS.len());
    }
}
