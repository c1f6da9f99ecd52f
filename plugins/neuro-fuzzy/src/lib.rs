//! The adaptive neuro-fuzzy friction model (method sections 4 to 6) as a tribod plugin.
//!
//! - [`dnfis`]: Gaussian rules, normalised basis functions, linear output weights.
//! - [`lyapunov`]: P from `A^T P + P A = -Q`, checked positive definite.
//! - [`mining`] and [`rulebase`]: rules mined from recorded data (`tribo-mine`) and the
//!   file they are kept in.
//!
//! Each tick the model returns `F_hat = theta^T xi(v_r)` and then updates
//! `theta <- Proj(theta + dt gamma ((z^T P b) xi - sigma_mod theta))` on the box
//! `[theta_min, theta_max]` (method section 6). Parameters (TOML, all optional):
//!
//! ```toml
//! rulebase = "rules.toml"    # initial rules and weights; else a uniform partition, theta = 0
//! rules = 13                 # without a rulebase: number of rules ...
//! v_min_m_per_s = -0.2       # ... uniformly over this range
//! v_max_m_per_s = 1.0
//! gamma = 1e4                # adaptation gain
//! q = [1e4, 1.0]             # diagonal of Q
//! theta_min_n = -15.0        # projection box (default [-F_N, F_N])
//! theta_max_n = 15.0
//! dead_zone = 0.0            # no update while |z^T P b| is below this
//! sigma_modification = 0.0   # leakage towards 0
//! law = "lyapunov"           # or "velocity-error": the ablation theta' = gamma (P b)_2 e' xi
//! adapt = true               # false freezes the weights
//! save_to = "learnt.toml"    # write the rulebase with the learnt weights when destroyed
//! ```

#![forbid(unsafe_code)]

pub mod dnfis;
pub mod lyapunov;
pub mod mining;
pub mod rulebase;

use std::path::PathBuf;

use nalgebra::DVector;
use serde::Deserialize;
use tribo_plugin_api::{FrictionModel, ModelContext, TickInput};

use crate::dnfis::Partition;
use crate::lyapunov::Lyapunov;
use crate::rulebase::Rulebase;

/// Which adaptation law runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Law {
    /// `theta' = gamma (z^T P b) xi`: drives z to zero.
    Lyapunov,
    /// The ablation `theta' = gamma (P b)_2 e' xi`: only e' goes to zero, an offset stays.
    VelocityError,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Params {
    rulebase: Option<PathBuf>,
    rules: usize,
    v_min_m_per_s: f64,
    v_max_m_per_s: f64,
    gamma: f64,
    q: [f64; 2],
    theta_min_n: Option<f64>,
    theta_max_n: Option<f64>,
    dead_zone: f64,
    sigma_modification: f64,
    law: Law,
    adapt: bool,
    save_to: Option<PathBuf>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            rulebase: None,
            rules: 13,
            v_min_m_per_s: -0.2,
            v_max_m_per_s: 1.0,
            gamma: 1e4,
            q: [1e4, 1.0],
            theta_min_n: None,
            theta_max_n: None,
            dead_zone: 0.0,
            sigma_modification: 0.0,
            law: Law::Lyapunov,
            adapt: true,
            save_to: None,
        }
    }
}

/// The exported state's format: little-endian binary, written into the host's buffer and
/// read back in place, so that a hand-over allocates nothing. A 32-byte header (`TNFS`,
/// format version 2 as `u32`, the rule count as `u32`, a zero `u32`, the input range
/// `v_min`, `v_max` as `f64`), then per rule its centre, width and weight (`f64` each).
/// (Version 1 was the TOML rulebase; rulebase files stay TOML.)
pub const STATE_FORMAT: &str = "tribo-nf-state/2";

const STATE_MAGIC: &[u8; 4] = b"TNFS";
const STATE_VERSION: u32 = 2;
const STATE_HEADER: usize = 32;
const STATE_RULE: usize = 24;

/// Bytes of the state of a model with `rules` rules.
fn state_len(rules: usize) -> usize {
    STATE_HEADER + STATE_RULE * rules
}

fn f64_at(state: &[u8], at: usize) -> f64 {
    f64::from_le_bytes(state[at..at + 8].try_into().expect("8 bytes"))
}

