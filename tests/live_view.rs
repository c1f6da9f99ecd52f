//! The live view: a client speaking the Foxglove WebSocket protocol (the SDK's protocol
//! messages over tokio-tungstenite) to a running `tribo-bridge` on loopback, beside real
//! `tribo-plant` and `tribod` processes. It sees the advertised schemas (the recordings'
//! own), every tick the bridge passes on with the recording's very bytes, a stalled viewer
//! losing messages (counted) while the loop and the other viewer carry on, and the live
//! values as parameters that are set as `triboctl set` sets them, under the same role
//! and limits.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use foxglove::ws_protocol::client::{
    GetParameters, SetParameters, Subscribe, SubscribeParameterUpdates, Subscription,
};
use foxglove::ws_protocol::parameter::{Parameter, ParameterValue};
use foxglove::ws_protocol::server::{Channel, ServerInfo, ServerMessage};
use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tribo_tests::*;

type Ws = tokio_tungstenite::WebSocketStream<tokio::net::TcpStream>;

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// A bridge serving `instance` on loopback, with `extra` set too; the live view's and the
/// metrics' addresses.
fn start_bridge(dir: &Path, instance: &str, extra: Toml) -> (Proc, String, String) {
    let view = format!("127.0.0.1:{}", free_port());
    let metrics = format!("127.0.0.1:{}", free_port());
    let config = bridge_config(instance)
        .set("zenoh.listen", [format!("tcp/127.0.0.1:{}", free_port())])
        .set("metrics.listen", &metrics)
        .set("foxglove.listen", &view)
        .with(extra);
    write(dir, "bridge.toml", &config.text());
    let bridge = Proc::spawn_env(
        dir,
        "bridge",
        &bin_dir().join("tribo-bridge"),
        &["bridge.toml"],
        &[("RUST_LOG", "info")],
    );
    wait_for_log(dir, "bridge", "live view at ws://");
    (bridge, view, metrics)
}

/// Connects to the view at `addr` offering the SDK's subprotocol, with a receive buffer of
/// `receive_buffer` bytes when given.
async fn connect(addr: &str, receive_buffer: Option<u32>) -> Ws {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    if let Some(bytes) = receive_buffer {
        socket.set_recv_buffer_size(bytes).unwrap();
    }
    let stream = socket.connect(addr.parse().unwrap()).await.unwrap();
    let mut request = format!("ws://{addr}").into_client_request().unwrap();
    request.headers_mut().insert(
        "sec-websocket-protocol",
        "foxglove.websocket.v1, foxglove.sdk.v1".parse().unwrap(),
    );
    let (ws, response) = tokio_tungstenite::client_async(request, stream)
        .await
        .expect("the view takes a Foxglove client");
    assert_eq!(
        response.headers()["sec-websocket-protocol"],
        "foxglove.sdk.v1"
    );
    ws
}

/// The next message of the server (watchdog 60 s).
async fn next(ws: &mut Ws) -> Message {
    loop {
        let message = tokio::time::timeout(Duration::from_secs(60), ws.next())
            .await
            .expect("the view said nothing for 60 s")
            .expect("the view closed the connection")
            .expect("a WebSocket message");
        if matches!(message, Message::Text(_) | Message::Binary(_)) {
            return message;
        }
    }
}

/// Reads the server's info and its advertisement.
async fn hello(ws: &mut Ws) -> (ServerInfo, Vec<Channel<'static>>) {
    let message = next(ws).await;
    let Ok(ServerMessage::ServerInfo(info)) = ServerMessage::try_from(&message) else {
        panic!("the view opens with serverInfo, not {message:?}");
    };
    let message = next(ws).await;
    let Ok(ServerMessage::Advertise(advertise)) = ServerMessage::try_from(&message) else {
        panic!("then it advertises its channels, not {message:?}");
    };
    (info, advertise.into_owned().channels)
}

