//! `/metrics`: each served instance's figures as Prometheus (OpenMetrics) text, encoded by
//! `prometheus-client` from what the bridge last saw ([`crate::serve::Seen`]).
//!
//! Counters are the daemon's own (they start over when `tribod` restarts, which
//! Prometheus' `rate()` handles); latency comes as the daemon's quantiles, gauges with a
//! `quantile` label, since the daemon keeps the histograms and sends their quantiles.

use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;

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

    /// The daemon's quantiles (ns) as seconds, labelled `quantile`.
    fn quantiles<'a>(
        &mut self,
        with: impl Fn(&[(&'static str, &str)]) -> Labels,
        rows: impl IntoIterator<Item = (&'a str, u64)>,
    ) {
        self.by(
            with,
            "quantile",
            rows.into_iter().map(|(q, ns)| (q, ns as f64 * 1e-9)),
        );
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

impl Figures {
    /// The collector for `rig`'s instances in `board`.
    pub fn new(rig: &str, board: Board) -> Self {
        Self {
            rig: rig.to_owned(),
            board,
        }
    }

    fn families(&self) -> Vec<Family> {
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
        let mut wake_up = Family::new(
            "tribo_wake_up_latency_seconds",
            "The loop's wake-up latency since start, as quantiles",
            Gauge,
        );
        let mut compute = Family::new(
            "tribo_compute_seconds",
            "One tick's compute time since start, as quantiles",
            Gauge,
        );
        let mut response = Family::new(
            "tribo_sensor_to_command_seconds",
            "From the plant's sensor sample to the daemon's command on it (the daemon's share of the round trip), since start, as quantiles",
            Gauge,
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
                ..
            } = seen;
            up.rows.push((
                base.clone(),
                f64::from(u8::from(unreachable.is_none() && stats.is_some())),
            ));
            telemetry
                .rows
                .push((with(&[("side", "forwarded")]), *telemetry_forwarded as f64));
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
                wake_up.quantiles(
                    with,
                    [
                        ("0.5", s.wake_up_p50_ns),
                        ("0.99", s.wake_up_p99_ns),
                        ("0.999", s.wake_up_p99_9_ns),
                    ],
                );
                compute.quantiles(
                    with,
                    [("0.5", s.compute_p50_ns), ("0.99", s.compute_p99_ns)],
                );
                response.quantiles(
                    with,
                    [
                        ("0.5", s.sensor_to_command_p50_ns),
                        ("0.99", s.sensor_to_command_p99_ns),
                    ],
                );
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
                let name = st.model.as_ref().map_or("none", |m| m.name.as_str());
                generation
                    .rows
                    .push((with(&[("model", name)]), st.generation as f64));
                swaps
                    .rows
                    .push((with(&[("outcome", "done")]), st.swaps.done as f64));
                swaps
                    .rows
                    .push((with(&[("outcome", "refused")]), st.swaps.refused as f64));
            }
        }
        vec![
            up, ticks, misses, stale, refused, faults, latched, generation, swaps, wake_up,
            compute, response, heartbeat, telemetry, requests,
        ]
    }
}

impl Collector for Figures {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        for family in self.families() {
            family.encode(&mut encoder)?;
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

fn answer(stream: TcpStream, registry: &Registry) -> std::io::Result<()> {
    stream.set_read_timeout(Some(Duration::from_secs(2)))?;
    stream.set_write_timeout(Some(Duration::from_secs(2)))?;
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut line = String::new();
    reader.read_line(&mut line)?;
    // The headers are read and ignored: a scrape asks for nothing else.
    let mut header = String::new();
    while reader.read_line(&mut header)? > 2 {
        header.clear();
    }
    let mut stream = stream;
    let mut parts = line.split_whitespace();
    let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let (status, kind, body) =
        if method == "GET" && (target == "/metrics" || target.starts_with("/metrics?")) {
            (
                "200 OK",
                "application/openmetrics-text; version=1.0.0; charset=utf-8",
                scrape(registry),
            )
        } else {
            (
                "404 Not Found",
                "text/plain",
                "tribo-bridge serves GET /metrics only\n".to_owned(),
            )
        };
    write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )?;
    stream.flush()
}

/// Serves `/metrics` on `listener` until `stop`, one scrape at a time (a scraper that
/// stalls is cut off after 2 s).
pub fn serve(listener: TcpListener, registry: Registry, stop: Arc<AtomicBool>) {
    if let Err(e) = listener.set_nonblocking(true) {
        tracing::error!("metrics: {e}");
        return;
    }
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                let _ = stream.set_nonblocking(false);
                if let Err(e) = answer(stream, &registry) {
                    tracing::debug!("metrics scrape: {e}");
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => {
                tracing::warn!("metrics: {e}");
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
}

/// Binds `addr` for [`serve`], with an error that names it.
pub fn bind(addr: SocketAddr) -> Result<TcpListener, String> {
    TcpListener::bind(addr).map_err(|e| format!("metrics: cannot listen on {addr}: {e}"))
}
