//! What the bridge does for one `tribod` instance, in two threads of its own:
//!
//! - the feed thread reads the instance's local feeds (iceoryx2) and publishes them on
//!   `tribo/<rig>/<instance>/{telemetry,events}`, dropping rather than waiting when the
//!   network is slow (zenoh's congestion control `Drop`);
//! - the request thread answers `tribo/<rig>/<instance>/{status,stats,command}` by asking
//!   the instance's control service, as a local `triboctl` would, and keeps the figures
//!   `/metrics` shows.
//!
//! Neither waits on the other, and neither is ever in `tribod`'s loop: a remote peer that
//! never reads costs the feed thread a dropped put, and the daemon a full subscriber
//! queue (which it counts and does not wait for).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use tribo_protocol::control::{Authority, Refusal, Refused, Request};
use tribo_protocol::{EventSample, TelemetrySample, WeightsSample};
use tribo_rt::feed::{Feed, FeedSubscriber};
use tribo_rt::recording::{message, plant_ns};
use zenoh::Wait;
use zenoh::qos::CongestionControl;
use zenoh::query::Query;

use crate::board::{Board, LOOK_WAIT, with_seen};
use crate::daemon::Daemon;
use crate::live::Kind;
use tribo_remote::access::Roles;
use tribo_remote::keys;

/// What one instance's threads need.
#[derive(Clone)]
pub struct Instance {
    /// The rig.
    pub rig: String,
    /// The instance.
    pub instance: String,
    /// The changing commands served remotely.
    pub allow: Vec<String>,
    /// Every user's role (`None`: no users file, every session anonymous, reading only).
    pub roles: Option<Roles>,
    /// How often the feeds and queries are polled.
    pub poll: Duration,
    /// How long a request to tribod may take.
    pub request_timeout: Duration,
    /// The session.
    pub session: zenoh::Session,
    /// What the bridge saw.
    pub board: Board,
    /// Set to stop.
    pub stop: Arc<AtomicBool>,
    /// The live view, when it is served, and this instance's index in it.
    pub live: Option<(Arc<crate::live::Hub>, usize)>,
}

/// Starts both threads of `instance`.
pub fn start(instance: Instance) -> std::io::Result<[JoinHandle<()>; 2]> {
    let feeds = {
        let instance = instance.clone();
        std::thread::Builder::new()
            .name(format!("feeds-{}", instance.instance))
            .spawn(move || forward_feeds(&instance))?
    };
    let requests = std::thread::Builder::new()
        .name(format!("requests-{}", instance.instance))
        .spawn(move || serve_requests(&instance))?;
    Ok([feeds, requests])
}

fn forward_feeds(me: &Instance) {
    let key = |leaf| keys::of(&me.rig, &me.instance, leaf);
    let declare = |leaf| {
        me.session
            .declare_publisher(key(leaf))
            .congestion_control(CongestionControl::Drop)
            .wait()
    };
    let (telemetry_out, events_out) = match (declare(keys::TELEMETRY), declare(keys::EVENTS)) {
        (Ok(t), Ok(e)) => (t, e),
        (Err(e), _) | (_, Err(e)) => {
            tracing::error!(instance = %me.instance, "cannot declare the feeds' publishers: {e}");
            return;
        }
    };
    let mut forwarder = Forwarder {
        me,
        telemetry_out,
        events_out,
        feeds: None,
        next_try: Instant::now(),
        expected: None,
        last_time_ns: 0,
    };
    // What a bridge that died here left (its subscriber ports) is removed first, or every
    // restart would keep one more full queue on the daemon's feeds.
    tribo_rt::cleanup::remove_stale_and_log(&me.instance);
    while !me.stop.load(Ordering::Relaxed) {
        forwarder.pass();
        std::thread::sleep(me.poll);
    }
}

/// The daemon's three feeds, read by the bridge.
type Feeds = (
    FeedSubscriber<TelemetrySample>,
    FeedSubscriber<EventSample>,
    FeedSubscriber<WeightsSample>,
);

