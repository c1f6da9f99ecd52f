//! What a rig's `tribo-bridge` and an engineer's `triboctl --remote` share over zenoh: the
//! key expressions of an instance ([`keys`]), the session settings ([`session`]), the
//! lab's users and roles ([`access`]), how a refusal travels ([`refusal`]), and the client
//! that sends a request and waits for its answer ([`client`]).
//!
//! It links zenoh and nothing of the bridge's servers (HTTP, WebSocket, Foxglove), so
//! `triboctl` carries only what a client needs.

#![forbid(unsafe_code)]

pub mod access;
pub mod client;
pub mod refusal;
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
    /// The command queryables: a request's JSON in, the daemon's answer (or a refusal)
    /// out, on [`command`]'s keys.
    pub const COMMAND: &str = "command";
    /// Events, published as they come (JSON).
    pub const EVENTS: &str = "events";
    /// Decimated telemetry, published as it comes (JSON).
    pub const TELEMETRY: &str = "telemetry";

    /// `tribo/<rig>/<instance>/command/<command>/<user>`: the key of one command sent by
    /// one user. zenoh's access control allows a user only the keys of its own name and
    /// its role's commands (see [`crate::access`]).
    pub fn command(rig: &str, instance: &str, command: &str, user: &str) -> String {
        format!("tribo/{rig}/{instance}/{COMMAND}/{command}/{user}")
    }

    /// `(rig, instance, leaf)` of a key `tribo/<rig>/<instance>/<leaf>`.
    pub fn split(key: &str) -> Option<(&str, &str, &str)> {
        let mut chunks = key.strip_prefix("tribo/")?.split('/');
        match (chunks.next(), chunks.next(), chunks.next(), chunks.next()) {
            (Some(rig), Some(instance), Some(leaf), None)
                if !rig.is_empty() && !instance.is_empty() && !leaf.is_empty() =>
            {
                Some((rig, instance, leaf))
            }
            _ => None,
        }
    }

    /// `(command, user)` of `key` when it is exactly a command key of `rig` and
    /// `instance`, with no wildcard.
    pub fn split_command<'a>(
        key: &'a str,
        rig: &str,
        instance: &str,
    ) -> Option<(&'a str, &'a str)> {
        let rest = key.strip_prefix(&format!("tribo/{rig}/{instance}/{COMMAND}/"))?;
        let (command, user) = rest.split_once('/')?;
        (valid_name(command) && valid_name(user)).then_some((command, user))
    }

    /// A name of a rig, an instance, a user or a command is one key chunk: 1 to 64
    /// characters of `[A-Za-z0-9_.-]`, and never a wildcard.
    pub fn valid_name(name: &str) -> bool {
        !name.is_empty()
            && name.len() <= 64
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_split_back_into_rig_instance_and_leaf() {
        let key = keys::of("rig1", "a", keys::STATUS);
        assert_eq!(key, "tribo/rig1/a/status");
        assert_eq!(keys::split(&key), Some(("rig1", "a", "status")));
        assert_eq!(keys::split("tribo/rig1/status"), None);
        assert_eq!(keys::split("tribo/rig1/lab/a/status"), None);
        assert_eq!(keys::split("other/rig1/a/status"), None);
        let command = keys::command("rig1", "a", "swap", "alice");
        assert_eq!(command, "tribo/rig1/a/command/swap/alice");
        assert_eq!(
            keys::split_command(&command, "rig1", "a"),
            Some(("swap", "alice"))
        );
        for other in [
            "tribo/rig1/a/command/swap/*",
            "tribo/rig1/a/command/**",
            "tribo/rig1/a/command/swap/alice/x",
            "tribo/rig2/a/command/swap/alice",
        ] {
            assert_eq!(keys::split_command(other, "rig1", "a"), None, "{other}");
        }
    }
}
