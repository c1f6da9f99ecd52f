//! `/metrics`: each served instance's figures as Prometheus (OpenMetrics) text, encoded by
//! `prometheus-client` from what the bridge last saw ([`crate::board::Seen`]).
//!
//! Counters are the daemon's own (they start over when `tribod` restarts, which
//! Prometheus' `rate()` handles). Latencies are histograms in the daemon's fixed buckets
//! (1 µs to 20 ms for wake-up and sensor-to-command, 100 ns to 100 µs for compute), so
//! `histogram_quantile` works and rigs aggregate.

use std::net::{SocketAddr, TcpListener};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric, NoLabelSet};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;

use tribo_protocol::control::{Buckets, StatsAnswer, StatusAnswer};
use tribo_protocol::figures::{FAMILIES, Family, Kind};

use crate::board::{Board, Seen};

type Labels = Vec<(&'static str, String)>;

/// The collector of every instance's figures.
#[derive(Debug)]
pub struct Figures {
    rig: String,
    board: Board,
}

/// One row's value.
enum Value {
    Number(f64),
    Histogram(Buckets),
}

/// The rows of each family of [`FAMILIES`] (in its order), for one scrape.
struct Rows {
    families: Vec<Vec<(Labels, Value)>>,
}

impl Rows {
    fn new() -> Self {
        Self {
            families: FAMILIES.iter().map(|_| Vec::new()).collect(),
        }
    }

    fn push(&mut self, family: &str, labels: Labels, value: Value) {
        let i = FAMILIES
            .iter()
            .position(|f| f.name == family)
            .unwrap_or_else(|| panic!("{family} is not in tribo_protocol::figures::FAMILIES"));
        self.families[i].push((labels, value));
    }

    fn encode(&self, encoder: &mut DescriptorEncoder) -> Result<(), std::fmt::Error> {
        for (family, rows) in FAMILIES.iter().zip(&self.families) {
            if rows.is_empty() {
                continue;
            }
            let kind = match family.kind {
                Kind::Counter => MetricType::Counter,
                Kind::Gauge => MetricType::Gauge,
                Kind::Histogram => MetricType::Histogram,
            };
            let mut metric = encoder.encode_descriptor(family.name, family.help, None, kind)?;
            for (labels, value) in rows {
                let mut row = metric.encode_family(labels)?;
                match (family.kind, value) {
                    (Kind::Counter, Value::Number(v)) => {
                        ConstCounter::new(*v as u64).encode(row)?
                    }
                    (_, Value::Number(v)) => ConstGauge::new(*v).encode(row)?,
                    (_, Value::Histogram(b)) => {
                        let bounds = b.le_ns.iter().map(|&ns| ns as f64 * 1e-9).chain([f64::MAX]);
                        let buckets: Vec<(f64, u64)> =
                            bounds.zip(b.counts.iter().copied()).collect();
                        let count = b.counts.iter().sum();
                        row.encode_histogram::<NoLabelSet>(
                            b.sum_ns as f64 * 1e-9,
                            count,
                            &buckets,
                            None,
                        )?;
                    }
                }
            }
        }
        Ok(())
    }
}

/// The labels of one instance's rows: `rig`, `instance`, and a row's own.
struct Instance(Labels);

impl Instance {
    fn base(&self) -> Labels {
        self.0.clone()
    }

    fn with(&self, extra: &[(&'static str, &str)]) -> Labels {
        let mut labels = self.0.clone();
        labels.extend(extra.iter().map(|(k, v)| (*k, (*v).to_owned())));
        labels
    }
}

impl Figures {
    /// The collector for `rig`'s instances in `board`.
    pub fn new(rig: &str, board: Board) -> Self {
        Self {
            rig: rig.to_owned(),
            board,
        }
    }

    fn rows(&self) -> Rows {
        let mut rows = Rows::new();
        let board = self.board.lock().unwrap_or_else(|p| p.into_inner());
        for (instance, seen) in board.iter() {
            let at = Instance(vec![
                ("rig", self.rig.clone()),
                ("instance", instance.clone()),
            ]);
            bridge_rows(&mut rows, &at, seen);
            if let Some(stats) = &seen.stats {
                stats_rows(&mut rows, &at, stats);
            }
            if let Some(status) = &seen.status {
                status_rows(&mut rows, &at, status);
            }
        }
        rows
    }
}

/// What the bridge itself saw of an instance: whether it answered, the telemetry it
/// forwarded, the live view, the remote requests.
fn bridge_rows(rows: &mut Rows, at: &Instance, seen: &Seen) {
    let up = seen.unreachable.is_none() && seen.stats.is_some();
    rows.push(
        "tribo_up",
        at.base(),
        Value::Number(f64::from(u8::from(up))),
    );
    rows.push(
        "tribo_telemetry_samples",
        at.with(&[("side", "forwarded")]),
        Value::Number(seen.telemetry_forwarded as f64),
    );
    if let Some(v) = &seen.live_view {
        for (side, n) in [("sent", v.sent), ("lost", v.lost)] {
            let labels = at.with(&[("side", side)]);
            rows.push("tribo_live_view_messages", labels, Value::Number(n as f64));
        }
        rows.push(
            "tribo_live_view_clients",
            at.base(),
            Value::Number(v.clients as f64),
        );
    }
    for (outcome, counts) in [("served", &seen.requests), ("refused", &seen.refused)] {
        for (command, n) in counts {
            let labels = at.with(&[("command", command), ("outcome", outcome)]);
            rows.push("tribo_remote_requests", labels, Value::Number(*n as f64));
        }
    }
}

/// The daemon's `stats`: every declared counter at its family's row, the latched faults,
/// the heartbeat and the histograms.
fn stats_rows(rows: &mut Rows, at: &Instance, s: &StatsAnswer) {
    for (field, value) in s.counted.values().chain(s.written.values()) {
        let Some(export) = field.export else { continue };
        let label = Family::named(export.family).and_then(|f| f.label);
        let labels = match (label, export.label) {
            (Some(key), Some(value)) => at.with(&[(key, value)]),
            _ => at.base(),
        };
        rows.push(export.family, labels, Value::Number(value as f64));
    }
    for (kind, latched) in [
        ("model", s.model_fault.is_some()),
        ("sensor", s.sensor_fault),
    ] {
        let labels = at.with(&[("kind", kind)]);
        let value = Value::Number(f64::from(u8::from(latched)));
        rows.push("tribo_fault_latched", labels, value);
    }
    rows.push(
        "tribo_heartbeat_age_seconds",
        at.base(),
        Value::Number(s.heartbeat_age_ms * 1e-3),
    );
    if let Some(h) = &s.histograms {
        for (family, buckets) in [
            ("tribo_wake_up_latency_seconds", &h.wake_up),
            ("tribo_compute_seconds", &h.compute),
            ("tribo_sensor_to_command_seconds", &h.sensor_to_command),
        ] {
            rows.push(family, at.base(), Value::Histogram(buckets.clone()));
        }
    }
}

/// The daemon's `status`: the active model and the swaps.
fn status_rows(rows: &mut Rows, at: &Instance, st: &StatusAnswer) {
    let name = label_value(st.model.as_ref().map_or("none", |m| m.name.as_str()));
    rows.push(
        "tribo_model_generation",
        at.with(&[("model", &name)]),
        Value::Number(st.generation as f64),
    );
    for (outcome, n) in [("done", st.swaps.done), ("refused", st.swaps.refused)] {
        let labels = at.with(&[("outcome", outcome)]);
        rows.push("tribo_swaps", labels, Value::Number(n as f64));
    }
}

impl Collector for Figures {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        self.rows().encode(&mut encoder)
    }
}

/// The registry with `figures` in it.
pub fn registry(figures: Figures) -> Registry {
    let mut registry = Registry::default();
    registry.register_collector(Box::new(figures));
    registry
}

/// The text of one scrape.
pub fn scrape(registry: &Registry) -> String {
    let mut text = String::new();
    prometheus_client::encoding::text::encode(&mut text, registry)
        .expect("writing to a String does not fail");
    text
}

/// How many connections are served at once; one beyond them is closed unanswered.
pub const MAX_CONNECTIONS: usize = 64;
/// How long a connection may take to send its request line and headers (a scraper sends
/// them at once): a slow client holds its place no longer.
pub const HEAD_DEADLINE: Duration = Duration::from_secs(2);
/// How long one connection may take, whole: reading the request, answering it.
pub const REQUEST_DEADLINE: Duration = Duration::from_secs(5);
/// The most a request's line and headers may hold; a longer one is answered 431 and
/// closed before more is read.
pub const MAX_REQUEST_BYTES: usize = 16 * 1024;

type Body = http_body_util::Full<hyper::body::Bytes>;

fn respond(
    request: &hyper::Request<hyper::body::Incoming>,
    registry: &Registry,
) -> hyper::Response<Body> {
    let (status, kind, body) = if request.method() != hyper::Method::GET {
        (
            hyper::StatusCode::METHOD_NOT_ALLOWED,
            "text/plain",
            "tribo-bridge serves GET /metrics only\n".to_owned(),
        )
    } else if request.uri().path() == "/metrics" {
        (
            hyper::StatusCode::OK,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
            scrape(registry),
        )
    } else {
        (
            hyper::StatusCode::NOT_FOUND,
            "text/plain",
            "tribo-bridge serves GET /metrics only\n".to_owned(),
        )
    };
    let mut response = hyper::Response::new(Body::from(body));
    *response.status_mut() = status;
    response.headers_mut().insert(
        hyper::header::CONTENT_TYPE,
        hyper::header::HeaderValue::from_static(kind),
    );
    response
}

/// Serves `/metrics` on `listener` until `stop`: HTTP/1 (hyper) on a runtime of its own,
/// up to [`MAX_CONNECTIONS`] at once, each given [`HEAD_DEADLINE`] for its request head
/// and [`REQUEST_DEADLINE`] whole, each request head at most [`MAX_REQUEST_BYTES`]. A client that sends a byte a second, or a request
/// line without end, holds one connection of its own and nothing else.
pub fn serve(listener: TcpListener, registry: Registry, stop: Arc<AtomicBool>) {
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            tracing::error!("metrics: cannot start its runtime: {e}");
            return;
        }
    };
    runtime.block_on(async move {
        let listener = match listener
            .set_nonblocking(true)
            .and_then(|()| tokio::net::TcpListener::from_std(listener))
        {
            Ok(l) => l,
            Err(e) => {
                tracing::error!("metrics: {e}");
                return;
            }
        };
        let registry = Arc::new(registry);
        let permits = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
        while !stop.load(Ordering::Relaxed) {
            let accepted =
                tokio::time::timeout(Duration::from_millis(100), listener.accept()).await;
            let stream = match accepted {
                Err(_) => continue,
                Ok(Ok((stream, _))) => stream,
                Ok(Err(e)) => {
                    tracing::warn!("metrics: {e}");
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    continue;
                }
            };
            let Ok(permit) = Arc::clone(&permits).try_acquire_owned() else {
                tracing::debug!("metrics: {MAX_CONNECTIONS} connections open; one more closed");
                continue;
            };
            let registry = Arc::clone(&registry);
            tokio::spawn(async move {
                let _permit = permit;
                let service = hyper::service::service_fn(move |request| {
                    let answer = respond(&request, &registry);
                    async move { Ok::<_, std::convert::Infallible>(answer) }
                });
                let connection = hyper::server::conn::http1::Builder::new()
                    .max_buf_size(MAX_REQUEST_BYTES)
                    .timer(hyper_util::rt::TokioTimer::new())
                    .header_read_timeout(HEAD_DEADLINE)
                    .keep_alive(false)
                    .serve_connection(hyper_util::rt::TokioIo::new(stream), service);
                match tokio::time::timeout(REQUEST_DEADLINE, connection).await {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => tracing::debug!("metrics scrape: {e}"),
                    Err(_) => tracing::debug!("metrics scrape: cut off after {REQUEST_DEADLINE:?}"),
                }
            });
        }
    });
}

/// Binds `addr` for [`serve`], with an error that names it.
pub fn bind(addr: SocketAddr) -> Result<TcpListener, String> {
    TcpListener::bind(addr).map_err(|e| format!("metrics: cannot listen on {addr}: {e}"))
}

/// `text` as a label value: printable ASCII but `"` and `\`, at most 64 characters (a
/// plugin names itself; its name never breaks the text format).
fn label_value(text: &str) -> String {
    text.chars()
        .map(|c| {
            if c.is_ascii_graphic() && c != '"' && c != '\\' || c == ' ' {
                c
            } else {
                '_'
            }
        })
        .take(64)
        .collect()
}