/// One instance's feeds, forwarded to zenoh and to the live view.
struct Forwarder<'a> {
    me: &'a Instance,
    telemetry_out: zenoh::pubsub::Publisher<'a>,
    events_out: zenoh::pubsub::Publisher<'a>,
    /// Open, or (`None`) to be opened again at `next_try`.
    feeds: Option<Feeds>,
    next_try: Instant,
    /// The telemetry sequence number expected next: a larger one is a gap.
    expected: Option<u64>,
    /// The newest plant time seen, ns: an event is logged at it (it has none).
    last_time_ns: u64,
}

impl Forwarder<'_> {
    /// Opens the feeds when they are closed and it is time, then forwards what waits.
    fn pass(&mut self) {
        if self.feeds.is_none() && Instant::now() >= self.next_try {
            self.open();
        }
        let Some((telemetry, events, weights)) = self.feeds.take() else {
            return;
        };
        let (forwarded, gaps, failed) = self.telemetry(&telemetry);
        let events_forwarded = self.events(&events);
        self.weights(&weights);
        if forwarded + events_forwarded > 0 {
            with_seen(&self.me.board, &self.me.instance, |seen| {
                seen.telemetry_forwarded += forwarded;
                seen.telemetry_gaps += gaps;
                seen.events_forwarded += events_forwarded;
            });
        }
        match failed {
            Some(e) => tracing::warn!(instance = %self.me.instance, "telemetry: {e}; reopening"),
            None => self.feeds = Some((telemetry, events, weights)),
        }
    }

    fn open(&mut self) {
        let instance = &self.me.instance;
        let opened = (|| {
            Ok::<Feeds, tribo_rt::OpenError>((
                FeedSubscriber::open(instance, Feed::Telemetry, "tribo-bridge")?,
                FeedSubscriber::open(instance, Feed::Events, "tribo-bridge")?,
                FeedSubscriber::open(instance, Feed::Weights, "tribo-bridge")?,
            ))
        })();
        match opened {
            Ok(feeds) => {
                tracing::info!(%instance, "reading the instance's telemetry and events");
                self.feeds = Some(feeds);
            }
            Err(e) => {
                tracing::warn!(%instance, "cannot read the feeds yet: {e}");
                self.next_try = Instant::now() + Duration::from_secs(1);
            }
        }
    }

    /// Forwards every waiting telemetry sample: how many, the sequence gaps among them,
    /// and why reading failed, if it did.
    fn telemetry(
        &mut self,
        telemetry: &FeedSubscriber<TelemetrySample>,
    ) -> (u64, u64, Option<String>) {
        let (mut forwarded, mut gaps) = (0, 0);
        loop {
            let sample = match telemetry.receive() {
                Ok(Some(sample)) => sample,
                Ok(None) => return (forwarded, gaps, None),
                Err(e) => return (forwarded, gaps, Some(e.to_string())),
            };
            // A new daemon run starts its sequence over.
            if let Some(next) = self.expected
                && sample.sequence > next
            {
                gaps += sample.sequence - next;
            }
            self.expected = Some(sample.sequence + 1);
            self.last_time_ns = plant_ns(sample.plant_time_s);
            if let Some((hub, index)) = &self.me.live {
                hub.publish(
                    *index,
                    Kind::Telemetry,
                    self.last_time_ns,
                    &message::Telemetry::of(&sample),
                );
            }
            let text = serde_json::to_string(&sample).expect("samples are plain data");
            if let Err(e) = self.telemetry_out.put(text).wait() {
                tracing::debug!("telemetry put: {e}");
            }
            forwarded += 1;
        }
    }

    /// Forwards every waiting event; returns how many.
    fn events(&mut self, events: &FeedSubscriber<EventSample>) -> u64 {
        let mut forwarded = 0;
        while let Ok(Some(event)) = events.receive() {
            if let Some((hub, index)) = &self.me.live {
                // Logged at the newest plant time seen: an event has no plant time.
                let at = self.last_time_ns;
                hub.publish(*index, Kind::Events, at, &message::Event::of(&event));
                if hub.watched(*index, Kind::Log) {
                    let log = message::Log::of(&event, &self.me.instance, at);
                    hub.publish(*index, Kind::Log, at, &log);
                }
            }
            let text = serde_json::to_string(&tribo_protocol::EventJson::of(&event))
                .expect("events are plain data");
            if let Err(e) = self.events_out.put(text).wait() {
                tracing::debug!("event put: {e}");
            }
            forwarded += 1;
        }
        forwarded
    }

    /// Passes every waiting weights sample to the live view (zenoh carries none).
    fn weights(&mut self, weights: &FeedSubscriber<WeightsSample>) {
        while let Ok(Some(w)) = weights.receive() {
            if let Some((hub, index)) = &self.me.live {
                let at = plant_ns(w.plant_time_s);
                hub.publish(*index, Kind::Weights, at, &message::Weights::of(&w));
            }
        }
    }
}

