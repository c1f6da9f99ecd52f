//! The prediction error of the composite law: what the friction was, measured or observed,
//! against what the model says it was, both seen through the same low-pass filter.
//!
//! The tracking law `theta' = gamma s xi` (`s = (P b)^T z`) treats every tracking error as
//! a friction error, so the error of a start-up transient moves the weights a long way
//! from what the data mining found. The composite law adds a second term driven by the
//! prediction error `eps = F_f - theta^T xi_f`, where `F_f` and `xi_f` are the friction
//! force and the regressor passed through `H(s) = lambda / (s + lambda)`:
//!
//! ```text
//! theta' = gamma s xi + gamma_p eps xi_f          (then projection)
//! ```
//!
//! `eps` does not depend on the tracking error at all: with exact rules it is zero whatever
//! the initial state. The friction force comes from the force sensor when the sample
//! carries one, else from the equation of motion `F = m x'' + k x - u` with `u` the
//! force the host commanded over the period that just ended (`TickInput::previous_force_n`).
//!
//! The update needs nothing but the sample: no allocation (the vectors are sized at
//! create), O(M) per tick.

use nalgebra::{DMatrix, DVector};
use tribo_plugin_api::{ModelContext, TickInput};

/// Where the prediction error's friction force comes from on a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The force sensor's reading.
    Sensor,
    /// `m x'' + k x - u` from two successive samples.
    Observer,
}

/// The memory of the prediction term: `R = int e^(-lambda (t - s)) xi_f xi_f^T ds` and
/// `r = int e^(-lambda (t - s)) F_f xi_f ds`, whose gradient `r - R theta` is that of the
/// exponentially weighted least-squares cost of every filtered sample seen. It keeps a
/// stretch of the curve fitted after the operating point has moved on: the instantaneous
/// term only fits where the loop is now.
#[derive(Debug, Clone)]
pub struct Memory {
    forgetting_per_s: f64,
    r_matrix: DMatrix<f64>,
    r_vector: DVector<f64>,
    /// `r - R theta`, written by [`Memory::gradient`].
    gradient: DVector<f64>,
    /// `trace(R)`, which bounds R's largest eigenvalue.
    trace: f64,
}

impl Memory {
    /// An empty memory for `rules` rules that forgets at `forgetting_per_s`.
    pub fn new(rules: usize, forgetting_per_s: f64) -> Self {
        Self {
            forgetting_per_s,
            r_matrix: DMatrix::zeros(rules, rules),
            r_vector: DVector::zeros(rules),
            gradient: DVector::zeros(rules),
            trace: 0.0,
        }
    }

    /// Forgets everything; `rules` may change.
    pub fn restart(&mut self, rules: usize) {
        if self.r_vector.len() == rules {
            self.r_matrix.fill(0.0);
            self.r_vector.fill(0.0);
        } else {
            *self = Self::new(rules, self.forgetting_per_s);
        }
        self.trace = 0.0;
    }

    /// Lets `dt` pass, adding the filtered sample `(xi_f, F_f)` when there is one.
    pub fn advance(&mut self, dt: f64, sample: Option<(&DVector<f64>, f64)>) {
        let keep = (-self.forgetting_per_s * dt).exp();
        self.r_matrix *= keep;
        self.r_vector *= keep;
        self.trace *= keep;
        if let Some((xi_f, force_f)) = sample {
            self.r_matrix.ger(dt, xi_f, xi_f, 1.0);
            self.r_vector.axpy(dt * force_f, xi_f, 1.0);
            self.trace += dt * xi_f.norm_squared();
        }
    }

    /// `r - R theta`.
    pub fn gradient(&mut self, theta: &DVector<f64>) -> &DVector<f64> {
        self.gradient.copy_from(&self.r_vector);
        self.gradient.gemv(-1.0, &self.r_matrix, theta, 1.0);
        &self.gradient
    }

    /// The rules the memory is sized for (0 when it keeps none).
    pub fn rules(&self) -> usize {
        self.r_vector.len()
    }

    /// `trace(R)`, s.
    pub fn trace(&self) -> f64 {
        self.trace
    }

    /// How many values [`Memory::write`] gives: `r`, then `R` column by column.
    pub fn state_values(&self) -> usize {
        self.r_vector.len() * (1 + self.r_vector.len())
    }

