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
    match run_steps(args) {
        Ok(code) | Err(code) => code,
    }
}

/// A bad argument: said, and exit 2.
fn usage(why: impl std::fmt::Display) -> ExitCode {
    eprintln!("triboctl: {why}");
    ExitCode::Usage
}

fn run_steps(args: &Args) -> Result<ExitCode, ExitCode> {
    let net = &args.net;
    let (credentials, tls) = net.login()?;
    let open = |endpoint: &str| {
        Remote::open(endpoint, credentials.clone(), tls.clone()).map_err(|e| remote_failed(&e))
    };
    let timeout = Duration::from_millis(args.timeout_ms);
    if let Command::Fleet { watch } = &args.command {
        let sessions = net
            .remote
            .iter()
            .map(|endpoint| open(endpoint))
            .collect::<Result<Vec<_>, _>>()?;
        return Ok(crate::fleet::run(&sessions, *watch, timeout, args.json));
    }
    if net.remote.len() > 1 {
        return Err(usage(
            "one --remote for a command to one rig; fleet takes several",
        ));
    }
    let rig = net.rig(&args.instance)?;
    let key = |leaf| keys::of(rig, &args.instance, leaf);
    if let Command::Watch {
        feed,
        count,
        duration,
        latency,
    } = &args.command
    {
        let session = open(&net.remote[0])?;
        let deadline = duration.map(|s| Instant::now() + Duration::from_secs_f64(s));
        let watched = key(feed.as_str());
        let probe = key(keys::STATUS);
        return Ok(watch(
            &session, &watched, &probe, deadline, *count, *latency,
        ));
    }
    // Remote paths are the rig's: they are sent as given, never made absolute here.
    let request = request::of(&args.command, Paths::Rig).map_err(usage)?;
    let session = open(&net.remote[0])?;
    let text = serde_json::to_string(&request).expect("requests are plain data");
    // A command's key names its sender: zenoh lets a session use only its own.
    let user = net.user.as_deref().unwrap_or(ANONYMOUS);
    let asked = match &request {
        Request::Status => session.ask(&key(keys::STATUS), None, timeout),
        Request::Stats => session.ask(&key(keys::STATS), None, timeout),
        _ => session.ask(
            &keys::command(rig, &args.instance, request.name(), user),
            Some(&text),
            timeout,
        ),
    };
    Ok(match asked {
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
    })
}

impl Net {
    /// The credentials (the password read from its file, which must be private) and the
    /// TLS settings the options give.
    fn login(&self) -> Result<(Option<Credentials>, Option<Tls>), ExitCode> {
        if let Some(file) = &self.password_file
            && let Err(e) = tribo_remote::access::check_private(file)
        {
            return Err(usage(format!("--password-file {e}")));
        }
        let credentials = match (&self.user, &self.password_file) {
            (Some(user), Some(file)) => {
                let text = std::fs::read_to_string(file)
                    .map_err(|e| usage(format!("--password-file {}: {e}", file.display())))?;
                Some(Credentials {
                    user: user.clone(),
                    password: text.trim_end_matches(['\n', '\r']).to_owned(),
                })
            }
            _ => None,
        };
        let tls = self.ca.as_ref().map(|ca| Tls {
            root_ca_certificate: ca.clone(),
            mutual: self.cert.is_some(),
            connect_certificate: self.cert.clone(),
            connect_private_key: self.key.clone(),
            ..Tls::default()
        });
        if let Some(endpoint) = self.remote.iter().find(|e| e.starts_with("tls/"))
            && tls.is_none()
        {
            return Err(usage(format!(
                "--remote {endpoint}: a tls/ endpoint needs --ca (the lab's CA)"
            )));
        }
        Ok((credentials, tls))
    }

    /// `--rig`, with `instance` and the user checked as key chunks.
    fn rig(&self, instance: &str) -> Result<&str, ExitCode> {
        let Some(rig) = &self.rig else {
            return Err(usage(
                "--remote needs --rig RIG (the rig's [bridge] rig); `fleet` lists them",
            ));
        };
        for (flag, name) in [
            ("--rig", rig.as_str()),
            ("--instance", instance),
            ("--user", self.user.as_deref().unwrap_or(ANONYMOUS)),
        ] {
            if !keys::valid_name(name) {
                return Err(usage(format!(
                    "{flag} {name:?} is not a name: use 1 to 64 characters of [A-Za-z0-9_.-]"
                )));
            }
        }
        Ok(rig)
    }
}

/// `watch` over the network: each sample of `watched` printed (or, `latency`, timed)
/// until `count` or `deadline`.
fn watch(
    session: &Remote,
    watched: &str,
    probe: &str,
    deadline: Option<Instant>,
    count: Option<u64>,
    latency: bool,
) -> ExitCode {
    let mut n = 0u64;
    let mut figures = Latency::default();
    let ready = || eprintln!("triboctl: watching {watched}");
    let followed = session.follow(watched, probe, deadline, ready, |text| {
        n += 1;
        if latency {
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
    if latency {
        figures.print();
    }
    ExitCode::Ok
}