/// Why the bridge refuses `command` from `user`, if it does.
fn refusal(me: &Instance, user: &str, command: &str) -> Option<String> {
    let why = match &me.roles {
        Some(roles) => roles.refusal(user, command, &me.allow)?,
        None if Request::authority_of(command) == Some(Authority::Read) => return None,
        None => "this bridge has no users file, so its sessions are anonymous and may only read"
            .to_owned(),
    };
    Some(format!(
        "rig {} refuses the remote command {command}: {why}",
        me.rig
    ))
}

/// Answers `query` on `key`, the queryable's own key (a query may be a wildcard:
/// `tribo/**/status` is answered by every instance, each on its own key). A refusal's
/// kind is its encoding's schema (`text/plain;busy`).
fn reply(query: &Query, key: &str, answer: Result<String, Refused>) {
    let sent = match answer {
        Ok(text) => query.reply(key, text).wait(),
        Err(refused) => query
            .reply_err(refused.reason)
            .encoding(tribo_remote::refusal::encoding(refused.kind))
            .wait(),
    };
    if let Err(e) = sent {
        tracing::debug!("reply: {e}");
    }
}

/// The latest look's answer for `leaf` ([`keys::STATUS`] or [`keys::STATS`]).
fn latest(board: &Board, instance: &str, leaf: &str) -> Option<String> {
    let map = board.lock().unwrap_or_else(|p| p.into_inner());
    let (status, stats) = map.get(instance)?.texts.as_ref()?;
    Some(if leaf == keys::STATUS { status } else { stats }.clone())
}

/// Adds the live view's figures to a `stats` answer's JSON, when the view is served.
fn with_live_view(board: &Board, instance: &str, stats: &mut String) {
    let counts = {
        let map = board.lock().unwrap_or_else(|p| p.into_inner());
        map.get(instance).and_then(|s| s.live_view)
    };
    if let Some(counts) = counts
        && let Ok(serde_json::Value::Object(mut fields)) = serde_json::from_str(stats)
    {
        fields.insert(
            "live_view".into(),
            serde_json::to_value(counts).expect("plain data"),
        );
        *stats = serde_json::Value::Object(fields).to_string();
    }
}

/// How many commands may wait for an instance's worker beside the one it runs; more are
/// answered "busy".
pub const COMMAND_QUEUE: usize = 2;

/// A command taken off the network: its query, to be answered by the worker.
struct Job {
    query: Query,
    request: Request,
    text: String,
    user: String,
}

fn serve_requests(me: &Instance) {
    let key = |leaf| keys::of(&me.rig, &me.instance, leaf);
    let declare = |key: String| me.session.declare_queryable(key).complete(true).wait();
    let commands = keys::command(&me.rig, &me.instance, "*", "*");
    let (status, stats, command) = match (
        declare(key(keys::STATUS)),
        declare(key(keys::STATS)),
        declare(commands),
    ) {
        (Ok(a), Ok(b), Ok(c)) => (a, b, c),
        (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => {
            tracing::error!(instance = %me.instance, "cannot declare the queryables: {e}");
            return;
        }
    };
    let events = match me
        .session
        .declare_publisher(key(keys::EVENTS))
        .congestion_control(CongestionControl::Drop)
        .wait()
    {
        Ok(p) => p,
        Err(e) => {
            tracing::error!(instance = %me.instance, "cannot declare the events publisher: {e}");
            return;
        }
    };
    // Commands run on a worker of their own: a minute-long swap never holds a status.
    let (jobs, queue) = std::sync::mpsc::sync_channel::<Job>(COMMAND_QUEUE);
    let worker = {
        let me = me.clone();
        std::thread::Builder::new()
            .name(format!("commands-{}", me.instance))
            .spawn(move || run_commands(&me, &queue, &events))
    };
    let worker = match worker {
        Ok(w) => w,
        Err(e) => {
            tracing::error!(instance = %me.instance, "cannot start the command worker: {e}");
            return;
        }
    };
    let mut server = Server {
        me,
        daemon: Daemon::default(),
        status_text: serde_json::to_string(&Request::Status).expect("plain data"),
        stats_text: serde_json::to_string(&Request::Stats).expect("plain data"),
        jobs,
    };
    let mut refreshed = Instant::now() - Duration::from_secs(10);
    while !me.stop.load(Ordering::Relaxed) {
        let served = server.looks(&status, keys::STATUS)
            | server.looks(&stats, keys::STATS)
            | server.commands(&command);
        // The figures for /metrics, once a second.
        if refreshed.elapsed() >= Duration::from_secs(1) {
            refreshed = Instant::now();
            server.refresh();
        }
        if !served {
            std::thread::sleep(me.poll);
        }
    }
    drop(server);
    let _ = worker.join();
}

type Queries = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<Query>>;

/// The request thread's side of one instance: its daemon, and the queue to the worker
/// that runs commands.
struct Server<'a> {
    me: &'a Instance,
    daemon: Daemon,
    status_text: String,
    stats_text: String,
    jobs: std::sync::mpsc::SyncSender<Job>,
}

