//! The wire contract between `tribo-plant` (or a real rig's I/O process), `tribod` and
//! `triboctl`: what crosses a process boundary, and nothing else. The runtime both
//! processes share (the iceoryx2 ports, the clock, real-time setup) is `tribo-rt`'s.
//!
//! Two fixed-size, `#[repr(C)]` sample types travel over iceoryx2 shared memory:
//! [`SensorSample`] from the plant to the daemon and [`ActuatorSample`] back. Every
//! service lives under an instance prefix ([`ServiceNames`]) so several rigs, or parallel
//! tests, never see each other's samples. Every service carries the attribute
//! [`PROTOCOL_ATTRIBUTE`] = [`PROTOCOL_VERSION`]; a peer built from another version fails
//! when it opens the service (`tribo_rt::OpenError::ProtocolMismatch`).
//!
//! Timestamps are nanoseconds of `CLOCK_MONOTONIC`, comparable between processes on one
//! host.
//!
//! The control service carries the typed [`control::Request`]s of `triboctl` and the
//! daemon's [`control::Response`]s, as JSON in one fixed-size [`control::ControlMessage`].
//!
//! ```
//! use tribo_protocol::{SensorSample, ServiceNames};
//! let names = ServiceNames::new("rig1").unwrap();
//! assert_eq!(names.sensor, "tribo/rig1/sensor");
//! assert_eq!(std::mem::size_of::<SensorSample>(), 64);
//! ```

#![forbid(unsafe_code)]

pub mod control;
pub mod figures;

use iceoryx2::prelude::*;

/// Version of this wire contract. Bump it on any change of a sample's layout or meaning.
pub const PROTOCOL_VERSION: u32 = 3;

/// In lockstep, only the samples whose sequence is a multiple of this are timed: the plant
/// reads the clock for their [`SensorSample::timestamp_ns`] and the daemon for their
/// [`ActuatorSample::send_timestamp_ns`]. A sample between carries the last read plus its
/// distance from that sample in ns (a lower bound that still advances), and its command
/// carries that timestamp as its send time. A clock read is a few percent of a spin
/// lockstep step; one in 16 still fills the latency histograms.
pub const LOCKSTEP_TIMED_EVERY: u64 = 16;

/// The iceoryx2 service attribute that carries [`PROTOCOL_VERSION`].
pub const PROTOCOL_ATTRIBUTE: &str = "tribo.protocol";

/// Bits of [`SensorSample::flags`].
pub mod sensor_flags {
    /// The plant has finished its run; no further samples follow. The daemon may exit.
    pub const END_OF_RUN: u32 = 1 << 0;
    /// `measured_friction_n` holds a force-sensor reading (else it is NaN).
    pub const FORCE_SENSOR: u32 = 1 << 1;
    /// The plant applied zero force for this period because the actuator was stale.
    pub const ACTUATOR_STALE: u32 = 1 << 2;
}

/// Bits of [`ActuatorSample::flags`].
pub mod actuator_flags {
    /// No friction compensation in this command although a model is configured: it
    /// faulted or returned a non-finite estimate, so the daemon fell back to PD only. (A
    /// config without a model is PD by choice, not a fallback: the bit stays clear.)
    pub const PD_ONLY_FALLBACK: u32 = 1 << 0;
    /// The command was clamped to `u_max`.
    pub const SATURATED: u32 = 1 << 1;
    /// The sensor sample was stale or invalid: the force is zero.
    pub const SENSOR_STALE: u32 = 1 << 2;
    /// Open-loop operation: the daemon commands zero force by configuration.
    pub const OPEN_LOOP: u32 = 1 << 3;
    /// The plugin panicked or reported an error; the instance is disabled.
    pub const MODEL_FAULT: u32 = 1 << 4;
    /// A bumpless transfer after a model change is under way: the compensation term is
    /// moving from the old model's value to the new one's.
    pub const MODEL_TRANSFER: u32 = 1 << 5;
    /// The model's host did not answer within its budget: the compensation is the last
    /// estimate held, or zero where the slip changed sign since (`isolation = "process"`).
    pub const MODEL_HELD: u32 = 1 << 6;
}

