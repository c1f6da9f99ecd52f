//! One simulated rig: plant, belt-speed profile and sensors, stepped one period at a time.
//!
//! [`Simulation`] is what both the `tribo-plant` process and an in-process run use, so a
//! lockstep run over IPC and an in-process run with the same config and seed produce the
//! same trace bit for bit.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use tribo_protocol::{SensorSample, sensor_flags};

use crate::dynamics::{Contact, Plant};

/// Belt speed over time.
#[derive(Debug, Clone, PartialEq)]
pub enum BeltProfile {
    /// One speed throughout, m/s.
    Constant(f64),
    /// Piecewise constant: `(from time s, speed m/s)`, sorted by time; before the first
    /// step the first speed applies.
    Steps(Vec<(f64, f64)>),
    /// Linear from `from` to `to` m/s between `start_s` and `end_s`, constant outside.
    Sweep {
        /// Speed up to `start_s`, m/s.
        from: f64,
        /// Speed from `end_s` on, m/s.
        to: f64,
        /// Sweep start, s.
        start_s: f64,
        /// Sweep end, s.
        end_s: f64,
    },
}

impl BeltProfile {
    /// Belt speed at time `t`, m/s.
    pub fn speed_at(&self, t: f64) -> f64 {
        match self {
            Self::Constant(v) => *v,
            Self::Steps(steps) => steps
                .iter()
                .take_while(|(at, _)| *at <= t)
                .last()
                .or(steps.first())
                .map(|(_, v)| *v)
                .unwrap_or(0.0),
            Self::Sweep {
                from,
                to,
                start_s,
                end_s,
            } => {
                if t <= *start_s {
                    *from
                } else if t >= *end_s {
                    *to
                } else {
                    from + (to - from) * (t - start_s) / (end_s - start_s)
                }
            }
        }
    }
}

/// Sensor noise (standard deviations) and the force-sensor channel.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorModel {
    /// Position noise, m.
    pub position_noise_m: f64,
    /// Velocity noise, m/s.
    pub velocity_noise_m_per_s: f64,
    /// Whether a force sensor measures the friction force.
    pub force_sensor: bool,
    /// Force-sensor noise, N.
    pub force_noise_n: f64,
    /// Seed of the noise generator.
    pub seed: u64,
}

/// Ground truth of one period, as written to the plant's trace (a CSV row, or the
/// recording's `/plant/truth` message, its JSON Schema derived from this type).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, schemars::JsonSchema)]
#[schemars(rename = "tribo.PlantTruth")]
pub struct TraceRow {
    /// Time at the start of the period, s.
    pub time_s: f64,
    /// True position, m.
    pub position_m: f64,
    /// True velocity, m/s.
    pub velocity_m_per_s: f64,
    /// Belt speed, m/s.
    pub belt_speed_m_per_s: f64,
    /// Actuator force applied over the period, N.
    pub force_n: f64,
    /// True friction at the start of the period under that force, N.
    pub true_friction_n: f64,
    /// What the force sensor reported at the start of the period, N (NaN without one).
    pub measured_friction_n: f64,
    /// Whether the block sticks to the belt (1) or slides (0).
    #[serde(serialize_with = "as_0_or_1")]
    #[schemars(with = "u8")]
    pub stuck: bool,
    /// Whether the force was zeroed because the actuator was stale (1).
    #[serde(serialize_with = "as_0_or_1")]
    #[schemars(with = "u8")]
    pub actuator_stale: bool,
}

/// A flag as the recording writes it, the number a plot draws.
fn as_0_or_1<S: serde::Serializer>(flag: &bool, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_u8(u8::from(*flag))
}

impl TraceRow {
    /// CSV header matching [`TraceRow::write_csv`].
    pub const CSV_HEADER: &'static str = "time_s,position_m,velocity_m_per_s,belt_speed_m_per_s,force_n,true_friction_n,measured_friction_n,stuck,actuator_stale";

