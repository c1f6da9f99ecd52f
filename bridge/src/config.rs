//! The bridge's config file, strict like every tribo config: unknown keys are refused and
//! every problem is named with its key and line.
//!
//! ```toml
//! [bridge]
//! rig = "rig1"                  # this rig's name on the network: tribo/<rig>/...
//! instances = ["default"]       # the tribod instances ([ipc] instance) it serves
//! loop_cpu = 1                  # keep the bridge off the loop's CPU
//!
//! [zenoh]
//! mode = "peer"                 # or "client"
//! listen = ["tcp/0.0.0.0:7447"] # default: loopback only, unless users_file is set
//! connect = []
//! multicast_scouting = false
//! gossip = false
//! max_message_bytes = 65536
//!
//! [zenoh.auth]                  # every session must log in with a user of users_file
//! users_file = "/etc/tribo/zenoh-users"        # mode 0600
//! # users_credential = "zenoh-users"           # instead: systemd's LoadCredential=
//! roles_file = "/etc/tribo/zenoh-roles.toml"   # each user's role (tribo_remote::access)
//! user = "rig1"                                # the bridge's own login ...
//! password_file = "/etc/tribo/zenoh-password"  # ... and password (or password_credential)
//!
//! [metrics]
//! listen = "127.0.0.1:9464"     # "" serves no metrics
//!
//! [remote]
//! allow = ["swap", "rollback"]  # changing commands served remotely (needs [zenoh.auth])
//!
//! [foxglove]                    # the live view (crate::live)
//! listen = "127.0.0.1:8765"     # "" serves none
//! queue = 1024                  # messages each client may fall behind before it loses some
//! max_clients = 8
//! user = "alice"                # parameters settable as this user (loopback only); default: read-only
//! ```

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;
use tribo_rt::config::{ConfigError, Validator, parse_file};

use tribo_remote::access::{self, Roles};
use tribo_remote::session::{Auth, Credentials, Mode, SessionSettings, Tls};

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    bridge: RawBridge,
    #[serde(default)]
    zenoh: RawZenoh,
    #[serde(default)]
    metrics: RawMetrics,
    #[serde(default)]
    remote: RawRemote,
    #[serde(default)]
    foxglove: RawFoxglove,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawFoxglove {
    listen: String,
    queue: usize,
    max_clients: usize,
    user: Option<String>,
}

impl Default for RawFoxglove {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8765".into(),
            queue: 1024,
            max_clients: 8,
            user: None,
        }
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBridge {
    rig: String,
    instances: Vec<String>,
    #[serde(default)]
    loop_cpu: Option<usize>,
    #[serde(default = "default_poll_ms")]
    poll_ms: u64,
    #[serde(default = "default_request_timeout_ms")]
    request_timeout_ms: u64,
}

fn default_poll_ms() -> u64 {
    2
}

