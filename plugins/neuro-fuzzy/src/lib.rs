//! The adaptive neuro-fuzzy friction model (method sections 4 to 6) as a tribod plugin.
//!
//! - [`dnfis`]: Gaussian rules, normalised basis functions, linear output weights.
//! - [`lyapunov`]: P from `A^T P + P A = -Q`, checked positive definite.
//! - [`law`]: the prediction error and the memory of the composite law.
//! - [`mining`] and [`rulebase`]: rules mined from recorded data (`tribo-mine`) and the
//!   file they are kept in.
//!
//! Each tick the model returns `F_hat = theta^T xi(v_r)` and then updates the weights by
//! one of three laws, projected on the box `[theta_min, theta_max]`:
//!
//! ```text
//! composite (default):  theta' = gamma s xi + gamma_p eps xi_f + kappa (r - R theta)
//! lyapunov (the paper): theta' = gamma s xi
//! velocity-error:       theta' = gamma (P b)_2 e' xi      (the ablation)
//! ```
//!
//! with `s = (P b)^T z` (method section 6), `eps = F_f - theta^T xi_f` the filtered
//! prediction error of the friction force and `R`, `r` its memory (see [`law`]; the
//! Lyapunov argument of each law is in `docs/neuro-fuzzy.md`). `sigma_modification` adds
//! `-gamma sigma theta` to each. Parameters (TOML, all optional):
//!
//! ```toml
//! rulebase = "rules.toml"    # initial rules and weights; else a uniform partition, theta = 0
//! rules = 13                 # without a rulebase: number of rules ...
//! v_min_m_per_s = -0.2       # ... uniformly over this range
//! v_max_m_per_s = 1.0
//! law = "composite"          # or "lyapunov" (the paper's), or "velocity-error"
//! gamma = 10.0               # tracking gain (default 10 for composite, 1e4 for the others)
//! q = [1e4, 1.0]             # diagonal of Q
//! prediction_gain = 100.0    # composite: gamma_p, 1/s
//! memory_gain = 100.0        # composite: kappa_0, 1/s^2 (0: no memory)
//! memory_forgetting_per_s = 0.01   # composite: the memory's forgetting rate lambda
//! observer_cutoff_hz = 20.0  # composite: the prediction filter's cutoff
//! stick_threshold_m_per_s = 0.02   # composite: no prediction while |v_r| is below this
//!                                  # (nor for two ticks after the belt's speed jumps by more)
//! memory_max_rate_m_per_s = 0.005  # composite: the memory takes only samples with |e'| below
//! theta_min_n = -15.0        # projection box (default [-F_N, F_N])
//! theta_max_n = 15.0
//! dead_zone = 0.0            # no tracking update while |z^T P b| is below this
//! sigma_modification = 0.0   # leakage towards 0
//! adapt = true               # false freezes the weights
//! ```
//!
//! The model never writes a file. `tribod` keeps a `save_to = "learnt.toml"` of these
//! parameters to itself: it writes the rulebase with the learnt weights there when the
//! instance retires (see the daemon's `files` module). `rulebase` reaches the model as the
//! absolute path of a file in the rig's `[paths] models`.

#![forbid(unsafe_code)]

pub mod dnfis;
pub mod law;
pub mod lyapunov;
pub mod mining;
pub mod rulebase;

use std::path::PathBuf;

use nalgebra::DVector;
use serde::Deserialize;
use tribo_plugin_api::abi::tick_flags;
use tribo_plugin_api::{FrictionModel, ModelContext, TickInput};

use crate::dnfis::Partition;
use crate::law::{Memory, Prediction};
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
    /// `theta' = gamma (z^T P b) xi + gamma_p eps xi_f`: the tracking term plus the
    /// filtered prediction error of the friction force (measured or observed), see [`law`].
    Composite,
}

impl Law {
    /// The adaptation gain gamma when the parameters name none.
    fn default_gamma(self) -> f64 {
        match self {
            Self::Lyapunov | Self::VelocityError => 1e4,
            Self::Composite => COMPOSITE_GAMMA,
        }
    }
}

/// The composite law's default tracking gain, a thousandth of the paper's: the tracking
/// error of a start-up transient then barely moves the mined weights, and the prediction
/// term, which a transient does not mislead, does the learning.
pub const COMPOSITE_GAMMA: f64 = 10.0;

/// The most values the composite law's memory holds: `r` and the band of `R`,
/// `2 + M (2b + 2)` for a band of half-width `b` (see [`law::Memory`]). 65 536 values are
/// 512 KiB and about as many multiply-adds a tick: 3 640 rules ordered by centre, or 181
/// rules that all overlap.
pub const MEMORY_MAX_VALUES: usize = 65_536;

/// Above this many multiply-adds a tick for the memory, `create` warns.
const MEMORY_WARN_VALUES: usize = 8_192;