impl Server<'_> {
    /// Answers every waiting `status` or `stats` query (`leaf`): fresh when the daemon
    /// answers within [`LOOK_WAIT`]; else, while it works on a command, the bridge's
    /// latest look. Whether there was one.
    fn looks(&mut self, queryable: &Queries, leaf: &str) -> bool {
        let me = self.me;
        let mut served = false;
        while let Ok(Some(query)) = queryable.try_recv() {
            served = true;
            let text = if leaf == keys::STATUS {
                &self.status_text
            } else {
                &self.stats_text
            };
            let mut answer = match self.daemon.ask(&me.instance, text, LOOK_WAIT) {
                Err(why) if why.kind == Refusal::Unreachable => {
                    latest(&me.board, &me.instance, leaf).ok_or(why)
                }
                answer => answer,
            };
            if leaf == keys::STATS
                && let Ok(text) = &mut answer
            {
                with_live_view(&me.board, &me.instance, text);
            }
            reply(&query, &keys::of(&me.rig, &me.instance, leaf), answer);
        }
        served
    }

    /// Takes every waiting command: refused, passed to the worker, or (a cancel) passed
    /// to the daemon at once. Whether there was one.
    fn commands(&mut self, queryable: &Queries) -> bool {
        let me = self.me;
        let mut served = false;
        while let Ok(Some(query)) = queryable.try_recv() {
            served = true;
            let job = match admit(me, &query) {
                Ok(job) => job,
                Err(why) => {
                    reply(&query, query.key_expr().as_str(), Err(why));
                    continue;
                }
            };
            // A cancel ends the command the worker is waiting on: it never waits behind it.
            if job.request == Request::SwapCancel {
                tracing::info!(instance = %me.instance, user = %job.user, "remote command swap-cancel");
                let answer = self.daemon.ask(&me.instance, &job.text, LOOK_WAIT * 5);
                reply(&job.query, job.query.key_expr().as_str(), answer);
                continue;
            }
            if let Err(std::sync::mpsc::TrySendError::Full(job)) = self.jobs.try_send(job) {
                let name = job.request.name();
                with_seen(&me.board, &me.instance, |s| {
                    *s.refused.entry(name.to_owned()).or_default() += 1;
                });
                let busy = format!(
                    "busy: instance {} has a command in progress and {COMMAND_QUEUE} waiting; ask again when they are done",
                    me.instance
                );
                let refused = Refused::new(Refusal::QueueFull, busy);
                reply(&job.query, job.query.key_expr().as_str(), Err(refused));
            }
        }
        served
    }

    /// The bridge's look at the daemon, for `/metrics` and for answers while it works.
    fn refresh(&mut self) {
        let instance = &self.me.instance;
        let status = self.daemon.ask(instance, &self.status_text, LOOK_WAIT);
        let stats = self.daemon.ask(instance, &self.stats_text, LOOK_WAIT);
        with_seen(&self.me.board, &self.me.instance, |seen| {
            match (status, stats) {
                (Ok(status), Ok(stats)) => {
                    seen.status = serde_json::from_str(&status).ok();
                    seen.stats = serde_json::from_str(&stats).ok();
                    seen.texts = Some((status, stats));
                    seen.unreachable = None;
                }
                (Err(why), _) | (_, Err(why)) => {
                    seen.unreachable = Some(why.reason);
                }
            }
        });
    }
}

