//! zenoh session settings, the same for the bridge and for `triboctl --remote`: which
//! mode, which links, TLS, and the user/password authentication zenoh does itself when a
//! link opens (a peer with a users file refuses every link that does not log in).

use std::path::PathBuf;
use std::time::Duration;

use zenoh::Wait;

/// zenoh's node mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Talks to peers directly and routes for its clients.
    Peer,
    /// Talks to the network through the one peer or router it connects to.
    Client,
}

/// TLS for `tls/` links.
#[derive(Debug, Clone, Default)]
pub struct Tls {
    /// The CA that signs the peers' certificates (the lab's).
    pub root_ca_certificate: PathBuf,
    /// This node's certificate, to listen on `tls/` endpoints.
    pub listen_certificate: Option<PathBuf>,
    /// Its private key.
    pub listen_private_key: Option<PathBuf>,
    /// Links must show a certificate of the CA both ways (mutual TLS).
    pub mutual: bool,
    /// This node's certificate when it connects (mutual TLS).
    pub connect_certificate: Option<PathBuf>,
    /// Its private key.
    pub connect_private_key: Option<PathBuf>,
}

/// The largest message a session takes, bytes: a request is a few hundred bytes, a
/// status a few KiB. zenoh's own default is 1 GiB.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024;

/// A user and its password.
#[derive(Clone)]
pub struct Credentials {
    /// The user.
    pub user: String,
    /// The password.
    pub password: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Credentials {{ user: {:?}, password: <hidden> }}",
            self.user
        )
    }
}

/// zenoh's user/password authentication.
#[derive(Debug, Clone)]
pub struct Auth {
    /// `user:password` lines: every link to this node must log in as one of them.
    pub users_file: Option<PathBuf>,
    /// How this node logs in to the nodes it links to.
    pub credentials: Option<Credentials>,
}

/// Everything the session is opened with.
#[derive(Debug, Clone)]
pub struct SessionSettings {
    /// Peer or client.
    pub mode: Mode,
    /// Endpoints to listen on (`tcp/HOST:PORT`, `tls/HOST:PORT`).
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Find peers by UDP multicast scouting (off: only `connect` and what its peers tell).
    pub multicast_scouting: bool,
    /// Tell peers of the peers this node knows, and link to those it is told of (off:
    /// only `connect`).
    pub gossip: bool,
    /// The largest message taken ([`MAX_MESSAGE_BYTES`] unless configured).
    pub max_message_bytes: usize,
    /// zenoh's `access_control`, when set (see [`crate::access::Roles::acl`]).
    pub access_control: Option<serde_json::Value>,
    /// TLS, when set.
    pub tls: Option<Tls>,
    /// Authentication, when set.
    pub auth: Option<Auth>,
    /// Fail the open when no `connect` endpoint can be reached (a command-line client:
    /// an endpoint that refuses the session, for one).
    pub exit_on_connect_failure: bool,
}

/// Whether `endpoint` is a link this build has: `tcp/HOST:PORT` or `tls/HOST:PORT`.
pub fn check_endpoint(endpoint: &str) -> Result<(), String> {
    let Some((protocol, address)) = endpoint.split_once('/') else {
        return Err(format!(
            "{endpoint:?} is not an endpoint: use tcp/HOST:PORT or tls/HOST:PORT"
        ));
    };
    if !matches!(protocol, "tcp" | "tls") {
        return Err(format!(
            "{endpoint:?}: the {protocol:?} link is not built in; use tcp/ or tls/"
        ));
    }
    let address = address.split('#').next().unwrap_or_default();
    match address.rsplit_once(':') {
        Some((host, port)) if !host.is_empty() && port.parse::<u16>().is_ok() => Ok(()),
        _ => Err(format!("{endpoint:?}: the address must be HOST:PORT")),
    }
}

fn json(value: &impl serde::Serialize) -> String {
    serde_json::to_string(value).expect("config values are plain data")
}

fn path_text(path: &std::path::Path) -> String {
    path.display().to_string()
}

