//! The live view: the served instances' telemetry, events and weights, live, to the
//! Foxglove app over the Foxglove WebSocket protocol (`ws://<listen>`, `[foxglove]`).
//!
//! Every frame on the wire is one of the Foxglove SDK's protocol messages
//! (`foxglove::ws_protocol`); the server around them is the bridge's own, because the view
//! must keep a bounded queue per client **and count what a slow client loses**: the SDK's
//! server drops a slow client's oldest messages without saying how many.
//!
//! - **Channels.** Per instance, `/tribo/<instance>/telemetry`, `/events` and `/weights`,
//!   JSON with the JSON Schemas of [`tribo_rt::recording::message`], the very ones the MCAP
//!   recordings carry. A message is logged at its plant time.
//! - **Never the loop's business.** The feed threads hand each message to
//!   [`Hub::publish`], which only tries to queue it for each subscribed client: a full queue
//!   loses the message and counts it ([`LiveCounts::lost`], in `stats` and `/metrics`).
//!   The loop is in another process and never waits for the bridge either.
//! - **Parameters.** Each instance's live values (`<instance>/kp_n_per_m`, ...) are
//!   Foxglove parameters, read from the instance's status. Setting one is `triboctl set`:
//!   the same request, the same checks and limits in `tribod`, and the same permission,
//!   that of `[foxglove] user`'s role and `[remote] allow`. Without that user the
//!   parameters are read-only.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use foxglove::ws_protocol::client::ClientMessage;
use foxglove::ws_protocol::parameter::{Parameter, ParameterValue};
use foxglove::ws_protocol::schema::Schema;
use foxglove::ws_protocol::server::server_info::Capability;
use foxglove::ws_protocol::server::{
    Advertise, Channel, MessageData, ParameterValues, ServerInfo, Status,
};
use futures_util::{SinkExt, StreamExt};
use serde::Serialize;
use tokio::sync::mpsc;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::http::{HeaderValue, StatusCode};
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tribo_protocol::control::{LiveKey, Refusal, Request as Command, SetAnswer};
use tribo_rt::recording::message;

use crate::board::Board;
use crate::daemon::Daemon;

/// The WebSocket subprotocols the view speaks, preferred first: the SDK's name for
/// protocol v1, and the name the older Foxglove clients offer for the same.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

/// Largest message a client may send, bytes (a request to set a few parameters is far
/// smaller).
pub const MAX_CLIENT_MESSAGE_BYTES: usize = 64 * 1024;

/// Protocol messages (advertisements, parameter values, statuses) that may wait for a
/// client; a client that lets more pile up is disconnected.
pub const CONTROL_QUEUE: usize = 256;

/// How long a connection may take to complete its WebSocket handshake.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// `[foxglove]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveConfig {
    /// Where the view listens.
    pub listen: SocketAddr,
    /// Messages each client may fall behind by before it loses some.
    pub queue: usize,
    /// Clients served at once.
    pub max_clients: usize,
    /// The user a Foxglove client sets parameters as (`None`: read-only).
    pub user: Option<String>,
}

/// What an instance's channels carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// [`message::Telemetry`].
    Telemetry = 0,
    /// [`message::Event`].
    Events = 1,
    /// [`message::Weights`].
    Weights = 2,
    /// [`message::Log`]: the events as Foxglove's Log panel reads them.
    Log = 3,
}

impl Kind {
    /// Every kind, in the order of [`message::all`].
    pub const ALL: [Kind; 4] = [Kind::Telemetry, Kind::Events, Kind::Weights, Kind::Log];
}

/// The live view's figures for one instance: `stats` and `/metrics` show them.
pub type LiveCounts = tribo_protocol::control::LiveViewStats;

#[derive(Default)]
struct Counts {
    sent: AtomicU64,
    lost: AtomicU64,
}

struct Client {
    addr: SocketAddr,
    /// Channel id to the client's subscription id.
    subscriptions: Mutex<HashMap<u64, u32>>,
    /// Parameter names the client follows.
    parameters: Mutex<BTreeSet<String>>,
    data: mpsc::Sender<(usize, Message)>,
    control: mpsc::Sender<Message>,
    lost: AtomicU64,
}

impl Client {
    /// Queues a protocol message; a client whose control queue is full is let go.
    fn tell(&self, message: Message) -> bool {
        self.control.try_send(message).is_ok()
    }
}