/// The memory a composite law with memory keeps for `partition` on `range`: its reach,
/// or why it is too large.
fn memory_reach(partition: &Partition, range: (f64, f64)) -> Result<usize, String> {
    let (rules, reach) = (partition.len(), partition.reach(range.0, range.1));
    let values = Memory::values_for(rules, reach);
    if values > MEMORY_MAX_VALUES {
        return Err(format!(
            "law \"composite\" keeps a memory of {values} values for these {rules} rules (each reaching {reach} neighbours), more than {MEMORY_MAX_VALUES} (set memory_gain = 0, or law = \"lyapunov\")"
        ));
    }
    Ok(reach)
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Params {
    rulebase: Option<PathBuf>,
    rules: usize,
    v_min_m_per_s: f64,
    v_max_m_per_s: f64,
    gamma: Option<f64>,
    q: [f64; 2],
    prediction_gain: f64,
    memory_gain: f64,
    memory_forgetting_per_s: f64,
    observer_cutoff_hz: f64,
    stick_threshold_m_per_s: f64,
    memory_max_rate_m_per_s: f64,
    theta_min_n: Option<f64>,
    theta_max_n: Option<f64>,
    dead_zone: f64,
    sigma_modification: f64,
    law: Law,
    adapt: bool,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            rulebase: None,
            rules: 13,
            v_min_m_per_s: -0.2,
            v_max_m_per_s: 1.0,
            gamma: None,
            q: [1e4, 1.0],
            prediction_gain: 100.0,
            memory_gain: 100.0,
            memory_forgetting_per_s: 0.01,
            observer_cutoff_hz: 20.0,
            stick_threshold_m_per_s: 0.02,
            memory_max_rate_m_per_s: 0.005,
            theta_min_n: None,
            theta_max_n: None,
            dead_zone: 0.0,
            sigma_modification: 0.0,
            law: Law::Composite,
            adapt: true,
        }
    }
}

/// The exported state's format: little-endian binary, written into the host's buffer and
/// read back in place, so that a hand-over allocates nothing. A 32-byte header (`TNFS`,
/// format version 5 as `u32`, the rule count M as `u32`, the count L of learning values as
/// `u32`, the input range `v_min`, `v_max` as `f64`), then per rule its centre, width and
/// weight (`f64` each), then L `f64`: the composite law's filters and memory (L = 0 for
/// the other laws; the memory is `r` and the band of `R`, see [`law::Memory::write`]).
/// Version 4's filters had no belt speed and no settling ticks: its rules and weights are
/// taken, its filters and memory start afresh. Version 3 held the whole M x M matrix `R`;
/// version 2 had no learning values; version 1 was the TOML rulebase (rulebase files stay
/// TOML).
pub const STATE_FORMAT: &str = "tribo-nf-state/5";

const STATE_MAGIC: &[u8; 4] = b"TNFS";
const STATE_VERSION: u32 = 5;
/// The oldest version whose rules and weights are still read.
const STATE_VERSION_RULES: u32 = 4;
const STATE_HEADER: usize = 32;
const STATE_RULE: usize = 24;

/// Bytes of the state of a model with `rules` rules and `learning` learning values.
fn state_len(rules: usize, learning: usize) -> usize {
    STATE_HEADER + STATE_RULE * rules + 8 * learning
}

fn f64_at(state: &[u8], at: usize) -> f64 {
    f64::from_le_bytes(state[at..at + 8].try_into().expect("8 bytes"))
}

/// Value `k` (centre, width, weight) of rule `l` in a state whose header was read.
fn rule_at(state: &[u8], l: usize, k: usize) -> f64 {
    f64_at(state, STATE_HEADER + STATE_RULE * l + 8 * k)
}

fn u32_at(state: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(state[at..at + 4].try_into().expect("4 bytes"))
}

/// A state's header, checked, with every rule checked too.
struct Header {
    version: u32,
    rules: usize,
    learning: usize,
    range: (f64, f64),
}

