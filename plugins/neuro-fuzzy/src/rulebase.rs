//! The rulebase file: the mined (or learnt) rules as TOML, with fit and provenance.
//!
//! ```toml
//! format = "tribo-rulebase/1"
//!
//! [input]
//! v_min_m_per_s = -0.2
//! v_max_m_per_s = 1.0
//!
//! [fit]                      # how well the rules fit the data they were mined from
//! rmse_data_n = 0.051
//! rmse_true_n = 0.012        # only when the data carried the true friction
//! refined = "ridge"          # "none" or "ridge"
//!
//! [provenance]
//! file = "ident-plant.csv"
//! rows = 60000
//! used_rows = 59800
//! sha256 = "..."
//!
//! [[rules]]
//! centre_m_per_s = -0.2
//! sigma_m_per_s = 0.06
//! theta_n = -3.9
//! support = 412.5            # sum of memberships over the data
//! spread_n = 0.05            # membership-weighted standard deviation of F: the confidence
//! completed = false          # true when filled from neighbours (no data)
//! ```

use std::path::Path;

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use crate::dnfis::Partition;

/// The format tag of this file version.
pub const FORMAT: &str = "tribo-rulebase/1";

/// One rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rule {
    /// Centre of the Gaussian set, m/s.
    pub centre_m_per_s: f64,
    /// Width of the Gaussian set, m/s.
    pub sigma_m_per_s: f64,
    /// Consequent (output weight), N.
    pub theta_n: f64,
    /// Support: sum of memberships over the data.
    #[serde(default)]
    pub support: f64,
    /// Membership-weighted standard deviation of F around theta, N.
    #[serde(default)]
    pub spread_n: f64,
    /// Filled from neighbours because the rule had too little data.
    #[serde(default)]
    pub completed: bool,
}

/// Input range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Input {
    /// Lower end, m/s.
    pub v_min_m_per_s: f64,
    /// Upper end, m/s.
    pub v_max_m_per_s: f64,
}

/// Fit errors.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fit {
    /// RMSE against the data, N.
    pub rmse_data_n: f64,
    /// RMSE against the true friction, N, when known.
    pub rmse_true_n: Option<f64>,
    /// RMSE of the weighted-mean consequents before refinement, N.
    pub rmse_weighted_mean_n: Option<f64>,
    /// `none` or `ridge`.
    pub refined: String,
}

/// Where the data came from.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// Data file name.
    pub file: String,
    /// Rows read.
    pub rows: u64,
    /// Rows used after cleaning.
    pub used_rows: u64,
    /// SHA-256 of the data file.
    pub sha256: String,
}

/// A rulebase file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rulebase {
    /// Must be [`FORMAT`].
    pub format: String,
    /// Input range.
    pub input: Input,
    /// Fit.
    #[serde(default)]
    pub fit: Fit,
    /// Provenance.
    #[serde(default)]
    pub provenance: Provenance,
    /// The rules, by increasing centre.
    pub rules: Vec<Rule>,
}

impl Rulebase {
    /// The partition and weights of the rules.
    pub fn to_model(&self) -> (Partition, DVector<f64>) {
        let n = self.rules.len();
        (
            Partition {
                centres: DVector::from_fn(n, |l, _| self.rules[l].centre_m_per_s),
                sigmas: DVector::from_fn(n, |l, _| self.rules[l].sigma_m_per_s),
            },
            DVector::from_fn(n, |l, _| self.rules[l].theta_n),
        )
    }

    /// A rulebase of `partition` and `theta`, without fit or provenance.
    pub fn from_model(partition: &Partition, theta: &DVector<f64>, v_min: f64, v_max: f64) -> Self {
        Self {
            format: FORMAT.to_owned(),
            input: Input {
                v_min_m_per_s: v_min,
                v_max_m_per_s: v_max,
            },
            fit: Fit {
                refined: "none".to_owned(),
                ..Fit::default()
            },
            provenance: Provenance::default(),
            rules: (0..partition.len())
                .map(|l| Rule {
                    centre_m_per_s: partition.centres[l],
                    sigma_m_per_s: partition.sigmas[l],
                    theta_n: theta[l],
                    support: 0.0,
                    spread_n: 0.0,
                    completed: false,
                })
                .collect(),
        }
    }

    /// Checks the format tag and every rule.
    pub fn validate(&self) -> Result<(), String> {
        if self.format != FORMAT {
            return Err(format!("format is {:?}, expected {FORMAT:?}", self.format));
        }
        if self.rules.is_empty() {
            return Err("the rulebase has no rules".to_owned());
        }
        for (i, r) in self.rules.iter().enumerate() {
            if !(r.centre_m_per_s.is_finite() && r.theta_n.is_finite()) {
                return Err(format!("rules[{i}]: centre and theta must be finite"));
            }
            if !(r.sigma_m_per_s.is_finite() && r.sigma_m_per_s > 0.0) {
                return Err(format!(
                    "rules[{i}].sigma_m_per_s = {} must be > 0",
                    r.sigma_m_per_s
                ));
            }
        }
        Ok(())
    }

    /// Parses and validates TOML text.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let rb: Self = toml::from_str(text).map_err(|e| e.to_string())?;
        rb.validate()?;
        Ok(rb)
    }

    /// Reads and validates a rulebase file.
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read rulebase {}: {e}", path.display()))?;
        Self::from_toml(&text).map_err(|e| format!("rulebase {}: {e}", path.display()))
    }

    /// TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a rulebase serialises")
    }
}