/// The view's state, shared by the feed threads (which publish) and the server.
pub struct Hub {
    instances: Vec<String>,
    channels: Vec<Channel<'static>>,
    clients: Mutex<Vec<Arc<Client>>>,
    /// Clients subscribed to each channel, by channel index: publishing skips the JSON of
    /// a channel nobody watches.
    watchers: Vec<AtomicUsize>,
    counts: Vec<Counts>,
}

/// The channel id of `kind` of the `index`-th instance (ids start at 1).
pub fn channel_id(index: usize, kind: Kind) -> u64 {
    (index * Kind::ALL.len() + kind as usize + 1) as u64
}

/// The topic of `kind` of `instance`.
pub fn topic(instance: &str, kind: Kind) -> String {
    let leaf = match kind {
        Kind::Telemetry => message::Telemetry::LEAF,
        Kind::Events => message::Event::LEAF,
        Kind::Weights => message::Weights::LEAF,
        Kind::Log => message::Log::LEAF,
    };
    format!("/tribo/{instance}/{leaf}")
}

/// The parameter name of `key` of `instance`.
pub fn parameter_name(instance: &str, key: LiveKey) -> String {
    format!("{instance}/{}", key.name())
}

impl Hub {
    /// The view of `instances`, in the bridge's order.
    pub fn new(instances: &[String]) -> Self {
        let schemas = message::all();
        let mut channels = Vec::new();
        for (i, instance) in instances.iter().enumerate() {
            for (kind, (_, name, json)) in Kind::ALL.into_iter().zip(schemas.iter()) {
                let channel = Channel::builder(channel_id(i, kind), topic(instance, kind), "json")
                    .with_schema(Schema::new(*name, "jsonschema", json.clone().into_bytes()))
                    .build()
                    .expect("a JSON channel with its schema");
                channels.push(channel);
            }
        }
        Self {
            instances: instances.to_vec(),
            watchers: channels.iter().map(|_| AtomicUsize::new(0)).collect(),
            channels,
            clients: Mutex::new(Vec::new()),
            counts: instances.iter().map(|_| Counts::default()).collect(),
        }
    }

    fn clients(&self) -> std::sync::MutexGuard<'_, Vec<Arc<Client>>> {
        self.clients.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// True when a client watches `kind` of the `index`-th instance.
    pub fn watched(&self, index: usize, kind: Kind) -> bool {
        let channel = channel_id(index, kind) as usize - 1;
        self.watchers
            .get(channel)
            .is_some_and(|w| w.load(Ordering::Relaxed) > 0)
    }

    /// Queues `message` (its JSON) for every client subscribed to `kind` of the
    /// `index`-th instance, logged at `log_time_ns`. Never waits: a client whose queue is
    /// full loses it, counted.
    pub fn publish(&self, index: usize, kind: Kind, log_time_ns: u64, message: &impl Serialize) {
        if !self.watched(index, kind) {
            return;
        }
        let Ok(payload) = serde_json::to_vec(message) else {
            return;
        };
        let channel = channel_id(index, kind);
        for client in self.clients().iter() {
            let subscription = client
                .subscriptions
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .get(&channel)
                .copied();
            let Some(subscription) = subscription else {
                continue;
            };
            let frame = Message::from(&MessageData::new(
                subscription,
                log_time_ns,
                payload.as_slice(),
            ));
            match client.data.try_send((index, frame)) {
                Ok(()) => {}
                Err(mpsc::error::TrySendError::Full(_)) => {
                    client.lost.fetch_add(1, Ordering::Relaxed);
                    self.counts[index].lost.fetch_add(1, Ordering::Relaxed);
                }
                // Going away: its reader ends it.
                Err(mpsc::error::TrySendError::Closed(_)) => {}
            }
        }
    }

    /// The figures of the `index`-th instance.
    pub fn counts(&self, index: usize) -> LiveCounts {
        LiveCounts {
            clients: self.clients().len() as u64,
            sent: self.counts[index].sent.load(Ordering::Relaxed),
            lost: self.counts[index].lost.load(Ordering::Relaxed),
        }
    }

