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

use nalgebra::DVector;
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
///
/// **Banded, O(M) a tick.** A Gaussian rule's basis function is nil, to a rounding
/// error, beyond a few neighbours (the partition's `reach` `h`, see
/// [`Partition::reach`](crate::dnfis::Partition::reach)). So `R` is kept as a band of
/// half-width `b = 2h` (the whole matrix up to [`WHOLE_MATRIX_RULES`]), stored row by row (`M (2b + 1)` values,
/// padded with zeros past the first and last rule), and a sample's outer product
/// `xi_f xi_f^T` is taken over the rules that hold its regressor but for
/// [`WINDOW_TOLERANCE`] of its mass. A sample that spans more than `b + 1` rules (the
/// filters still remember an operating point far from the present one) is not taken. The
/// memory thus holds exactly the outer products it was given: `R` stays positive
/// semi-definite, and `r = R theta*` for rules that represent the friction, up to the
/// rounding-sized mass left out (docs/neuro-fuzzy.md).
///
/// Forgetting is lazy: the stored values are `R / K` and `r / K` with `K = e^(-lambda t)`
/// kept aside, so that a tick costs one banded product (`M (2b + 1)` multiply-adds) and,
/// on a quasi-static sample, the square of its window more. Below [`RENORMALISE_BELOW`]
/// the stored values are scaled back once.
#[derive(Debug, Clone)]
pub struct Memory {
    forgetting_per_s: f64,
    rules: usize,
    /// How many rules each side of its largest entry a basis function reaches (sizes the
    /// band).
    reach: usize,
    /// `R / K`, row `i` holding columns `i - b ..= i + b`.
    band: Vec<f64>,
    /// `r / K`.
    r_vector: DVector<f64>,
    /// `K`, the forgetting since the stored values were last scaled.
    scale: f64,
    /// `r - R theta`, written by [`Memory::gradient`].
    gradient: DVector<f64>,
    /// theta between `b` zeros each side, for [`Memory::gradient`].
    padded: Vec<f64>,
    /// `trace(R) / K`, which bounds R's largest eigenvalue.
    trace: f64,
}

/// The most of a sample's regressor mass left outside its window (relative): a rounding
/// error's worth.
pub const WINDOW_TOLERANCE: f64 = f64::EPSILON;

/// Up to this many rules the memory is the whole matrix (it costs no more than a band
/// would), and takes every sample, however far apart the operating points its filters
/// still remember.
pub const WHOLE_MATRIX_RULES: usize = 16;

/// The forgetting factor below which the stored values are scaled back (so that they
/// never overflow).
pub const RENORMALISE_BELOW: f64 = 1e-100;

impl Memory {
    /// An empty memory for `rules` rules whose samples reach `reach` rules each side,
    /// forgetting at `forgetting_per_s`. It allocates `rules (4 reach + 1)` values (or
    /// `rules (2 rules - 1)` if that is fewer).
    pub fn new(rules: usize, reach: usize, forgetting_per_s: f64) -> Self {
        let reach = reach.min(rules.saturating_sub(1));
        Self {
            forgetting_per_s,
            rules,
            reach,
            band: vec![0.0; rules * Self::width_of(rules, reach)],
            padded: vec![0.0; rules + Self::width_of(rules, reach) - 1],
            r_vector: DVector::zeros(rules),
            scale: 1.0,
            gradient: DVector::zeros(rules),
            trace: 0.0,
        }
    }

    /// A row's width `2b + 1`: `b = 2 reach`, at most `rules - 1`, and the whole matrix
    /// up to [`WHOLE_MATRIX_RULES`].
    fn width_of(rules: usize, reach: usize) -> usize {
        let whole = rules.saturating_sub(1);
        let b = if rules <= WHOLE_MATRIX_RULES {
            whole
        } else {
            (2 * reach).min(whole)
        };
        2 * b + 1
    }

    /// The band's half-width b.
    fn half_width(&self) -> usize {
        self.width() / 2
    }

    /// A row's width, 2b + 1.
    fn width(&self) -> usize {
        Self::width_of(self.rules, self.reach)
    }