fn u32_at(state: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(state[at..at + 4].try_into().expect("4 bytes"))
}

/// The adaptive neuro-fuzzy friction model.
#[derive(Debug, Clone)]
pub struct NeuroFuzzy {
    partition: Partition,
    theta: DVector<f64>,
    initial: (Partition, DVector<f64>),
    xi: DVector<f64>,
    lyapunov: Lyapunov,
    gamma: f64,
    box_n: (f64, f64),
    dead_zone: f64,
    sigma_modification: f64,
    law: Law,
    adapt: bool,
    range: (f64, f64),
    save_to: Option<PathBuf>,
    warnings: Vec<String>,
}

fn check(name: &str, value: f64, ok: bool) -> Result<f64, String> {
    if value.is_finite() && ok {
        Ok(value)
    } else {
        Err(format!("parameter `{name}` = {value} is out of range"))
    }
}

impl NeuroFuzzy {
    /// The weights theta.
    pub fn theta(&self) -> &DVector<f64> {
        &self.theta
    }

    /// The rules' antecedents.
    pub fn partition(&self) -> &Partition {
        &self.partition
    }

    /// P and P b.
    pub fn lyapunov(&self) -> &Lyapunov {
        &self.lyapunov
    }

    /// `F_hat(v)` with the current weights, without adapting.
    pub fn evaluate(&self, v: f64) -> f64 {
        self.partition.basis(v).dot(&self.theta)
    }

    /// The current rules and weights as a rulebase.
    pub fn to_rulebase(&self) -> Rulebase {
        Rulebase::from_model(&self.partition, &self.theta, self.range.0, self.range.1)
    }

    fn set_model(&mut self, partition: Partition, theta: DVector<f64>) {
        self.xi = DVector::zeros(partition.len());
        self.partition = partition;
        self.theta = theta;
        self.project();
    }

    fn project(&mut self) {
        let (lo, hi) = self.box_n;
        self.theta.apply(|t| *t = t.clamp(lo, hi));
    }
}

impl FrictionModel for NeuroFuzzy {
    const NAME: &'static str = "neuro-fuzzy";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const STATE_FORMAT: &'static str = STATE_FORMAT;
    // Its weights are learnt, so nothing bounds the sign of F v.
    const PASSIVE: bool = false;
    const ADAPTIVE: bool = true;
    // The Lyapunov law's P solves A^T P + P A = -Q for the closed loop of Kp and Kd.
    const USES_GAINS: bool = true;