    fn subscribe(&self, client: &Client, subscription: u32, channel: u64) -> Result<(), String> {
        let index = self
            .channels
            .iter()
            .position(|c| c.id == channel)
            .ok_or_else(|| format!("there is no channel {channel}"))?;
        let mut subscriptions = client
            .subscriptions
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        if subscriptions.values().any(|&s| s == subscription) {
            return Err(format!("subscription id {subscription} is in use"));
        }
        if subscriptions.insert(channel, subscription).is_none() {
            self.watchers[index].fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    fn unsubscribe(&self, client: &Client, subscription: u32) {
        let mut subscriptions = client
            .subscriptions
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let channels: Vec<u64> = subscriptions
            .iter()
            .filter(|&(_, &s)| s == subscription)
            .map(|(&c, _)| c)
            .collect();
        for channel in channels {
            subscriptions.remove(&channel);
            self.watchers[channel as usize - 1].fetch_sub(1, Ordering::Relaxed);
        }
    }

    fn forget(&self, client: &Arc<Client>) {
        let subscriptions: Vec<u32> = client
            .subscriptions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .copied()
            .collect();
        for s in subscriptions {
            self.unsubscribe(client, s);
        }
        self.clients().retain(|c| !Arc::ptr_eq(c, client));
    }
}

/// What the view needs besides its hub.
#[derive(Clone)]
pub struct Context {
    /// The view's state.
    pub hub: Arc<Hub>,
    /// `[foxglove]`.
    pub config: LiveConfig,
    /// The rig.
    pub rig: String,
    /// What the bridge saw of each instance (their live values).
    pub board: Board,
    /// Every user's role (`None`: no users file, nobody may set).
    pub roles: Option<tribo_remote::access::Roles>,
    /// `[remote] allow`.
    pub allow: Vec<String>,
    /// How long a request to tribod may take.
    pub request_timeout: Duration,
    /// Set to stop.
    pub stop: Arc<AtomicBool>,
}

/// Binds the view's address (before any thread starts, so that a taken port fails the
/// start-up with its name).
pub fn bind(listen: SocketAddr) -> Result<std::net::TcpListener, String> {
    let listener = std::net::TcpListener::bind(listen).map_err(|e| {
        format!("cannot listen for the live view on {listen}: {e} (set [foxglove] listen)")
    })?;
    listener
        .set_nonblocking(true)
        .map_err(|e| format!("live view on {listen}: {e}"))?;
    Ok(listener)
}

/// Serves the view on `listener` until `ctx.stop` is set, on a small runtime of its own.
pub fn serve(listener: std::net::TcpListener, ctx: Context) {
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            tracing::error!("live view: cannot start its runtime: {e}");
            return;
        }
    };
    runtime.block_on(async move {
        let listener = match tokio::net::TcpListener::from_std(listener) {
            Ok(l) => l,
            Err(e) => {
                tracing::error!("live view: {e}");
                return;
            }
        };
        tokio::spawn(follow_parameters(ctx.clone()));
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        while !ctx.stop.load(Ordering::Relaxed) {
            tokio::select! {
                accepted = listener.accept() => match accepted {
                    Ok((stream, addr)) => {
                        if ctx.hub.clients().len() >= ctx.config.max_clients {
                            tracing::warn!(%addr, "live view: refusing a client, {} are connected ([foxglove] max_clients)", ctx.config.max_clients);
                            continue;
                        }
                        tokio::spawn(client(stream, addr, ctx.clone()));
                    }
                    Err(e) => tracing::debug!("live view: accept: {e}"),
                },
                _ = tick.tick() => {}
            }
        }
    });
}

/// The subprotocol to answer a handshake offering `offered` with, if the view speaks one.
fn choose_subprotocol(offered: Option<&HeaderValue>) -> Option<&'static str> {
    let offered: Vec<&str> = offered
        .and_then(|h| h.to_str().ok())
        .map(|s| s.split(',').map(str::trim).collect())
        .unwrap_or_default();
    SUBPROTOCOLS.into_iter().find(|p| offered.contains(p))
}

type Ws = tokio_tungstenite::WebSocketStream<tokio::net::TcpStream>;