    /// Gives the memory's values to `put`.
    pub fn write(&self, put: &mut impl FnMut(f64)) {
        self.r_vector
            .iter()
            .chain(self.r_matrix.iter())
            .for_each(|v| put(*v));
    }

    /// Takes the values [`Memory::write`] gave, checked finite with a non-negative
    /// diagonal by [`Memory::check`].
    pub fn read(&mut self, take: &mut impl FnMut() -> f64) {
        self.r_vector.iter_mut().for_each(|v| *v = take());
        self.r_matrix.iter_mut().for_each(|v| *v = take());
        self.trace = self.r_matrix.diagonal().sum();
    }

    /// Why values for [`Memory::read`] are no memory, if they are not.
    pub fn check(&self, values: impl Iterator<Item = f64>) -> Result<(), String> {
        let m = self.r_vector.len();
        for (i, v) in values.enumerate() {
            if !v.is_finite() {
                return Err(format!("the memory's value {i} is {v}"));
            }
            let diagonal = i >= m && (i - m).is_multiple_of(m + 1);
            if diagonal && v < 0.0 {
                return Err(format!("the memory R has a negative diagonal entry {v}"));
            }
        }
        Ok(())
    }
}

/// One tick's filtered sample.
#[derive(Debug, Clone, Copy)]
pub struct Filtered<'a> {
    /// The filtered regressor `xi_f`.
    pub xi_f: &'a DVector<f64>,
    /// The filtered force `F_f`, N.
    pub force_f: f64,
    /// The filters hold only quasi-static sliding (the memory takes only such samples).
    pub quasi_static: bool,
}

/// The previous tick, for the observer's difference quotient.
#[derive(Debug, Clone, Copy)]
struct Previous {
    position_m: f64,
    velocity_m_per_s: f64,
}

/// Filters and state of the prediction error.
#[derive(Debug, Clone)]
pub struct Prediction {
    ctx: ModelContext,
    cutoff_rad_per_s: f64,
    stick_m_per_s: f64,
    /// A force beyond this is no friction but a glitch, N.
    force_limit_n: f64,
    range: (f64, f64),
    previous: Option<Previous>,
    /// The regressor of the previous tick (the observer's force is the period's mean).
    xi_previous: DVector<f64>,
    /// The filtered regressor `xi_f`.
    xi_f: DVector<f64>,
    /// The filtered force `F_f`, N.
    force_f: f64,
    /// Below this `|e'|` the block is in quasi-static sliding, m/s.
    quasi_static_m_per_s: f64,
    /// Ticks in a row in quasi-static sliding.
    quasi_static_ticks: u32,
}

impl Prediction {
    /// Filters for `rules` rules with cutoff `cutoff_hz`, learning only where
    /// `stick_m_per_s <= |v_r|`, `v_r` lies in `range` and the force is within
    /// `force_limit_n`.
    pub fn new(
        ctx: &ModelContext,
        rules: usize,
        cutoff_hz: f64,
        stick_m_per_s: f64,
        quasi_static_m_per_s: f64,
        range: (f64, f64),
        force_limit_n: f64,
    ) -> Self {
        Self {
            ctx: *ctx,
            cutoff_rad_per_s: std::f64::consts::TAU * cutoff_hz,
            stick_m_per_s,
            force_limit_n,
            range,
            previous: None,
            xi_previous: DVector::zeros(rules),
            xi_f: DVector::zeros(rules),
            force_f: 0.0,
            quasi_static_m_per_s,
            quasi_static_ticks: 0,
        }
    }

    /// Forgets the filters' past (after a reset or a new rulebase); `rules` may change.
    pub fn restart(&mut self, rules: usize, range: (f64, f64)) {
        if self.xi_f.len() != rules {
            self.xi_f = DVector::zeros(rules);
            self.xi_previous = DVector::zeros(rules);
        }
        self.range = range;
        self.previous = None;
        self.quasi_static_ticks = 0;
    }

    /// How many values [`Prediction::write`] gives.
    pub fn state_values(&self) -> usize {
        5 + 2 * self.xi_f.len()
    }

    /// Whether the filters hold only quasi-static sliding: `|e'|` has stayed below the
    /// threshold for three of the filter's time constants, so that the force is the
    /// static friction curve's even for a friction with dynamics (LuGre's bristles).
    fn quasi_static(&self, dt: f64) -> bool {
        f64::from(self.quasi_static_ticks) * dt * self.cutoff_rad_per_s >= 3.0
    }

