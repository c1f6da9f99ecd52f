//! Rule extraction by data mining (method section 5), offline.
//!
//! 1. Clean: drop non-finite rows and stick samples (`|v_r|` below a threshold, where
//!    friction is no function of v); optionally smooth F with a moving average.
//! 2. Partition the range into M overlapping Gaussian sets (uniform centres or centres at
//!    quantiles of the data; neighbours cross at membership 0.5).
//! 3. Consequents: the membership-weighted mean of F per rule, with its support (sum of
//!    memberships) and spread (weighted standard deviation): no conflicting rules.
//! 4. Prune rules whose support is below a minimum and complete them from their nearest
//!    supported neighbours (interpolated between two, copied beyond the last), so every v
//!    in the range fires a rule with a meaningful consequent.
//! 5. Optionally refine theta by ridge least squares on the same data.
//! 6. Report the fit (against the data, and against the true friction when known).

use nalgebra::{DMatrix, DVector};

use crate::dnfis::Partition;
use crate::rulebase::{FORMAT, Fit, Input, Provenance, Rule, Rulebase};

/// One recorded pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Relative slip velocity, m/s.
    pub v: f64,
    /// Measured friction force, N.
    pub f: f64,
    /// True friction, N (NaN when unknown).
    pub truth: f64,
}

/// Where rule centres go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Centres {
    /// Evenly spaced over the range.
    Uniform,
    /// At quantiles of the cleaned data.
    Quantile,
}

/// Mining options.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    /// Number of rules M.
    pub rules: usize,
    /// Range; `None` for the observed range.
    pub range: Option<(f64, f64)>,
    /// Samples with `|v| <` this are stick samples and dropped, m/s.
    pub stick_threshold_m_per_s: f64,
    /// Moving-average window over F (1: none).
    pub smooth: usize,
    /// Centre placement.
    pub centres: Centres,
    /// Rules with less support are completed from neighbours.
    pub min_support: f64,
    /// Ridge parameter for the least-squares refinement; `None`: no refinement.
    pub ridge: Option<f64>,
    /// Smallest spacing of centres that still makes sense, m/s.
    pub min_spacing_m_per_s: f64,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            rules: 13,
            range: None,
            stick_threshold_m_per_s: 1e-3,
            smooth: 1,
            centres: Centres::Uniform,
            min_support: 1.0,
            ridge: None,
            min_spacing_m_per_s: 1e-3,
        }
    }
}

/// Why no rulebase could be mined.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MineError {
    /// Nothing left after cleaning.
    #[error(
        "no usable samples: {rows} rows read, {non_finite} non-finite and {stick} stick samples (|v_r| < threshold) dropped"
    )]
    Empty {
        /// Rows read.
        rows: usize,
        /// Non-finite rows dropped.
        non_finite: usize,
        /// Stick rows dropped.
        stick: usize,
    },
    /// Fewer rules than allowed, or a bad option.
    #[error("{0}")]
    BadOption(String),
    /// The range cannot hold that many rules.
    #[error(
        "the range [{v_min}, {v_max}] m/s is too narrow for {rules} rules (spacing {spacing:.3e} m/s < {min_spacing:.3e} m/s); use fewer rules or data over a wider range"
    )]
    RangeTooNarrow {
        /// Lower end.
        v_min: f64,
        /// Upper end.
        v_max: f64,
        /// Rules asked for.
        rules: usize,
        /// The spacing that would result.
        spacing: f64,
        /// The smallest allowed spacing.
        min_spacing: f64,
    },
    /// Not one rule had enough support.
    #[error("no rule has support >= {min_support}: the data do not cover the range")]
    NoSupportedRule {
        /// The minimum.
        min_support: f64,
    },
}

/// The result of mining.
#[derive(Debug, Clone, PartialEq)]
pub struct Mined {
    /// The rulebase (theta refined when ridge was asked for).
    pub rulebase: Rulebase,
    /// Samples used.
    pub used: usize,
    /// Non-finite rows dropped.
    pub dropped_non_finite: usize,
    /// Stick rows dropped.
    pub dropped_stick: usize,
}