async fn client(stream: tokio::net::TcpStream, addr: SocketAddr, ctx: Context) {
    let Some(ws) = handshake(stream, addr).await else {
        return;
    };
    let (sink, mut source) = ws.split();
    let (data, data_rx) = mpsc::channel(ctx.config.queue);
    let (control, control_rx) = mpsc::channel(CONTROL_QUEUE);
    let me = Arc::new(Client {
        addr,
        subscriptions: Mutex::new(HashMap::new()),
        parameters: Mutex::new(BTreeSet::new()),
        data,
        control,
        lost: AtomicU64::new(0),
    });
    me.tell(Message::from(&server_info(&ctx)));
    me.tell(Message::from(&Advertise::new(
        ctx.hub.channels.iter().cloned(),
    )));
    ctx.hub.clients().push(Arc::clone(&me));
    tracing::info!(%addr, "live view: client connected");
    let writer = tokio::spawn(write(sink, control_rx, data_rx, Arc::clone(&ctx.hub)));
    while let Some(received) = source.next().await {
        let message = match received {
            Ok(Message::Close(_)) | Err(_) => break,
            Ok(m @ (Message::Text(_) | Message::Binary(_))) => m,
            Ok(_) => continue,
        };
        if !handle(&ctx, &me, &message).await {
            break;
        }
    }
    writer.abort();
    ctx.hub.forget(&me);
    tracing::info!(
        addr = %me.addr,
        lost = me.lost.load(Ordering::Relaxed),
        "live view: client gone"
    );
}

/// The WebSocket handshake, with the Foxglove subprotocol; `None` (logged) for a peer that
/// offers none, or does not complete it within [`HANDSHAKE_TIMEOUT`].
async fn handshake(stream: tokio::net::TcpStream, addr: SocketAddr) -> Option<Ws> {
    let _ = stream.set_nodelay(true);
    let negotiate = |request: &Request, mut response: Response| match choose_subprotocol(
        request.headers().get("sec-websocket-protocol"),
    ) {
        Some(p) => {
            response
                .headers_mut()
                .insert("sec-websocket-protocol", HeaderValue::from_static(p));
            Ok(response)
        }
        None => {
            let mut refusal = ErrorResponse::new(Some(format!(
                "this is tribo's live view: speak the Foxglove WebSocket protocol ({})",
                SUBPROTOCOLS.join(" or ")
            )));
            *refusal.status_mut() = StatusCode::BAD_REQUEST;
            Err(refusal)
        }
    };
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_CLIENT_MESSAGE_BYTES))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE_BYTES));
    // A peer that never completes its handshake is let go: it holds no slot for long.
    let handshake = tokio::time::timeout(
        HANDSHAKE_TIMEOUT,
        tokio_tungstenite::accept_hdr_async_with_config(stream, negotiate, Some(config)),
    );
    match handshake.await {
        Ok(Ok(ws)) => Some(ws),
        Ok(Err(e)) => {
            tracing::info!(%addr, "live view: handshake refused: {e}");
            None
        }
        Err(_) => {
            tracing::info!(%addr, "live view: no handshake within {HANDSHAKE_TIMEOUT:?}");
            None
        }
    }
}

/// What the view says of itself first: the rig, its instances, whether parameters may be
/// set.
fn server_info(ctx: &Context) -> ServerInfo {
    let parameters = if ctx.config.user.is_some() {
        "settable"
    } else {
        "read-only"
    };
    ServerInfo::new(format!("tribo-bridge {}", ctx.rig))
        .with_capabilities([Capability::Parameters, Capability::ParametersSubscribe])
        .with_metadata(
            [
                ("rig".to_owned(), ctx.rig.clone()),
                ("instances".to_owned(), ctx.hub.instances.join(",")),
                ("parameters".to_owned(), parameters.to_owned()),
            ]
            .into(),
        )
        .with_session_id(format!("{}", std::process::id()))
}

/// A client's writer: protocol messages first, then data, flushed when both queues are
/// empty; each data message written is counted to its instance.
async fn write(
    mut sink: futures_util::stream::SplitSink<Ws, Message>,
    mut control_rx: mpsc::Receiver<Message>,
    mut data_rx: mpsc::Receiver<(usize, Message)>,
    hub: Arc<Hub>,
) {
    loop {
        let sent = tokio::select! {
            biased;
            Some(m) = control_rx.recv() => sink.feed(m).await.map(|()| None),
            Some((index, m)) = data_rx.recv() => sink.feed(m).await.map(|()| Some(index)),
            else => break,
        };
        match sent {
            Ok(index) => {
                if let Some(index) = index {
                    hub.counts[index].sent.fetch_add(1, Ordering::Relaxed);
                }
                if control_rx.is_empty() && data_rx.is_empty() && sink.flush().await.is_err() {
                    break;
                }
            }
            Err(_) => break,
        }
    }
}