fn channel<'a>(channels: &'a [Channel<'static>], topic: &str) -> &'a Channel<'static> {
    channels
        .iter()
        .find(|c| c.topic == topic)
        .unwrap_or_else(|| panic!("{topic} is not advertised: {channels:?}"))
}

async fn subscribe(ws: &mut Ws, subscriptions: &[(u32, u64)]) {
    let subscribe = Subscribe::new(
        subscriptions
            .iter()
            .map(|&(id, channel)| Subscription::new(id, channel)),
    );
    ws.send(Message::from(&subscribe)).await.unwrap();
}

/// Returns once the view has handled everything this client sent before: it handles a
/// client's messages in order, and answers a `getParameters` (here of nothing).
async fn handled(ws: &mut Ws) {
    let ask = GetParameters::new(Vec::<String>::new()).with_id("handled");
    ws.send(Message::from(&ask)).await.unwrap();
    wait_for(ws, |m| match m {
        ServerMessage::ParameterValues(v) if v.id.as_deref() == Some("handled") => Some(()),
        _ => None,
    })
    .await;
}

/// The messages of `topic` in the MCAP file at `path`: (log time, payload).
fn recorded(path: &Path, topic: &str) -> (Vec<(u64, Vec<u8>)>, String) {
    let bytes = std::fs::read(path).unwrap();
    let mut schema = String::new();
    let mut out = Vec::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        if message.channel.topic == topic {
            let s = message.channel.schema.as_ref().unwrap();
            schema = String::from_utf8(s.data.to_vec()).unwrap();
            out.push((message.log_time, message.data.to_vec()));
        }
    }
    (out, schema)
}

/// The value of the Prometheus sample named exactly `series` in `text`.
fn sample(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.trim().parse().ok())
}

