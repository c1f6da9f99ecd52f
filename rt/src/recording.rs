//! MCAP recordings, the format Foxglove and PlotJuggler open directly: each channel's
//! messages are JSON with a JSON Schema, and each message is logged at its plant time. The
//! daemon's trace (`[trace] path = "run.mcap"`, `triboctl record start run.mcap`) and the
//! plant's ground truth use it; a path that does not end in `.mcap` stays CSV.
//!
//! JSON has no NaN: a NaN value (a force sensor the rig lacks) is written as `null`.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use serde::Serialize;

/// True when `path` names an MCAP recording (it ends in `.mcap`).
pub fn is_mcap(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mcap"))
}

fn io(e: mcap::McapError) -> std::io::Error {
    std::io::Error::other(e.to_string())
}

/// One channel: its topic and the JSON Schema of its messages (`properties` as given, every
/// one of them a number unless its schema says otherwise).
pub struct Channel<'a> {
    /// The topic, for example `/tribo/sensor`.
    pub topic: &'a str,
    /// The schema's name, for example `tribo.SensorRow`.
    pub schema: &'a str,
    /// The schema's JSON text.
    pub json_schema: &'a str,
}

/// An MCAP file being written.
pub struct McapFile {
    writer: mcap::Writer<BufWriter<File>>,
    channels: Vec<u16>,
    sequence: u32,
    buffer: Vec<u8>,
}

impl McapFile {
    /// Creates (or truncates) `path` with `channels`, in that order: [`McapFile::write`]
    /// takes a channel by its index in this list.
    pub fn create(path: &Path, channels: &[Channel]) -> std::io::Result<Self> {
        Self::in_file(File::create(path)?, channels)
    }

    /// The same, in a file opened already (new, empty).
    pub fn in_file(file: File, channels: &[Channel]) -> std::io::Result<Self> {
        let file = BufWriter::with_capacity(1 << 20, file);
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("tribo ", env!("CARGO_PKG_VERSION")))
            .compression(None)
            .create(file)
            .map_err(io)?;
        let mut ids = Vec::with_capacity(channels.len());
        for channel in channels {
            let schema = writer
                .add_schema(channel.schema, "jsonschema", channel.json_schema.as_bytes())
                .map_err(io)?;
            ids.push(
                writer
                    .add_channel(schema, channel.topic, "json", &BTreeMap::new())
                    .map_err(io)?,
            );
        }
        Ok(Self {
            writer,
            channels: ids,
            sequence: 0,
            buffer: Vec::with_capacity(512),
        })
    }

    /// Writes `message` on channel `index`, logged at `log_time_ns` (plant time) and
    /// published at `publish_time_ns` (the host's clock).
    pub fn write(
        &mut self,
        index: usize,
        log_time_ns: u64,
        publish_time_ns: u64,
        message: &impl Serialize,
    ) -> std::io::Result<()> {
        self.buffer.clear();
        serde_json::to_writer(&mut self.buffer, message).map_err(std::io::Error::other)?;
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[index],
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.sequence = self.sequence.wrapping_add(1);
        self.writer
            .write_to_known_channel(&header, &self.buffer)
            .map_err(io)
    }

    /// Writes the summary and the footer, and flushes: a file not finished has no index,
    /// which MCAP readers can recover, but slowly.
    pub fn finish(mut self) -> std::io::Result<()> {
        self.writer.finish().map_err(io)?;
        let mut out = self.writer.into_inner();
        std::io::Write::flush(&mut out)
    }
}

/// Nanoseconds of plant time `time_s` (0 for a time before the run's start).
pub fn plant_ns(time_s: f64) -> u64 {
    if time_s.is_finite() && time_s > 0.0 {
        (time_s * 1e9).round() as u64
    } else {
        0
    }
}

/// The JSON Schema of `T`, derived from its Rust type, as one line of text: a number may
/// also be `null`, since serde_json writes NaN (a rig without a force sensor) as `null`.
pub fn json_schema<T: schemars::JsonSchema>() -> String {
    let mut schema = serde_json::Value::from(schemars::schema_for!(T));
    numbers_nullable(&mut schema);
    schema.to_string()
}