    /// Gives the filters' values to `put`: whether there is a previous tick, its position,
    /// and velocity, `F_f`, the quasi-static ticks, then the previous regressor
    /// and `xi_f`.
    pub fn write(&self, put: &mut impl FnMut(f64)) {
        let p = self.previous.unwrap_or(Previous {
            position_m: 0.0,
            velocity_m_per_s: 0.0,
        });
        let head = [
            f64::from(u8::from(self.previous.is_some())),
            p.position_m,
            p.velocity_m_per_s,
            self.force_f,
            f64::from(self.quasi_static_ticks),
        ];
        head.into_iter()
            .chain(self.xi_previous.iter().copied())
            .chain(self.xi_f.iter().copied())
            .for_each(put);
    }

    /// Takes the values [`Prediction::write`] gave (checked finite by the caller).
    pub fn read(&mut self, take: &mut impl FnMut() -> f64) {
        let has_previous = take() != 0.0;
        let previous = Previous {
            position_m: take(),
            velocity_m_per_s: take(),
        };
        self.previous = has_previous.then_some(previous);
        self.force_f = take();
        self.quasi_static_ticks = take().clamp(0.0, f64::from(u32::MAX)) as u32;
        self.xi_previous.iter_mut().for_each(|v| *v = take());
        self.xi_f.iter_mut().for_each(|v| *v = take());
    }

    /// Takes the tick's sample (`xi` = xi(v_r) of this tick) and returns the filtered regressor and prediction error
    /// `(xi_f, F_f)` with whether they are quasi-static, or `None` on a sample the rules cannot explain
    /// (sticking, outside the rules' range, the first tick without a force sensor).
    pub fn update(&mut self, input: &TickInput, xi: &DVector<f64>) -> Option<Filtered<'_>> {
        let dt = input.period_s;
        let v = input.slip_velocity_m_per_s;
        let c = &self.ctx;
        let previous = self.previous.replace(Previous {
            position_m: input.position_m,
            velocity_m_per_s: input.velocity_m_per_s,
        });
        self.quasi_static_ticks = if input.error_rate_m_per_s.abs() < self.quasi_static_m_per_s {
            self.quasi_static_ticks.saturating_add(1)
        } else {
            0
        };
        let sensed = input.measured_friction_n;
        let (force, source) = if sensed.is_finite() {
            (Some(sensed), Source::Sensor)
        } else {
            // NaN when the host did not command the last period: no sample then.
            let observed = previous.map(|p| {
                c.mass_kg * (input.velocity_m_per_s - p.velocity_m_per_s) / dt
                    + c.stiffness_n_per_m * 0.5 * (input.position_m + p.position_m)
                    - input.previous_force_n
            });
            (observed, Source::Observer)
        };
        let usable = force.is_some_and(|f| f.abs() <= self.force_limit_n)
            && v.is_finite()
            && v.abs() >= self.stick_m_per_s
            && (self.range.0..=self.range.1).contains(&v);
        // The observer's force is the mean over the period that just ended: its regressor
        // is the mean of the two ends'.
        let alpha = -(-self.cutoff_rad_per_s * dt).exp_m1();
        let (xi_previous, xi_f) = (&mut self.xi_previous, &mut self.xi_f);
        match (usable, source) {
            (true, Source::Observer) => {
                for ((f, p), x) in xi_f.iter_mut().zip(xi_previous.iter()).zip(xi.iter()) {
                    *f += alpha * (0.5 * (p + x) - *f);
                }
            }
            (true, Source::Sensor) => {
                for (f, x) in xi_f.iter_mut().zip(xi.iter()) {
                    *f += alpha * (x - *f);
                }
            }
            (false, _) => {}
        }
        xi_previous.copy_from(xi);
        let Some(force) = force.filter(|_| usable) else {
            // The filters start again from rest: `H` applied to a signal that starts now
            // keeps `F_f = theta*^T xi_f` exact, and nothing of the unusable part remains.
            self.force_f = 0.0;
            self.xi_f.fill(0.0);
            return None;
        };
        self.force_f += alpha * (force - self.force_f);
        Some(Filtered {
            quasi_static: self.quasi_static(dt),
            xi_f: &self.xi_f,
            force_f: self.force_f,
        })
    }
}