fn status_error(message: impl Into<String>, id: Option<String>) -> Message {
    let mut status = Status::error(message);
    status.id = id;
    Message::from(&status)
}

/// Handles one message of a client; false when the client is to be let go.
async fn handle(ctx: &Context, me: &Arc<Client>, message: &Message) -> bool {
    let parsed = match ClientMessage::try_from(message) {
        Ok(m) => m,
        Err(e) => {
            return me.tell(status_error(
                format!("tribo's live view did not understand a message: {e}"),
                None,
            ));
        }
    };
    match parsed {
        ClientMessage::Subscribe(s) => {
            for sub in s.subscriptions {
                if let Err(why) = ctx.hub.subscribe(me, sub.id, sub.channel_id)
                    && !me.tell(status_error(format!("cannot subscribe: {why}"), None))
                {
                    return false;
                }
            }
            true
        }
        ClientMessage::Unsubscribe(u) => {
            for id in u.subscription_ids {
                ctx.hub.unsubscribe(me, id);
            }
            true
        }
        ClientMessage::GetParameters(get) => {
            look_up_missing(ctx).await;
            let values = parameters(ctx, &get.parameter_names);
            let mut answer = ParameterValues::new(values);
            answer.id = get.id;
            me.tell(Message::from(&answer))
        }
        ClientMessage::SubscribeParameterUpdates(s) => {
            me.parameters
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .extend(s.parameter_names);
            true
        }
        ClientMessage::UnsubscribeParameterUpdates(u) => {
            let mut followed = me.parameters.lock().unwrap_or_else(|p| p.into_inner());
            for name in &u.parameter_names {
                followed.remove(name);
            }
            true
        }
        ClientMessage::SetParameters(set) => {
            let names: Vec<String> = set.parameters.iter().map(|p| p.name.clone()).collect();
            if let Err(why) = set_parameters(ctx, set.parameters).await {
                tracing::warn!(addr = %me.addr, "live view: set refused: {why}");
                if !me.tell(status_error(why, set.id.clone())) {
                    return false;
                }
            }
            // The values in force, to the one who asked (its panels go back to them on a
            // refusal) and to whoever follows them.
            look_up_missing(ctx).await;
            let values = parameters(ctx, &names);
            if let Some(id) = set.id {
                let answer = ParameterValues::new(values.clone()).with_id(id);
                if !me.tell(Message::from(&answer)) {
                    return false;
                }
            }
            broadcast_parameters(ctx, &values);
            true
        }
        _ => me.tell(status_error(
            "tribo's live view serves channels and parameters only",
            None,
        )),
    }
}

/// The parameters `names` (all of them when empty), from the newest status of each
/// instance.
fn parameters(ctx: &Context, names: &[String]) -> Vec<Parameter> {
    let board = ctx.board.lock().unwrap_or_else(|p| p.into_inner());
    let mut out = Vec::new();
    for instance in &ctx.hub.instances {
        let Some(status) = board.get(instance).and_then(|s| s.status.as_ref()) else {
            continue;
        };
        for key in LiveKey::ALL {
            let name = parameter_name(instance, key);
            if names.is_empty() || names.contains(&name) {
                out.push(Parameter::float64(name, status.live.get(key)));
            }
        }
    }
    out
}

/// Asks each instance the bridge has no status of yet (it has just started) for one, so
/// that a `getParameters` is answered with values rather than nothing.
async fn look_up_missing(ctx: &Context) {
    let missing: Vec<String> = {
        let board = ctx.board.lock().unwrap_or_else(|p| p.into_inner());
        ctx.hub
            .instances
            .iter()
            .filter(|i| board.get(*i).is_none_or(|s| s.status.is_none()))
            .cloned()
            .collect()
    };
    for instance in missing {
        let asked = instance.clone();
        let status = tokio::task::spawn_blocking(move || {
            let text = serde_json::to_string(&Command::Status).expect("plain data");
            let answer = Daemon::default()
                .ask(&asked, &text, crate::board::LOOK_WAIT)
                .ok()?;
            serde_json::from_str::<tribo_protocol::control::StatusAnswer>(&answer).ok()
        })
        .await;
        if let Ok(Some(status)) = status {
            crate::board::with_seen(&ctx.board, &instance, |seen| {
                seen.status.get_or_insert(status);
            });
        }
    }
}