impl Header {
    /// Reads and checks `state`'s header and rules (not its learning values).
    fn read(state: &[u8]) -> Result<Self, String> {
        if state.len() < STATE_HEADER || &state[..4] != STATE_MAGIC {
            return Err(format!(
                "not a {STATE_FORMAT} state ({} bytes, no TNFS header)",
                state.len()
            ));
        }
        let version = u32_at(state, 4);
        if !(STATE_VERSION_RULES..=STATE_VERSION).contains(&version) {
            return Err(format!(
                "state format version {version}, expected {STATE_VERSION_RULES} to {STATE_VERSION}"
            ));
        }
        let rules = u32_at(state, 8) as usize;
        let learning = u32_at(state, 12) as usize;
        if rules == 0 || state.len() != state_len(rules, learning) {
            return Err(format!(
                "the state claims {rules} rules and {learning} learning values in {} bytes, which takes {}",
                state.len(),
                state_len(rules, learning)
            ));
        }
        let (v_min, v_max) = (f64_at(state, 16), f64_at(state, 24));
        if !(v_min.is_finite() && v_max.is_finite() && v_min < v_max) {
            return Err(format!(
                "the state's input range [{v_min}, {v_max}] is empty"
            ));
        }
        let rule = |l: usize, k: usize| rule_at(state, l, k);
        for l in 0..rules {
            let (centre, sigma, theta) = (rule(l, 0), rule(l, 1), rule(l, 2));
            if !(centre.is_finite() && theta.is_finite()) {
                return Err(format!("rules[{l}]: centre and theta must be finite"));
            }
            if !(sigma.is_finite() && sigma > 0.0) {
                return Err(format!("rules[{l}]: sigma = {sigma} must be > 0"));
            }
        }
        Ok(Self {
            version,
            rules,
            learning,
            range: (v_min, v_max),
        })
    }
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
    prediction_gain: f64,
    memory_gain: f64,
    prediction: Prediction,
    memory: Memory,
    box_n: (f64, f64),
    dead_zone: f64,
    sigma_modification: f64,
    law: Law,
    adapt: bool,
    range: (f64, f64),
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
        self.prediction.restart(partition.len(), self.range);
        if self.memory_gain > 0.0 {
            let reach = partition.reach(self.range.0, self.range.1);
            self.memory.restart(partition.len(), reach);
        }
        self.partition = partition;
        self.theta = theta;
        self.project();
    }

    /// How many learning values the state carries.
    fn learning_values(&self) -> usize {
        if self.law == Law::Composite {
            self.prediction.state_values() + self.memory.state_values()
        } else {
            0
        }
    }

    fn project(&mut self) {
        let (lo, hi) = self.box_n;
        self.theta.apply(|t| *t = t.clamp(lo, hi));
    }
}

/// A model's rules: the fuzzy sets, their weights, and the speed range they cover.
type Rules = (Partition, DVector<f64>, (f64, f64));

impl Params {
    /// Every parameter in its range: the adaptation gain and the projection box.
    fn checked(&self, ctx: &ModelContext) -> Result<(f64, (f64, f64)), String> {
        let gamma = self.gamma.unwrap_or(self.law.default_gamma());
        let gamma = check("gamma", gamma, gamma >= 0.0)?;
        check(
            "prediction_gain",
            self.prediction_gain,
            self.prediction_gain >= 0.0,
        )?;
        check("memory_gain", self.memory_gain, self.memory_gain >= 0.0)?;
        check(
            "memory_max_rate_m_per_s",
            self.memory_max_rate_m_per_s,
            self.memory_max_rate_m_per_s > 0.0,
        )?;
        check(
            "memory_forgetting_per_s",
            self.memory_forgetting_per_s,
            self.memory_forgetting_per_s >= 0.0,
        )?;
        check(
            "observer_cutoff_hz",
            self.observer_cutoff_hz,
            self.observer_cutoff_hz > 0.0,
        )?;
        check(
            "stick_threshold_m_per_s",
            self.stick_threshold_m_per_s,
            self.stick_threshold_m_per_s >= 0.0,
        )?;
        check("q[0]", self.q[0], self.q[0] > 0.0)?;
        check("q[1]", self.q[1], self.q[1] > 0.0)?;
        check("dead_zone", self.dead_zone, self.dead_zone >= 0.0)?;
        check(
            "sigma_modification",
            self.sigma_modification,
            self.sigma_modification >= 0.0,
        )?;
        let lo = check(
            "theta_min_n",
            self.theta_min_n.unwrap_or(-ctx.normal_force_n),
            true,
        )?;
        let hi = check(
            "theta_max_n",
            self.theta_max_n.unwrap_or(ctx.normal_force_n),
            true,
        )?;
        if lo >= hi {
            return Err(format!(
                "the projection box [theta_min_n, theta_max_n] = [{lo}, {hi}] is empty"
            ));
        }
        Ok((gamma, (lo, hi)))
    }

    /// The rules to start from: the rulebase file's, or `rules` uniform sets over
    /// [v_min, v_max] with zero weights; and the range they cover.
    fn initial_rules(&self) -> Result<Rules, String> {
        match &self.rulebase {
            Some(path) => {
                let rb = Rulebase::load(path)?;
                let (partition, theta) = rb.to_model();
                Ok((
                    partition,
                    theta,
                    (rb.input.v_min_m_per_s, rb.input.v_max_m_per_s),
                ))
            }
            None => {
                if self.rules < 2 || self.rules > 10_000 {
                    return Err(format!(
                        "parameter `rules` = {} must be in [2, 10000]",
                        self.rules
                    ));
                }
                check("v_min_m_per_s", self.v_min_m_per_s, true)?;
                check(
                    "v_max_m_per_s",
                    self.v_max_m_per_s,
                    self.v_max_m_per_s > self.v_min_m_per_s,
                )?;
                let partition =
                    Partition::uniform(self.rules, self.v_min_m_per_s, self.v_max_m_per_s);
                let theta = DVector::zeros(self.rules);
                Ok((partition, theta, (self.v_min_m_per_s, self.v_max_m_per_s)))
            }
        }
    }