    /// Writes the row as CSV. Floats use the shortest representation that reads back to
    /// the same bits, so traces compare exactly.
    pub fn write_csv(&self, out: &mut impl std::io::Write) -> std::io::Result<()> {
        writeln!(
            out,
            "{},{},{},{},{},{},{},{},{}",
            self.time_s,
            self.position_m,
            self.velocity_m_per_s,
            self.belt_speed_m_per_s,
            self.force_n,
            self.true_friction_n,
            self.measured_friction_n,
            u8::from(self.stuck),
            u8::from(self.actuator_stale)
        )
    }
}

/// Plant, belt and sensors with a period counter.
#[derive(Debug, Clone)]
pub struct Simulation {
    plant: Plant,
    belt: BeltProfile,
    sensor: SensorModel,
    rng: ChaCha8Rng,
    period_s: f64,
    step: u64,
    last_force_n: f64,
    last_measured_friction_n: f64,
}

fn normal(std: f64) -> Normal<f64> {
    Normal::new(0.0, std).expect("noise standard deviations are validated finite and >= 0")
}

impl Simulation {
    /// A simulation at period `period_s`.
    pub fn new(plant: Plant, belt: BeltProfile, sensor: SensorModel, period_s: f64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(sensor.seed),
            plant,
            belt,
            sensor,
            period_s,
            step: 0,
            last_force_n: 0.0,
            last_measured_friction_n: f64::NAN,
        }
    }

    /// Periods stepped so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.step as f64 * self.period_s
    }

    /// The plant.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// Belt speed now, m/s.
    pub fn belt_speed(&self) -> f64 {
        self.belt.speed_at(self.time_s())
    }

    /// Measures the plant now (adds noise; advances the noise generator).
    pub fn measure(&mut self, timestamp_ns: u64) -> SensorSample {
        let belt = self.belt_speed();
        let mut noise = |std: f64| {
            if std > 0.0 {
                normal(std).sample(&mut self.rng)
            } else {
                0.0
            }
        };
        let position = self.plant.x + noise(self.sensor.position_noise_m);
        let velocity = self.plant.v + noise(self.sensor.velocity_noise_m_per_s);
        let force_noise = noise(self.sensor.force_noise_n);
        let (friction, flags) = if self.sensor.force_sensor {
            (
                self.plant.friction_force(self.last_force_n, belt) + force_noise,
                sensor_flags::FORCE_SENSOR,
            )
        } else {
            (f64::NAN, 0)
        };
        self.last_measured_friction_n = friction;
        SensorSample {
            sequence: self.step,
            timestamp_ns,
            plant_time_s: self.time_s(),
            position_m: position,
            velocity_m_per_s: velocity,
            belt_speed_m_per_s: belt,
            measured_friction_n: friction,
            flags,
            reserved: 0,
        }
    }

    /// Steps one period with `held_n` until the first switch, then each switch's force
    /// from its time on (`(seconds into the period, force)`, in order; clamped to the
    /// period): commands applied when they arrived. The period's trace row carries the
    /// force it ended with.
    pub fn advance_switching(
        &mut self,
        held_n: f64,
        switches: impl Iterator<Item = (f64, f64)> + Clone,
        actuator_stale: bool,
    ) -> TraceRow {
        let last = switches.clone().last().map_or(held_n, |(_, f)| f);
        let row = self.row(last, actuator_stale);
        let belt = self.belt_speed();
        let (mut at, mut force) = (0.0, held_n);
        for (switch_s, next) in switches {
            let switch_s = switch_s.clamp(at, self.period_s);
            if switch_s > at {
                self.plant.step(force, belt, switch_s - at);
            }
            (at, force) = (switch_s, next);
        }
        if at < self.period_s {
            self.plant.step(force, belt, self.period_s - at);
        }
        self.last_force_n = force;
        self.step += 1;
        row
    }

    fn row(&self, force_n: f64, actuator_stale: bool) -> TraceRow {
        let belt = self.belt_speed();
        TraceRow {
            time_s: self.time_s(),
            position_m: self.plant.x,
            velocity_m_per_s: self.plant.v,
            belt_speed_m_per_s: belt,
            force_n,
            true_friction_n: self.plant.friction_force(force_n, belt),
            measured_friction_n: self.last_measured_friction_n,
            stuck: self.plant.contact == Contact::Stick && !self.plant.friction().is_dynamic(),
            actuator_stale,
        }
    }

    /// Applies `force_n` for one period and returns the ground truth of that period.
    pub fn advance(&mut self, force_n: f64, actuator_stale: bool) -> TraceRow {
        let row = self.row(force_n, actuator_stale);
        self.plant.step(force_n, self.belt_speed(), self.period_s);
        self.last_force_n = force_n;
        self.step += 1;
        row
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trace_row_has_a_value_for_every_header_column() {
        let row = TraceRow {
            time_s: 0.0,
            position_m: -0.02,
            velocity_m_per_s: 0.02,
            belt_speed_m_per_s: 0.3,
            force_n: 1.0,
            true_friction_n: 4.0,
            measured_friction_n: f64::NAN,
            stuck: true,
            actuator_stale: false,
        };
        let mut out = Vec::new();
        row.write_csv(&mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert_eq!(
            text.trim_end().split(',').count(),
            TraceRow::CSV_HEADER.split(',').count()
        );
    }

    fn simulation() -> Simulation {
        let cfg = crate::config::PlantConfig::from_str(std::path::Path::new("p.toml"), "").unwrap();
        cfg.simulation()
    }

    fn state(sim: &Simulation) -> (f64, f64) {
        (sim.plant().x, sim.plant().v)
    }

    #[test]
    fn a_command_applies_from_the_instant_it_arrived() {
        let period = simulation().period_s;
        // Arrived at the start: the whole period with it, as `advance`.
        let (mut a, mut b) = (simulation(), simulation());
        a.advance(5.0, false);
        b.advance_switching(-3.0, [(0.0, 5.0)].into_iter(), false);
        assert_eq!(state(&a), state(&b));
        // Nothing arrived: the held force the whole period.
        let (mut a, mut b) = (simulation(), simulation());
        a.advance(-3.0, false);
        let row = b.advance_switching(-3.0, std::iter::empty(), false);
        assert_eq!((state(&a), row.force_n), (state(&b), -3.0));
        // Two arrivals: the held force, then each from its instant (one after the end of
        // the period counts at the end), the row carrying the last.
        let mut a = simulation();
        let belt = a.belt_speed();
        a.plant.step(-3.0, belt, 0.2 * period);
        a.plant.step(5.0, belt, 0.5 * period);
        a.plant.step(7.0, belt, 0.3 * period);
        let mut b = simulation();
        let row = b.advance_switching(
            -3.0,
            [(0.2 * period, 5.0), (0.7 * period, 7.0)].into_iter(),
            false,
        );
        assert_eq!((state(&a), row.force_n), (state(&b), 7.0));
        assert_eq!(b.step_count(), 1);
        let mut c = simulation();
        c.advance_switching(-3.0, [(2.0 * period, 5.0)].into_iter(), false);
        let mut d = simulation();
        d.advance(-3.0, false);
        assert_eq!(state(&c), state(&d));
    }

    #[test]
    fn belt_profiles() {
        assert_eq!(BeltProfile::Constant(0.3).speed_at(7.0), 0.3);
        let steps = BeltProfile::Steps(vec![(0.0, 0.1), (2.0, 0.3)]);
        assert_eq!(steps.speed_at(1.9), 0.1);
        assert_eq!(steps.speed_at(2.0), 0.3);
        let sweep = BeltProfile::Sweep {
            from: 0.0,
            to: 1.0,
            start_s: 1.0,
            end_s: 3.0,
        };
        assert_eq!(sweep.speed_at(0.5), 0.0);
        assert_eq!(sweep.speed_at(2.0), 0.5);
        assert_eq!(sweep.speed_at(9.0), 1.0);
    }
}