fn rmse(
    partition: &Partition,
    theta: &DVector<f64>,
    data: &[Sample],
    target: impl Fn(&Sample) -> f64,
) -> f64 {
    let mut xi = DVector::zeros(partition.len());
    let sum: f64 = data
        .iter()
        .map(|s| {
            partition.basis_into(s.v, &mut xi);
            (theta.dot(&xi) - target(s)).powi(2)
        })
        .sum();
    (sum / data.len().max(1) as f64).sqrt()
}

fn quantile_partition(sorted_v: &[f64], rules: usize) -> Partition {
    let n = sorted_v.len();
    let centres = DVector::from_fn(rules, |l, _| {
        let q = l as f64 / (rules - 1) as f64;
        sorted_v[((q * (n - 1) as f64).round() as usize).min(n - 1)]
    });
    // Each width makes the set cross its neighbours (on average) at membership 0.5.
    let sigmas = DVector::from_fn(rules, |l, _| {
        let left = if l > 0 {
            centres[l] - centres[l - 1]
        } else {
            centres[1] - centres[0]
        };
        let right = if l + 1 < rules {
            centres[l + 1] - centres[l]
        } else {
            left
        };
        (0.25 * (left + right) / std::f64::consts::LN_2.sqrt()).max(1e-9)
    });
    Partition { centres, sigmas }
}

/// Mines a rulebase from `samples` (in recording order).
pub fn mine(
    samples: &[Sample],
    options: &Options,
    provenance: Provenance,
) -> Result<Mined, MineError> {
    check_options(options)?;
    let Cleaned {
        mut data,
        non_finite,
        stick,
    } = clean(samples, options)?;
    let empty = MineError::Empty {
        rows: samples.len(),
        non_finite,
        stick,
    };
    let (partition, (v_min, v_max)) = partition_of(&mut data, options, empty)?;
    let m = partition.len();
    let Consequents {
        support,
        mut theta,
        spread2,
    } = consequents(&partition, &data);
    let completed = complete(&partition, &support, options.min_support, &mut theta)?;
    let mut theta = DVector::from_vec(theta);
    let rmse_weighted_mean = rmse(&partition, &theta, &data, |s| s.f);
    if let Some(lambda) = options.ridge {
        refine(&partition, &data, lambda, &mut theta);
    }
    let refined = options.ridge.is_some();

    let truth_known = data.iter().all(|s| s.truth.is_finite());
    let rulebase = Rulebase {
        format: FORMAT.to_owned(),
        input: Input {
            v_min_m_per_s: v_min,
            v_max_m_per_s: v_max,
        },
        fit: Fit {
            rmse_data_n: rmse(&partition, &theta, &data, |s| s.f),
            rmse_true_n: truth_known.then(|| rmse(&partition, &theta, &data, |s| s.truth)),
            rmse_weighted_mean_n: refined.then_some(rmse_weighted_mean),
            refined: if refined { "ridge" } else { "none" }.to_owned(),
        },
        provenance: Provenance {
            used_rows: data.len() as u64,
            ..provenance
        },
        rules: (0..m)
            .map(|l| Rule {
                centre_m_per_s: partition.centres[l],
                sigma_m_per_s: partition.sigmas[l],
                theta_n: theta[l],
                support: support[l],
                spread_n: if support[l] > 0.0 {
                    (spread2[l] / support[l]).sqrt()
                } else {
                    0.0
                },
                completed: completed[l],
            })
            .collect(),
    };
    Ok(Mined {
        rulebase,
        used: data.len(),
        dropped_non_finite: non_finite,
        dropped_stick: stick,
    })
}

fn check_options(options: &Options) -> Result<(), MineError> {
    if options.rules < 2 {
        return Err(MineError::BadOption(format!(
            "at least 2 rules are needed, got {}",
            options.rules
        )));
    }
    if options.smooth == 0 {
        return Err(MineError::BadOption(
            "the smoothing window must be >= 1".to_owned(),
        ));
    }
    if let Some(lambda) = options.ridge
        && !(lambda >= 0.0 && lambda.is_finite())
    {
        return Err(MineError::BadOption(format!(
            "the ridge parameter must be >= 0, got {lambda}"
        )));
    }
    Ok(())
}

/// The samples mining uses, and how many were dropped.
struct Cleaned {
    data: Vec<Sample>,
    non_finite: usize,
    stick: usize,
}