fn numbers_nullable(schema: &mut serde_json::Value) {
    match schema {
        serde_json::Value::Object(map) => {
            if map.get("type").is_some_and(|t| t == "number") {
                map.insert("type".to_owned(), serde_json::json!(["number", "null"]));
            }
            map.values_mut().for_each(numbers_nullable);
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(numbers_nullable),
        _ => {}
    }
}

/// The messages a recording and the live view share: each has one JSON Schema and one
/// serialisation, so an MCAP file opened after a run and the Foxglove live view of the same
/// run show the same fields under the same names.
pub mod message {
    use schemars::JsonSchema;
    use serde::Serialize;
    use tribo_protocol::{EventSample, TelemetrySample, WeightsSample, event_kind};

    /// One tick as observers see it (`/tribo/telemetry` in a recording,
    /// `/tribo/<instance>/telemetry` live).
    #[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
    #[schemars(rename = "tribo.Telemetry")]
    pub struct Telemetry {
        /// Plant time of the sample used, s.
        pub time_s: f64,
        /// Measured position, m.
        pub position_m: f64,
        /// Measured velocity, m/s.
        pub velocity_m_per_s: f64,
        /// Position error, m.
        pub error_m: f64,
        /// Commanded force, N.
        pub force_n: f64,
        /// Friction estimate, N.
        pub estimate_n: f64,
        /// The force sensor's friction, N (`null` on a rig without one).
        pub measured_friction_n: f64,
        /// Belt speed, m/s.
        pub belt_speed_m_per_s: f64,
        /// Sequence of the sensor sample used.
        pub sensor_sequence: u64,
        /// The loop's tick.
        pub tick: u64,
        /// Generation of the model that made the estimate (0: none).
        pub model_generation: u64,
        /// Actuator flags.
        pub flags: u32,
    }

    impl Telemetry {
        /// The schema's name.
        pub const SCHEMA: &'static str = "tribo.Telemetry";
        /// The topic's last part.
        pub const LEAF: &'static str = "telemetry";

        /// The JSON Schema.
        pub fn json_schema() -> String {
            super::json_schema::<Self>()
        }

        /// The message of a telemetry feed's sample.
        pub fn of(s: &TelemetrySample) -> Self {
            Self {
                time_s: s.plant_time_s,
                position_m: s.position_m,
                velocity_m_per_s: s.velocity_m_per_s,
                error_m: s.error_m,
                force_n: s.force_n,
                estimate_n: s.estimate_n,
                measured_friction_n: s.measured_friction_n,
                belt_speed_m_per_s: s.belt_speed_m_per_s,
                sensor_sequence: s.sensor_sequence,
                tick: s.tick,
                model_generation: s.model_generation,
                flags: s.flags,
            }
        }
    }

    /// One event (`/tribo/events`, `/tribo/<instance>/events`).
    #[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
    #[schemars(rename = "tribo.Event")]
    pub struct Event<'a> {
        /// The loop's tick then.
        pub tick: u64,
        /// The active model's generation then.
        pub model_generation: u64,
        /// Its kind's name (`swap`, `model-fault`, ...).
        pub kind: &'a str,
        /// What happened.
        pub text: &'a str,
    }

    impl<'a> Event<'a> {
        /// The schema's name.
        pub const SCHEMA: &'static str = "tribo.Event";
        /// The topic's last part.
        pub const LEAF: &'static str = "events";

        /// The JSON Schema.
        pub fn json_schema() -> String {
            super::json_schema::<Self>()
        }

        /// The message of an events feed's sample.
        pub fn of(e: &'a EventSample) -> Self {
            Self {
                tick: e.tick,
                model_generation: e.model_generation,
                kind: event_kind::name(e.kind),
                text: e.text(),
            }
        }
    }

    /// A snapshot of the model's weights (`/tribo/weights`, `/tribo/<instance>/weights`).
    #[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
    #[schemars(rename = "tribo.Weights")]
    pub struct Weights<'a> {
        /// Plant time, s.
        pub time_s: f64,
        /// Generation of the model the values are of (0: not known).
        pub model_generation: u64,
        /// The values, in the model's order.
        pub weights: &'a [f64],
    }

    impl<'a> Weights<'a> {
        /// The schema's name.
        pub const SCHEMA: &'static str = "tribo.Weights";
        /// The topic's last part.
        pub const LEAF: &'static str = "weights";

        /// The JSON Schema.
        pub fn json_schema() -> String {
            super::json_schema::<Self>()
        }

        /// The message of a weights feed's sample.
        pub fn of(w: &'a WeightsSample) -> Self {
            Self {
                time_s: w.plant_time_s,
                model_generation: w.model_generation,
                weights: w.values(),
            }
        }
    }

    /// An event as a log line, in the schema Foxglove's Log panel reads (`foxglove.Log`,
    /// on `/tribo/log` and `/tribo/<instance>/log`).
    #[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
    #[schemars(rename = "foxglove.Log")]
    pub struct Log<'a> {
        /// When, as plant time.
        pub timestamp: Timestamp,
        /// 2 info, 3 warning, 4 error (Foxglove's levels).
        #[schemars(extend("enum" = [2, 3, 4]))]
        pub level: u8,
        /// `<kind>: <text>`.
        pub message: String,
        /// Who: the instance.
        pub name: &'a str,
        /// Not used: empty.
        pub file: &'static str,
        /// Not used: 0.
        pub line: u32,
    }

    /// A time in seconds and nanoseconds.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, JsonSchema)]
    pub struct Timestamp {
        /// Whole seconds.
        pub sec: u32,
        /// And nanoseconds.
        pub nsec: u32,
    }

    impl<'a> Log<'a> {
        /// The schema's name: Foxglove's own.
        pub const SCHEMA: &'static str = "foxglove.Log";
        /// The topic's last part.
        pub const LEAF: &'static str = "log";

        /// The JSON Schema (of the fields tribo fills).
        pub fn json_schema() -> String {
            super::json_schema::<Self>()
        }

        /// Event `e` of instance `name`, logged at `time_ns` of plant time.
        pub fn of(e: &EventSample, name: &'a str, time_ns: u64) -> Self {
            use event_kind as k;
            let level = match e.kind {
                k::MODEL_FAULT | k::SENSOR_STALE | k::QUARANTINE => 4,
                k::INVALID_SAMPLE | k::ROLLBACK | k::SWAP_REFUSED | k::PLANT_RESTARTED => 3,
                _ => 2,
            };
            Self {
                timestamp: Timestamp {
                    sec: u32::try_from(time_ns / 1_000_000_000).unwrap_or(u32::MAX),
                    nsec: (time_ns % 1_000_000_000) as u32,
                },
                level,
                message: format!("{}: {}", event_kind::name(e.kind), e.text()),
                name,
                file: "",
                line: 0,
            }
        }
    }

    /// `(leaf, schema name, JSON Schema)` of every shared message, in the order
    /// telemetry, events, weights, log.
    pub fn all() -> [(&'static str, &'static str, String); 4] {
        [
            (Telemetry::LEAF, Telemetry::SCHEMA, Telemetry::json_schema()),
            (Event::LEAF, Event::SCHEMA, Event::json_schema()),
            (Weights::LEAF, Weights::SCHEMA, Weights::json_schema()),
            (Log::LEAF, Log::SCHEMA, Log::json_schema()),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_reads_back_with_its_schemas() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.mcap");
        #[derive(serde::Serialize, schemars::JsonSchema)]
        #[schemars(rename = "t.Row")]
        struct Row {
            x: f64,
            n: u64,
        }
        let schema = json_schema::<Row>();
        let mut file = McapFile::create(
            &path,
            &[Channel {
                topic: "/t",
                schema: "t.Row",
                json_schema: &schema,
            }],
        )
        .unwrap();
        for n in 0..3u64 {
            let x = if n == 1 { f64::NAN } else { n as f64 * 0.5 };
            file.write(0, n * 1000, 7, &Row { x, n }).unwrap();
        }
        file.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let messages: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(Result::unwrap)
            .collect();
        assert_eq!(messages.len(), 3);
        assert_eq!(messages[2].log_time, 2000);
        let schema = messages[0].channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "jsonschema");
        assert_eq!(schema.name, "t.Row");
        let schema: serde_json::Value = serde_json::from_slice(&schema.data).unwrap();
        assert_eq!(schema["title"], "t.Row");
        assert_eq!(
            schema["properties"]["x"]["type"],
            serde_json::json!(["number", "null"])
        );
        assert_eq!(schema["properties"]["n"]["type"], "integer");
        let value: serde_json::Value = serde_json::from_slice(&messages[1].data).unwrap();
        assert!(value["x"].is_null());
        assert_eq!(value["n"], 1);
    }
}
