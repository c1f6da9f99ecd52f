//! `tribo-plant`'s config file: raw TOML structs, then validated values.
//!
//! See `docs/config.md` for every key. Every section and key is optional; the defaults are
//! the method's (mass 0.6 kg, stiffness 763 N/m, F_N 15 N, belt 0.3 m/s, Stribeck truth).

use std::path::{Path, PathBuf};

use serde::Deserialize;
use tribo_rt::clock::Overrun;
use tribo_rt::config::{ConfigError, IpcSection, Validator, parse_file, parse_str};

use crate::dynamics::{Plant, PlantParams};
use crate::friction::{Exponent, TrueFriction};
use crate::sim::{BeltProfile, SensorModel, Simulation};

/// How the plant process paces itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Publish sample n, wait for the answer to n, step; as fast as possible, deterministic.
    Lockstep,
    /// Fixed rate on the monotonic clock, newest actuator sample with zero-order hold.
    Realtime,
}

pub use tribo_rt::wait::Wait;

/// When the realtime plant applies an actuator sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Apply {
    /// At the next release (zero-order hold over whole periods): the sample of period n
    /// is published right after period n - 1 is stepped, and the newest answer is taken
    /// at release n.
    #[default]
    AtRelease,
    /// The moment it arrives, as an actuator would. Each release steps the period that
    /// just ended, with the held force up to each command's arrival and that command's
    /// force after it, then publishes the sample of that instant. A command arrives when
    /// the daemon publishes it (zero-copy: the sample is in shared memory then), at its
    /// `send_timestamp_ns`; the plant costs no CPU between releases. The round trip is
    /// sensor-to-actuator: sample sent to command applied.
    OnArrival,
    /// As `on_arrival`, but the plant busy-polls between releases and takes a command's
    /// arrival from its own clock when it sees it: the same latency plus the cost of the
    /// publish and of noticing it, at the price of a core kept busy.
    OnArrivalPolled,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Raw {
    ipc: IpcSection,
    run: RawRun,
    plant: RawPlant,
    friction: RawFriction,
    belt: RawBelt,
    sensor: RawSensor,
    trace: RawTrace,
    realtime: tribo_rt::realtime::RawRealtime,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawRun {
    mode: Mode,
    rate_hz: f64,
    duration_s: f64,
    startup_timeout_ms: u64,
    answer_timeout_ms: u64,
    stale_after_periods: u64,
    wait: Wait,
    overrun: Overrun,
    apply: Option<Apply>,
}
impl Default for RawRun {
    fn default() -> Self {
        Self {
            mode: Mode::Lockstep,
            rate_hz: 1000.0,
            duration_s: 20.0,
            startup_timeout_ms: 10_000,
            answer_timeout_ms: 5_000,
            stale_after_periods: 3,
            wait: Wait::Event,
            overrun: Overrun::Skip,
            apply: None,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawPlant {
    mass_kg: f64,
    stiffness_n_per_m: f64,
    initial_position_m: f64,
    initial_velocity_m_per_s: f64,
    max_substep_s: f64,
    lugre_substep_s: f64,
}
impl Default for RawPlant {
    fn default() -> Self {
        Self {
            mass_kg: 0.6,
            stiffness_n_per_m: 763.0,
            initial_position_m: -0.02,
            initial_velocity_m_per_s: 0.02,
            max_substep_s: 1e-4,
            lugre_substep_s: 1e-5,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawFriction {
    model: String,
    normal_force_n: f64,
    mu_static: f64,
    mu_coulomb: f64,
    stribeck_velocity_m_per_s: f64,
    exponent: f64,
    viscous_n_s_per_m: f64,
    sigma0_n_per_m: f64,
    sigma1_n_s_per_m: f64,
}
impl Default for RawFriction {
    fn default() -> Self {
        Self {
            model: "stribeck".into(),
            normal_force_n: 15.0,
            mu_static: 0.4,
            mu_coulomb: 0.25,
            stribeck_velocity_m_per_s: 0.1,
            exponent: 1.0,
            viscous_n_s_per_m: 0.0,
            sigma0_n_per_m: 1e5,
            sigma1_n_s_per_m: 316.0,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStep {
    at_s: f64,
    speed_m_per_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawBelt {
    profile: String,
    speed_m_per_s: Option<f64>,
    steps: Option<Vec<RawStep>>,
    from_m_per_s: Option<f64>,
    to_m_per_s: Option<f64>,
    start_s: Option<f64>,
    end_s: Option<f64>,
}
impl Default for RawBelt {
    fn default() -> Self {
        Self {
            profile: "constant".into(),
            speed_m_per_s: None,
            steps: None,
            from_m_per_s: None,
            to_m_per_s: None,
            start_s: None,
            end_s: None,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawSensor {
    position_noise_m: f64,
    velocity_noise_m_per_s: f64,
    force_sensor: bool,
    force_noise_n: f64,
    seed: u64,
}
impl Default for RawSensor {
    fn default() -> Self {
        Self {
            position_noise_m: 0.0,
            velocity_noise_m_per_s: 0.0,
            force_sensor: true,
            force_noise_n: 0.0,
            seed: 1,
        }
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawTrace {
    path: Option<PathBuf>,
}

/// A validated plant config.
#[derive(Debug, Clone)]
pub struct PlantConfig {
    /// Service instance prefix.
    pub instance: String,
    /// Pacing.
    pub mode: Mode,
    /// Period, s.
    pub period_s: f64,
    /// Periods to run (then an end-of-run sample is sent).
    pub steps: u64,
    /// How long to wait for the daemon at start, ms.
    pub startup_timeout_ms: u64,
    /// Lockstep: how long the daemon may take to answer one sample, ms.
    pub answer_timeout_ms: u64,
    /// Realtime: periods without a fresh actuator sample before zero force is applied.
    pub stale_after_periods: u64,
    /// Lockstep wait strategy.
    pub wait: Wait,
    /// Realtime overrun policy.
    pub overrun: Overrun,
    /// Realtime: when an actuator sample is applied.
    pub apply: Apply,
    /// Real-time settings of the loop thread.
    pub realtime: tribo_rt::realtime::RealtimeConfig,
    /// Mechanics.
    pub plant: PlantParams,
    /// Initial position, m.
    pub initial_position_m: f64,
    /// Initial velocity, m/s.
    pub initial_velocity_m_per_s: f64,
    /// True friction.
    pub friction: TrueFriction,
    /// Belt speed profile.
    pub belt: BeltProfile,
    /// Sensors.
    pub sensor: SensorModel,
    /// Where to write the ground-truth trace (relative to the working directory).
    pub trace_path: Option<PathBuf>,
}

impl PlantConfig {
    /// Reads and validates `file`.
    pub fn load(file: &Path) -> Result<Self, ConfigError> {
        let (raw, src) = parse_file::<Raw>(file)?;
        validate(file, &src, raw)
    }

    /// Validates config text (for tests and generated configs).
    pub fn from_str(file: &Path, src: &str) -> Result<Self, ConfigError> {
        validate(file, src, parse_str::<Raw>(file, src)?)
    }

    /// A fresh simulation of this config.
    pub fn simulation(&self) -> Simulation {
        let plant = Plant::new(
            self.plant.clone(),
            self.friction.clone(),
            self.initial_position_m,
            self.initial_velocity_m_per_s,
            self.belt.speed_at(0.0),
        );
        Simulation::new(plant, self.belt.clone(), self.sensor.clone(), self.period_s)
    }
}

/// The longest timeout a config may set, ms (a day).
const MAX_TIMEOUT_MS: u64 = 86_400_000;

fn validate(file: &Path, src: &str, raw: Raw) -> Result<PlantConfig, ConfigError> {
    let mut v = Validator::new(file, src);
    let instance = raw.ipc.validate(&mut v);
    let rate = v.in_range("run.rate_hz", raw.run.rate_hz, 1.0, 100_000.0);
    let duration = v.positive("run.duration_s", raw.run.duration_s);
    check_run(&mut v, &raw.run);
    let p = &raw.plant;
    let plant = PlantParams {
        mass_kg: v.positive("plant.mass_kg", p.mass_kg),
        stiffness_n_per_m: v.positive("plant.stiffness_n_per_m", p.stiffness_n_per_m),
        max_substep_s: v.in_range("plant.max_substep_s", p.max_substep_s, 1e-7, 1e-2),
        lugre_substep_s: v.in_range("plant.lugre_substep_s", p.lugre_substep_s, 1e-8, 1e-3),
    };
    v.finite("plant.initial_position_m", p.initial_position_m);
    v.finite("plant.initial_velocity_m_per_s", p.initial_velocity_m_per_s);

    let friction = true_friction(&mut v, &raw.friction);
    let belt = belt_profile(&mut v, &raw.belt);
    let s = &raw.sensor;
    let sensor = SensorModel {
        position_noise_m: v.non_negative("sensor.position_noise_m", s.position_noise_m),
        velocity_noise_m_per_s: v
            .non_negative("sensor.velocity_noise_m_per_s", s.velocity_noise_m_per_s),
        force_sensor: s.force_sensor,
        force_noise_n: v.non_negative("sensor.force_noise_n", s.force_noise_n),
        seed: s.seed,
    };
    let realtime = tribo_rt::realtime::RealtimeConfig::validate(&mut v, "realtime", &raw.realtime);
    let period_s = 1.0 / rate;
    let steps = (duration * rate).round().max(0.0) as u64;
    if raw.run.apply.is_some() && raw.run.mode != Mode::Realtime {
        v.problem(
            "run.apply",
            "only applies to mode = \"realtime\" (lockstep applies each answer as it comes)",
        );
    }
    v.finish(PlantConfig {
        instance,
        mode: raw.run.mode,
        period_s,
        steps,
        startup_timeout_ms: raw.run.startup_timeout_ms,
        answer_timeout_ms: raw.run.answer_timeout_ms,
        stale_after_periods: raw.run.stale_after_periods,
        wait: raw.run.wait,
        overrun: raw.run.overrun,
        apply: raw.run.apply.unwrap_or_default(),
        realtime,
        plant,
        initial_position_m: p.initial_position_m,
        initial_velocity_m_per_s: p.initial_velocity_m_per_s,
        friction,
        belt,
        sensor,
        trace_path: raw.trace.path,
    })
}

/// `[run]`'s timeouts (each in (0, a day]) and stale limit.
fn check_run(v: &mut Validator, run: &RawRun) {
    for (key, value) in [
        ("run.startup_timeout_ms", run.startup_timeout_ms),
        ("run.answer_timeout_ms", run.answer_timeout_ms),
    ] {
        if value == 0 {
            v.problem(key, "must be > 0");
        } else if value > MAX_TIMEOUT_MS {
            v.problem(
                key,
                format!("must be at most {MAX_TIMEOUT_MS} (a day), got {value}"),
            );
        }
    }
    if run.stale_after_periods == 0 {
        v.problem("run.stale_after_periods", "must be >= 1");
    }
}

/// `[friction]`: the plant's true friction, of the model it names.
fn true_friction(v: &mut Validator, f: &RawFriction) -> TrueFriction {
    let normal = v.non_negative("friction.normal_force_n", f.normal_force_n);
    let mu_s = v.non_negative("friction.mu_static", f.mu_static);
    let mu_c = v.non_negative("friction.mu_coulomb", f.mu_coulomb);
    let vs = v.positive(
        "friction.stribeck_velocity_m_per_s",
        f.stribeck_velocity_m_per_s,
    );
    let viscous = v.non_negative("friction.viscous_n_s_per_m", f.viscous_n_s_per_m);
    let friction = match f.model.as_str() {
        "coulomb" => TrueFriction::Coulomb {
            coulomb_n: mu_c * normal,
        },
        "stribeck" => {
            if mu_s < mu_c {
                v.problem(
                    "friction.mu_static",
                    format!("must be >= mu_coulomb ({mu_c}), got {mu_s}"),
                );
            }
            TrueFriction::Stribeck {
                static_n: mu_s * normal,
                coulomb_n: mu_c * normal,
                stribeck_velocity: vs,
                exponent: Exponent::new(v.positive("friction.exponent", f.exponent)),
                viscous,
            }
        }
        "lugre" => TrueFriction::LuGre {
            static_n: mu_s * normal,
            coulomb_n: mu_c * normal,
            stribeck_velocity: vs,
            sigma0: v.positive("friction.sigma0_n_per_m", f.sigma0_n_per_m),
            sigma1: v.non_negative("friction.sigma1_n_s_per_m", f.sigma1_n_s_per_m),
            viscous,
        },
        other => {
            v.problem(
                "friction.model",
                format!("unknown model {other:?}; expected \"coulomb\", \"stribeck\" or \"lugre\""),
            );
            TrueFriction::Coulomb { coulomb_n: 0.0 }
        }
    };
    if matches!(friction, TrueFriction::LuGre { .. }) && mu_c <= 0.0 {
        v.problem(
            "friction.mu_coulomb",
            "must be > 0 for LuGre (g(v) divides)",
        );
    }
    friction
}

fn belt_profile(v: &mut Validator, b: &RawBelt) -> BeltProfile {
    // The keys a profile uses; any other one given is refused by name.
    let uses: &[&str] = match b.profile.as_str() {
        "constant" => &["speed_m_per_s"],
        "steps" => &["steps"],
        "sweep" => &["from_m_per_s", "to_m_per_s", "start_s", "end_s"],
        _ => &[],
    };
    let given = [
        ("speed_m_per_s", b.speed_m_per_s.is_some()),
        ("steps", b.steps.is_some()),
        ("from_m_per_s", b.from_m_per_s.is_some()),
        ("to_m_per_s", b.to_m_per_s.is_some()),
        ("start_s", b.start_s.is_some()),
        ("end_s", b.end_s.is_some()),
    ];
    if !uses.is_empty() {
        for (key, present) in given {
            if present && !uses.contains(&key) {
                v.problem(
                    &format!("belt.{key}"),
                    format!("is not used by profile {:?}", b.profile),
                );
            }
        }
    }
    match b.profile.as_str() {
        "constant" => BeltProfile::Constant(match b.speed_m_per_s {
            Some(s) => v.in_range("belt.speed_m_per_s", s, -10.0, 10.0),
            None => 0.3,
        }),
        "steps" => steps_of(v, b.steps.as_deref().unwrap_or_default()),
        "sweep" => sweep_of(v, b),
        other => {
            v.problem(
                "belt.profile",
                format!("unknown profile {other:?}; expected \"constant\", \"steps\" or \"sweep\""),
            );
            BeltProfile::Constant(0.0)
        }
    }
}

/// A belt speed a profile needs, in [-10, 10] m/s.
fn belt_speed(v: &mut Validator, key: &str, value: Option<f64>) -> f64 {
    match value {
        Some(s) => v.in_range(key, s, -10.0, 10.0),
        None => {
            v.problem(key, "is required by this belt profile");
            0.0
        }
    }
}

/// Profile "steps": at least one, in increasing time order.
fn steps_of(v: &mut Validator, steps: &[RawStep]) -> BeltProfile {
    if steps.is_empty() {
        v.problem(
            "belt.steps",
            "profile \"steps\" needs at least one [[belt.steps]] entry",
        );
    }
    let mut last = f64::NEG_INFINITY;
    let out = steps
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let at = v.non_negative(&format!("belt.steps[{i}].at_s"), s.at_s);
            if at <= last {
                v.problem(
                    &format!("belt.steps[{i}].at_s"),
                    "steps must be in increasing time order",
                );
            }
            last = at;
            let key = format!("belt.steps[{i}].speed_m_per_s");
            (at, belt_speed(v, &key, Some(s.speed_m_per_s)))
        })
        .collect();
    BeltProfile::Steps(out)
}

/// Profile "sweep": from one speed to another between start_s and end_s.
fn sweep_of(v: &mut Validator, b: &RawBelt) -> BeltProfile {
    let from = belt_speed(v, "belt.from_m_per_s", b.from_m_per_s);
    let to = belt_speed(v, "belt.to_m_per_s", b.to_m_per_s);
    let start_s = v.non_negative("belt.start_s", b.start_s.unwrap_or(0.0));
    let end_s = match b.end_s {
        Some(e) => v.positive("belt.end_s", e),
        None => {
            v.problem("belt.end_s", "is required by profile \"sweep\"");
            1.0
        }
    };
    if end_s <= start_s {
        v.problem(
            "belt.end_s",
            format!("must be after start_s ({start_s}), got {end_s}"),
        );
    }
    BeltProfile::Sweep {
        from,
        to,
        start_s,
        end_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(src: &str) -> Result<PlantConfig, ConfigError> {
        PlantConfig::from_str(Path::new("plant.toml"), src)
    }

    #[test]
    fn empty_config_is_the_method_default() {
        let c = load("").unwrap();
        assert_eq!(c.steps, 20_000);
        assert_eq!(c.friction.static_limit(), 6.0);
        assert_eq!(c.belt.speed_at(3.0), 0.3);
    }

    #[test]
    fn problems_name_their_keys() {
        let err = load("[plant]\nmass_kg = -1.0\n[friction]\nmodel = \"luGre\"\n[belt]\nprofile = \"sweep\"\nfrom_m_per_s = 0.0\n").unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("line 2, plant.mass_kg: must be > 0"),
            "{text}"
        );
        assert!(
            text.contains("line 4, friction.model: unknown model \"luGre\""),
            "{text}"
        );
        assert!(text.contains("belt.to_m_per_s: is required"), "{text}");
        assert!(text.contains("belt.end_s: is required"), "{text}");
    }

    #[test]
    fn apply_is_a_realtime_setting() {
        let err = load("[run]\napply = \"on_arrival\"\n").unwrap_err();
        assert_eq!(err.problems[0].key, "run.apply");
        assert!(
            err.problems[0]
                .message
                .contains("only applies to mode = \"realtime\"")
        );
        let c = load("[run]\nmode = \"realtime\"\napply = \"on_arrival_polled\"\n").unwrap();
        assert_eq!(c.apply, Apply::OnArrivalPolled);
        assert_eq!(
            load("[run]\nmode = \"realtime\"\n").unwrap().apply,
            Apply::AtRelease
        );
        let err = load("[run]\nmode = \"realtime\"\napply = \"later\"\n").unwrap_err();
        assert!(err.to_string().contains("apply"), "{err}");
    }

    #[test]
    fn steps_must_increase() {
        let err = load("[belt]\nprofile = \"steps\"\n[[belt.steps]]\nat_s = 1.0\nspeed_m_per_s = 0.1\n[[belt.steps]]\nat_s = 0.5\nspeed_m_per_s = 0.2\n").unwrap_err();
        assert_eq!(err.problems[0].key, "belt.steps[1].at_s");
        assert_eq!(err.problems[0].line, Some(7));
    }
}