fn broadcast_parameters(ctx: &Context, values: &[Parameter]) {
    for client in ctx.hub.clients().iter() {
        let followed = client.parameters.lock().unwrap_or_else(|p| p.into_inner());
        let wanted: Vec<Parameter> = values
            .iter()
            .filter(|p| followed.contains(&p.name))
            .cloned()
            .collect();
        if !wanted.is_empty() {
            client.tell(Message::from(&ParameterValues::new(wanted)));
        }
    }
}

/// The parameters' values as the instances' `set` requests, or what is wrong with them.
fn set_requests(
    instances: &[String],
    parameters: Vec<Parameter>,
) -> Result<BTreeMap<String, BTreeMap<LiveKey, f64>>, String> {
    let mut requests: BTreeMap<String, BTreeMap<LiveKey, f64>> = BTreeMap::new();
    for p in parameters {
        let (instance, key) = p
            .name
            .rsplit_once('/')
            .and_then(|(i, k)| Some((i, LiveKey::from_name(k)?)))
            .filter(|(i, _)| instances.iter().any(|x| x == i))
            .ok_or_else(|| {
                format!(
                    "{:?} is not a parameter of this view: they are <instance>/<value>, the instances {} and the values {}",
                    p.name,
                    instances.join(", "),
                    LiveKey::ALL.map(LiveKey::name).join(", ")
                )
            })?;
        let value = match p.value {
            Some(ParameterValue::Float64(v)) => v,
            Some(ParameterValue::Integer(v)) => v as f64,
            other => return Err(format!("{} must be a number, got {other:?}", p.name)),
        };
        requests
            .entry(instance.to_owned())
            .or_default()
            .insert(key, value);
    }
    Ok(requests)
}

/// Sets `parameters` as `triboctl set` would, as `[foxglove] user`; on success the
/// board's live values are the daemon's answer.
async fn set_parameters(ctx: &Context, parameters: Vec<Parameter>) -> Result<(), String> {
    let Some(user) = ctx.config.user.clone() else {
        return Err(format!(
            "the parameters of rig {} are read-only in the live view: its bridge sets [foxglove] user to allow setting them",
            ctx.rig
        ));
    };
    let refusal = match &ctx.roles {
        Some(roles) => roles.refusal(&user, "set", &ctx.allow),
        None => Some("this bridge has no users file, so it has no user who may set".into()),
    };
    if let Some(why) = refusal {
        return Err(format!("rig {} refuses set: {why}", ctx.rig));
    }
    for (instance, values) in set_requests(&ctx.hub.instances, parameters)? {
        let request = Command::Set { values };
        request
            .check()
            .map_err(|e| format!("bad request: set {e}"))?;
        let text = serde_json::to_string(&request).expect("plain data");
        tracing::info!(%instance, %user, "live view: set {text}");
        let timeout = ctx.request_timeout;
        let asked = instance.clone();
        let answer =
            tokio::task::spawn_blocking(move || Daemon::default().ask(&asked, &text, timeout))
                .await
                .map_err(|e| format!("set: {e}"))?;
        // No answer is no request the daemon refused: not counted.
        if let Err(why) = &answer
            && why.kind == Refusal::Unreachable
        {
            return Err(why.reason.clone());
        }
        crate::board::count_request(&ctx.board, &instance, "set", answer.is_ok());
        let answer = answer.map_err(|why| format!("instance {instance}: {why}"))?;
        if let Ok(set) = serde_json::from_str::<SetAnswer>(&answer) {
            crate::board::with_seen(&ctx.board, &instance, |seen| {
                if let Some(status) = &mut seen.status {
                    status.live = set.live;
                }
            });
        }
    }
    Ok(())
}