/// Step 1, clean: non-finite rows and stick (|v| below the threshold) dropped, the force
/// smoothed by a centred moving mean.
fn clean(samples: &[Sample], options: &Options) -> Result<Cleaned, MineError> {
    let non_finite = samples
        .iter()
        .filter(|s| !(s.v.is_finite() && s.f.is_finite()))
        .count();
    let finite: Vec<Sample> = samples
        .iter()
        .copied()
        .filter(|s| s.v.is_finite() && s.f.is_finite())
        .collect();
    let mut data: Vec<Sample> = finite
        .iter()
        .copied()
        .filter(|s| s.v.abs() >= options.stick_threshold_m_per_s)
        .collect();
    let stick = finite.len() - data.len();
    if data.is_empty() {
        return Err(MineError::Empty {
            rows: samples.len(),
            non_finite,
            stick,
        });
    }
    if options.smooth > 1 {
        let w = options.smooth;
        let raw: Vec<f64> = data.iter().map(|s| s.f).collect();
        for (i, s) in data.iter_mut().enumerate() {
            let lo = i.saturating_sub(w / 2);
            let hi = (i + w / 2 + 1).min(raw.len());
            s.f = raw[lo..hi].iter().sum::<f64>() / (hi - lo) as f64;
        }
    }
    Ok(Cleaned {
        data,
        non_finite,
        stick,
    })
}

/// Step 2, partition: the range (given, or the data's), the data outside it dropped, and
/// the fuzzy sets over it; `empty` when no sample is left in the range.
fn partition_of(
    data: &mut Vec<Sample>,
    options: &Options,
    empty: MineError,
) -> Result<(Partition, (f64, f64)), MineError> {
    let (v_min, v_max) = options.range.unwrap_or_else(|| {
        data.iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                (lo.min(s.v), hi.max(s.v))
            })
    });
    let spacing = (v_max - v_min) / (options.rules - 1) as f64;
    if spacing.is_nan() || spacing < options.min_spacing_m_per_s {
        return Err(MineError::RangeTooNarrow {
            v_min,
            v_max,
            rules: options.rules,
            spacing,
            min_spacing: options.min_spacing_m_per_s,
        });
    }
    data.retain(|s| s.v >= v_min && s.v <= v_max);
    if data.is_empty() {
        return Err(empty);
    }
    let partition = match options.centres {
        Centres::Uniform => Partition::uniform(options.rules, v_min, v_max),
        Centres::Quantile => {
            let mut v: Vec<f64> = data.iter().map(|s| s.v).collect();
            v.sort_by(f64::total_cmp);
            quantile_partition(&v, options.rules)
        }
    };
    Ok((partition, (v_min, v_max)))
}

/// Each rule's support (its memberships summed), weighted-mean consequent and weighted
/// squared spread.
struct Consequents {
    support: Vec<f64>,
    theta: Vec<f64>,
    spread2: Vec<f64>,
}

/// Step 3: the weighted-mean consequents, their support and spread.
fn consequents(partition: &Partition, data: &[Sample]) -> Consequents {
    let m = partition.len();
    let mut support = vec![0.0; m];
    let mut weighted = vec![0.0; m];
    for s in data {
        for l in 0..m {
            let mu = partition.membership(l, s.v);
            support[l] += mu;
            weighted[l] += mu * s.f;
        }
    }
    let theta: Vec<f64> = (0..m)
        .map(|l| {
            if support[l] > 0.0 {
                weighted[l] / support[l]
            } else {
                0.0
            }
        })
        .collect();
    let mut spread2 = vec![0.0; m];
    for s in data {
        for l in 0..m {
            spread2[l] += partition.membership(l, s.v) * (s.f - theta[l]).powi(2);
        }
    }
    Consequents {
        support,
        theta,
        spread2,
    }
}

