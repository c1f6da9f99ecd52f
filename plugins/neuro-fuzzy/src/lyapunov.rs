//! The Lyapunov equation of the adaptation law (method section 6).
//!
//! With error state `z = [e, e']` and `u = k x_ref - Kp e - Kd e' - F_hat`, the closed loop
//! is `z' = A z + b (F - F_hat)` with `A = [[0, 1], [-(k + Kp)/m, -Kd/m]]`, `b = [0, 1/m]`.
//! For `Q > 0`, `A^T P + P A = -Q` has a unique `P > 0` when A is Hurwitz; the law is
//! `theta' = gamma (z^T P b) xi(v_r)`.

use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};

/// Why the configuration admits no Lyapunov function of this form.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LyapunovError {
    /// The closed-loop matrix has an eigenvalue with non-negative real part.
    #[error(
        "the closed loop A = [[0, 1], [-(k + Kp)/m, -Kd/m]] = {a:?} is not Hurwitz (needs k + Kp > 0 and Kd > 0)"
    )]
    NotHurwitz {
        /// A, row-major.
        a: [f64; 4],
    },
    /// Q is not symmetric positive definite.
    #[error("Q = diag({q0}, {q1}) is not positive definite")]
    QNotPositiveDefinite {
        /// Q's first diagonal entry.
        q0: f64,
        /// Q's second diagonal entry.
        q1: f64,
    },
    /// The solution is not positive definite (numerically).
    #[error("the solution P of A^T P + P A = -Q is not positive definite: {p:?}")]
    PNotPositiveDefinite {
        /// P, row-major.
        p: [f64; 4],
    },
}

/// P, and the vector `P b` the law uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lyapunov {
    /// The closed-loop matrix A.
    pub a: Matrix2<f64>,
    /// The input vector b.
    pub b: Vector2<f64>,
    /// The solution P.
    pub p: Matrix2<f64>,
    /// `P b`.
    pub pb: Vector2<f64>,
}

impl Lyapunov {
    /// Solves for the plant `m`, `k` and gains `kp`, `kd`, with `Q = diag(q0, q1)`.
    pub fn solve(
        m: f64,
        k: f64,
        kp: f64,
        kd: f64,
        q0: f64,
        q1: f64,
    ) -> Result<Self, LyapunovError> {
        let a = Matrix2::new(0.0, 1.0, -(k + kp) / m, -kd / m);
        let b = Vector2::new(0.0, 1.0 / m);
        // A 2x2 matrix is Hurwitz iff trace < 0 and det > 0.
        if !(a.trace() < 0.0 && a.determinant() > 0.0) {
            return Err(LyapunovError::NotHurwitz {
                a: [a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)]],
            });
        }
        if !(q0 > 0.0 && q1 > 0.0 && q0.is_finite() && q1.is_finite()) {
            return Err(LyapunovError::QNotPositiveDefinite { q0, q1 });
        }
        // vec(A^T P + P A) = (I (x) A^T + A^T (x) I) vec(P), column-major vec.
        let at = a.transpose();
        let i2 = Matrix2::<f64>::identity();
        let kron = |x: &Matrix2<f64>, y: &Matrix2<f64>| {
            Matrix4::from_fn(|r, c| x[(r / 2, c / 2)] * y[(r % 2, c % 2)])
        };
        let lhs = kron(&i2, &at) + kron(&at, &i2);
        let rhs = -Vector4::new(q0, 0.0, 0.0, q1);
        let lu = lhs.lu();
        let solution = lu.solve(&rhs).ok_or(LyapunovError::NotHurwitz {
            a: [a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)]],
        })?;
        let p = Matrix2::new(solution[0], solution[2], solution[1], solution[3]);
        let p = 0.5 * (p + p.transpose());
        if p.cholesky().is_none() {
            return Err(LyapunovError::PNotPositiveDefinite {
                p: [p[(0, 0)], p[(0, 1)], p[(1, 0)], p[(1, 1)]],
            });
        }
        Ok(Self { a, b, p, pb: p * b })
    }

    /// The Lyapunov function `V = 1/2 z^T P z + 1/(2 gamma) |theta* - theta|^2`.
    pub fn v(&self, e: f64, e_dot: f64, theta: &[f64], theta_star: &[f64], gamma: f64) -> f64 {
        let mismatch: f64 = theta
            .iter()
            .zip(theta_star)
            .map(|(t, s)| (s - t).powi(2))
            .sum();
        self.tracking_energy(e, e_dot) + mismatch / (2.0 * gamma)
    }

    /// `1/2 z^T P z`, the tracking part of V.
    pub fn tracking_energy(&self, e: f64, e_dot: f64) -> f64 {
        let z = Vector2::new(e, e_dot);
        0.5 * (z.transpose() * self.p * z)[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_the_lyapunov_equation_at_the_defaults() {
        let l = Lyapunov::solve(0.6, 763.0, 763.0, 10.7, 1e4, 1.0).unwrap();
        let residual = l.a.transpose() * l.p + l.p * l.a + Matrix2::new(1e4, 0.0, 0.0, 1.0);
        assert!(residual.norm() < 1e-9, "residual {residual}");
        assert!(l.p[(0, 0)] > 0.0 && l.p.determinant() > 0.0);
        // With Q = I the position entry of P b is under 1 % of the velocity entry (the stall
        // the method warns about); with Q = diag(1e4, 1) it dominates.
        let identity = Lyapunov::solve(0.6, 763.0, 763.0, 10.7, 1.0, 1.0).unwrap();
        // Seen: Q = I gives P b = [3.3e-4, 4.7e-2]; the defaults give [3.28, 0.23].
        assert!(identity.pb[0] / identity.pb[1] < 1e-2);
        assert!(l.pb[0] / l.pb[1] > 10.0);
    }

    #[test]
    fn refuses_an_unstable_loop() {
        assert!(matches!(
            Lyapunov::solve(0.6, 763.0, 763.0, 0.0, 1e4, 1.0),
            Err(LyapunovError::NotHurwitz { .. })
        ));
        assert!(matches!(
            Lyapunov::solve(0.6, 763.0, -800.0, 10.7, 1e4, 1.0),
            Err(LyapunovError::NotHurwitz { .. })
        ));
        assert!(matches!(
            Lyapunov::solve(0.6, 763.0, 763.0, 10.7, 0.0, 1.0),
            Err(LyapunovError::QNotPositiveDefinite { .. })
        ));
    }
}