/// One measurement of the plant, published once per plant period.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tribo::SensorSample")]
pub struct SensorSample {
    /// Sample number, starting at 0 and increasing by one per period.
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` time the sample was taken, in ns (in lockstep read for every
    /// [`LOCKSTEP_TIMED_EVERY`]th sample only).
    pub timestamp_ns: u64,
    /// Simulated (or rig) time of the sample since the start of the run, in s.
    pub plant_time_s: f64,
    /// Block position from the spring's rest position, in m.
    pub position_m: f64,
    /// Block velocity, in m/s.
    pub velocity_m_per_s: f64,
    /// Belt speed, in m/s.
    pub belt_speed_m_per_s: f64,
    /// Friction force from the force sensor, in N; NaN when the rig has none.
    pub measured_friction_n: f64,
    /// [`sensor_flags`] bits.
    pub flags: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// One force command from the daemon, answering one [`SensorSample`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tribo::ActuatorSample")]
pub struct ActuatorSample {
    /// The daemon's own command number, starting at 0.
    pub sequence: u64,
    /// [`SensorSample::sequence`] of the sample this command was computed from.
    pub sensor_sequence: u64,
    /// [`SensorSample::timestamp_ns`] of that sample.
    pub sensor_timestamp_ns: u64,
    /// `CLOCK_MONOTONIC` time this command was sent, in ns: read as the control computation
    /// ends, just before the command is written to shared memory (in lockstep for a timed
    /// sample's command only, see [`LOCKSTEP_TIMED_EVERY`]).
    pub send_timestamp_ns: u64,
    /// Actuator force to apply, in N.
    pub force_n: f64,
    /// Friction estimate subtracted in this command, in N (0 when none was used).
    pub friction_estimate_n: f64,
    /// Identifies the model instance that produced the estimate (0: none).
    pub model_instance: u64,
    /// [`actuator_flags`] bits.
    pub flags: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

impl SensorSample {
    /// True when every physical value that must be finite is.
    pub fn is_finite(&self) -> bool {
        self.plant_time_s.is_finite()
            && self.position_m.is_finite()
            && self.velocity_m_per_s.is_finite()
            && self.belt_speed_m_per_s.is_finite()
    }
}

/// One decimated row of the loop, published by `tribod`'s writer thread (never the loop)
/// at `[telemetry] rate_hz` on [`ServiceNames::telemetry`], for `tribo-bridge` and other
/// local observers.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize)]
#[repr(C)]
#[type_name("tribo::TelemetrySample")]
pub struct TelemetrySample {
    /// Telemetry sample number, starting at 0; a gap is a sample the subscriber lost.
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` time the loop sent the actuator sample of this row, in ns.
    pub loop_timestamp_ns: u64,
    /// `CLOCK_MONOTONIC` time the writer thread published this sample, in ns.
    pub publish_timestamp_ns: u64,
    /// Plant time of the row, s.
    pub plant_time_s: f64,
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
    /// Friction the plant's force sensor measured, N (NaN on a rig without one).
    pub measured_friction_n: f64,
    /// Belt speed of the sample, m/s.
    pub belt_speed_m_per_s: f64,
    /// Sequence of the sensor sample the row used.
    pub sensor_sequence: u64,
    /// Generation of the model instance that made the estimate (0: none).
    pub model_generation: u64,
    /// The loop's tick count at this row.
    pub tick: u64,
    /// Telemetry samples the daemon could not deliver to a subscriber so far (a full
    /// queue: a subscriber that does not read, or a dead one).
    pub dropped: u64,
    /// [`actuator_flags`] bits of the row.
    pub flags: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// Most values one [`WeightsSample`] carries.
pub const WEIGHTS_VALUES: usize = 128;

/// A snapshot of the active model's internal values (the neuro-fuzzy model's weights),
/// published by the daemon's writer thread at most at `[telemetry] rate_hz` on
/// [`ServiceNames::weights`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tribo::WeightsSample")]
pub struct WeightsSample {
    /// Weights sample number, starting at 0; a gap is a sample the subscriber lost.
    pub sequence: u64,
    /// Plant time of the snapshot, s.
    pub plant_time_s: f64,
    /// Generation of the model instance the values are of.
    pub model_generation: u64,
    /// How many of `values` hold values.
    pub len: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// The values; those from `len` on are zero.
    pub values: [f64; WEIGHTS_VALUES],
}

impl WeightsSample {
    /// The values the snapshot holds.
    pub fn values(&self) -> &[f64] {
        &self.values[..(self.len as usize).min(WEIGHTS_VALUES)]
    }
}

/// Longest text an [`EventSample`] carries, bytes.
pub const EVENT_TEXT_BYTES: usize = 232;

/// Kinds of [`EventSample`].
pub mod event_kind {
    /// The friction model failed; PD only.
    pub const MODEL_FAULT: u32 = 1;
    /// Sensor samples went stale.
    pub const SENSOR_STALE: u32 = 2;
    /// Sensor samples are fresh again.
    pub const SENSOR_RECOVERED: u32 = 3;
    /// A sensor sample was refused.
    pub const INVALID_SAMPLE: u32 = 4;
    /// A new plant run began.
    pub const PLANT_RESTARTED: u32 = 5;
    /// A hot swap was done.
    pub const SWAP: u32 = 6;
    /// A model instance was rolled back (by an operator or on probation).
    pub const ROLLBACK: u32 = 7;
    /// A swap was refused.
    pub const SWAP_REFUSED: u32 = 8;
    /// A library was quarantined or its quarantine lifted.
    pub const QUARANTINE: u32 = 9;
    /// A latched fault was reset.
    pub const FAULT_RESET: u32 = 10;

