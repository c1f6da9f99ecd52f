//! Where the steady sliding of the block is stable under a sampled PD law: the linearised
//! condition behind the stick-slip map (`docs/sweeps.md`).
//!
//! Sliding at the equilibrium, the slip velocity is `v0 - x'`, so friction adds
//! `-F'(v0) x'` to the block's force: on the falling branch of the curve (`F' < 0`) it is
//! negative damping. With the law `u = -Kp x - Kd x'` acting continuously the sliding is
//! stable exactly when `Kd > -F'(v0)`. The law is sampled, though: `u_k` is computed from
//! the sample at `t_k` and held until `t_{k+1}` (the plant's lockstep, a zero-order hold).
//! The hold delays the command by half a period on average, and a delayed `-Kp x` feeds
//! energy in. [`Sliding::critical_kd`] gives the exact boundary of the sampled loop: the `Kd` at
//! which the discrete closed loop's spectral radius is 1.

use nalgebra::{Matrix2, Matrix3, RowVector2, Vector2};

/// The block, its spring, the friction slope at the sliding point and the sampled law.
#[derive(Debug, Clone, Copy)]
pub struct Sliding {
    /// m, kg.
    pub mass_kg: f64,
    /// k, N/m.
    pub stiffness_n_per_m: f64,
    /// dF/dv of the friction curve at the belt speed, N s/m (negative on the falling branch).
    pub slope_n_s_per_m: f64,
    /// Kp, N/m.
    pub kp_n_per_m: f64,
    /// The law's period, s.
    pub period_s: f64,
}

impl Sliding {
    /// The discrete closed loop over one period with `kd`: `x_{k+1} = (Phi - Gamma K) x_k`.
    fn closed_loop(&self, kd: f64) -> Matrix2<f64> {
        let (m, k, t) = (self.mass_kg, self.stiffness_n_per_m, self.period_s);
        // [x, x']' = A [x, x'] + B u, held u: exp([[A, B], [0, 0]] T) = [[Phi, Gamma], [0, 1]].
        #[rustfmt::skip]
        let augmented = Matrix3::new(
            0.0, 1.0, 0.0,
            -k / m, -self.slope_n_s_per_m / m, 1.0 / m,
            0.0, 0.0, 0.0,
        ) * t;
        let e = augmented.exp();
        let phi = Matrix2::new(e[(0, 0)], e[(0, 1)], e[(1, 0)], e[(1, 1)]);
        let gamma = Vector2::new(e[(0, 2)], e[(1, 2)]);
        phi - gamma * RowVector2::new(self.kp_n_per_m, kd)
    }

    /// The largest |eigenvalue| of the sampled closed loop with `kd`: below 1, small
    /// perturbations of the sliding decay.
    pub fn spectral_radius(&self, kd: f64) -> f64 {
        let c = self.closed_loop(kd);
        let (tr, det) = (c.trace(), c.determinant());
        let disc = tr * tr / 4.0 - det;
        if disc >= 0.0 {
            let r = disc.sqrt();
            (tr / 2.0 + r).abs().max((tr / 2.0 - r).abs())
        } else {
            // A complex pair: |lambda|^2 = det.
            det.sqrt()
        }
    }

    /// The `Kd` above which the sampled loop's sliding is stable, within `[0, 100]` N s/m
    /// (`None` when it is stable or unstable throughout): found by bisection to 1e-9.
    pub fn critical_kd(&self) -> Option<f64> {
        let unstable = |kd: f64| self.spectral_radius(kd) >= 1.0;
        let (mut lo, mut hi) = (0.0, 100.0);
        if !unstable(lo) || unstable(hi) {
            return None;
        }
        while hi - lo > 1e-9 {
            let mid = 0.5 * (lo + hi);
            if unstable(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Some(hi)
    }

    /// The boundary of the continuous law, for comparison: `-F'(v0)`.
    pub fn continuous_critical_kd(&self) -> f64 {
        -self.slope_n_s_per_m
    }
}

/// dF/dv of the steady-state friction curve at `v` (a central difference of 1e-6 m/s).
pub fn slope(friction: &crate::friction::TrueFriction, v: f64) -> f64 {
    let h = 1e-6;
    (friction.steady_state(v + h) - friction.steady_state(v - h)) / (2.0 * h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::friction::{Exponent, TrueFriction};

    fn stribeck() -> TrueFriction {
        TrueFriction::Stribeck {
            static_n: 6.0,
            coulomb_n: 3.75,
            stribeck_velocity: 0.1,
            exponent: Exponent::new(1.0),
            viscous: 0.0,
        }
    }

    fn at(v0: f64, period_s: f64) -> Sliding {
        Sliding {
            mass_kg: 0.6,
            stiffness_n_per_m: 763.0,
            slope_n_s_per_m: slope(&stribeck(), v0),
            kp_n_per_m: 763.0,
            period_s,
        }
    }

    #[test]
    fn the_slope_is_the_stribeck_curves() {
        // F' = -(F_s - F_c) / v_s exp(-v / v_s) for delta = 1.
        let exact = -(6.0 - 3.75) / 0.1 * (-3.0f64).exp();
        assert!((slope(&stribeck(), 0.3) - exact).abs() < 1e-6);
    }

    #[test]
    fn a_fast_enough_law_has_the_continuous_boundary_and_the_sampled_one_needs_more_damping() {
        let fast = at(0.3, 1e-6);
        let continuous = fast.continuous_critical_kd();
        let sampled_fast = fast.critical_kd().unwrap();
        assert!(
            (sampled_fast - continuous).abs() < 1e-3 * continuous,
            "{sampled_fast} against {continuous}"
        );
        let khz = at(0.3, 1e-3).critical_kd().unwrap();
        assert!(khz > continuous, "{khz} against {continuous}");
        // Either side of it, the radius is either side of 1.
        let s = at(0.3, 1e-3);
        assert!(s.spectral_radius(khz * 0.9) > 1.0 && s.spectral_radius(khz * 1.1) < 1.0);
    }

    #[test]
    fn on_the_rising_branch_no_damping_is_needed() {
        let rising = Sliding {
            slope_n_s_per_m: 0.5,
            ..at(0.3, 1e-3)
        };
        assert!(rising.critical_kd().is_none());
        assert!(rising.spectral_radius(0.0) < 1.0);
    }
}
