//! `triboctl --remote`'s client: one zenoh session to a bridge's endpoint, the same
//! requests and answers as locally.
//!
//! A request goes to one key (`tribo/<rig>/<instance>/command`, or `status`/`stats`). The
//! client first waits until the network has told it of a queryable for that key, then
//! asks once: a request that changes a rig is never sent twice.

use std::time::{Duration, Instant};

use tribo_protocol::control::Refused;
use zenoh::Wait;
use zenoh::query::{QueryTarget, Reply};

use crate::session::{Auth, Credentials, DISCOVERY, Mode, SessionSettings, Tls};

/// Why a remote exchange gave no answer.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    /// The session could not be opened (the endpoint is unreachable, or refused it).
    #[error("{0}")]
    Session(String),
    /// No bridge on the network serves the key.
    #[error(
        "no bridge serves {key} (within {waited:?} of asking the network): is the rig's bridge running, and are --rig and --instance right?"
    )]
    Unserved {
        /// The key.
        key: String,
        /// How long the client waited to hear of one.
        waited: Duration,
    },
    /// The bridge did not answer in time.
    #[error("no answer on {key} within {timeout:?}{}", if key.contains("/command/") {
        ": the rig's access control drops, unanswered, a command that the user's role does not have and one sent through another rig's bridge (send it to the rig's own); a long command may need a longer --timeout-ms"
    } else {
        ""
    })]
    Timeout {
        /// The key.
        key: String,
        /// The timeout.
        timeout: Duration,
    },
    /// zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

fn zenoh_err(e: impl std::fmt::Display) -> RemoteError {
    RemoteError::Zenoh(e.to_string())
}

/// One answer to a wildcard query: the key it came from (empty for a refusal, which
/// carries none) and the answer or the refusal.
pub type Answer = (String, Result<String, Refused>);

/// An open session to the network.
pub struct Remote {
    session: zenoh::Session,
}

/// A reply's answer, or its refusal: the kind from its encoding's schema
/// (see [`crate::refusal`]).
fn text_of(reply: &Reply) -> Result<String, Refused> {
    match reply.result() {
        Ok(sample) => Ok(sample.payload().try_to_string().map_or_else(
            |e| format!("<an answer that is not UTF-8: {e}>"),
            |t| t.into_owned(),
        )),
        Err(e) => {
            let kind = crate::refusal::kind(e.encoding());
            let reason = e.payload().try_to_string().map_or_else(
                |e| format!("<a refusal that is not UTF-8: {e}>"),
                |t| t.into_owned(),
            );
            Err(Refused::new(kind, reason))
        }
    }
}

impl Remote {
    /// Opens a client session through `endpoint` (a bridge, or the lab's router), logging
    /// in with `credentials` when given: the peer at the endpoint routes for it, to every
    /// rig it is linked to. Fails when the endpoint cannot be reached or refuses the
    /// session.
    pub fn open(
        endpoint: &str,
        credentials: Option<Credentials>,
        tls: Option<Tls>,
    ) -> Result<Self, RemoteError> {
        crate::session::check_endpoint(endpoint).map_err(RemoteError::Session)?;
        let settings = SessionSettings {
            mode: Mode::Client,
            listen: Vec::new(),
            connect: vec![endpoint.to_owned()],
            multicast_scouting: false,
            gossip: false,
            max_message_bytes: crate::session::MAX_MESSAGE_BYTES,
            access_control: None,
            tls,
            auth: credentials.map(|c| Auth {
                users_file: None,
                credentials: Some(c),
            }),
            exit_on_connect_failure: true,
        };
        Ok(Self {
            session: settings.open().map_err(RemoteError::Session)?,
        })
    }

    /// Sends `payload` to the one queryable of `key` and waits up to `timeout` for its
    /// answer: `Ok(answer)` or, when refused, `Err(refused)`.
    pub fn ask(
        &self,
        key: &str,
        payload: Option<&str>,
        timeout: Duration,
    ) -> Result<Result<String, Refused>, RemoteError> {
        let querier = self
            .session
            .declare_querier(key)
            .target(QueryTarget::BestMatching)
            .timeout(timeout)
            .wait()
            .map_err(zenoh_err)?;
        let start = Instant::now();
        while !querier
            .matching_status()
            .wait()
            .map_err(zenoh_err)?
            .matching()
        {
            if start.elapsed() > DISCOVERY {
                return Err(RemoteError::Unserved {
                    key: key.to_owned(),
                    waited: DISCOVERY,
                });
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let get = querier.get();
        let replies = match payload {
            Some(p) => get.payload(p.to_owned()).wait(),
            None => get.wait(),
        }
        .map_err(zenoh_err)?;
        match replies.recv() {
            Ok(reply) => Ok(text_of(&reply)),
            // The channel closes without a reply when the query timed out.
            Err(_) => Err(RemoteError::Timeout {
                key: key.to_owned(),
                timeout,
            }),
        }
    }

    /// Every answer to `selector` (for example `tribo/**/status`) within `timeout`, with
    /// the key each came from. Waits up to `settle` after the first queryable is known, so
    /// the other peers' declarations arrive too.
    pub fn gather(
        &self,
        selector: &str,
        timeout: Duration,
        settle: Duration,
    ) -> Result<Vec<Answer>, RemoteError> {
        // A wildcard has no one queryable to wait for: the peers the endpoint told of
        // are given `settle` to declare theirs.
        std::thread::sleep(settle);
        let replies = self
            .session
            .get(selector)
            .target(QueryTarget::All)
            .timeout(timeout)
            .wait()
            .map_err(zenoh_err)?;
        let mut answers = Vec::new();
        while let Ok(reply) = replies.recv() {
            // A refusal carries no key: it is kept with an empty one.
            let key = reply
                .result()
                .map_or_else(|_| String::new(), |sample| sample.key_expr().to_string());
            answers.push((key, text_of(&reply)));
        }
        Ok(answers)
    }

    /// Subscribes to `key`; each sample's text is passed to `each` until it returns false
    /// or `deadline` passes. `ready` is called once the subscription is known to the
    /// bridge: one answer from its `status` queryable (`probe`) came back over the link
    /// that carried the subscription first.
    pub fn follow(
        &self,
        key: &str,
        probe: &str,
        deadline: Option<Instant>,
        ready: impl FnOnce(),
        mut each: impl FnMut(&str) -> bool,
    ) -> Result<(), RemoteError> {
        let subscriber = self
            .session
            .declare_subscriber(key)
            .wait()
            .map_err(zenoh_err)?;
        // Any answer will do, a refusal too: it proves the route.
        let _answer = self.ask(probe, None, Duration::from_secs(10))?;
        ready();
        loop {
            let wait = match deadline {
                Some(d) => match d.checked_duration_since(Instant::now()) {
                    Some(left) => left.min(Duration::from_millis(200)),
                    None => return Ok(()),
                },
                None => Duration::from_millis(200),
            };
            if let Some(sample) = subscriber.recv_timeout(wait).map_err(zenoh_err)? {
                let text = sample.payload().try_to_string().map_err(zenoh_err)?;
                if !each(&text) {
                    return Ok(());
                }
            }
        }
    }
}