    /// A warning when the adaptation is far from a sane rate: roughly 1e-3..1e2 N per
    /// second per mm/s of velocity error; far outside, theta either stalls or runs into
    /// the box.
    fn rate_warning(&self, gamma: f64, lyapunov: &Lyapunov) -> Option<String> {
        let rate = gamma * self.law_gain(lyapunov) * 1e-3;
        (self.adapt && gamma > 0.0 && !(1e-4..=1e3).contains(&rate)).then(|| {
            format!(
                "gamma (P b) = {:.3e} N/s per mm/s of error is far from the sane range [1e-4, 1e3]: the weights will {} (Q = diag({}, {}), gamma = {gamma})",
                rate,
                if rate < 1e-4 { "barely adapt" } else { "run into the projection bounds" },
                self.q[0],
                self.q[1]
            )
        })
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
    // A state renders as the rulebase file `rulebase =` loads.
    const RENDERS_STATE: bool = true;

    fn create(params: &str, ctx: &ModelContext) -> Result<Self, String> {
        let p: Params = toml::from_str(params)
            .map_err(|e| format!("neuro-fuzzy parameters: {}", e.message()))?;
        let (gamma, (lo, hi)) = p.checked(ctx)?;
        let lyapunov = Lyapunov::solve(
            ctx.mass_kg,
            ctx.stiffness_n_per_m,
            ctx.kp_n_per_m,
            ctx.kd_n_s_per_m,
            p.q[0],
            p.q[1],
        )
        .map_err(|e| format!("adaptation law: {e}"))?;
        let (partition, theta, range) = p.initial_rules()?;
        let mut warnings = Vec::new();
        warnings.extend(p.rate_warning(gamma, &lyapunov));
        let n = partition.len();
        let memory = match p.law {
            Law::Composite if p.memory_gain > 0.0 => {
                let reach = memory_reach(&partition, range)?;
                Memory::new(n, reach, p.memory_forgetting_per_s)
            }
            _ => Memory::new(0, 0, p.memory_forgetting_per_s),
        };
        if memory.state_values() > MEMORY_WARN_VALUES {
            warnings.push(format!(
                "law \"composite\" with {n} rules reaching {} neighbours each: its memory costs {} multiply-adds per tick; memory_gain = 0 drops it",
                memory.reach(),
                memory.state_values()
            ));
        }
        let prediction = Prediction::new(
            ctx,
            n,
            p.observer_cutoff_hz,
            p.stick_threshold_m_per_s,
            p.memory_max_rate_m_per_s,
            range,
            // Twice the largest weight the box allows: a reading beyond it (a sensor's
            // glitch, a stall's difference quotient) is no friction the rules could learn.
            2.0 * lo.abs().max(hi.abs()),
        );
        let mut model = Self {
            initial: (partition.clone(), theta.clone()),
            partition,
            theta,
            xi: DVector::zeros(n),
            lyapunov,
            gamma,
            prediction_gain: if p.law == Law::Composite {
                p.prediction_gain
            } else {
                0.0
            },
            memory_gain: if memory.rules() > 0 {
                p.memory_gain
            } else {
                0.0
            },
            prediction,
            memory,
            box_n: (lo, hi),
            dead_zone: p.dead_zone,
            sigma_modification: p.sigma_modification,
            law: p.law,
            adapt: p.adapt,
            range,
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
        if !(self.adapt
            && dt > 0.0
            && dt.is_finite()
            && input.error_m.is_finite()
            && input.error_rate_m_per_s.is_finite())
        {
            return estimate;
        }
        // Held by the host: the prediction filters run on (so that they are current when
        // learning resumes); the weights and the memory stay as they are.
        let learn = input.flags & tick_flags::HOLD_ADAPTATION == 0;
        if learn {
            let pb = self.lyapunov.pb;
            let mut s = match self.law {
                Law::Lyapunov | Law::Composite => {
                    pb[0] * input.error_m + pb[1] * input.error_rate_m_per_s
                }
                Law::VelocityError => pb[1] * input.error_rate_m_per_s,
            };
            if s.abs() < self.dead_zone {
                s = 0.0;
            }
            let (g, leak) = (dt * self.gamma, self.sigma_modification);
            for (t, x) in self.theta.iter_mut().zip(self.xi.iter()) {
                *t += g * (s * x - leak * *t);
            }
        }
        if self.law == Law::Composite {
            let sample = self.prediction.update(input, &self.xi);
            if learn && let Some(f) = sample {
                let eps = f.force_f - self.theta.dot(f.xi_f);
                self.theta
                    .axpy(dt * self.prediction_gain * eps, f.xi_f, 1.0);
            }
            if learn && self.memory_gain > 0.0 {
                let steady = sample.filter(|f| f.quasi_static);
                self.memory.advance(dt, steady.map(|f| (f.xi_f, f.force_f)));
                // kappa(t) = kappa_0 / max(1, kappa_0 dt trace R) keeps the discrete
                // step stable as R grows (trace R bounds its largest eigenvalue).
                let kappa =
                    self.memory_gain / (self.memory_gain * dt * self.memory.trace()).max(1.0);
                let gradient = self.memory.gradient(&self.theta);
                self.theta.axpy(dt * kappa, gradient, 1.0);
            }
        }
        if learn {
            self.project();
        }
        estimate
    }

    fn reset(&mut self) {
        let (partition, theta) = self.initial.clone();
        self.set_model(partition, theta);
    }

    fn export_state(&self) -> Vec<u8> {
        let mut state = vec![0; state_len(self.partition.len(), self.learning_values())];
        self.export_state_into(&mut state)
            .expect("the buffer has the state's length");
        state
    }

    fn export_state_into(&self, buf: &mut [u8]) -> Result<usize, usize> {
        let rules = self.partition.len();
        let learning = self.learning_values();
        let len = state_len(rules, learning);
        let out = buf.get_mut(..len).ok_or(len)?;
        out[..4].copy_from_slice(STATE_MAGIC);
        out[4..8].copy_from_slice(&STATE_VERSION.to_le_bytes());
        out[8..12].copy_from_slice(&(rules as u32).to_le_bytes());
        out[12..16].copy_from_slice(&(learning as u32).to_le_bytes());
        out[16..24].copy_from_slice(&self.range.0.to_le_bytes());
        out[24..32].copy_from_slice(&self.range.1.to_le_bytes());
        let mut at = STATE_HEADER;
        let mut put = |value: f64| {
            out[at..at + 8].copy_from_slice(&value.to_le_bytes());
            at += 8;
        };
        for l in 0..rules {
            put(self.partition.centres[l]);
            put(self.partition.sigmas[l]);
            put(self.theta[l]);
        }
        if learning > 0 {
            self.prediction.write(&mut put);
            self.memory.write(&mut put);
        }
        Ok(len)
    }

    fn import_state(&mut self, state: &[u8]) -> Result<(), String> {
        let Header {
            version,
            rules,
            learning,
            range: (v_min, v_max),
        } = Header::read(state)?;
        let rule = |l: usize, k: usize| rule_at(state, l, k);
        let learnt = STATE_HEADER + STATE_RULE * rules;
        let value = |i: usize| f64_at(state, learnt + 8 * i);
        // The filters and memory carry over between instances that keep the same kind
        // (a composite law with or without memory, for this many rules); otherwise they
        // start afresh and only the rules and weights carry over.
        let filters = Prediction::HEAD + 2 * rules;
        let carried = version == STATE_VERSION
            && self.law == Law::Composite
            && rules == self.partition.len()
            && learning == filters + self.memory.state_values();
        if carried {
            if let Some(i) = (0..filters).find(|i| !value(*i).is_finite()) {
                return Err(format!("the filters' value {i} is {}", value(i)));
            }
            self.memory.check(|i| value(filters + i))?;
        }
        if rules == self.partition.len() {
            self.range = (v_min, v_max);
            // In place: the hand-over between instances of one configuration allocates
            // nothing.
            for l in 0..rules {
                self.partition.centres[l] = rule(l, 0);
                self.partition.sigmas[l] = rule(l, 1);
                self.theta[l] = rule(l, 2);
            }
            self.xi.fill(0.0);
            self.prediction.restart(rules, self.range);
            self.memory
                .restart(self.memory.rules(), self.memory.reach());
            if carried {
                let mut i = 0;
                let mut take = || {
                    i += 1;
                    value(i - 1)
                };
                self.prediction.read(&mut take);
                self.memory.read(&mut take);
            }
            self.project();
        } else {
            let partition = Partition {
                centres: DVector::from_fn(rules, |l, _| rule(l, 0)),
                sigmas: DVector::from_fn(rules, |l, _| rule(l, 1)),
            };
            if self.memory_gain > 0.0 {
                memory_reach(&partition, (v_min, v_max))
                    .map_err(|e| format!("the state's rules: {e}"))?;
            }
            self.range = (v_min, v_max);
            self.set_model(partition, DVector::from_fn(rules, |l, _| rule(l, 2)));
        }
        Ok(())
    }

    fn warnings(&self) -> Vec<String> {
        self.warnings.clone()
    }

    fn render_state(state: &[u8]) -> Result<String, String> {
        let header = Header::read(state)?;
        let rule = |l: usize, k: usize| rule_at(state, l, k);
        let partition = Partition {
            centres: DVector::from_fn(header.rules, |l, _| rule(l, 0)),
            sigmas: DVector::from_fn(header.rules, |l, _| rule(l, 1)),
        };
        let theta = DVector::from_fn(header.rules, |l, _| rule(l, 2));
        let (v_min, v_max) = header.range;
        Ok(Rulebase::from_model(&partition, &theta, v_min, v_max).to_toml())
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
        let mut m = model("law = \"lyapunov\"");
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

    /// A sample at slip velocity `v` with the given errors and force-sensor reading.
    fn sample(v: f64, error_m: f64, force_n: f64) -> TickInput {
        TickInput {
            period_s: 1e-3,
            slip_velocity_m_per_s: v,
            position_m: error_m,
            error_m,
            measured_friction_n: force_n,
            ..TickInput::default()
        }
    }

    #[test]
    fn the_prediction_term_learns_the_measured_force_without_a_tracking_error() {
        let mut composite = model("gamma = 0.0");
        let mut paper = model("law = \"lyapunov\"");
        for _ in 0..2000 {
            composite.estimate(&sample(0.3, 0.0, 4.0));
            paper.estimate(&sample(0.3, 0.0, 4.0));
        }
        assert!(
            (composite.evaluate(0.3) - 4.0).abs() < 1e-6,
            "{}",
            composite.evaluate(0.3)
        );
        // The paper's law sees no error, so it learns nothing.
        assert_eq!(paper.evaluate(0.3), 0.0);
    }

    #[test]
    fn rules_that_predict_the_force_are_kept_however_large_the_tracking_error() {
        let exact = |v: f64| 3.75 + 2.25 * (-v / 0.1).exp();
        let params = "gamma = 0.0\nv_min_m_per_s = 0.05";
        let mut m = model(params);
        let theta = m.partition().best_weights(exact, 0.05, 1.0, 200);
        m.theta.copy_from(&theta);
        // A transient: errors of 20 mm, the slip velocity swinging across the range, and a
        // sensor that reads what the rules predict.
        for n in 0..3000 {
            let v = 0.5 + 0.45 * (n as f64 * 0.05).sin();
            let reading = m.evaluate(v);
            m.estimate(&sample(v, 0.02 * (n as f64 * 0.05).cos(), reading));
        }
        let moved = (m.theta() - &theta).amax();
        assert!(moved < 1e-9, "the weights moved by {moved} N");
        // The paper's law, on the same transient, moves them a long way.
        let mut paper = model("law = \"lyapunov\"\nv_min_m_per_s = 0.05");
        paper.theta.copy_from(&theta);
        for n in 0..3000 {
            let v = 0.5 + 0.45 * (n as f64 * 0.05).sin();
            paper.estimate(&sample(v, 0.02 * (n as f64 * 0.05).cos(), f64::NAN));
        }
        assert!((paper.theta() - &theta).amax() > 0.1);
    }

    #[test]
    fn the_memory_keeps_a_visited_point_fitted_after_the_loop_moved_on() {
        // Fit F = 5 N at 0.2 m/s, then F = 4 N at 0.4 m/s for a long time: the neighbours
        // overlap, so the instantaneous term alone drags the first point with the second.
        let error_at_first = |params: &str| {
            let mut m = model(params);
            for n in 0..40_000 {
                let (v, f) = if n < 10_000 { (0.2, 5.0) } else { (0.4, 4.0) };
                m.estimate(&sample(v, 0.0, f));
            }
            (m.evaluate(0.2) - 5.0).abs()
        };
        let with_memory = error_at_first("gamma = 0.0");
        let without = error_at_first("gamma = 0.0\nmemory_gain = 0.0");
        assert!(with_memory < 0.01, "with memory {with_memory} N off");
        assert!(
            without > 5.0 * with_memory,
            "without memory {without} N off"
        );
    }

    #[test]
    fn stick_and_out_of_range_samples_teach_nothing() {
        let mut m = model("gamma = 0.0\nv_min_m_per_s = 0.05");
        for v in [0.0, 0.01, -0.3, 1.5] {
            for _ in 0..500 {
                m.estimate(&sample(v, 0.0, 6.0));
            }
        }
        assert!(m.theta().iter().all(|t| *t == 0.0), "{}", m.theta());
    }

    /// Closed loop at the defaults, from the method's initial state, on a friction the
    /// rules represent exactly (`F = theta*^T xi(v_r)`, so `w = 0`), integrated with RK4
    /// in ten sub-steps per period; returns V at every tick.
    fn lyapunov_v_along_a_transient(params: &str, force_sensor: bool) -> Vec<f64> {
        let ctx = conformance::default_context();
        let mut m = model(params);
        let stribeck = |v: f64| v.signum() * (3.75 + 2.25 * (-v.abs() / 0.1).exp());
        let theta_star = m.partition().best_weights(stribeck, -0.2, 1.0, 400);
        let partition = m.partition().clone();
        let friction = |v: f64| partition.basis(v).dot(&theta_star);
        let (mass, k, belt, dt) = (ctx.mass_kg, ctx.stiffness_n_per_m, 0.3, 1e-3);
        let gamma = m.gamma;
        let (mut x, mut v) = (-0.02, 0.02);
        let mut previous_force_n = f64::NAN;
        let mut values = Vec::new();
        for n in 0..5000 {
            let input = TickInput {
                time_s: n as f64 * dt,
                period_s: dt,
                slip_velocity_m_per_s: belt - v,
                position_m: x,
                velocity_m_per_s: v,
                error_m: x,
                error_rate_m_per_s: v,
                measured_friction_n: if force_sensor {
                    friction(belt - v)
                } else {
                    f64::NAN
                },
                previous_force_n,
                ..TickInput::default()
            };
            let estimate = m.estimate(&input);
            let u = (-ctx.kp_n_per_m * x - ctx.kd_n_s_per_m * v - estimate).clamp(-50.0, 50.0);
            previous_force_n = u;
            let accel = |x: f64, v: f64| (friction(belt - v) - k * x + u) / mass;
            let h = dt / 10.0;
            for _ in 0..10 {
                let (k1x, k1v) = (v, accel(x, v));
                let (k2x, k2v) = (
                    v + 0.5 * h * k1v,
                    accel(x + 0.5 * h * k1x, v + 0.5 * h * k1v),
                );
                let (k3x, k3v) = (
                    v + 0.5 * h * k2v,
                    accel(x + 0.5 * h * k2x, v + 0.5 * h * k2v),
                );
                let (k4x, k4v) = (v + h * k3v, accel(x + h * k3x, v + h * k3v));
                x += h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x);
                v += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
            }
            values.push(
                m.lyapunov()
                    .v(x, v, m.theta().as_slice(), theta_star.as_slice(), gamma),
            );
        }
        values
    }

    #[test]
    fn v_never_grows_under_the_composite_law_when_the_rules_can_represent_the_friction() {
        for (params, sensor) in [("", true), ("", false), ("memory_gain = 0.0", true)] {
            let values = lyapunov_v_along_a_transient(params, sensor);
            let worst = values
                .windows(2)
                .map(|w| (w[1] - w[0]) / w[0])
                .fold(f64::MIN, f64::max);
            assert!(
                worst < 1e-9,
                "{params:?}, force sensor {sensor}: V rose by a fraction {worst:e}"
            );
            assert!(
                values.last().unwrap() < &(0.5 * values[0]),
                "{params:?}: V barely fell"
            );
        }
    }

    #[test]
    fn a_held_tick_learns_nothing_and_learning_resumes_after_it() {
        for law in ["composite", "lyapunov"] {
            let mut m = model(&format!("law = {law:?}"));
            let held = TickInput {
                flags: tick_flags::HOLD_ADAPTATION,
                ..sample(0.3, 1e-3, 4.0)
            };
            for _ in 0..500 {
                m.estimate(&held);
            }
            assert!(m.theta().iter().all(|t| *t == 0.0), "{law}: {}", m.theta());
            m.estimate(&sample(0.3, 1e-3, 4.0));
            assert!(
                m.theta().iter().any(|t| *t > 0.0),
                "{law}: learning resumes"
            );
        }
    }

    #[test]
    fn a_state_renders_as_the_rulebase_it_holds() {
        let mut m = model("rules = 5\nv_min_m_per_s = 0.05");
        for input in conformance::input_sequence(200) {
            m.estimate(&input);
        }
        let text = NeuroFuzzy::render_state(&m.export_state()).unwrap();
        let rulebase: Rulebase = Rulebase::from_toml(&text).unwrap();
        let (partition, theta) = rulebase.to_model();
        assert_eq!(&theta, m.theta());
        assert_eq!(partition, *m.partition());
        let err = NeuroFuzzy::render_state(b"TNFS").unwrap_err();
        assert!(err.contains("no TNFS header"), "{err}");
    }

    #[test]
    fn without_a_force_sensor_the_friction_comes_from_the_commanded_force() {
        // The block held still at x = 1 mm while the belt slides under it at 0.3 m/s: the
        // friction is k x - u, with u the force the host commanded.
        let held = |previous_force_n: f64| TickInput {
            period_s: 1e-3,
            slip_velocity_m_per_s: 0.3,
            position_m: 1e-3,
            measured_friction_n: f64::NAN,
            previous_force_n,
            ..TickInput::default()
        };
        let mut m = model("gamma = 0.0");
        for _ in 0..3000 {
            m.estimate(&held(-3.237));
        }
        let friction = 763.0 * 1e-3 + 3.237;
        assert!(
            (m.evaluate(0.3) - friction).abs() < 1e-3,
            "{}",
            m.evaluate(0.3)
        );
        // A period the host did not command teaches nothing.
        let mut blind = model("gamma = 0.0");
        for _ in 0..3000 {
            blind.estimate(&held(f64::NAN));
        }
        assert!(blind.theta().iter().all(|t| *t == 0.0), "{}", blind.theta());
    }

    #[test]
    fn a_force_reading_beyond_the_box_teaches_nothing() {
        let mut m = model("gamma = 0.0");
        for reading in [1e300, -31.0, f64::INFINITY] {
            for _ in 0..500 {
                m.estimate(&sample(0.3, 0.0, reading));
            }
        }
        assert!(m.theta().iter().all(|t| *t == 0.0), "{}", m.theta());
        for _ in 0..500 {
            m.estimate(&sample(0.3, 0.0, 29.0));
        }
        assert!(
            m.evaluate(0.3) > 1.0,
            "a large but plausible force is learnt"
        );
    }

    #[test]
    fn the_two_ticks_from_a_belt_jump_teach_nothing() {
        // A friction with dynamics reads tens of newtons at a jump of the belt (LuGre's
        // bristles); the block's velocity is 0 here, so the slip velocity is the belt's.
        let mut m = model("gamma = 0.0\nmemory_gain = 0.0");
        for _ in 0..500 {
            m.estimate(&sample(0.3, 0.0, 4.0));
        }
        let before = m.theta().clone();
        m.estimate(&sample(0.6, 0.0, -25.0));
        m.estimate(&sample(0.6, 0.0, -20.0));
        assert_eq!(
            m.theta(),
            &before,
            "the jump's readings are no samples of the curve"
        );
        for _ in 0..500 {
            m.estimate(&sample(0.6, 0.0, 3.5));
        }
        assert!(
            (m.evaluate(0.6) - 3.5).abs() < 0.1,
            "learning resumes after the jump: {}",
            m.evaluate(0.6)
        );
        // The same readings at a belt that did not jump are learnt.
        let mut steady = model("gamma = 0.0\nmemory_gain = 0.0");
        for _ in 0..500 {
            steady.estimate(&sample(0.6, 0.0, 3.5));
        }
        let before = steady.theta().clone();
        steady.estimate(&sample(0.6, 0.0, -25.0));
        assert_ne!(steady.theta(), &before);
    }

    #[test]
    fn a_version_4_state_gives_its_rules_and_weights_and_its_filters_start_afresh() {
        let mut a = model("rules = 7\nv_min_m_per_s = 0.0");
        for input in conformance::input_sequence(300) {
            a.estimate(&input);
        }
        // Version 4: the same rules, its filters two values shorter (no belt speed, no
        // settling ticks).
        let v5 = a.export_state();
        let rules_end = STATE_HEADER + STATE_RULE * 7;
        let learning = u32_at(&v5, 12) as usize - 2;
        let mut v4 = v5[..rules_end].to_vec();
        v4[4..8].copy_from_slice(&4u32.to_le_bytes());
        v4[12..16].copy_from_slice(&(learning as u32).to_le_bytes());
        v4.extend(std::iter::repeat_n(0u8, 8 * learning));
        let mut b = model("rules = 7\nv_min_m_per_s = 0.0");
        b.import_state(&v4).unwrap();
        assert_eq!(b.theta(), a.theta());
        let mut old = v4.clone();
        old[4..8].copy_from_slice(&3u32.to_le_bytes());
        let err = b.import_state(&old).unwrap_err();
        assert!(err.contains("version 3, expected 4 to 5"), "{err}");
    }

    #[test]
    fn the_memory_refuses_a_rulebase_too_large_for_it() {
        let ctx = conformance::default_context();
        // Ordered rules reach 4 neighbours, the band is 8 each side: 18 values a rule,
        // so 300 fit and 4000 do not.
        assert!(NeuroFuzzy::create("rules = 300", &ctx).is_ok());
        let err = NeuroFuzzy::create("rules = 4000", &ctx).unwrap_err();
        assert!(
            err.contains("72002 values") && err.contains("4000 rules") && err.contains("65536"),
            "{err}"
        );
        assert!(NeuroFuzzy::create("rules = 4000\nmemory_gain = 0.0", &ctx).is_ok());
        assert!(NeuroFuzzy::create("rules = 4000\nlaw = \"lyapunov\"", &ctx).is_ok());
        let err = NeuroFuzzy::create("observer_cutoff_hz = 0.0", &ctx).unwrap_err();
        assert!(err.contains("observer_cutoff_hz"), "{err}");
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