/// Every half second: the figures onto the board, and changed live values to the clients
/// that follow them.
async fn follow_parameters(ctx: Context) {
    let mut last: BTreeMap<String, f64> = BTreeMap::new();
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    loop {
        tick.tick().await;
        for (index, instance) in ctx.hub.instances.iter().enumerate() {
            let counts = ctx.hub.counts(index);
            crate::board::with_seen(&ctx.board, instance, |seen| seen.live_view = Some(counts));
        }
        let changed: Vec<Parameter> = parameters(&ctx, &[])
            .into_iter()
            .filter(|p| {
                let Some(ParameterValue::Float64(v)) = p.value else {
                    return false;
                };
                last.insert(p.name.clone(), v) != Some(v)
            })
            .collect();
        if !changed.is_empty() {
            broadcast_parameters(&ctx, &changed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_carry_the_recordings_schemas() {
        let hub = Hub::new(&["a".to_owned(), "b".to_owned()]);
        assert_eq!(hub.channels.len(), 8);
        let telemetry = &hub.channels[4];
        assert_eq!(telemetry.id, channel_id(1, Kind::Telemetry));
        assert_eq!(telemetry.topic, "/tribo/b/telemetry");
        assert_eq!(telemetry.schema_name, message::Telemetry::SCHEMA);
        assert_eq!(telemetry.schema, message::Telemetry::json_schema());
        assert_eq!(hub.channels[6].topic, "/tribo/b/weights");
        assert_eq!(hub.channels[7].schema_name, "foxglove.Log");
    }

    /// The shipped layout shows only what the view serves: each topic a channel of the
    /// rig's instance, each field one its schema has, each panel placed once.
    #[test]
    fn the_shipped_layout_names_only_served_channels_and_fields() {
        let file = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../configs/foxglove/tribo-rig1.json"
        );
        let layout: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
        let hub = Hub::new(&["rig1".to_owned()]);
        let mut checked = 0;
        let panels = layout["configById"].as_object().unwrap();
        for (id, config) in panels {
            let mut names = Vec::new();
            for p in config["paths"].as_array().into_iter().flatten() {
                names.push(p["value"].as_str().unwrap());
            }
            names.extend(config["path"].as_str());
            names.extend(config["topicToRender"].as_str());
            for name in names {
                let (topic, field) = name.split_once('.').unwrap_or((name, ""));
                let channel = hub
                    .channels
                    .iter()
                    .find(|c| c.topic == topic)
                    .unwrap_or_else(|| panic!("{id}: {topic} is not served"));
                if !field.is_empty() {
                    let schema: serde_json::Value = serde_json::from_str(&channel.schema).unwrap();
                    assert!(
                        schema["properties"].get(field).is_some(),
                        "{id}: {topic} has no field {field}"
                    );
                }
                checked += 1;
            }
        }
        assert!(checked >= 8, "{checked} paths");
        fn placed<'a>(node: &'a serde_json::Value, out: &mut Vec<&'a str>) {
            match node {
                serde_json::Value::String(id) => out.push(id),
                other => {
                    placed(&other["first"], out);
                    placed(&other["second"], out);
                }
            }
        }
        let mut ids = Vec::new();
        placed(&layout["layout"], &mut ids);
        ids.sort_unstable();
        let mut configured: Vec<&str> = panels.keys().map(String::as_str).collect();
        configured.sort_unstable();
        assert_eq!(ids, configured, "every panel is placed once");
    }

    #[test]
    fn the_view_speaks_foxglove_v1_only() {
        let h = |s| HeaderValue::from_static(s);
        assert_eq!(
            choose_subprotocol(Some(&h("foxglove.websocket.v1, foxglove.sdk.v1"))),
            Some("foxglove.sdk.v1")
        );
        assert_eq!(
            choose_subprotocol(Some(&h("foxglove.websocket.v1"))),
            Some("foxglove.websocket.v1")
        );
        assert_eq!(choose_subprotocol(Some(&h("chat"))), None);
        assert_eq!(choose_subprotocol(None), None);
    }

    #[test]
    fn a_set_names_an_instance_and_a_live_value() {
        let instances = ["rig1".to_owned()];
        let ok = set_requests(
            &instances,
            vec![
                Parameter::float64("rig1/kp_n_per_m", 2.5e5),
                Parameter::integer("rig1/x_ref", 0),
            ],
        )
        .unwrap();
        assert_eq!(ok["rig1"][&LiveKey::KpNPerM], 2.5e5);
        assert_eq!(ok["rig1"][&LiveKey::XRefM], 0.0);
        let unknown = set_requests(&instances, vec![Parameter::float64("rig2/kp", 1.0)]);
        assert!(
            unknown
                .unwrap_err()
                .contains("\"rig2/kp\" is not a parameter")
        );
        let text = set_requests(&instances, vec![Parameter::string("rig1/kd", "x")]);
        assert!(text.unwrap_err().contains("rig1/kd must be a number"));
    }
}