fn default_request_timeout_ms() -> u64 {
    120_000
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawZenoh {
    mode: String,
    listen: Option<Vec<String>>,
    connect: Vec<String>,
    multicast_scouting: bool,
    gossip: bool,
    max_message_bytes: usize,
    tls: Option<RawTls>,
    auth: Option<RawAuth>,
}

impl Default for RawZenoh {
    fn default() -> Self {
        Self {
            mode: "peer".into(),
            listen: None,
            connect: Vec::new(),
            multicast_scouting: false,
            gossip: false,
            max_message_bytes: tribo_remote::session::MAX_MESSAGE_BYTES,
            tls: None,
            auth: None,
        }
    }
}

/// Where a bridge listens when the config does not say: loopback, unless every session
/// must log in (`[zenoh.auth] users_file`).
fn default_listen(authenticated: bool) -> Vec<String> {
    vec![if authenticated {
        "tcp/0.0.0.0:7447".into()
    } else {
        "tcp/127.0.0.1:7447".into()
    }]
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTls {
    root_ca_certificate: PathBuf,
    listen_certificate: Option<PathBuf>,
    listen_private_key: Option<PathBuf>,
    #[serde(default)]
    mutual: bool,
    connect_certificate: Option<PathBuf>,
    connect_private_key: Option<PathBuf>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAuth {
    users_file: Option<PathBuf>,
    users_credential: Option<String>,
    roles_file: Option<PathBuf>,
    user: Option<String>,
    password_file: Option<PathBuf>,
    password_credential: Option<String>,
}

impl RawAuth {
    /// Whether sessions must log in: a users file is named, by path or as a credential.
    fn authenticated(&self) -> bool {
        self.users_file.is_some() || self.users_credential.is_some()
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawMetrics {
    listen: String,
}

impl Default for RawMetrics {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:9464".into(),
        }
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawRemote {
    allow: Vec<String>,
}

/// A validated bridge config.
#[derive(Debug, Clone)]
pub struct BridgeConfig {
    /// The file it came from.
    pub file: PathBuf,
    /// This rig's name on the network.
    pub rig: String,
    /// The instances served.
    pub instances: Vec<String>,
    /// The loop's CPU, which the bridge keeps off.
    pub loop_cpu: Option<usize>,
    /// How often the feeds are read.
    pub poll: Duration,
    /// How long a request to tribod may take (a swap with a long shadow trial).
    pub request_timeout: Duration,
    /// The zenoh session.
    pub session: SessionSettings,
    /// Where `/metrics` is served, if anywhere.
    pub metrics: Option<SocketAddr>,
    /// The changing commands served remotely.
    pub allow: Vec<String>,
    /// Every user's role; `None` without a users file, when every remote session is
    /// anonymous and may only read.
    pub roles: Option<Roles>,
    /// The live view, if served.
    pub foxglove: Option<crate::live::LiveConfig>,
}

fn read_secret(v: &mut Validator, key: &str, file: &Path) -> String {
    if let Err(e) = access::check_private(file) {
        v.problem(key, e);
    }
    match std::fs::read_to_string(file) {
        Ok(text) => text.trim_end_matches(['\n', '\r']).to_owned(),
        Err(e) => {
            v.problem(key, format!("cannot read {}: {e}", file.display()));
            String::new()
        }
    }
}

fn readable(v: &mut Validator, key: &str, file: &Path) {
    if let Err(e) = std::fs::metadata(file) {
        v.problem(key, format!("cannot read {}: {e}", file.display()));
    }
}

impl BridgeConfig {
    /// Reads and validates `file`.
    ///
    /// A secret named as a credential (`users_credential`, `password_credential`) is read
    /// from `$CREDENTIALS_DIRECTORY`, where systemd's `LoadCredential=` puts it.
    pub fn load(file: &Path) -> Result<Self, ConfigError> {
        let credentials = std::env::var_os("CREDENTIALS_DIRECTORY").map(PathBuf::from);
        Self::load_with(file, credentials.as_deref())
    }

    /// [`load`](Self::load), with the credentials' directory given.
    fn load_with(file: &Path, credentials: Option<&Path>) -> Result<Self, ConfigError> {
        let (raw, src): (Raw, String) = parse_file(file)?;
        let mut v = Validator::new(file, &src);
        check_bridge(&mut v, &raw.bridge);
        let mode = mode_of(&mut v, &raw.zenoh.mode);
        let authenticated = raw.zenoh.auth.as_ref().is_some_and(RawAuth::authenticated);
        let listen = raw
            .zenoh
            .listen
            .clone()
            .unwrap_or_else(|| default_listen(authenticated));
        check_network(&mut v, &raw.zenoh, mode, &listen);
        let tls = raw.zenoh.tls.map(|t| tls_of(&mut v, t));
        let roles_file = raw.zenoh.auth.as_ref().and_then(|a| a.roles_file.clone());
        let (auth, users) = match raw.zenoh.auth.map(|a| auth_of(&mut v, a, credentials)) {
            Some((auth, users)) => (Some(auth), users),
            None => (None, Vec::new()),
        };
        let metrics = metrics_of(&mut v, &raw.metrics.listen);
        check_allow(&mut v, &raw.remote.allow, authenticated);
        let roles = roles_of(&mut v, authenticated, roles_file.as_deref(), &users);
        let foxglove = live_config(&mut v, raw.foxglove, roles.as_ref(), &raw.remote.allow);
        let acl = roles.as_ref().map(|r| r.acl(&raw.bridge.rig));
        let config = Self {
            file: file.to_owned(),
            rig: raw.bridge.rig,
            instances: raw.bridge.instances,
            loop_cpu: raw.bridge.loop_cpu,
            poll: Duration::from_millis(raw.bridge.poll_ms),
            request_timeout: Duration::from_millis(raw.bridge.request_timeout_ms),
            session: SessionSettings {
                mode,
                listen,
                connect: raw.zenoh.connect,
                multicast_scouting: raw.zenoh.multicast_scouting,
                gossip: raw.zenoh.gossip,
                max_message_bytes: raw.zenoh.max_message_bytes,
                access_control: acl,
                tls,
                auth,
                exit_on_connect_failure: false,
            },
            metrics,
            allow: raw.remote.allow,
            roles,
            foxglove,
        };
        v.finish(config)
    }
}

/// `[bridge]`: the rig's name, its instances (each a valid, servable name, once), the
/// poll period and the request timeout.
fn check_bridge(v: &mut Validator, bridge: &RawBridge) {
    if !tribo_remote::keys::valid_name(&bridge.rig) {
        v.problem(
            "bridge.rig",
            format!(
                "{:?} is not a rig name: use 1 to 64 characters of [A-Za-z0-9_.-]",
                bridge.rig
            ),
        );
    }
    if bridge.instances.is_empty() {
        v.problem("bridge.instances", "name at least one tribod instance");
    }
    for (i, instance) in bridge.instances.iter().enumerate() {
        let key = format!("bridge.instances[{i}]");
        if let Err(e) = tribo_protocol::ServiceNames::new(instance) {
            v.problem(&key, e.to_string());
        } else if !tribo_remote::keys::valid_name(instance) {
            v.problem(
                &key,
                format!(
                    "{instance:?} cannot be served: a served instance names one key chunk, 1 to 64 characters of [A-Za-z0-9_.-]"
                ),
            );
        }
        if bridge.instances[..i].contains(instance) {
            v.problem(&key, format!("{instance:?} is listed twice"));
        }
    }
    if !(1..=1000).contains(&bridge.poll_ms) {
        v.problem(
            "bridge.poll_ms",
            format!("must be in [1, 1000], got {}", bridge.poll_ms),
        );
    }
    if bridge.request_timeout_ms == 0 {
        v.problem("bridge.request_timeout_ms", "must be >= 1");
    }
}

/// `[zenoh] mode`.
fn mode_of(v: &mut Validator, mode: &str) -> Mode {
    match mode {
        "peer" => Mode::Peer,
        "client" => Mode::Client,
        other => {
            v.problem(
                "zenoh.mode",
                format!("{other:?} is not a mode: peer or client"),
            );
            Mode::Peer
        }
    }
}

/// `[zenoh]`'s message size and endpoints (`listen` as it will be used).
fn check_network(v: &mut Validator, zenoh: &RawZenoh, mode: Mode, listen: &[String]) {
    if !(1024..=1 << 24).contains(&zenoh.max_message_bytes) {
        v.problem(
            "zenoh.max_message_bytes",
            format!(
                "must be in [1024, 16777216], got {}",
                zenoh.max_message_bytes
            ),
        );
    }
    for (key, endpoints) in [("zenoh.listen", listen), ("zenoh.connect", &zenoh.connect)] {
        for (i, endpoint) in endpoints.iter().enumerate() {
            if let Err(e) = tribo_remote::session::check_endpoint(endpoint) {
                v.problem(&format!("{key}[{i}]"), e);
            }
        }
    }
    if mode == Mode::Client && zenoh.connect.is_empty() {
        v.problem("zenoh.connect", "a client must connect somewhere");
    }
}

/// `[zenoh.tls]`: every file readable, the private keys private, each certificate with
/// its key.
fn tls_of(v: &mut Validator, t: RawTls) -> Tls {
    readable(v, "zenoh.tls.root_ca_certificate", &t.root_ca_certificate);
    for (key, file) in [
        ("zenoh.tls.listen_certificate", &t.listen_certificate),
        ("zenoh.tls.connect_certificate", &t.connect_certificate),
    ] {
        if let Some(file) = file {
            readable(v, key, file);
        }
    }
    for (key, file) in [
        ("zenoh.tls.listen_private_key", &t.listen_private_key),
        ("zenoh.tls.connect_private_key", &t.connect_private_key),
    ] {
        if let Some(file) = file
            && let Err(e) = access::check_private(file)
        {
            v.problem(key, e);
        }
    }
    for (side, cert, key) in [
        ("listen", &t.listen_certificate, &t.listen_private_key),
        ("connect", &t.connect_certificate, &t.connect_private_key),
    ] {
        if cert.is_some() != key.is_some() {
            v.problem(
                "zenoh.tls",
                format!("{side}_certificate and {side}_private_key go together"),
            );
        }
    }
    Tls {
        root_ca_certificate: t.root_ca_certificate,
        listen_certificate: t.listen_certificate,
        listen_private_key: t.listen_private_key,
        mutual: t.mutual,
        connect_certificate: t.connect_certificate,
        connect_private_key: t.connect_private_key,
    }
}

/// Where one secret of `[zenoh.auth]` is, with the key it was named by: `<what>_file`, a
/// path, or `<what>_credential`, the name of a systemd credential in `credentials` (the
/// unit's `$CREDENTIALS_DIRECTORY`). At most one of the two.
fn secret_at(
    v: &mut Validator,
    what: &str,
    file: Option<PathBuf>,
    credential: Option<String>,
    credentials: Option<&Path>,
) -> Option<(PathBuf, String)> {
    let by_file = format!("zenoh.auth.{what}_file");
    let by_credential = format!("zenoh.auth.{what}_credential");
    match (file, credential) {
        (None, None) => None,
        (Some(file), None) => Some((file, by_file)),
        (Some(_), Some(_)) => {
            v.problem(
                &by_credential,
                format!("{what}_file and {what}_credential name the same secret twice: keep one"),
            );
            None
        }
        (None, Some(name)) => {
            if name.is_empty() || name == "." || name == ".." || name.contains('/') {
                v.problem(
                    &by_credential,
                    format!("{name:?} is not a credential's name (LoadCredential=NAME:FILE)"),
                );
                return None;
            }
            let Some(dir) = credentials else {
                v.problem(
                    &by_credential,
                    format!(
                        "{name:?} is a systemd credential, and this process was given none \
                         (CREDENTIALS_DIRECTORY is not set): run it under its unit, whose \
                         LoadCredential={name}:FILE hands it over, or name the file with {what}_file"
                    ),
                );
                return None;
            };
            Some((dir.join(&name), by_credential))
        }
    }
}

/// `[zenoh.auth]`: the users file's users (it private), and the bridge's own credentials.
fn auth_of(v: &mut Validator, a: RawAuth, credentials: Option<&Path>) -> (Auth, Vec<String>) {
    let mut users = Vec::new();
    let users_file = secret_at(v, "users", a.users_file, a.users_credential, credentials);
    if let Some((file, key)) = &users_file {
        if let Err(e) = access::check_private(file) {
            v.problem(key, e);
        }
        match std::fs::read_to_string(file)
            .map_err(|e| e.to_string())
            .and_then(|t| access::users_of(&t))
        {
            Ok(names) => users = names,
            Err(e) => v.problem(key, format!("{}: {e}", file.display())),
        }
    }
    let named = a.password_file.is_some() || a.password_credential.is_some();
    let password = secret_at(
        v,
        "password",
        a.password_file,
        a.password_credential,
        credentials,
    );
    let own = match (a.user, password) {
        (Some(user), Some((file, key))) => Some(Credentials {
            password: read_secret(v, &key, &file),
            user,
        }),
        // A password that could not be found is a problem named already.
        (user, _) => {
            if user.is_some() != named {
                v.problem(
                    "zenoh.auth",
                    "user and its password (password_file or password_credential) go together",
                );
            }
            None
        }
    };
    let auth = Auth {
        users_file: users_file.map(|(file, _)| file),
        credentials: own,
    };
    (auth, users)
}

/// `[metrics] listen`: an address, or empty for none.
fn metrics_of(v: &mut Validator, listen: &str) -> Option<SocketAddr> {
    if listen.is_empty() {
        return None;
    }
    listen
        .parse::<SocketAddr>()
        .map_err(|e| {
            v.problem(
                "metrics.listen",
                format!("{listen:?} is not an address:port: {e}"),
            )
        })
        .ok()
}

/// `[remote] allow`: commands that change a rig, from authenticated sessions only.
fn check_allow(v: &mut Validator, allow: &[String], authenticated: bool) {
    for (i, command) in allow.iter().enumerate() {
        if !tribo_protocol::control::Request::changing().any(|c| c == command) {
            v.problem(
                &format!("remote.allow[{i}]"),
                format!(
                    "{command:?} is not a command that changes a rig; they are {}",
                    tribo_protocol::control::Request::changing()
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            );
        }
    }
    if !allow.is_empty() && !authenticated {
        v.problem(
            "remote.allow",
            "remote commands that change a rig are accepted only from authenticated sessions: set [zenoh.auth] users_file or users_credential",
        );
    }
}

/// `[zenoh.auth] roles_file`: the roles of the users file's users, there exactly when
/// the users file is.
fn roles_of(
    v: &mut Validator,
    authenticated: bool,
    roles_file: Option<&Path>,
    users: &[String],
) -> Option<Roles> {
    let key = "zenoh.auth.roles_file";
    match (authenticated, roles_file) {
        (true, Some(file)) => match access::read_roles(file) {
            Ok(table) => match Roles::new(&table, users) {
                Ok(roles) => Some(roles),
                Err(problems) => {
                    for p in problems {
                        v.problem(key, format!("{}: {p}", file.display()));
                    }
                    None
                }
            },
            Err(e) => {
                v.problem(key, e);
                None
            }
        },
        (true, None) => {
            v.problem(
                key,
                "a bridge with a users file needs the roles of its users: set roles_file",
            );
            None
        }
        (false, Some(_)) => {
            v.problem(
                key,
                "roles are those of the users file's users, and neither users_file nor users_credential is set",
            );
            None
        }
        (false, None) => None,
    }
}

/// `[foxglove]`: the live view's address and queue, and the user it sets parameters as.
/// A WebSocket client cannot log in, so whoever reaches the address acts as that user:
/// a settable view listens on loopback only (reached over an SSH tunnel), and the user's
/// role must allow `set` and `[remote] allow` list it, as for `triboctl --remote set`.
fn live_config(
    v: &mut Validator,
    raw: RawFoxglove,
    roles: Option<&Roles>,
    allow: &[String],
) -> Option<crate::live::LiveConfig> {
    if raw.listen.is_empty() {
        return None;
    }
    let listen = match raw.listen.parse::<SocketAddr>() {
        Ok(addr) => addr,
        Err(e) => {
            v.problem(
                "foxglove.listen",
                format!("{:?} is not an address:port: {e}", raw.listen),
            );
            return None;
        }
    };
    if !(16..=1 << 20).contains(&raw.queue) {
        v.problem(
            "foxglove.queue",
            format!("must be in [16, 1048576] messages, got {}", raw.queue),
        );
    }
    if !(1..=64).contains(&raw.max_clients) {
        v.problem(
            "foxglove.max_clients",
            format!("must be in [1, 64], got {}", raw.max_clients),
        );
    }
    if let Some(user) = &raw.user {
        if !listen.ip().is_loopback() {
            v.problem(
                "foxglove.user",
                format!(
                    "a Foxglove client cannot log in, so parameters are settable only on a loopback address, and foxglove.listen is {listen}: serve the view read-only, or listen on 127.0.0.1 and reach it over an SSH tunnel"
                ),
            );
        }
        match roles {
            None => v.problem(
                "foxglove.user",
                "settable parameters need the user's role: set [zenoh.auth] users_file (or users_credential) and roles_file",
            ),
            Some(roles) => {
                if let Some(why) = roles.refusal(user, "set", allow) {
                    v.problem("foxglove.user", format!("{user:?} may not set: {why}"));
                }
            }
        }
    }
    Some(crate::live::LiveConfig {
        listen,
        queue: raw.queue,
        max_clients: raw.max_clients,
        user: raw.user,
    })
}