    fn create(params: &str, ctx: &ModelContext) -> Result<Self, String> {
        let p: Params = toml::from_str(params)
            .map_err(|e| format!("neuro-fuzzy parameters: {}", e.message()))?;
        let gamma = check("gamma", p.gamma, p.gamma >= 0.0)?;
        check("q[0]", p.q[0], p.q[0] > 0.0)?;
        check("q[1]", p.q[1], p.q[1] > 0.0)?;
        check("dead_zone", p.dead_zone, p.dead_zone >= 0.0)?;
        check(
            "sigma_modification",
            p.sigma_modification,
            p.sigma_modification >= 0.0,
        )?;
        let lo = check(
            "theta_min_n",
            p.theta_min_n.unwrap_or(-ctx.normal_force_n),
            true,
        )?;
        let hi = check(
            "theta_max_n",
            p.theta_max_n.unwrap_or(ctx.normal_force_n),
            true,
        )?;
        if lo >= hi {
            return Err(format!(
                "the projection box [theta_min_n, theta_max_n] = [{lo}, {hi}] is empty"
            ));
        }
        let lyapunov = Lyapunov::solve(
            ctx.mass_kg,
            ctx.stiffness_n_per_m,
            ctx.kp_n_per_m,
            ctx.kd_n_s_per_m,
            p.q[0],
            p.q[1],
        )
        .map_err(|e| format!("adaptation law: {e}"))?;
        let (partition, theta, range) = match &p.rulebase {
            Some(path) => {
                let rb = Rulebase::load(path)?;
                let (partition, theta) = rb.to_model();
                (
                    partition,
                    theta,
                    (rb.input.v_min_m_per_s, rb.input.v_max_m_per_s),
                )
            }
            None => {
                if p.rules < 2 || p.rules > 10_000 {
                    return Err(format!(
                        "parameter `rules` = {} must be in [2, 10000]",
                        p.rules
                    ));
                }
                check("v_min_m_per_s", p.v_min_m_per_s, true)?;
                check(
                    "v_max_m_per_s",
                    p.v_max_m_per_s,
                    p.v_max_m_per_s > p.v_min_m_per_s,
                )?;
                let partition = Partition::uniform(p.rules, p.v_min_m_per_s, p.v_max_m_per_s);
                let theta = DVector::zeros(p.rules);
                (partition, theta, (p.v_min_m_per_s, p.v_max_m_per_s))
            }
        };
        // A sane adaptation moves a weight by roughly 1e-3..1e2 N per second per mm/s of
        // velocity error; far outside, theta either stalls or runs into the box.
        let mut warnings = Vec::new();
        let rate = gamma * p.law_gain(&lyapunov) * 1e-3;
        if p.adapt && gamma > 0.0 && !(1e-4..=1e3).contains(&rate) {
            warnings.push(format!(
                "gamma (P b) = {:.3e} N/s per mm/s of error is far from the sane range [1e-4, 1e3]: the weights will {} (Q = diag({}, {}), gamma = {gamma})",
                rate,
                if rate < 1e-4 { "barely adapt" } else { "run into the projection bounds" },
                p.q[0],
                p.q[1]
            ));
        }
        let n = partition.len();
        let mut model = Self {
            initial: (partition.clone(), theta.clone()),
            partition,
            theta,
            xi: DVector::zeros(n),
            lyapunov,
            gamma,
            box_n: (lo, hi),
            dead_zone: p.dead_zone,
            sigma_modification: p.sigma_modification,
            law: p.law,
            adapt: p.adapt,
            range,
            save_to: p.save_to,
            warnings,
        };
        model.project();
        Ok(model)
    }

    fn estimate(&mut self, input: &TickInput) -> f64 {
        self.partition
            .basis_into(input.slip_velocity_m_per_s, &mut self.xi);
        let estimate = self.theta.dot(&self.xi);
        let dt = input.period_s;
        if self.adapt
            && dt > 0.0
            && dt.is_finite()
            && input.error_m.is_finite()
            && input.error_rate_m_per_s.is_finite()
        {
            let pb = self.lyapunov.pb;
            let mut s = match self.law {
                Law::Lyapunov => pb[0] * input.error_m + pb[1] * input.error_rate_m_per_s,
                Law::VelocityError => pb[1] * input.error_rate_m_per_s,
            };
            if s.abs() < self.dead_zone {
                s = 0.0;
            }
            let (lo, hi) = self.box_n;
            let (g, leak) = (dt * self.gamma, self.sigma_modification);
            for (t, x) in self.theta.iter_mut().zip(self.xi.iter()) {
                *t = (*t + g * (s * x - leak * *t)).clamp(lo, hi);
            }
        }
        estimate
    }

    fn reset(&mut self) {
        let (partition, theta) = self.initial.clone();
        self.set_model(partition, theta);
    }

    fn export_state(&self) -> Vec<u8> {
        let mut state = vec![0; state_len(self.partition.len())];
        self.export_state_into(&mut state)
            .expect("the buffer has the state's length");
        state
    }

    fn export_state_into(&self, buf: &mut [u8]) -> Result<usize, usize> {
        let rules = self.partition.len();
        let len = state_len(rules);
        let out = buf.get_mut(..len).ok_or(len)?;
        out[..4].copy_from_slice(STATE_MAGIC);
        out[4..8].copy_from_slice(&STATE_VERSION.to_le_bytes());
        out[8..12].copy_from_slice(&(rules as u32).to_le_bytes());
        out[12..16].copy_from_slice(&0u32.to_le_bytes());
        out[16..24].copy_from_slice(&self.range.0.to_le_bytes());
        out[24..32].copy_from_slice(&self.range.1.to_le_bytes());
        for l in 0..rules {
            let rule = [
                self.partition.centres[l],
                self.partition.sigmas[l],
                self.theta[l],
            ];
            for (k, value) in rule.into_iter().enumerate() {
                let at = STATE_HEADER + STATE_RULE * l + 8 * k;
                out[at..at + 8].copy_from_slice(&value.to_le_bytes());
            }
        }
        Ok(len)
    }