    /// How many values a memory of `rules` rules reaching `reach` holds in a state
    /// (2 + M (2b + 2), none for no rules).
    pub fn values_for(rules: usize, reach: usize) -> usize {
        if rules == 0 {
            return 0;
        }
        let reach = reach.min(rules - 1);
        2 + rules * (1 + Self::width_of(rules, reach))
    }

    /// Forgets everything; `rules` and `reach` may change.
    pub fn restart(&mut self, rules: usize, reach: usize) {
        if self.rules == rules && self.reach == reach.min(rules.saturating_sub(1)) {
            self.band.fill(0.0);
            self.r_vector.fill(0.0);
            self.scale = 1.0;
            self.trace = 0.0;
        } else {
            *self = Self::new(rules, reach, self.forgetting_per_s);
        }
    }

    /// The rules `lo..=hi` that hold `xi_f` but for [`WINDOW_TOLERANCE`] of its mass, or
    /// `None` when they span more than the band.
    fn window(&self, xi_f: &DVector<f64>) -> Option<(usize, usize)> {
        let x = xi_f.as_slice();
        let allowance = 0.5 * WINDOW_TOLERANCE * x.iter().map(|v| v.abs()).sum::<f64>();
        // How many entries from one end hold no more than the allowance together.
        fn edge<'a>(entries: impl Iterator<Item = &'a f64>, allowance: f64) -> usize {
            let mut dropped = 0.0;
            entries
                .take_while(|v| {
                    dropped += v.abs();
                    dropped <= allowance
                })
                .count()
        }
        let lo = edge(x.iter(), allowance).min(x.len() - 1);
        let hi = (x.len() - 1 - edge(x.iter().rev(), allowance)).max(lo);
        (hi - lo <= self.half_width()).then_some((lo, hi))
    }

    /// Lets `dt` pass, adding the filtered sample `(xi_f, F_f)` when there is one (and its
    /// window holds it).
    pub fn advance(&mut self, dt: f64, sample: Option<(&DVector<f64>, f64)>) {
        if self.rules == 0 {
            return;
        }
        self.scale *= (-self.forgetting_per_s * dt).exp();
        if self.scale < RENORMALISE_BELOW {
            let k = self.scale;
            self.band.iter_mut().for_each(|v| *v *= k);
            self.r_vector *= k;
            self.trace *= k;
            self.scale = 1.0;
        }
        let Some((xi_f, force_f)) = sample else {
            return;
        };
        let Some((lo, hi)) = self.window(xi_f) else {
            return;
        };
        let (b, w) = (self.half_width(), self.width());
        let weight = dt / self.scale;
        for i in lo..=hi {
            let x = xi_f[i];
            // Row i's column j sits at i w + b + j - i (|i - j| <= b within a window);
            // `weight * (x_i x_j)` rounds alike for (i, j) and (j, i): R stays symmetric.
            let row = &mut self.band[i * w + b - i..];
            for j in lo..=hi {
                row[j] += weight * (x * xi_f[j]);
            }
            self.r_vector[i] += weight * force_f * x;
            self.trace += weight * (x * x);
        }
    }

    /// `r - R theta`, row by row over the band: theta is copied between `b` zeros each
    /// side, so that every row is one product of `2b + 1` values (the band's padding
    /// meeting the zeros), summed in four independent lanes.
    pub fn gradient(&mut self, theta: &DVector<f64>) -> &DVector<f64> {
        let (b, w) = (self.half_width(), self.width());
        self.padded[b..b + self.rules].copy_from_slice(theta.as_slice());
        for ((g, r), (row, column)) in self
            .gradient
            .iter_mut()
            .zip(self.r_vector.iter())
            .zip(self.band.chunks_exact(w).zip(self.padded.windows(w)))
        {
            *g = self.scale * (r - dot(row, column));
        }
        &self.gradient
    }

    /// The rules the memory is sized for (0 when it keeps none).
    pub fn rules(&self) -> usize {
        self.rules
    }

    /// How many rules each side of its largest entry a sample's window reaches.
    pub fn reach(&self) -> usize {
        self.reach
    }

    /// `trace(R)`, s.
    pub fn trace(&self) -> f64 {
        self.scale * self.trace
    }

    /// How many values [`Memory::write`] gives.
    pub fn state_values(&self) -> usize {
        Self::values_for(self.rules, self.reach)
    }

    /// Gives the memory's values to `put`, as kept, so that a hand-over continues bit for
    /// bit: the forgetting `K`, `trace(R) / K`, `r / K`, then each row of `R / K`'s band
    /// (columns `i - b ..= i + b`, zero outside the rules). Nothing for no rules.
    pub fn write(&self, put: &mut impl FnMut(f64)) {
        if self.rules == 0 {
            return;
        }
        [self.scale, self.trace]
            .iter()
            .chain(self.r_vector.iter())
            .chain(self.band.iter())
            .for_each(|v| put(*v));
    }

    /// Takes the values [`Memory::write`] gave, checked by [`Memory::check`].
    pub fn read(&mut self, take: &mut impl FnMut() -> f64) {
        if self.rules == 0 {
            return;
        }
        self.scale = take();
        self.trace = take();
        self.r_vector.iter_mut().for_each(|v| *v = take());
        self.band.iter_mut().for_each(|v| *v = take());
    }

    /// Why values for [`Memory::read`] are no memory, if they are not: `value(i)` is the
    /// `i`th of [`Memory::state_values`] values. Each must be finite, the diagonal
    /// non-negative, the band symmetric and nil outside the rules. Allocates nothing.
    pub fn check(&self, value: impl Fn(usize) -> f64) -> Result<(), String> {
        let (m, b, w) = (self.rules, self.half_width(), self.width());
        if let Some(i) = (0..self.state_values()).find(|i| !value(*i).is_finite()) {
            return Err(format!("the memory's value {i} is {}", value(i)));
        }
        if m == 0 {
            return Ok(());
        }
        let (scale, trace) = (value(0), value(1));
        if !(scale > 0.0 && scale <= 1.0) {
            return Err(format!("the memory's forgetting {scale} is not in (0, 1]"));
        }
        if trace < 0.0 {
            return Err(format!("the memory's trace {trace} is negative"));
        }
        // R[i][j], for i - b <= j <= i + b (j may lie outside the rules: padding).
        let value = |i: usize| value(2 + i);
        let entry = |i: usize, j: usize| value(m + i * w + b + j - i);
        for i in 0..m {
            for j in i.saturating_sub(b)..=i + b {
                let v = entry(i, j);
                if j >= m {
                    if v != 0.0 {
                        return Err(format!(
                            "the memory's R has {v} at ({i}, {j}), outside the {m} rules"
                        ));
                    }
                } else if j == i && v < 0.0 {
                    return Err(format!("the memory R has a negative diagonal entry {v}"));
                } else if v != entry(j, i) {
                    return Err(format!("the memory's R is not symmetric at ({i}, {j})"));
                }
            }
            // Row i's padding before column 0.
            if let Some(k) = (0..b.saturating_sub(i)).find(|k| value(m + i * w + k) != 0.0) {
                return Err(format!(
                    "the memory's R has {} at ({i}, {}), outside the {m} rules",
                    value(m + i * w + k),
                    k as isize - (b - i) as isize
                ));
            }
        }
        Ok(())
    }
}

