//! The true friction of the simulated contact (method section 2).
//!
//! Coulomb and Stribeck are static curves with a static (breakaway) limit used while the
//! block sticks; LuGre is dynamic, with a bristle state `z`, and needs no stick switch.

/// sgn with sgn(0) = 0.
pub(crate) fn sgn(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// The Stribeck shape's exponent delta, with the method's default, 1, apart: `powf(r, 1.0)`
/// is `r` exactly (pow is within half an ulp, and r is a double), so skipping libm's pow
/// there changes no bit, and pow was a fifth of a lockstep step. (A plain `if delta == 1.0`
/// would not do: the compiler, knowing pow(r, 1) = r, folds the branch back into the call.)
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Exponent {
    /// delta = 1.
    One,
    /// Any other delta.
    Other(f64),
}

impl Exponent {
    /// delta.
    pub fn new(delta: f64) -> Self {
        if delta == 1.0 {
            Self::One
        } else {
            Self::Other(delta)
        }
    }

    /// `r^delta`.
    pub fn of(self, r: f64) -> f64 {
        match self {
            Self::One => r,
            Self::Other(delta) => r.powf(delta),
        }
    }
}

/// The friction law the plant obeys.
#[derive(Debug, Clone, PartialEq)]
pub enum TrueFriction {
    /// `F = F_c sgn(v)`; the static limit equals `F_c`.
    Coulomb {
        /// Coulomb force, N.
        coulomb_n: f64,
    },
    /// `F = sgn(v) [F_c + (F_s - F_c) exp(-(|v|/v_s)^delta)] + F_v v`; static limit `F_s`.
    Stribeck {
        /// Static force, N.
        static_n: f64,
        /// Coulomb force, N.
        coulomb_n: f64,
        /// Stribeck velocity, m/s.
        stribeck_velocity: f64,
        /// Shape exponent delta.
        exponent: Exponent,
        /// Viscous coefficient, N s/m.
        viscous: f64,
    },
    /// LuGre: `z' = v - sigma0 |v| z / g(v)`, `F = sigma0 z + sigma1 z' + F_v v`.
    LuGre {
        /// Static force, N.
        static_n: f64,
        /// Coulomb force, N.
        coulomb_n: f64,
        /// Stribeck velocity, m/s.
        stribeck_velocity: f64,
        /// Bristle stiffness, N/m.
        sigma0: f64,
        /// Bristle damping, N s/m.
        sigma1: f64,
        /// Viscous coefficient, N s/m.
        viscous: f64,
    },
}

impl TrueFriction {
    /// The largest force friction can supply while the block sticks (static models).
    pub fn static_limit(&self) -> f64 {
        match *self {
            Self::Coulomb { coulomb_n } => coulomb_n,
            Self::Stribeck { static_n, .. } | Self::LuGre { static_n, .. } => static_n,
        }
    }

    /// Slip friction of the static models for slip direction `sign` (+1 or -1) at relative
    /// velocity `v`. The magnitude uses `|v|` so the curve continues smoothly through a
    /// sub-step that overshoots `v = 0` before the crossing is located.
    pub fn slip_force(&self, sign: f64, v: f64) -> f64 {
        match *self {
            Self::Coulomb { coulomb_n } => sign * coulomb_n,
            Self::Stribeck {
                static_n,
                coulomb_n,
                stribeck_velocity,
                exponent,
                viscous,
            } => {
                let shape = (-exponent.of(v.abs() / stribeck_velocity)).exp();
                sign * (coulomb_n + (static_n - coulomb_n) * shape) + viscous * v
            }
            Self::LuGre { .. } => unreachable!("LuGre has no slip/stick split"),
        }
    }

    /// The steady-state curve `F(v)` (for LuGre: `g(v) sgn(v) + F_v v`).
    pub fn steady_state(&self, v: f64) -> f64 {
        match *self {
            Self::LuGre { viscous, .. } => self.lugre_g(v) * sgn(v) + viscous * v,
            _ => self.slip_force(sgn(v), v),
        }
    }

    /// LuGre's `g(v) = F_c + (F_s - F_c) exp(-(v/v_s)^2)`.
    pub(crate) fn lugre_g(&self, v: f64) -> f64 {
        match *self {
            Self::LuGre {
                static_n,
                coulomb_n,
                stribeck_velocity,
                ..
            } => coulomb_n + (static_n - coulomb_n) * (-(v / stribeck_velocity).powi(2)).exp(),
            _ => unreachable!("only LuGre has g(v)"),
        }
    }

    /// LuGre: `(z', F)` at relative velocity `v` and bristle state `z`.
    pub(crate) fn lugre(&self, v: f64, z: f64) -> (f64, f64) {
        match *self {
            Self::LuGre {
                sigma0,
                sigma1,
                viscous,
                ..
            } => {
                let z_dot = v - sigma0 * v.abs() * z / self.lugre_g(v);
                (z_dot, sigma0 * z + sigma1 * z_dot + viscous * v)
            }
            _ => unreachable!("only LuGre has a bristle state"),
        }
    }

    /// True for LuGre.
    pub fn is_dynamic(&self) -> bool {
        matches!(self, Self::LuGre { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lugre() -> TrueFriction {
        TrueFriction::LuGre {
            static_n: 6.0,
            coulomb_n: 3.75,
            stribeck_velocity: 0.1,
            sigma0: 1e5,
            sigma1: 316.0,
            viscous: 0.0,
        }
    }

    #[test]
    fn lugre_steady_state_is_its_curve() {
        let f = lugre();
        for v in [-0.5, -0.05, 0.02, 0.3] {
            let z_ss = f.lugre_g(v) * sgn(v) / 1e5;
            let (z_dot, force) = f.lugre(v, z_ss);
            assert!(z_dot.abs() < 1e-12);
            assert!((force - f.steady_state(v)).abs() < 1e-9);
        }
    }

    #[test]
    fn stribeck_falls_from_static_to_coulomb() {
        let f = TrueFriction::Stribeck {
            static_n: 6.0,
            coulomb_n: 3.75,
            stribeck_velocity: 0.1,
            exponent: Exponent::One,
            viscous: 0.0,
        };
        assert!((f.slip_force(1.0, 0.0) - 6.0).abs() < 1e-12);
        assert!(f.steady_state(0.3) < f.steady_state(0.1));
        assert!((f.steady_state(10.0) - 3.75).abs() < 1e-9);
        assert_eq!(f.static_limit(), 6.0);
    }
}