impl SessionSettings {
    /// The zenoh config of these settings.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, String> {
        let mut c = zenoh::Config::default();
        let mut set = |key: &str, value: String| {
            c.insert_json5(key, &value)
                .map_err(|e| format!("zenoh config {key} = {value}: {e}"))
        };
        set(
            "mode",
            json(&match self.mode {
                Mode::Peer => "peer",
                Mode::Client => "client",
            }),
        )?;
        set("listen/endpoints", json(&self.listen))?;
        set("connect/endpoints", json(&self.connect))?;
        set("scouting/multicast/enabled", json(&self.multicast_scouting))?;
        // Off, gossip stays on in form (a peer of zenoh 1.10 without it logs errors on
        // its routing) and does nothing: no peer is told of others, none is linked to
        // for having been heard of.
        if !self.gossip {
            set(
                "scouting/gossip/target",
                r#"{"router": [], "peer": []}"#.into(),
            )?;
            set(
                "scouting/gossip/autoconnect",
                r#"{"router": [], "peer": [], "client": []}"#.into(),
            )?;
        }
        set(
            "transport/link/rx/max_message_size",
            json(&self.max_message_bytes),
        )?;
        if let Some(acl) = &self.access_control {
            set("access_control", acl.to_string())?;
        }
        // tribo's own liveliness and admin keys are not exposed.
        set("adminspace/enabled", json(&false))?;
        if self.exit_on_connect_failure {
            set("connect/exit_on_failure", json(&true))?;
            set("connect/timeout_ms", json(&5_000))?;
        }
        if let Some(tls) = &self.tls {
            set(
                "transport/link/tls/root_ca_certificate",
                json(&path_text(&tls.root_ca_certificate)),
            )?;
            for (side, pair) in [
                ("listen", (&tls.listen_certificate, &tls.listen_private_key)),
                (
                    "connect",
                    (&tls.connect_certificate, &tls.connect_private_key),
                ),
            ] {
                if let (Some(cert), Some(key)) = pair {
                    set(
                        &format!("transport/link/tls/{side}_certificate"),
                        json(&path_text(cert)),
                    )?;
                    set(
                        &format!("transport/link/tls/{side}_private_key"),
                        json(&path_text(key)),
                    )?;
                }
            }
            set("transport/link/tls/enable_mtls", json(&tls.mutual))?;
        }
        if let Some(auth) = &self.auth {
            if let Some(users) = &auth.users_file {
                set(
                    "transport/auth/usrpwd/dictionary_file",
                    json(&path_text(users)),
                )?;
            }
            if let Some(own) = &auth.credentials {
                set("transport/auth/usrpwd/user", json(&own.user))?;
                set("transport/auth/usrpwd/password", json(&own.password))?;
            }
        }
        Ok(c)
    }

    /// Opens the session.
    pub fn open(&self) -> Result<zenoh::Session, String> {
        let config = self.zenoh_config()?;
        zenoh::open(config).wait().map_err(|e| {
            let endpoints = if self.connect.is_empty() {
                "no endpoint".to_owned()
            } else {
                self.connect.join(", ")
            };
            format!(
                "cannot open a zenoh session to {endpoints}: {e} (a bridge with [zenoh.auth] users_file refuses a session that does not log in)"
            )
        })
    }
}

/// How long a command-line client waits for the network to tell it about a key's
/// queryables before it asks.
pub const DISCOVERY: Duration = Duration::from_secs(5);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_checked() {
        assert!(check_endpoint("tcp/127.0.0.1:7447").is_ok());
        assert!(check_endpoint("tls/rig1.lab:7447").is_ok());
        assert!(check_endpoint("udp/127.0.0.1:7447").is_err());
        assert!(check_endpoint("tcp/127.0.0.1").is_err());
        assert!(check_endpoint("127.0.0.1:7447").is_err());
    }

    #[test]
    fn settings_make_a_zenoh_config() {
        let settings = SessionSettings {
            mode: Mode::Peer,
            listen: vec!["tcp/127.0.0.1:0".into()],
            connect: vec![],
            multicast_scouting: false,
            gossip: false,
            max_message_bytes: MAX_MESSAGE_BYTES,
            access_control: None,
            tls: None,
            auth: Some(Auth {
                users_file: None,
                credentials: Some(Credentials {
                    user: "ops".into(),
                    password: "secret".into(),
                }),
            }),
            exit_on_connect_failure: true,
        };
        let config = settings.zenoh_config().unwrap();
        let text = format!("{config}");
        assert!(text.contains("tcp/127.0.0.1:0"), "{text}");
        assert!(!format!("{:?}", settings.auth).contains("secret"));
    }
}