/// Step 4, prune and complete: a rule with less than `min_support` takes its consequent
/// from its supported neighbours (interpolated between them, or the one there is).
/// Returns which rules were completed.
fn complete(
    partition: &Partition,
    support: &[f64],
    min_support: f64,
    theta: &mut [f64],
) -> Result<Vec<bool>, MineError> {
    let m = partition.len();
    let supported: Vec<usize> = (0..m).filter(|&l| support[l] >= min_support).collect();
    if supported.is_empty() {
        return Err(MineError::NoSupportedRule { min_support });
    }
    let mut completed = vec![false; m];
    for l in 0..m {
        if support[l] >= min_support {
            continue;
        }
        completed[l] = true;
        let left = supported.iter().rev().find(|&&j| j < l).copied();
        let right = supported.iter().find(|&&j| j > l).copied();
        theta[l] = match (left, right) {
            (Some(a), Some(b)) => {
                let t = (partition.centres[l] - partition.centres[a])
                    / (partition.centres[b] - partition.centres[a]);
                theta[a] + t * (theta[b] - theta[a])
            }
            (Some(a), None) => theta[a],
            (None, Some(b)) => theta[b],
            (None, None) => unreachable!("at least one rule is supported"),
        };
    }
    Ok(completed)
}

/// Step 5, ridge least squares: (Phi^T Phi + lambda I) theta = Phi^T F, accumulated row by
/// row, each rule pulled towards its value so far (a completed rule towards its completed
/// value, not towards 0). A singular system leaves `theta` as it was.
fn refine(partition: &Partition, data: &[Sample], lambda: f64, theta: &mut DVector<f64>) {
    let m = partition.len();
    let mut gram = DMatrix::<f64>::zeros(m, m);
    let mut rhs = DVector::<f64>::zeros(m);
    let mut xi = DVector::zeros(m);
    for s in data {
        partition.basis_into(s.v, &mut xi);
        gram.ger(1.0, &xi, &xi, 1.0);
        rhs.axpy(s.f, &xi, 1.0);
    }
    for l in 0..m {
        gram[(l, l)] += lambda;
        rhs[l] += lambda * theta[l];
    }
    if let Some(solution) = gram.cholesky().map(|c| c.solve(&rhs)) {
        *theta = solution;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stribeck(v: f64) -> f64 {
        v.signum() * (3.75 + 2.25 * (-v.abs() / 0.1).exp())
    }

    /// A sweep of `n` samples over [lo, hi] with deterministic pseudo-noise of std `s`.
    fn sweep(n: usize, lo: f64, hi: f64, s: f64) -> Vec<Sample> {
        let mut state = 12345u64;
        let mut gauss = move || {
            // Sum of 12 uniforms minus 6: close enough to N(0, 1) for these checks.
            (0..12)
                .map(|_| {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    (state >> 11) as f64 / (1u64 << 53) as f64
                })
                .sum::<f64>()
                - 6.0
        };
        (0..n)
            .map(|i| {
                let v = lo + (hi - lo) * i as f64 / (n - 1) as f64;
                Sample {
                    v,
                    f: stribeck(v) + s * gauss(),
                    truth: stribeck(v),
                }
            })
            .collect()
    }

    fn model(m: &Mined) -> (Partition, DVector<f64>) {
        m.rulebase.to_model()
    }

    #[test]
    fn noise_free_stribeck_is_recovered_within_two_percent_of_the_static_force() {
        // The falling branch from half the Stribeck velocity up: near v = 0 the curve jumps
        // (sgn) and a normalised Gaussian basis cannot follow a steep slope at the edge of
        // its range, so identification data start above the stick band.
        let data = sweep(20_000, 0.05, 1.0, 0.0);
        let options = Options {
            ridge: Some(1e-6),
            ..Options::default()
        };
        let mined = mine(&data, &options, Provenance::default()).unwrap();
        let (p, theta) = model(&mined);
        let worst = data
            .iter()
            .map(|s| (p.basis(s.v).dot(&theta) - s.truth).abs())
            .fold(0.0, f64::max);

        assert!(worst < 0.02 * 6.0, "worst deviation {worst} N");
        // Every v in the range fires some rule noticeably.
        for s in &data {
            let strongest = (0..p.len())
                .map(|l| p.membership(l, s.v))
                .fold(0.0, f64::max);
            assert!(strongest >= 0.5, "v = {} fires no rule", s.v);
        }
        assert!(mined.rulebase.fit.rmse_true_n.unwrap() < 0.05);
    }

    #[test]
    fn noise_moves_the_consequents_by_about_sigma_over_root_n() {
        let clean = mine(
            &sweep(13_000, 0.05, 1.0, 0.0),
            &Options::default(),
            Provenance::default(),
        )
        .unwrap();
        let noisy = mine(
            &sweep(13_000, 0.05, 1.0, 0.5),
            &Options::default(),
            Provenance::default(),
        )
        .unwrap();
        for (a, b) in clean.rulebase.rules.iter().zip(&noisy.rulebase.rules) {
            // The effective number of points per rule is its support.
            let expected = 0.5 / a.support.sqrt();
            let moved = (a.theta_n - b.theta_n).abs();
            assert!(
                moved < 4.0 * expected,
                "moved {moved}, expected about {expected}"
            );
        }
        let rms_moved = (clean
            .rulebase
            .rules
            .iter()
            .zip(&noisy.rulebase.rules)
            .map(|(a, b)| (a.theta_n - b.theta_n).powi(2))
            .sum::<f64>()
            / 13.0)
            .sqrt();
        let rms_expected = (clean
            .rulebase
            .rules
            .iter()
            .map(|r| 0.25 / r.support)
            .sum::<f64>()
            / 13.0)
            .sqrt();
        assert!(
            rms_moved > 0.3 * rms_expected && rms_moved < 3.0 * rms_expected,
            "{rms_moved} vs {rms_expected}"
        );
        // The spread reports the noise.
        let spread = noisy.rulebase.rules[6].spread_n;
        assert!((spread - 0.5).abs() < 0.1, "spread {spread}");
    }

    #[test]
    fn cleaning_drops_non_finite_and_stick_samples() {
        let mut data = sweep(1000, 0.1, 1.0, 0.0);
        data.push(Sample {
            v: f64::NAN,
            f: 1.0,
            truth: f64::NAN,
        });
        data.push(Sample {
            v: 0.0,
            f: 5.0,
            truth: 5.0,
        });
        let mined = mine(&data, &Options::default(), Provenance::default()).unwrap();
        assert_eq!(
            (mined.dropped_non_finite, mined.dropped_stick, mined.used),
            (1, 1, 1000)
        );
    }

    #[test]
    fn gaps_are_completed_from_neighbours() {
        let mut data = sweep(2000, -0.2, -0.05, 0.0);
        data.extend(sweep(2000, 0.5, 1.0, 0.0));
        let options = Options {
            range: Some((-0.2, 1.0)),
            ..Options::default()
        };
        let mined = mine(&data, &options, Provenance::default()).unwrap();
        let rules = &mined.rulebase.rules;
        let completed: Vec<bool> = rules.iter().map(|r| r.completed).collect();
        assert!(completed[3] && completed[4], "{completed:?}");
        assert!(!completed[0] && !completed[12]);
        // Interpolated between the nearest supported rules on either side.
        let (a, b) = (
            rules
                .iter()
                .rposition(|r| !r.completed && r.centre_m_per_s < 0.1)
                .unwrap(),
            rules
                .iter()
                .position(|r| !r.completed && r.centre_m_per_s > 0.1)
                .unwrap(),
        );
        let l = 4;
        let t = (rules[l].centre_m_per_s - rules[a].centre_m_per_s)
            / (rules[b].centre_m_per_s - rules[a].centre_m_per_s);
        assert!(
            (rules[l].theta_n - (rules[a].theta_n + t * (rules[b].theta_n - rules[a].theta_n)))
                .abs()
                < 1e-12
        );
    }

    #[test]
    fn clear_errors() {
        assert!(matches!(
            mine(&[], &Options::default(), Provenance::default()),
            Err(MineError::Empty { .. })
        ));
        let narrow = sweep(100, 0.3, 0.301, 0.0);
        let err = mine(&narrow, &Options::default(), Provenance::default()).unwrap_err();
        assert!(matches!(err, MineError::RangeTooNarrow { .. }), "{err}");
        assert!(err.to_string().contains("too narrow for 13 rules"));
    }

    #[test]
    fn quantile_centres_follow_the_data() {
        let mut data = sweep(9000, 0.1, 0.4, 0.0);
        data.extend(sweep(1000, 0.4, 1.0, 0.0));
        let options = Options {
            centres: Centres::Quantile,
            ..Options::default()
        };
        let mined = mine(&data, &options, Provenance::default()).unwrap();
        let below = mined
            .rulebase
            .rules
            .iter()
            .filter(|r| r.centre_m_per_s < 0.4)
            .count();
        assert!(
            below >= 10,
            "{below} of 13 centres where 90 % of the data is"
        );
    }
}