/// A command query the bridge takes, or why not: its key must be exactly one of this
/// instance's command keys, its payload a request of at most [`MAX_REQUEST_BYTES`] for
/// the command the key names, and the sender's role must have it.
fn admit(me: &Instance, query: &Query) -> Result<Job, Refused> {
    let invalid = |why: String| Refused::new(Refusal::Invalid, why);
    let key = query.key_expr().as_str();
    let Some((command, user)) = keys::split_command(key, &me.rig, &me.instance) else {
        return Err(invalid(format!(
            "{key} is not a command key of this bridge: send to {}",
            keys::command(&me.rig, &me.instance, "COMMAND", "USER")
        )));
    };
    let payload = query
        .payload()
        .ok_or_else(|| invalid("the request is empty".into()))?;
    // Measured before anything is copied.
    if payload.len() > MAX_REQUEST_BYTES {
        return Err(invalid(format!(
            "the request is {} bytes; at most {MAX_REQUEST_BYTES} are taken",
            payload.len()
        )));
    }
    let text = payload
        .try_to_string()
        .map_err(|e| invalid(format!("the request is not UTF-8: {e}")))?
        .into_owned();
    let request = serde_json::from_str::<Request>(&text).map_err(|e| {
        invalid(format!(
            "bad request: {e}; tribod answers {}",
            Request::commands()
        ))
    })?;
    request
        .check()
        .map_err(|e| invalid(format!("bad request: {} {e}", request.name())))?;
    if request.name() != command {
        return Err(invalid(format!(
            "the key names {command} but the request is {}",
            request.name()
        )));
    }
    if let Some(why) = refusal(me, user, command) {
        tracing::warn!(instance = %me.instance, user, command, "remote command refused: {why}");
        with_seen(&me.board, &me.instance, |s| {
            *s.refused.entry(command.to_owned()).or_default() += 1;
        });
        return Err(Refused::new(Refusal::Forbidden, why));
    }
    Ok(Job {
        query: query.clone(),
        request,
        text,
        user: user.to_owned(),
    })
}

/// The largest request payload taken, bytes (a swap's parameters included).
pub const MAX_REQUEST_BYTES: usize = 32 * 1024;

/// What the bridge publishes on the instance's events when it passes on a command that
/// changes the rig: who sent it, and how it ended.
#[derive(Debug, Serialize)]
struct RemoteCommandEvent<'a> {
    kind: &'static str,
    user: &'a str,
    command: &'a str,
    outcome: &'a str,
    /// A refusal's kind.
    #[serde(skip_serializing_if = "Option::is_none")]
    refusal: Option<Refusal>,
    text: &'a str,
}

fn run_commands(
    me: &Instance,
    queue: &std::sync::mpsc::Receiver<Job>,
    events: &zenoh::pubsub::Publisher<'_>,
) {
    let mut daemon = Daemon::default();
    while let Ok(job) = queue.recv() {
        let name = job.request.name();
        let changing = job.request.changes_rig();
        if changing {
            tracing::info!(instance = %me.instance, user = %job.user, command = name, "remote command");
        }
        with_seen(&me.board, &me.instance, |s| {
            *s.requests.entry(name.to_owned()).or_default() += 1;
        });
        let answer = daemon.ask(&me.instance, &job.text, me.request_timeout);
        if changing {
            let (outcome, refusal, text) = match &answer {
                Ok(_) => ("done", None, String::new()),
                Err(why) => ("refused", Some(why.kind), why.reason.clone()),
            };
            tracing::info!(instance = %me.instance, user = %job.user, command = name, outcome, "remote command ended");
            let event = RemoteCommandEvent {
                kind: "remote-command",
                user: &job.user,
                command: name,
                outcome,
                refusal,
                text: &text,
            };
            let json = serde_json::to_string(&event).expect("plain data");
            if let Err(e) = events.put(json).wait() {
                tracing::debug!("event put: {e}");
            }
        }
        reply(&job.query, job.query.key_expr().as_str(), answer);
    }
}