    fn import_state(&mut self, state: &[u8]) -> Result<(), String> {
        if state.len() < STATE_HEADER || &state[..4] != STATE_MAGIC {
            return Err(format!(
                "not a {STATE_FORMAT} state ({} bytes, no TNFS header)",
                state.len()
            ));
        }
        let version = u32_at(state, 4);
        if version != STATE_VERSION {
            return Err(format!(
                "state format version {version}, expected {STATE_VERSION}"
            ));
        }
        let rules = u32_at(state, 8) as usize;
        if rules == 0 || state.len() != state_len(rules) {
            return Err(format!(
                "the state claims {rules} rules in {} bytes, which takes {}",
                state.len(),
                state_len(rules)
            ));
        }
        let (v_min, v_max) = (f64_at(state, 16), f64_at(state, 24));
        if !(v_min.is_finite() && v_max.is_finite() && v_min < v_max) {
            return Err(format!(
                "the state's input range [{v_min}, {v_max}] is empty"
            ));
        }
        let rule = |l: usize, k: usize| f64_at(state, STATE_HEADER + STATE_RULE * l + 8 * k);
        // Every value checked before one is written: a refused state changes nothing.
        for l in 0..rules {
            let (centre, sigma, theta) = (rule(l, 0), rule(l, 1), rule(l, 2));
            if !(centre.is_finite() && theta.is_finite()) {
                return Err(format!("rules[{l}]: centre and theta must be finite"));
            }
            if !(sigma.is_finite() && sigma > 0.0) {
                return Err(format!("rules[{l}]: sigma = {sigma} must be > 0"));
            }
        }
        self.range = (v_min, v_max);
        if rules == self.partition.len() {
            // In place: the hand-over between instances of one configuration allocates
            // nothing.
            for l in 0..rules {
                self.partition.centres[l] = rule(l, 0);
                self.partition.sigmas[l] = rule(l, 1);
                self.theta[l] = rule(l, 2);
            }
            self.xi.fill(0.0);
            self.project();
        } else {
            let partition = Partition {
                centres: DVector::from_fn(rules, |l, _| rule(l, 0)),
                sigmas: DVector::from_fn(rules, |l, _| rule(l, 1)),
            };
            self.set_model(partition, DVector::from_fn(rules, |l, _| rule(l, 2)));
        }
        Ok(())
    }

    fn warnings(&self) -> Vec<String> {
        self.warnings.clone()
    }

    fn diagnostics(&self, out: &mut [f64]) -> usize {
        for (o, t) in out.iter_mut().zip(self.theta.iter()) {
            *o = *t;
        }
        self.theta.len()
    }
}

impl Params {
    /// The factor multiplying a velocity error in the law.
    fn law_gain(&self, l: &Lyapunov) -> f64 {
        l.pb[1].abs()
    }
}

impl Drop for NeuroFuzzy {
    fn drop(&mut self) {
        if let Some(path) = &self.save_to {
            // Off the real-time thread (instances are destroyed by the host's control side);
            // a failure here has no one to report to but stderr.
            if let Err(e) = std::fs::write(path, self.to_rulebase().to_toml()) {
                eprintln!(
                    "neuro-fuzzy: cannot save the learnt rulebase to {}: {e}",
                    path.display()
                );
            }
        }
    }
}

tribo_plugin_api::export_friction_model!(NeuroFuzzy);

#[cfg(test)]
mod tests {
    use super::*;
    use tribo_plugin_api::conformance;

    fn model(params: &str) -> NeuroFuzzy {
        NeuroFuzzy::create(params, &conformance::default_context()).unwrap()
    }

    #[test]
    fn passes_conformance() {
        conformance::check(|| model(""), false).unwrap();
        conformance::check(
            || model("law = \"velocity-error\"\ndead_zone = 1e-4\nsigma_modification = 0.1"),
            false,
        )
        .unwrap();
        conformance::check(|| model("adapt = false"), false).unwrap();
    }

