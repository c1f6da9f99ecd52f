//! `/metrics`: each served instance's figures as Prometheus (OpenMetrics) text, encoded by
//! `prometheus-client` from what the bridge last saw ([`crate::serve::Seen`]).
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

use tribo_protocol::control::Buckets;

use crate::serve::{Board, Seen};

type Labels = Vec<(&'static str, String)>;

/// The collector of every instance's figures.
#[derive(Debug)]
pub struct Figures {
    rig: String,
    board: Board,
}

/// One metric family, filled per instance.
struct Family {
    name: &'static str,
    help: &'static str,
    kind: MetricType,
    rows: Vec<(Labels, f64)>,
}

impl Family {
    fn new(name: &'static str, help: &'static str, kind: MetricType) -> Self {
        Self {
            name,
            help,
            kind,
            rows: Vec::new(),
        }
    }

    /// One row per `(value of key, figure)`, labelled by `with` and `key`.
    fn by<'a>(
        &mut self,
        with: impl Fn(&[(&'static str, &str)]) -> Labels,
        key: &'static str,
        rows: impl IntoIterator<Item = (&'a str, f64)>,
    ) {
        for (value, figure) in rows {
            self.rows.push((with(&[(key, value)]), figure));
        }
    }

    fn encode(&self, encoder: &mut DescriptorEncoder) -> Result<(), std::fmt::Error> {
        if self.rows.is_empty() {
            return Ok(());
        }
        let mut metric = encoder.encode_descriptor(self.name, self.help, None, self.kind)?;
        for (labels, value) in &self.rows {
            let family = metric.encode_family(labels)?;
            match self.kind {
                MetricType::Counter => ConstCounter::new(*value as u64).encode(family)?,
                _ => ConstGauge::new(*value).encode(family)?,
            }
        }
        Ok(())
    }
}

/// One histogram family, filled per instance from the daemon's buckets (ns, shown in
/// seconds).
struct HistogramFamily {
    name: &'static str,
    help: &'static str,
    rows: Vec<(Labels, Buckets)>,
}

impl HistogramFamily {
    fn new(name: &'static str, help: &'static str) -> Self {
        Self {
            name,
            help,
            rows: Vec::new(),
        }
    }

    fn encode(&self, encoder: &mut DescriptorEncoder) -> Result<(), std::fmt::Error> {
        if self.rows.is_empty() {
            return Ok(());
        }
        let mut metric =
            encoder.encode_descriptor(self.name, self.help, None, MetricType::Histogram)?;
        for (labels, b) in &self.rows {
            let bounds = b.le_ns.iter().map(|&ns| ns as f64 * 1e-9).chain([f64::MAX]);
            let buckets: Vec<(f64, u64)> = bounds.zip(b.counts.iter().copied()).collect();
            let count = b.counts.iter().sum();
            metric
                .encode_family(labels)?
                .encode_histogram::<NoLabelSet>(b.sum_ns as f64 * 1e-9, count, &buckets, None)?;
        }
        Ok(())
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

    fn families(&self) -> (Vec<Family>, Vec<HistogramFamily>) {
        use MetricType::{Counter, Gauge};
        let mut up = Family::new(
            "tribo_up",
            "1 when the bridge reached the instance's tribod at its last look",
            Gauge,
        );
        let mut ticks = Family::new("tribo_ticks", "Control ticks run", Counter);
        let mut misses = Family::new(
            "tribo_deadline_misses",
            "Deadline misses, by cause",
            Counter,
        );
        let mut stale = Family::new(
            "tribo_stale_ticks",
            "Ticks with zero force because the sensor sample was stale",
            Counter,
        );
        let mut refused = Family::new(
            "tribo_refused_samples",
            "Sensor samples refused, by kind",
            Counter,
        );
        let mut faults = Family::new(
            "tribo_faults",
            "Faults: sensor faults latched, model overruns, plant restarts",
            Counter,
        );
        let mut latched = Family::new(
            "tribo_fault_latched",
            "1 while a fault is latched, by kind (model, sensor)",
            Gauge,
        );
        let mut generation = Family::new(
            "tribo_model_generation",
            "The active model's generation, labelled with its name (0 and none: PD only)",
            Gauge,
        );
        let mut swaps = Family::new("tribo_swaps", "Hot swaps, by outcome", Counter);
        let mut wake_up = HistogramFamily::new(
            "tribo_wake_up_latency_seconds",
            "The loop's wake-up latency since start",
        );
        let mut compute = HistogramFamily::new(
            "tribo_compute_seconds",
            "One tick's compute time since start",
        );
        let mut response = HistogramFamily::new(
            "tribo_sensor_to_command_seconds",
            "From the plant's sensor sample to the daemon's command on it (the daemon's share of the round trip), since start",
        );
        let mut heartbeat = Family::new(
            "tribo_heartbeat_age_seconds",
            "Time since the loop last moved",
            Gauge,
        );
        let mut telemetry = Family::new(
            "tribo_telemetry_samples",
            "Telemetry samples: published by tribod, dropped by tribod (a full subscriber queue), forwarded by the bridge",
            Counter,
        );
        let mut live_view = Family::new(
            "tribo_live_view_messages",
            "Live view (Foxglove) messages of the instance: sent to clients, lost by a client a whole queue behind",
            Counter,
        );
        let mut live_clients = Family::new(
            "tribo_live_view_clients",
            "Clients connected to the live view",
            Gauge,
        );
        let mut requests = Family::new(
            "tribo_remote_requests",
            "Remote requests, by command and outcome at the bridge (served, refused)",
            Counter,
        );
        let board = self.board.lock().unwrap_or_else(|p| p.into_inner());
        for (instance, seen) in board.iter() {
            let base: Labels = vec![("rig", self.rig.clone()), ("instance", instance.clone())];
            let with = |extra: &[(&'static str, &str)]| {
                let mut labels = base.clone();
                labels.extend(extra.iter().map(|(k, v)| (*k, (*v).to_owned())));
                labels
            };
            let Seen {
                status,
                stats,
                unreachable,
                telemetry_forwarded,
                requests: served,
                refused: refusals,
                live_view: live,
                ..
            } = seen;
            up.rows.push((
                base.clone(),
                f64::from(u8::from(unreachable.is_none() && stats.is_some())),
            ));
            telemetry
                .rows
                .push((with(&[("side", "forwarded")]), *telemetry_forwarded as f64));
            if let Some(v) = live {
                live_view.by(
                    with,
                    "side",
                    [("sent", v.sent as f64), ("lost", v.lost as f64)],
                );
                live_clients.rows.push((base.clone(), v.clients as f64));
            }
            for (command, n) in served {
                requests.rows.push((
                    with(&[("command", command), ("outcome", "served")]),
                    *n as f64,
                ));
            }
            for (command, n) in refusals {
                requests.rows.push((
                    with(&[("command", command), ("outcome", "refused")]),
                    *n as f64,
                ));
            }
            if let Some(s) = stats {
                ticks.rows.push((base.clone(), s.ticks as f64));
                let other = s
                    .deadline_misses
                    .saturating_sub(s.misses_after_long_tick + s.misses_late_wake_up);
                misses.by(
                    with,
                    "cause",
                    [
                        ("long_tick", s.misses_after_long_tick as f64),
                        ("late_wake_up", s.misses_late_wake_up as f64),
                        ("other", other as f64),
                    ],
                );
                stale.rows.push((base.clone(), s.stale_ticks as f64));
                refused.by(
                    with,
                    "kind",
                    [
                        ("non_finite", s.refused_non_finite as f64),
                        ("time", s.refused_time as f64),
                        ("belt_speed", s.refused_belt_speed as f64),
                    ],
                );
                faults.by(
                    with,
                    "kind",
                    [
                        ("sensor", s.sensor_faults as f64),
                        ("model_overrun", s.model_overruns as f64),
                        ("plant_restart", s.plant_restarts as f64),
                    ],
                );
                latched.rows.push((
                    with(&[("kind", "model")]),
                    f64::from(u8::from(s.model_fault.is_some())),
                ));
                latched.rows.push((
                    with(&[("kind", "sensor")]),
                    f64::from(u8::from(s.sensor_fault)),
                ));
                if let Some(h) = &s.histograms {
                    wake_up.rows.push((base.clone(), h.wake_up.clone()));
                    compute.rows.push((base.clone(), h.compute.clone()));
                    response
                        .rows
                        .push((base.clone(), h.sensor_to_command.clone()));
                }
                heartbeat
                    .rows
                    .push((base.clone(), s.heartbeat_age_ms * 1e-3));
                telemetry
                    .rows
                    .push((with(&[("side", "published")]), s.telemetry_published as f64));
                telemetry
                    .rows
                    .push((with(&[("side", "dropped")]), s.telemetry_dropped as f64));
            }
            if let Some(st) = status {
                let name = label_value(st.model.as_ref().map_or("none", |m| m.name.as_str()));
                generation
                    .rows
                    .push((with(&[("model", &name)]), st.generation as f64));
                swaps
                    .rows
                    .push((with(&[("outcome", "done")]), st.swaps.done as f64));
                swaps
                    .rows
                    .push((with(&[("outcome", "refused")]), st.swaps.refused as f64));
            }
        }
        (
            vec![
                up,
                ticks,
                misses,
                stale,
                refused,
                faults,
                latched,
                generation,
                swaps,
                heartbeat,
                telemetry,
                requests,
                live_view,
                live_clients,
            ],
            vec![wake_up, compute, response],
        )
    }
}

impl Collector for Figures {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let (families, histograms) = self.families();
        for family in families {
            family.encode(&mut encoder)?;
        }
        for histogram in histograms {
            histogram.encode(&mut encoder)?;
        }
        Ok(())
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