#[test]
fn the_live_view_shows_each_tick_as_the_recording_holds_it_and_a_stalled_viewer_costs_nothing() {
    let dir = tempfile::TempDir::new().unwrap();
    let dir = dir.path();
    let instance = unique_instance("live");
    let (bridge, view, metrics) =
        start_bridge(dir, &instance, Toml::new().set("foxglove.queue", 4096));
    let topic = format!("/tribo/{instance}/telemetry");

    // The watching viewer reads everything; the stalled one subscribes and never reads
    // again, with a socket buffer of 4 KiB.
    let done = Arc::new(AtomicBool::new(false));
    let ready = Arc::new(Mutex::new(None::<Vec<Channel<'static>>>));
    let watcher = {
        let (view, topic, done, ready) = (
            view.clone(),
            topic.clone(),
            Arc::clone(&done),
            Arc::clone(&ready),
        );
        std::thread::spawn(move || {
            runtime().block_on(async move {
                let mut ws = connect(&view, None).await;
                let (info, channels) = hello(&mut ws).await;
                assert_eq!(info.metadata["parameters"], "read-only");
                let id = channel(&channels, &topic).id;
                subscribe(&mut ws, &[(7, id)]).await;
                handled(&mut ws).await;
                *ready.lock().unwrap() = Some(channels);
                let mut got = Vec::new();
                let mut quiet_since = Instant::now();
                loop {
                    let message = tokio::time::timeout(Duration::from_millis(200), ws.next()).await;
                    match message {
                        Ok(Some(Ok(m @ Message::Binary(_)))) => {
                            let Ok(ServerMessage::MessageData(data)) = ServerMessage::try_from(&m)
                            else {
                                panic!("binary frames are message data: {m:?}");
                            };
                            assert_eq!(data.subscription_id, 7);
                            got.push((data.log_time, data.data.to_vec()));
                            quiet_since = Instant::now();
                        }
                        Ok(Some(Ok(_))) => {}
                        Ok(None) | Ok(Some(Err(_))) => panic!("the view dropped the watcher"),
                        Err(_)
                            if done.load(Ordering::Relaxed)
                                && quiet_since.elapsed() > Duration::from_secs(2) =>
                        {
                            break;
                        }
                        Err(_) => {}
                    }
                }
                ws.close(None).await.ok();
                got
            })
        })
    };
    let stalled_in = Arc::new(AtomicBool::new(false));
    let stalled = {
        let (view, topic, done, stalled_in) = (
            view.clone(),
            topic.clone(),
            Arc::clone(&done),
            Arc::clone(&stalled_in),
        );
        std::thread::spawn(move || {
            runtime().block_on(async move {
                let mut ws = connect(&view, Some(4096)).await;
                let (_, channels) = hello(&mut ws).await;
                let id = channel(&channels, &topic).id;
                subscribe(&mut ws, &[(1, id)]).await;
                handled(&mut ws).await;
                stalled_in.store(true, Ordering::Relaxed);
                while !done.load(Ordering::Relaxed) {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                ws
            })
        })
    };
    // Both subscriptions are in before the first tick.
    eventually("both viewers subscribed", WATCHDOG, || {
        ready.lock().unwrap().is_some() && stalled_in.load(Ordering::Relaxed)
    });

    // A lockstep run at the loop's rate, every tick a telemetry sample, recorded as MCAP.
    let plant = plant_config(&instance, 60.0, Toml::new());
    let daemon = daemon_config(
        &instance,
        Toml::new()
            .model("stribeck")
            .set("telemetry.rate_hz", 1000.0),
    );
    run_pair_traced(dir, &plant, &daemon, "mcap");
    done.store(true, Ordering::Relaxed);
    let got = watcher.join().expect("the watcher saw what it should");
    let _stalled = stalled.join().unwrap();

    // The advertised schema is the recording's, with the fields a rig engineer watches.
    let channels = ready.lock().unwrap().take().unwrap();
    let advertised = channel(&channels, &topic);
    let (recorded, recorded_schema) = recorded(&dir.join("daemon.mcap"), "/tribo/telemetry");
    assert_eq!(advertised.encoding, "json");
    assert_eq!(advertised.schema_name, "tribo.Telemetry");
    assert_eq!(advertised.schema_encoding.as_deref(), Some("jsonschema"));
    assert_eq!(advertised.schema, recorded_schema);
    // The schema describes the message as sent: the same fields, each of its type.
    let schema: serde_json::Value = serde_json::from_str(&advertised.schema).unwrap();
    let properties = schema["properties"]
        .as_object()
        .expect("the schema's properties");
    let first: serde_json::Value = serde_json::from_slice(&recorded[0].1).unwrap();
    let fields = first.as_object().expect("a telemetry message is an object");
    assert_eq!(
        properties.keys().collect::<Vec<_>>(),
        fields.keys().collect::<Vec<_>>(),
        "the schema's properties are the message's fields"
    );
    for (name, value) in fields {
        let types = &properties[name]["type"];
        let of = |t: &str| types == t || types.as_array().is_some_and(|a| a.iter().any(|x| x == t));
        let fits = match value {
            serde_json::Value::Number(n) if n.is_f64() => of("number"),
            serde_json::Value::Number(_) => of("integer") || of("number"),
            serde_json::Value::Null => of("null"),
            _ => false,
        };
        assert!(fits, "{name} = {value} against the schema's {types}");
    }
    assert!(properties.contains_key("position_m") && properties.contains_key("estimate_n"));
    for leaf in ["events", "weights"] {
        channel(&channels, &format!("/tribo/{instance}/{leaf}"));
    }

    // At least 1000 messages, in strictly increasing plant time, each the recording's
    // message of the same tick, byte for byte.
    assert!(
        got.len() >= 1000,
        "the watcher got {} telemetry messages",
        got.len()
    );
    let by_time: BTreeMap<u64, &[u8]> = recorded
        .iter()
        .map(|(t, data)| (*t, data.as_slice()))
        .collect();
    let mut previous = f64::NEG_INFINITY;
    for (log_time, data) in &got {
        let value: serde_json::Value = serde_json::from_slice(data).unwrap();
        let time_s = value["time_s"].as_f64().unwrap();
        assert!(time_s > previous, "plant time {time_s} after {previous}");
        previous = time_s;
        assert_eq!(
            by_time.get(log_time).copied(),
            Some(data.as_slice()),
            "the tick at {time_s} s: live {} against the recording",
            String::from_utf8_lossy(data)
        );
    }

    // The stalled viewer lost messages, counted; the loop ran every one of its ticks.
    let summary = read_json(&dir.join("summary.json"));
    assert_eq!(summary["ticks"].as_u64(), Some(recorded.len() as u64));
    let base = format!("rig=\"live\",instance=\"{instance}\"");
    let mut lost = None;
    eventually(
        "the view's figures in /metrics",
        Duration::from_secs(30),
        || {
            let text = http_get(&metrics, "/metrics").unwrap_or_default();
            lost = sample(
                &text,
                &format!("tribo_live_view_messages_total{{{base},side=\"lost\"}}"),
            );
            let sent = sample(
                &text,
                &format!("tribo_live_view_messages_total{{{base},side=\"sent\"}}"),
            );
            lost.is_some_and(|l| l > 0.0) && sent.is_some_and(|s| s >= got.len() as f64)
        },
    );
    eprintln!(
        "live view: {} of {} ticks to the watcher, {lost:?} lost by the stalled viewer",
        got.len(),
        recorded.len()
    );
    drop(_stalled);
    let finished = stop(bridge);
    assert!(finished.status.success(), "{}", finished.stderr);
    assert!(
        finished.stderr.contains("live view: client gone"),
        "{}",
        finished.stderr
    );
}

/// A client that has said hello: the next message of the kind `pick` takes.
async fn wait_for<T>(ws: &mut Ws, mut pick: impl FnMut(ServerMessage<'_>) -> Option<T>) -> T {
    loop {
        let message = next(ws).await;
        if let Ok(m) = ServerMessage::try_from(&message)
            && let Some(found) = pick(m)
        {
            return found;
        }
    }
}

fn value_of(parameters: &[Parameter], name: &str) -> Option<f64> {
    parameters
        .iter()
        .find(|p| p.name == name)
        .and_then(|p| match p.value {
            Some(ParameterValue::Float64(v)) => Some(v),
            _ => None,
        })
}

async fn get(ws: &mut Ws, name: &str) -> f64 {
    ws.send(Message::from(&GetParameters::new([name]).with_id("get")))
        .await
        .unwrap();
    wait_for(ws, |m| match m {
        ServerMessage::ParameterValues(v) if v.id.as_deref() == Some("get") => {
            value_of(&v.parameters, name)
        }
        _ => None,
    })
    .await
}

async fn set(ws: &mut Ws, name: &str, value: f64, id: &str) {
    let request = SetParameters::new([Parameter::float64(name, value)]).with_id(id);
    ws.send(Message::from(&request)).await.unwrap();
}

/// The error status the view answers request `id` with.
async fn refusal(ws: &mut Ws, id: &str) -> String {
    wait_for(ws, |m| match m {
        ServerMessage::Status(s) if s.id.as_deref() == Some(id) => Some(s.message),
        _ => None,
    })
    .await
}

#[test]
fn live_values_are_parameters_set_as_triboctl_sets_them_under_the_same_role_and_limits() {
    let dir = tempfile::TempDir::new().unwrap();
    let dir = dir.path();
    let instance = unique_instance("live-set");
    let (_plant, daemon) = running_pair(
        dir,
        &instance,
        Toml::new().set("control.kp_n_per_m", 1000.0),
    );
    let kp = format!("{instance}/kp_n_per_m");

    // A read-only view: it shows the values and refuses to set them.
    let (bridge, view, _) = start_bridge(dir, &instance, Toml::new());
    runtime().block_on(async {
        // A client that speaks no Foxglove protocol is refused at the handshake.
        let stream = tokio::net::TcpStream::connect(&view).await.unwrap();
        let plain = format!("ws://{view}").into_client_request().unwrap();
        let refused = tokio_tungstenite::client_async(plain, stream).await;
        assert!(refused.is_err(), "a plain WebSocket client was taken");
        let mut ws = connect(&view, None).await;
        hello(&mut ws).await;
        // A message the view does not understand: named, and the connection stays.
        ws.send(Message::Text(r#"{"op":"launch"}"#.into()))
            .await
            .unwrap();
        let why = wait_for(&mut ws, |m| match m {
            ServerMessage::Status(s) => Some(s.message),
            _ => None,
        })
        .await;
        assert!(why.contains("did not understand"), "{why}");
        assert_eq!(get(&mut ws, &kp).await, 1000.0);
        set(&mut ws, &kp, 1500.0, "ro").await;
        let why = refusal(&mut ws, "ro").await;
        assert!(why.contains("read-only"), "{why}");
    });
    assert_eq!(status(&instance).live.kp_n_per_m, 1000.0);
    assert!(stop(bridge).status.success());

    // A settable one: as a tuner, whose role has `set`, and `[remote] allow` lists it.
    let users = secret_file(
        dir,
        "zenoh-users",
        "tuner1:tuner-secret\nviewer1:viewer-secret\n",
    );
    let roles = write(
        dir,
        "zenoh-roles.toml",
        "tuner = [\"tuner1\"]\nviewer = [\"viewer1\"]\n",
    );
    let auth = Toml::new()
        .set("zenoh.auth.users_file", &users)
        .set("zenoh.auth.roles_file", &roles)
        .set("remote.allow", ["set"]);
    // A viewer may not be the view's user; nor may a view on the network set anything.
    for (foxglove, needle) in [
        (
            Toml::new().set("foxglove.user", "viewer1"),
            "\"viewer1\" may not set",
        ),
        (
            Toml::new()
                .set("foxglove.user", "tuner1")
                .set("foxglove.listen", "0.0.0.0:8765"),
            "loopback",
        ),
    ] {
        let refused = bridge_config(&instance).with(foxglove).with(auth.clone());
        write(dir, "refused.toml", &refused.text());
        let check = run(
            dir,
            "check",
            &bin_dir().join("tribo-bridge"),
            &["refused.toml", "--check"],
        );
        check.ended(ExitCode::Usage);
        assert!(
            check.stderr.contains("foxglove.user") && check.stderr.contains(needle),
            "{}",
            check.stderr
        );
    }
    let (bridge, view, _) = start_bridge(
        dir,
        &instance,
        Toml::new().set("foxglove.user", "tuner1").with(auth),
    );
    runtime().block_on(async {
        let mut ws = connect(&view, None).await;
        let (info, _) = hello(&mut ws).await;
        assert_eq!(info.metadata["parameters"], "settable");
        ws.send(Message::from(&SubscribeParameterUpdates::new([kp.clone()])))
            .await
            .unwrap();
        // Within [limits]: set, at one tick, as `triboctl set` would.
        set(&mut ws, &kp, 1500.0, "ok").await;
        let answered = wait_for(&mut ws, |m| match m {
            ServerMessage::ParameterValues(v) if v.id.as_deref() == Some("ok") => {
                value_of(&v.parameters, &kp)
            }
            _ => None,
        })
        .await;
        assert_eq!(answered, 1500.0);
        assert_eq!(status(&instance).live.kp_n_per_m, 1500.0);
        // Beyond them: the daemon's own refusal, and nothing changes.
        set(&mut ws, &kp, 1e9, "far").await;
        let why = refusal(&mut ws, "far").await;
        assert!(why.contains("kp_n_per_m"), "{why}");
        assert_eq!(status(&instance).live.kp_n_per_m, 1500.0);
        // Not a parameter of this view: named.
        set(&mut ws, "elsewhere/kp", 1.0, "bad").await;
        let why = refusal(&mut ws, "bad").await;
        assert!(why.contains("\"elsewhere/kp\" is not a parameter"), "{why}");
        // A change made elsewhere (a local `triboctl set`) reaches a follower.
        let local = ctl(dir, &instance, &["set", "kp=1200"]);
        assert!(local.status.success(), "{}", local.stderr);
        let followed = wait_for(&mut ws, |m| match m {
            ServerMessage::ParameterValues(v) if v.id.is_none() => {
                value_of(&v.parameters, &kp).filter(|&v| v == 1200.0)
            }
            _ => None,
        })
        .await;
        assert_eq!(followed, 1200.0);
    });
    assert!(stop(bridge).status.success());
    assert!(stop(daemon).status.success());
}

#[test]
fn released_by_the_sample_the_live_view_shows_each_plant_sample_once() {
    let dir = tempfile::TempDir::new().unwrap();
    let dir = dir.path();
    let instance = unique_instance("live-sample");
    let (bridge, view, metrics) =
        start_bridge(dir, &instance, Toml::new().set("foxglove.queue", 4096));
    let topic = format!("/tribo/{instance}/telemetry");
    const WANTED: usize = 4000;
    let watcher = std::thread::spawn(move || {
        runtime().block_on(async move {
            let mut ws = connect(&view, None).await;
            let (_, channels) = hello(&mut ws).await;
            let id = channel(&channels, &topic).id;
            subscribe(&mut ws, &[(3, id)]).await;
            handled(&mut ws).await;
            let mut got: Vec<serde_json::Value> = Vec::new();
            while got.len() < WANTED {
                let message = next(&mut ws).await;
                if let Ok(ServerMessage::MessageData(data)) = ServerMessage::try_from(&message) {
                    got.push(serde_json::from_slice(&data.data).unwrap());
                }
            }
            ws.close(None).await.ok();
            got
        })
    });
    // A realtime pair released by the sample, the plant applying on arrival.
    let (plant, daemon) = spawn_pair_traced(
        dir,
        &plant_config(
            &instance,
            600.0,
            Toml::new()
                .set("run.mode", "realtime")
                .set("run.apply", "on_arrival"),
        ),
        &daemon_config(
            &instance,
            Toml::new()
                .set("loop.mode", "realtime")
                .set("loop.release", "sample")
                .set("loop.max_sensor_age_ms", 3.0)
                .set("telemetry.rate_hz", 1000.0),
        ),
        "csv",
    );
    let got = watcher.join().expect("the watcher saw its messages");
    let answer = stats(&instance);
    let (counted, counted_written) = (answer.counted, answer.written);
    let base = format!("rig=\"live\",instance=\"{instance}\"");
    let text = http_get(&metrics, "/metrics").unwrap_or_default();
    let lost = sample(
        &text,
        &format!("tribo_live_view_messages_total{{{base},side=\"lost\"}}"),
    )
    .unwrap_or(0.0) as u64;
    stop(daemon).succeeded();
    stop(plant);
    stop(bridge);

    // One message per plant sample: plant time strictly increasing, the next sample's
    // each, every gap one that a count explains (samples overtaken before their tick,
    // telemetry the daemon or the view dropped).
    let at = |m: &serde_json::Value| {
        (
            m["time_s"].as_f64().unwrap(),
            m["sensor_sequence"].as_u64().unwrap(),
        )
    };
    let mut missing = 0;
    for pair in got.windows(2) {
        let ((t0, s0), (t1, s1)) = (at(&pair[0]), at(&pair[1]));
        assert!(
            t1 > t0 && s1 > s0,
            "sample {s1} at {t1} s after sample {s0} at {t0} s: a sample shown twice"
        );
        missing += s1 - s0 - 1;
    }
    let dropped = counted_written.telemetry_dropped;
    let explained = counted.skipped_samples + dropped + lost;
    eprintln!(
        "live view released by the sample: {} messages, {missing} plant samples not shown; \
         {} skipped by the loop, {dropped} dropped by the daemon, {lost} by the view",
        got.len(),
        counted.skipped_samples
    );
    assert!(
        missing <= explained,
        "{missing} plant samples not shown, {explained} counted"
    );
}
