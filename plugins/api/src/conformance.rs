//! The conformance suite every friction model passes.
//!
//! One suite, two ways in: [`check`] on a model type called directly, and (with the `host`
//! feature) [`check_library`] on a loaded `.so` through the C ABI. The checks: finite
//! outputs over the velocity range, dissipation `F v >= 0` when the model says it is
//! passive, determinism, reset, and a state round trip that continues bit-identically.

use crate::FrictionModel;
use crate::abi::{ModelContext, TickInput};

/// The operations the suite needs from a model under test.
pub trait ModelUnderTest {
    /// One tick.
    fn tick(&mut self, input: &TickInput) -> Result<f64, String>;
    /// Reset to the created state.
    fn reset_model(&mut self) -> Result<(), String>;
    /// Export state bytes.
    fn export(&mut self) -> Result<Vec<u8>, String>;
    /// Import state bytes.
    fn import(&mut self, state: &[u8]) -> Result<(), String>;
}

impl<T: FrictionModel> ModelUnderTest for T {
    fn tick(&mut self, input: &TickInput) -> Result<f64, String> {
        Ok(self.estimate(input))
    }
    fn reset_model(&mut self) -> Result<(), String> {
        self.reset();
        Ok(())
    }
    fn export(&mut self) -> Result<Vec<u8>, String> {
        Ok(self.export_state())
    }
    fn import(&mut self, state: &[u8]) -> Result<(), String> {
        self.import_state(state)
    }
}

#[cfg(feature = "host")]
impl ModelUnderTest for crate::host::Instance {
    fn tick(&mut self, input: &TickInput) -> Result<f64, String> {
        self.estimate(input)
            .map_err(|e| format!("{e}: {}", self.last_error()))
    }
    fn reset_model(&mut self) -> Result<(), String> {
        self.reset().map_err(|e| e.to_string())
    }
    fn export(&mut self) -> Result<Vec<u8>, String> {
        self.export_state().map_err(|e| e.to_string())
    }
    fn import(&mut self, state: &[u8]) -> Result<(), String> {
        self.import_state(state).map_err(|e| e.to_string())
    }
}

/// The method's default plant and controller constants (SI).
pub fn default_context() -> ModelContext {
    ModelContext {
        mass_kg: 0.6,
        stiffness_n_per_m: 763.0,
        normal_force_n: 15.0,
        belt_speed_m_per_s: 0.3,
        kp_n_per_m: 763.0,
        kd_n_s_per_m: 10.7,
        x_ref_m: 0.0,
        u_max_n: 50.0,
        period_s: 1e-3,
    }
}

/// A reproducible sequence of plausible closed-loop inputs (slip velocity in [-0.5, 1] m/s,
/// errors of a few mm), from a fixed linear congruential generator.
pub fn input_sequence(n: usize) -> Vec<TickInput> {
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut unit = move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|i| {
            let v = -0.5 + 1.5 * unit();
            let e = 0.02 * (unit() - 0.5);
            let e_dot = unit() - 0.5;
            TickInput {
                time_s: i as f64 * 1e-3,
                period_s: 1e-3,
                slip_velocity_m_per_s: v,
                position_m: e,
                velocity_m_per_s: 0.3 - v,
                error_m: e,
                error_rate_m_per_s: e_dot,
                measured_friction_n: f64::NAN,
                previous_force_n: -763.0 * e,
                flags: 0,
                reserved: 0,
            }
        })
        .collect()
}

/// What the suite saw.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// Inputs evaluated in total.
    pub evaluations: usize,
    /// Largest |F| seen, N.
    pub max_abs_estimate_n: f64,
}

fn run<M: ModelUnderTest>(model: &mut M, inputs: &[TickInput]) -> Result<Vec<f64>, String> {
    inputs.iter().map(|input| model.tick(input)).collect()
}

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Runs every check on instances made by `make`. Returns every failure, not just the first.
pub fn check<M: ModelUnderTest>(
    mut make: impl FnMut() -> M,
    passive: bool,
) -> Result<Report, Vec<String>> {
    let mut failures = Vec::new();
    let mut evaluations = 0;
    let mut max_abs: f64 = 0.0;

    // Finite over the velocity range, and dissipative when passive.
    let mut model = make();
    for i in -1000..=1000 {
        let v = i as f64 * 1e-3;
        let input = TickInput {
            slip_velocity_m_per_s: v,
            velocity_m_per_s: 0.3 - v,
            period_s: 1e-3,
            measured_friction_n: f64::NAN,
            ..TickInput::default()
        };
        evaluations += 1;
        match model.tick(&input) {
            Ok(f) if !f.is_finite() => failures.push(format!("non-finite estimate {f} at v = {v}")),
            Ok(f) => {
                max_abs = max_abs.max(f.abs());
                if passive && f * v < -1e-12 {
                    failures.push(format!("passive model feeds energy in: F({v}) = {f}"));
                }
            }
            Err(e) => failures.push(format!("estimate failed at v = {v}: {e}")),
        }
    }

    let inputs = input_sequence(500);
    evaluations += 5 * inputs.len();
    let first = run(&mut make(), &inputs);
    let second = run(&mut make(), &inputs);
    match (&first, &second) {
        (Ok(a), Ok(b)) if !same_bits(a, b) => {
            failures.push("two instances given the same inputs disagree".to_owned())
        }
        (Err(e), _) | (_, Err(e)) => failures.push(format!("estimate failed: {e}")),
        _ => {}
    }

    // Reset: after a run and a reset, the same inputs give the same outputs again.
    let mut model = make();
    let before = run(&mut model, &inputs);
    let after = model.reset_model().and_then(|()| run(&mut model, &inputs));
    match (before, after) {
        (Ok(a), Ok(b)) if !same_bits(&a, &b) => {
            failures.push("reset does not restore the created state".to_owned())
        }
        (Err(e), _) | (_, Err(e)) => failures.push(format!("reset check failed: {e}")),
        _ => {}
    }

    // State round trip: a fresh instance importing the state continues identically.
    let (head, tail) = inputs.split_at(inputs.len() / 2);
    let mut original = make();
    let mut copy = make();
    let round_trip = run(&mut original, head)
        .and_then(|_| original.export())
        .and_then(|state| copy.import(&state))
        .and_then(|()| Ok((run(&mut original, tail)?, run(&mut copy, tail)?)));
    match round_trip {
        Ok((a, b)) if !same_bits(&a, &b) => failures
            .push("an instance importing exported state does not continue identically".to_owned()),
        Err(e) => failures.push(format!("state round trip failed: {e}")),
        _ => {}
    }
    if copy.import(b"\xffnot a state of any model").is_ok() {
        failures.push("import accepted bytes that are no state of this model".to_owned());
    }

    if failures.is_empty() {
        Ok(Report {
            evaluations,
            max_abs_estimate_n: max_abs,
        })
    } else {
        Err(failures)
    }
}

/// Loads the library at `path` and runs [`check`] on instances created with
/// `params_toml` through the C ABI.
#[cfg(feature = "host")]
pub fn check_library(path: &std::path::Path, params_toml: &str) -> Result<Report, Vec<String>> {
    let library = crate::host::Library::load(path).map_err(|e| vec![e.to_string()])?;
    let context = default_context();
    library
        .instantiate(params_toml, &context)
        .map_err(|e| vec![e.to_string()])?;
    let passive = library.is_passive();
    check(
        || {
            library
                .instantiate(params_toml, &context)
                .expect("created once already")
        },
        passive,
    )
}
