//! `--remote`: the same commands through the rig's `tribo-bridge`, over zenoh.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use tribo_protocol::TelemetrySample;
use tribo_protocol::control::{Request, Response};
use tribo_remote::access::ANONYMOUS;
use tribo_remote::client::Remote;
use tribo_remote::keys;
use tribo_remote::session::{Credentials, Tls};
use tribo_rt::ExitCode;

use crate::failed::remote_failed;
use crate::request::{self, Paths};
use crate::watch::Latency;
use crate::{Args, Command, answer};

/// Why `fleet` needs more than this machine.
pub(crate) const FLEET_NEEDS: &str = "give --remote ENDPOINT";

/// The zenoh side's options.
#[derive(Debug, clap::Args)]
pub(crate) struct Net {
    /// Go through the zenoh network: the rig's bridge's endpoint, for example
    /// tcp/rig1:7447 (bridges relay nothing: each rig is reached at its own). `fleet`
    /// takes it once per rig.
    #[arg(long, value_name = "ENDPOINT")]
    pub(crate) remote: Vec<String>,
    /// The rig (`[bridge] rig` of its bridge); with --remote, every command but fleet
    /// needs it.
    #[arg(long)]
    pub(crate) rig: Option<String>,
    /// Log in to the network as USER (zenoh user/password authentication); the password
    /// is read from --password-file.
    #[arg(long, requires = "password_file")]
    pub(crate) user: Option<String>,
    /// The file that holds USER's password (one line).
    #[arg(long, requires = "user")]
    pub(crate) password_file: Option<PathBuf>,
    /// With a tls/ endpoint: the lab's CA, which signed the bridge's certificate.
    #[arg(long, value_name = "FILE")]
    pub(crate) ca: Option<PathBuf>,
    /// With a tls/ endpoint whose bridge asks for one: this desk's certificate (mutual
    /// TLS), signed by the lab's CA.
    #[arg(long, value_name = "FILE", requires_all = ["ca", "key"])]
    pub(crate) cert: Option<PathBuf>,
    /// Its private key.
    #[arg(long, value_name = "FILE", requires = "cert")]
    pub(crate) key: Option<PathBuf>,
}

impl Net {
    /// `--remote` was given.
    pub(crate) fn given(&self) -> bool {
        !self.remote.is_empty()
    }
}

/// Everything with `--remote`.
pub(crate) fn run(args: &Args) -> ExitCode {
    let net = &args.net;
    let endpoint = net.remote[0].as_str();
    if let Some(file) = &net.password_file
        && let Err(e) = tribo_remote::access::check_private(file)
    {
        eprintln!("triboctl: --password-file {e}");
        return ExitCode::Usage;
    }
    let credentials = match (&net.user, &net.password_file) {
        (Some(user), Some(file)) => match std::fs::read_to_string(file) {
            Ok(text) => Some(Credentials {
                user: user.clone(),
                password: text.trim_end_matches(['\n', '\r']).to_owned(),
            }),
            Err(e) => {
                eprintln!("triboctl: --password-file {}: {e}", file.display());
                return ExitCode::Usage;
            }
        },
        _ => None,
    };
    let tls = net.ca.as_ref().map(|ca| Tls {
        root_ca_certificate: ca.clone(),
        mutual: net.cert.is_some(),
        connect_certificate: net.cert.clone(),
        connect_private_key: net.key.clone(),
        ..Tls::default()
    });
    if let Some(endpoint) = net.remote.iter().find(|e| e.starts_with("tls/"))
        && tls.is_none()
    {
        eprintln!("triboctl: --remote {endpoint}: a tls/ endpoint needs --ca (the lab's CA)");
        return ExitCode::Usage;
    }
    let open = || Remote::open(endpoint, credentials.clone(), tls.clone());
    let timeout = Duration::from_millis(args.timeout_ms);
    if let Command::Fleet { watch } = &args.command {
        let mut sessions = Vec::new();
        for endpoint in &net.remote {
            match Remote::open(endpoint, credentials.clone(), tls.clone()) {
                Ok(s) => sessions.push(s),
                Err(e) => return remote_failed(&e),
            }
        }
        return crate::fleet::run(&sessions, *watch, timeout, args.json);
    }
    if net.remote.len() > 1 {
        eprintln!("triboctl: one --remote for a command to one rig; fleet takes several");
        return ExitCode::Usage;
    }
    let Some(rig) = &net.rig else {
        eprintln!(
            "triboctl: --remote needs --rig RIG (the rig's [bridge] rig); `fleet` lists them"
        );
        return ExitCode::Usage;
    };
    for (flag, name) in [
        ("--rig", rig.as_str()),
        ("--instance", args.instance.as_str()),
        ("--user", net.user.as_deref().unwrap_or(ANONYMOUS)),
    ] {
        if !keys::valid_name(name) {
            eprintln!(
                "triboctl: {flag} {name:?} is not a name: use 1 to 64 characters of [A-Za-z0-9_.-]"
            );
            return ExitCode::Usage;
        }
    }
    // A command's key names its sender: zenoh lets a session use only its own.
    let user = net.user.as_deref().unwrap_or(ANONYMOUS);
    let key = |leaf| keys::of(rig, &args.instance, leaf);
    if let Command::Watch {
        feed,
        count,
        duration,
        latency,
    } = &args.command
    {
        let session = match open() {
            Ok(s) => s,
            Err(e) => return remote_failed(&e),
        };
        let deadline = duration.map(|s| Instant::now() + Duration::from_secs_f64(s));
        let mut n = 0u64;
        let mut figures = Latency::default();
        let watched = key(feed.as_str());
        let ready = || eprintln!("triboctl: watching {watched}");
        let followed = session.follow(&watched, &key(keys::STATUS), deadline, ready, |text| {
            n += 1;
            if *latency {
                if let Ok(sample) = serde_json::from_str::<TelemetrySample>(text) {
                    figures.add(&sample);
                }
            } else {
                println!("{text}");
            }
            count.is_none_or(|c| n < c)
        });
        if let Err(e) = followed {
            return remote_failed(&e);
        }
        if *latency {
            figures.print();
        }
        return ExitCode::Ok;
    }
    // Remote paths are the rig's: they are sent as given, never made absolute here.
    let request = match request::of(&args.command, Paths::Rig) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("triboctl: {e}");
            return ExitCode::Usage;
        }
    };
    let session = match open() {
        Ok(s) => s,
        Err(e) => return remote_failed(&e),
    };
    let text = serde_json::to_string(&request).expect("requests are plain data");
    let asked = match &request {
        Request::Status => session.ask(&key(keys::STATUS), None, timeout),
        Request::Stats => session.ask(&key(keys::STATS), None, timeout),
        _ => session.ask(
            &keys::command(rig, &args.instance, request.name(), user),
            Some(&text),
            timeout,
        ),
    };
    match asked {
        Ok(Ok(answer)) => match Response::parse(&request, &answer) {
            Ok(answer) => {
                answer::print(&answer, args.json);
                ExitCode::Ok
            }
            Err(e) => {
                eprintln!(
                    "triboctl: the answer to {} is not one this build reads: {e}",
                    request.name()
                );
                ExitCode::Failed
            }
        },
        Ok(Err(refused)) => {
            eprintln!(
                "triboctl: rig {rig} refused {} ({}): {refused}",
                request.name(),
                refused.kind
            );
            ExitCode::of_refusal(refused.kind)
        }
        Err(e) => remote_failed(&e),
    }
}
