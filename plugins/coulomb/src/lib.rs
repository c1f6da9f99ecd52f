//! The Coulomb friction model as a tribod plugin (method eq. 4): `F(v) = F_c sgn(v)`,
//! `F_c = mu_coulomb F_N` with `F_N` from the model context.
//!
//! Parameters (TOML, all optional):
//!
//! ```toml
//! mu_coulomb = 0.25
//! # 0 (default) is the ideal relay; > 0 replaces sgn(v) by tanh(v / smoothing) so the
//! # compensation does not chatter around v = 0.
//! smoothing_velocity_m_per_s = 0.0
//! ```

#![forbid(unsafe_code)]

use serde::Deserialize;
use tribo_plugin_api::{FrictionModel, ModelContext, TickInput, sgn};

/// Parameters as written in the TOML table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Coulomb friction coefficient.
    pub mu_coulomb: f64,
    /// Width of the tanh smoothing, m/s; 0 for the ideal relay.
    pub smoothing_velocity_m_per_s: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            mu_coulomb: 0.25,
            smoothing_velocity_m_per_s: 0.0,
        }
    }
}

/// Coulomb friction, stateless.
#[derive(Debug, Clone, PartialEq)]
pub struct Coulomb {
    coulomb_n: f64,
    smoothing: f64,
}

impl Coulomb {
    /// `F(v)`, N.
    pub fn force(&self, v: f64) -> f64 {
        if self.smoothing > 0.0 {
            self.coulomb_n * (v / self.smoothing).tanh()
        } else {
            self.coulomb_n * sgn(v)
        }
    }
}

impl FrictionModel for Coulomb {
    const NAME: &'static str = "coulomb";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const STATE_FORMAT: &'static str = "stateless/1";

    fn create(params: &str, context: &ModelContext) -> Result<Self, String> {
        let p: Params =
            toml::from_str(params).map_err(|e| format!("coulomb parameters: {}", e.message()))?;
        if !(p.mu_coulomb.is_finite() && p.mu_coulomb >= 0.0) {
            return Err(format!(
                "parameter `mu_coulomb` = {} is out of range",
                p.mu_coulomb
            ));
        }
        if !(p.smoothing_velocity_m_per_s.is_finite() && p.smoothing_velocity_m_per_s >= 0.0) {
            return Err(format!(
                "parameter `smoothing_velocity_m_per_s` = {} is out of range",
                p.smoothing_velocity_m_per_s
            ));
        }
        if !(context.normal_force_n.is_finite() && context.normal_force_n >= 0.0) {
            return Err(format!(
                "context normal_force_n = {} is out of range",
                context.normal_force_n
            ));
        }
        Ok(Self {
            coulomb_n: p.mu_coulomb * context.normal_force_n,
            smoothing: p.smoothing_velocity_m_per_s,
        })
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

tribo_plugin_api::export_friction_model!(Coulomb);

#[cfg(test)]
mod tests {
    use super::*;
    use tribo_plugin_api::conformance;

    fn model(params: &str) -> Result<Coulomb, String> {
        Coulomb::create(params, &conformance::default_context())
    }

    #[test]
    fn passes_conformance() {
        conformance::check(|| model("").unwrap(), true).unwrap();
        conformance::check(|| model("smoothing_velocity_m_per_s = 0.01").unwrap(), true).unwrap();
    }

    #[test]
    fn relay_of_coulomb_force() {
        let m = model("").unwrap();
        assert_eq!(m.force(0.3), 3.75);
        assert_eq!(m.force(-1e-9), -3.75);
        assert_eq!(m.force(0.0), 0.0);
    }

    #[test]
    fn bad_parameters_are_named() {
        assert!(
            model("mu_coulomb = nan")
                .unwrap_err()
                .contains("mu_coulomb")
        );
        assert!(model("speed = 1.0").unwrap_err().contains("speed"));
    }
}