    /// The kind's name on the wire (`unknown` for a kind this build does not know).
    pub fn name(kind: u32) -> &'static str {
        match kind {
            MODEL_FAULT => "model-fault",
            SENSOR_STALE => "sensor-stale",
            SENSOR_RECOVERED => "sensor-recovered",
            INVALID_SAMPLE => "invalid-sample",
            PLANT_RESTARTED => "plant-restarted",
            SWAP => "swap",
            ROLLBACK => "rollback",
            SWAP_REFUSED => "swap-refused",
            QUARANTINE => "quarantine",
            FAULT_RESET => "fault-reset",
            _ => "unknown",
        }
    }
}

/// Something an operator must hear about (a fault, a swap, a rollback, a quarantine),
/// published by `tribod` on [`ServiceNames::events`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("tribo::EventSample")]
pub struct EventSample {
    /// Event number, starting at 0.
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` time it was published, ns.
    pub timestamp_ns: u64,
    /// The loop's tick count when it happened (0 when not from the loop).
    pub tick: u64,
    /// The active model's generation then.
    pub model_generation: u64,
    /// One of [`event_kind`].
    pub kind: u32,
    /// Bytes of `text` in use.
    pub text_len: u32,
    /// What happened, UTF-8, cut at a character boundary.
    pub text: [u8; EVENT_TEXT_BYTES],
}

impl EventSample {
    /// An event of `kind` saying `text` (cut to [`EVENT_TEXT_BYTES`] at a character
    /// boundary).
    pub fn new(kind: u32, tick: u64, model_generation: u64, text: &str) -> Self {
        let mut end = text.len().min(EVENT_TEXT_BYTES);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let mut bytes = [0u8; EVENT_TEXT_BYTES];
        bytes[..end].copy_from_slice(&text.as_bytes()[..end]);
        Self {
            sequence: 0,
            timestamp_ns: 0,
            tick,
            model_generation,
            kind,
            text_len: end as u32,
            text: bytes,
        }
    }

    /// The text, or a placeholder when it is not UTF-8.
    pub fn text(&self) -> &str {
        let len = (self.text_len as usize).min(EVENT_TEXT_BYTES);
        core::str::from_utf8(&self.text[..len]).unwrap_or("<not UTF-8>")
    }
}

/// The names of every service of one tribo instance.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// Sensor samples, plant to daemon (publish-subscribe).
    pub sensor: String,
    /// Actuator samples, daemon to plant (publish-subscribe).
    pub actuator: String,
    /// "A sensor sample was published" wake-ups (event), used in lockstep.
    pub sensor_ready: String,
    /// "An actuator sample was published" wake-ups (event), used in lockstep.
    pub actuator_ready: String,
    /// The control service (request-response) of `tribod`.
    pub control: String,
    /// Decimated telemetry, daemon to local observers (publish-subscribe).
    pub telemetry: String,
    /// Events, daemon to local observers (publish-subscribe).
    pub events: String,
    /// The model's weights, daemon to local observers (publish-subscribe).
    pub weights: String,
}

/// How a service's peers talk (iceoryx2's messaging patterns, as far as tribo uses them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pattern {
    /// Samples, one publisher to its subscribers.
    PublishSubscribe,
    /// Wake-ups without data.
    Event,
    /// Requests and their responses.
    RequestResponse,
}

/// An instance prefix that cannot name services.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "instance name {0:?} is invalid: use 1 to 64 characters of [A-Za-z0-9_.-], '/' separating non-empty parts"
)]
pub struct InvalidInstance(pub String);

impl ServiceNames {
    /// The services of instance `instance` (for example `rig1`, or `test-4711-lockstep`).
    pub fn new(instance: &str) -> Result<Self, InvalidInstance> {
        let valid_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-');
        let valid = !instance.is_empty()
            && instance.len() <= 64
            && instance
                .split('/')
                .all(|part| !part.is_empty() && part.chars().all(valid_char));
        if !valid {
            return Err(InvalidInstance(instance.to_owned()));
        }
        let name = |leaf: &str| format!("tribo/{instance}/{leaf}");
        Ok(Self {
            sensor: name("sensor"),
            actuator: name("actuator"),
            sensor_ready: name("sensor-ready"),
            actuator_ready: name("actuator-ready"),
            control: name("control"),
            telemetry: name("telemetry"),
            events: name("events"),
            weights: name("weights"),
        })
    }

    /// Every service of the instance with its pattern: the one list that opening, listing
    /// and cleaning up the services go by.
    pub fn all(&self) -> [(&str, Pattern); 8] {
        [
            (&self.sensor, Pattern::PublishSubscribe),
            (&self.actuator, Pattern::PublishSubscribe),
            (&self.sensor_ready, Pattern::Event),
            (&self.actuator_ready, Pattern::Event),
            (&self.control, Pattern::RequestResponse),
            (&self.telemetry, Pattern::PublishSubscribe),
            (&self.events, Pattern::PublishSubscribe),
            (&self.weights, Pattern::PublishSubscribe),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_layouts_are_fixed() {
        assert_eq!(std::mem::size_of::<SensorSample>(), 64);
        assert_eq!(std::mem::size_of::<ActuatorSample>(), 64);
        assert_eq!(std::mem::align_of::<SensorSample>(), 8);
        assert_eq!(std::mem::size_of::<TelemetrySample>(), 128);
        assert_eq!(
            std::mem::size_of::<WeightsSample>(),
            32 + 8 * WEIGHTS_VALUES
        );
        assert_eq!(std::mem::size_of::<EventSample>(), 272);
    }

    #[test]
    fn event_text_is_cut_at_a_character_boundary() {
        let long = "ü".repeat(EVENT_TEXT_BYTES);
        let event = EventSample::new(event_kind::SWAP, 1, 2, &long);
        assert_eq!(event.text_len as usize, EVENT_TEXT_BYTES);
        assert_eq!(event.text(), "ü".repeat(EVENT_TEXT_BYTES / 2));
        let odd = format!("x{long}");
        let event = EventSample::new(event_kind::SWAP, 1, 2, &odd);
        assert_eq!(event.text_len as usize, EVENT_TEXT_BYTES - 1);
        assert_eq!(event_kind::name(event.kind), "swap");
    }

    #[test]
    fn instance_names_are_checked() {
        assert!(ServiceNames::new("rig1").is_ok());
        assert!(ServiceNames::new("lab/rig-2").is_ok());
        for bad in ["", "a//b", "/a", "a b", "ü", &"x".repeat(65)] {
            assert!(ServiceNames::new(bad).is_err(), "{bad:?} accepted");
        }
    }
}

/// An event as JSON shows it (the bridge's `events` key, `triboctl watch events`).
#[derive(Debug, serde::Serialize)]
pub struct EventJson<'a> {
    /// Event number, from 0 per daemon run.
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` time it was published, ns.
    pub timestamp_ns: u64,
    /// The loop's tick then.
    pub tick: u64,
    /// The active model's generation then.
    pub model_generation: u64,
    /// Its kind's name.
    pub kind: &'static str,
    /// What happened.
    pub text: &'a str,
}

impl<'a> EventJson<'a> {
    /// The wire form of `event`.
    pub fn of(event: &'a EventSample) -> Self {
        Self {
            sequence: event.sequence,
            timestamp_ns: event.timestamp_ns,
            tick: event.tick,
            model_generation: event.model_generation,
            kind: event_kind::name(event.kind),
            text: event.text(),
        }
    }
}