    #[test]
    fn weights_stay_in_the_projection_box() {
        let mut m = model("gamma = 1e9\ntheta_min_n = -2.0\ntheta_max_n = 3.0");
        for input in conformance::input_sequence(2000) {
            m.estimate(&input);
            assert!(m.theta().iter().all(|t| (-2.0..=3.0).contains(t)));
        }
        assert!(
            m.theta().iter().any(|t| *t == 3.0 || *t == -2.0),
            "the gain drives theta to the bounds"
        );
        assert!(m.warnings().iter().any(|w| w.contains("projection bounds")));
    }

    #[test]
    fn frozen_weights_do_not_move() {
        let mut m = model("adapt = false");
        for input in conformance::input_sequence(100) {
            m.estimate(&input);
        }
        assert!(m.theta().iter().all(|t| *t == 0.0));
    }

    #[test]
    fn an_unstable_loop_is_refused() {
        let mut ctx = conformance::default_context();
        ctx.kd_n_s_per_m = 0.0;
        let err = NeuroFuzzy::create("", &ctx).unwrap_err();
        assert!(err.contains("not Hurwitz"), "{err}");
    }

    #[test]
    fn the_update_follows_the_law_in_sign_and_size() {
        let mut m = model("");
        let input = TickInput {
            period_s: 1e-3,
            slip_velocity_m_per_s: 0.3,
            error_m: 1e-3,
            error_rate_m_per_s: 0.0,
            ..TickInput::default()
        };
        let xi = m.partition().basis(0.3);
        m.estimate(&input);
        // A positive error means friction was underestimated: the weights rise.
        let expected = 1e-3 * 1e4 * m.lyapunov().pb[0] * 1e-3;
        for l in 0..13 {
            assert!((m.theta()[l] - expected * xi[l]).abs() < 1e-15);
        }
        assert!(m.theta()[5] > 0.0);
    }

    #[test]
    fn state_carries_rules_and_weights() {
        let mut a = model("rules = 7\nv_min_m_per_s = 0.0");
        for input in conformance::input_sequence(300) {
            a.estimate(&input);
        }
        let mut b = model("");
        b.import_state(&a.export_state()).unwrap();
        assert_eq!(b.partition().len(), 7);
        assert_eq!(b.theta(), a.theta());
        assert!(b.import_state(b"format = \"tribo-nf-state/0\"").is_err());
        // The same rule count imports in place, and continues bit-identically.
        let mut c = model("rules = 7\nv_min_m_per_s = 0.0");
        c.import_state(&a.export_state()).unwrap();
        let inputs = conformance::input_sequence(50);
        let outputs = |m: &mut NeuroFuzzy| -> Vec<u64> {
            inputs.iter().map(|i| m.estimate(i).to_bits()).collect()
        };
        assert_eq!(outputs(&mut a.clone()), outputs(&mut c));
    }

    #[test]
    fn a_bad_state_is_refused_and_changes_nothing() {
        let a = model("");
        let good = a.export_state();
        let mut b = model("");
        b.estimate(&conformance::input_sequence(1)[0]);
        let before = (b.theta().clone(), b.partition().centres.clone());
        let mut zero_sigma = good.clone();
        zero_sigma[STATE_HEADER + 8..STATE_HEADER + 16].copy_from_slice(&0.0f64.to_le_bytes());
        let mut wrong_count = good.clone();
        wrong_count[8..12].copy_from_slice(&99u32.to_le_bytes());
        for (state, why) in [
            (&good[..good.len() - 1], "takes"),
            (&zero_sigma[..], "sigma = 0 must be > 0"),
            (&wrong_count[..], "claims 99 rules"),
            (&b"TNFS"[..], "no TNFS header"),
        ] {
            let err = b.import_state(state).unwrap_err();
            assert!(err.contains(why), "{why}: {err}");
            assert_eq!((b.theta().clone(), b.partition().centres.clone()), before);
        }
        // Too small a buffer: the length needed, nothing written.
        let mut short = [0u8; 8];
        assert_eq!(a.export_state_into(&mut short), Err(good.len()));
    }
}