/// `a . b`, in eight lanes.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    const LANES: usize = 8;
    let mut lanes = [0.0; LANES];
    let (a8, b8) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f64 = a8
        .remainder()
        .iter()
        .zip(b8.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in a8.zip(b8) {
        for k in 0..LANES {
            lanes[k] += x[k] * y[k];
        }
    }
    lanes.iter().sum::<f64>() + tail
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
    /// The belt's speed, `v_r + x'`, m/s.
    belt_m_per_s: f64,
}

/// The ticks from a jump of the belt's speed that teach nothing: the sensor's sample at
/// the jump and the observer's mean over the period after it.
const SETTLING_TICKS: u32 = 2;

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
    /// Ticks still unusable after the belt jumped.
    settling_ticks: u32,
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
            settling_ticks: 0,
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
        self.settling_ticks = 0;
    }

    /// How many values [`Prediction::write`] gives.
    pub fn state_values(&self) -> usize {
        Self::HEAD + 2 * self.xi_f.len()
    }

    /// The values [`Prediction::write`] gives before the regressors.
    pub const HEAD: usize = 7;

    /// Whether the filters hold only quasi-static sliding: `|e'|` has stayed below the
    /// threshold for three of the filter's time constants, so that the force is the
    /// static friction curve's even for a friction with dynamics (LuGre's bristles).
    fn quasi_static(&self, dt: f64) -> bool {
        f64::from(self.quasi_static_ticks) * dt * self.cutoff_rad_per_s >= 3.0
    }

    /// Gives the filters' values to `put`: whether there is a previous tick, its position,
    /// velocity and belt speed, `F_f`, the quasi-static ticks, the settling ticks, then the
    /// previous regressor and `xi_f`.
    pub fn write(&self, put: &mut impl FnMut(f64)) {
        let p = self.previous.unwrap_or(Previous {
            position_m: 0.0,
            velocity_m_per_s: 0.0,
            belt_m_per_s: 0.0,
        });
        let head: [f64; Self::HEAD] = [
            f64::from(u8::from(self.previous.is_some())),
            p.position_m,
            p.velocity_m_per_s,
            p.belt_m_per_s,
            self.force_f,
            f64::from(self.quasi_static_ticks),
            f64::from(self.settling_ticks),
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
            belt_m_per_s: take(),
        };
        self.previous = has_previous.then_some(previous);
        self.force_f = take();
        self.quasi_static_ticks = take().clamp(0.0, f64::from(u32::MAX)) as u32;
        self.settling_ticks = take().clamp(0.0, f64::from(SETTLING_TICKS)) as u32;
        self.xi_previous.iter_mut().for_each(|v| *v = take());
        self.xi_f.iter_mut().for_each(|v| *v = take());
    }

    /// Takes the tick's sample (`xi` = xi(v_r) of this tick) and returns the filtered regressor and prediction error
    /// `(xi_f, F_f)` with whether they are quasi-static, or `None` on a sample the rules cannot explain
    /// (sticking, outside the rules' range, the first tick without a force sensor, the
    /// two ticks from a jump of the belt's speed).
    pub fn update(&mut self, input: &TickInput, xi: &DVector<f64>) -> Option<Filtered<'_>> {
        let dt = input.period_s;
        let v = input.slip_velocity_m_per_s;
        let c = &self.ctx;
        let belt = v + input.velocity_m_per_s;
        let previous = self.previous.replace(Previous {
            position_m: input.position_m,
            velocity_m_per_s: input.velocity_m_per_s,
            belt_m_per_s: belt,
        });
        // A belt that jumped (by more than the stick threshold in one period) leaves a
        // friction with dynamics in a transient no curve of v_r holds: LuGre's bristles
        // give a spike of tens of newtons at the jump. The sensor's sample at the jump and
        // the observer's mean over the period after it are no samples of the curve.
        if previous.is_some_and(|p| (belt - p.belt_m_per_s).abs() > self.stick_m_per_s) {
            self.settling_ticks = SETTLING_TICKS;
        }
        let settled = self.settling_ticks == 0;
        self.settling_ticks = self.settling_ticks.saturating_sub(1);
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
        let usable = settled
            && force.is_some_and(|f| f.abs() <= self.force_limit_n)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dnfis::Partition;
    use nalgebra::DMatrix;

    /// The dense memory of the same windowed samples, as version 3 kept it.
    struct Dense {
        r_matrix: DMatrix<f64>,
        r_vector: DVector<f64>,
    }

    impl Dense {
        fn advance(&mut self, keep: f64, dt: f64, xi: &DVector<f64>, force: f64) {
            self.r_matrix *= keep;
            self.r_vector *= keep;
            self.r_matrix.ger(dt, xi, xi, 1.0);
            self.r_vector.axpy(dt * force, xi, 1.0);
        }
    }

    #[test]
    fn the_band_holds_what_the_whole_matrix_would_for_samples_within_reach() {
        let partition = Partition::uniform(60, -0.2, 1.0);
        let reach = partition.reach(-0.2, 1.0);
        let (forgetting, dt) = (5.0, 1e-3);
        let mut memory = Memory::new(60, reach, forgetting);
        let mut dense = Dense {
            r_matrix: DMatrix::zeros(60, 60),
            r_vector: DVector::zeros(60),
        };
        let keep = (-forgetting * dt).exp();
        for k in 0..5000 {
            let v = -0.2 + 1.2 * (0.5 + 0.5 * (k as f64 * 0.0037).sin());
            let xi = partition.basis(v);
            let force = 3.0 + v;
            memory.advance(dt, Some((&xi, force)));
            dense.advance(keep, dt, &xi, force);
        }
        let theta = DVector::from_fn(60, |l, _| (l as f64 * 0.3).cos());
        let expected = &dense.r_vector - &dense.r_matrix * &theta;
        let scale = expected.amax();
        let got = memory.gradient(&theta).clone();
        assert!(
            (&got - &expected).amax() <= 1e-12 * scale,
            "banded and dense gradients differ by {}",
            (&got - &expected).amax()
        );
        let trace = dense.r_matrix.trace();
        assert!((memory.trace() - trace).abs() <= 1e-12 * trace);
    }

    #[test]
    fn a_sample_spread_beyond_its_window_is_not_taken() {
        let partition = Partition::uniform(40, -0.2, 1.0);
        let mut memory = Memory::new(40, partition.reach(-0.2, 1.0), 0.0);
        // The filters still remember a far operating point: half of each.
        let mixed = 0.5 * (partition.basis(0.0) + partition.basis(0.8));
        memory.advance(1e-3, Some((&mixed, 2.0)));
        assert_eq!(memory.trace(), 0.0);
        memory.advance(1e-3, Some((&partition.basis(0.8), 2.0)));
        assert!(memory.trace() > 0.0);
    }

    #[test]
    fn forgetting_scales_back_before_the_stored_values_overflow() {
        let partition = Partition::uniform(13, -0.2, 1.0);
        let xi = partition.basis(0.3);
        let mut memory = Memory::new(13, 4, 1e4);
        let theta = DVector::from_element(13, 1.0);
        for _ in 0..100 {
            memory.advance(1e-3, Some((&xi, 1.0)));
        }
        // e^(-10 per tick): K falls below 1e-100 every 23 ticks.
        let gradient = memory.gradient(&theta).clone();
        assert!(gradient.iter().all(|g| g.is_finite()) && memory.trace().is_finite());
        // The stationary memory: dt xi xi^T / (1 - e^(-lambda dt)).
        let expected = 1e-3 * xi.norm_squared() / (1.0 - (-10.0f64).exp());
        assert!((memory.trace() - expected).abs() <= 1e-9 * expected);
    }

    #[test]
    fn a_state_round_trips_and_a_broken_one_is_refused() {
        let partition = Partition::uniform(13, -0.2, 1.0);
        let mut memory = Memory::new(13, 4, 0.01);
        for v in [0.1, 0.3, 0.31, 0.9] {
            memory.advance(1e-3, Some((&partition.basis(v), 2.0 + v)));
        }
        let mut values = Vec::new();
        memory.write(&mut |v| values.push(v));
        assert_eq!(values.len(), memory.state_values());
        assert_eq!(memory.check(|i| values[i]), Ok(()));
        let mut copy = Memory::new(13, 4, 0.01);
        let mut at = 0;
        copy.read(&mut || {
            at += 1;
            values[at - 1]
        });
        let theta = DVector::from_element(13, 0.5);
        assert_eq!(copy.gradient(&theta), memory.gradient(&theta));

        // 13 rules: the band is the whole matrix, b = 12.
        let (m, w) = (13, 25);
        let broken = |at: usize, v: f64| {
            let mut bad = values.clone();
            bad[at] = v;
            memory.check(|i| bad[i]).unwrap_err()
        };
        assert!(broken(5, f64::NAN).contains("value 5 is NaN"));
        assert!(broken(0, 0.0).contains("forgetting 0 is not in (0, 1]"));
        assert!(broken(1, -1.0).contains("trace -1 is negative"));
        // After K, the trace and r: row 0's diagonal sits at offset b = 12; its column -1
        // at offset 11; the last row's column 13 at offset 13.
        let band = 2 + m;
        assert!(broken(band + 12, -1.0).contains("negative diagonal"));
        assert!(broken(band + 11, 1.0).contains("outside the 13 rules"));
        assert!(broken(band + 12 * w + 13, 1.0).contains("outside the 13 rules"));
        assert!(broken(band + 12 + 1, 7.0).contains("not symmetric at (0, 1)"));
    }
}
