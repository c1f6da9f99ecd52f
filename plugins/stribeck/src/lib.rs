//! The Stribeck friction model as a tribod plugin (method eq. 5):
//!
//! `F(v) = sgn(v) [F_c + (F_s - F_c) exp(-(|v| / v_s)^delta)] + F_v v`
//!
//! with `F_s = mu_static F_N` and `F_c = mu_coulomb F_N`, `F_N` from the model context.
//! Parameters (TOML, all optional, defaults from the method):
//!
//! ```toml
//! mu_static = 0.4
//! mu_coulomb = 0.25
//! stribeck_velocity_m_per_s = 0.1
//! exponent = 1.0            # 2.0 is the Gaussian variant
//! viscous_n_s_per_m = 0.0
//! ```

#![forbid(unsafe_code)]

use serde::Deserialize;
use tribo_plugin_api::{FrictionModel, ModelContext, TickInput, sgn};

/// Parameters as written in the TOML table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Static friction coefficient.
    pub mu_static: f64,
    /// Coulomb (kinetic) friction coefficient.
    pub mu_coulomb: f64,
    /// Stribeck velocity, m/s.
    pub stribeck_velocity_m_per_s: f64,
    /// Shape exponent delta.
    pub exponent: f64,
    /// Viscous coefficient, N s/m.
    pub viscous_n_s_per_m: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            mu_static: 0.4,
            mu_coulomb: 0.25,
            stribeck_velocity_m_per_s: 0.1,
            exponent: 1.0,
            viscous_n_s_per_m: 0.0,
        }
    }
}

/// The Stribeck curve, stateless.
#[derive(Debug, Clone, PartialEq)]
pub struct Stribeck {
    static_n: f64,
    coulomb_n: f64,
    stribeck_velocity: f64,
    exponent: Exponent,
    viscous: f64,
}

/// The shape's exponent, with the default, 1, apart: `powf(r, 1.0)` is `r` exactly, and a
/// tick saves libm's `pow`. (An `if delta == 1.0` on an `f64` field would not: the compiler,
/// knowing pow(r, 1) = r, folds the branch back into the call.)
#[derive(Debug, Clone, Copy, PartialEq)]
enum Exponent {
    One,
    Other(f64),
}

impl Exponent {
    fn of(self, r: f64) -> f64 {
        match self {
            Self::One => r,
            Self::Other(delta) => r.powf(delta),
        }
    }
}

impl Stribeck {
    /// The model from validated forces.
    pub fn from_params(p: &Params, normal_force_n: f64) -> Result<Self, String> {
        let checks = [
            ("mu_static", p.mu_static, p.mu_static >= 0.0),
            ("mu_coulomb", p.mu_coulomb, p.mu_coulomb >= 0.0),
            (
                "stribeck_velocity_m_per_s",
                p.stribeck_velocity_m_per_s,
                p.stribeck_velocity_m_per_s > 0.0,
            ),
            ("exponent", p.exponent, p.exponent > 0.0),
            (
                "viscous_n_s_per_m",
                p.viscous_n_s_per_m,
                p.viscous_n_s_per_m >= 0.0,
            ),
        ];
        for (name, value, ok) in checks {
            if !value.is_finite() || !ok {
                return Err(format!("parameter `{name}` = {value} is out of range"));
            }
        }
        if !(normal_force_n.is_finite() && normal_force_n >= 0.0) {
            return Err(format!(
                "context normal_force_n = {normal_force_n} is out of range"
            ));
        }
        Ok(Self {
            static_n: p.mu_static * normal_force_n,
            coulomb_n: p.mu_coulomb * normal_force_n,
            stribeck_velocity: p.stribeck_velocity_m_per_s,
            exponent: if p.exponent == 1.0 {
                Exponent::One
            } else {
                Exponent::Other(p.exponent)
            },
            viscous: p.viscous_n_s_per_m,
        })
    }

    /// `F(v)`, N.
    pub fn force(&self, v: f64) -> f64 {
        let shape = (-self.exponent.of(v.abs() / self.stribeck_velocity)).exp();
        sgn(v) * (self.coulomb_n + (self.static_n - self.coulomb_n) * shape) + self.viscous * v
    }
}

impl FrictionModel for Stribeck {
    const NAME: &'static str = "stribeck";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const STATE_FORMAT: &'static str = "stateless/1";

    fn create(params: &str, context: &ModelContext) -> Result<Self, String> {
        let p: Params =
            toml::from_str(params).map_err(|e| format!("stribeck parameters: {}", e.message()))?;
        Self::from_params(&p, context.normal_force_n)
    }
    fn estimate(&mut self, input: &TickInput) -> f64 {
        self.force(input.slip_velocity_m_per_s)
    }
    fn reset(&mut self) {}
    fn export_state(&self) -> Vec<u8> {
        Vec::new()
    }
    fn import_state(&mut self, state: &[u8]) -> Result<(), String> {
        tribo_plugin_api::import_no_state(Self::NAME, state)
    }
}

tribo_plugin_api::export_friction_model!(Stribeck);

#[cfg(test)]
mod tests {
    use super::*;
    use tribo_plugin_api::conformance;

    fn model(params: &str) -> Result<Stribeck, String> {
        Stribeck::create(params, &conformance::default_context())
    }

    #[test]
    fn passes_conformance() {
        conformance::check(|| model("").unwrap(), true).unwrap();
        conformance::check(
            || model("exponent = 2.0\nviscous_n_s_per_m = 0.5").unwrap(),
            true,
        )
        .unwrap();
    }

    #[test]
    fn the_default_exponent_gives_pows_very_bits() {
        let m = model("").unwrap();
        assert_eq!(m.exponent, Exponent::One);
        for i in -2000..=2000 {
            let v = f64::from(i) * 7.3e-4;
            let r = v.abs() / m.stribeck_velocity;
            let by_pow = sgn(v) * (m.coulomb_n + (m.static_n - m.coulomb_n) * (-r.powf(1.0)).exp());
            assert_eq!(m.force(v).to_bits(), by_pow.to_bits(), "v = {v}");
        }
    }

    #[test]
    fn curve_matches_the_method_at_the_belt_speed() {
        let m = model("").unwrap();
        let expected = 3.75 + 2.25 * (-3.0f64).exp();
        assert!((m.force(0.3) - expected).abs() < 1e-12);
        assert_eq!(m.force(-0.3), -m.force(0.3));
        assert!((m.force(1e-9) - 6.0).abs() < 1e-6, "tends to F_s at rest");
        assert_eq!(m.force(0.0), 0.0);
    }

    #[test]
    fn bad_parameters_are_named() {
        assert!(model("mu_static = -1.0").unwrap_err().contains("mu_static"));
        assert!(
            model("stribeck_velocity_m_per_s = 0.0")
                .unwrap_err()
                .contains("stribeck_velocity")
        );
        assert!(model("mu_statik = 0.4").unwrap_err().contains("mu_statik"));
        assert!(model("exponent = \"two\"").is_err());
    }
}
