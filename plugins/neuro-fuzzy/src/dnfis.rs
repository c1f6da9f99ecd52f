//! The data-mining-based neuro-fuzzy inference system (method section 4).
//!
//! Rules `l = 1..M`: IF v_r is A_l THEN F = theta_l, with Gaussian memberships
//! `mu_l(v) = exp(-((v - c_l)/sigma_l)^2)`, fuzzy basis functions
//! `xi_l = mu_l / sum_j mu_j`, and output `F_hat = theta^T xi`. As a network: input,
//! membership, normalisation and a linear output layer with weights theta.

use nalgebra::DVector;

/// Antecedents of the rules: centres and widths of the Gaussian sets.
#[derive(Debug, Clone, PartialEq)]
pub struct Partition {
    /// Centres c_l, m/s.
    pub centres: DVector<f64>,
    /// Widths sigma_l, m/s.
    pub sigmas: DVector<f64>,
}

impl Partition {
    /// `rules` uniform centres over `[v_min, v_max]`, widths such that neighbours cross at
    /// membership 0.5.
    pub fn uniform(rules: usize, v_min: f64, v_max: f64) -> Self {
        assert!(rules >= 2 && v_max > v_min, "validated by the callers");
        let spacing = (v_max - v_min) / (rules - 1) as f64;
        let sigma = 0.5 * spacing / std::f64::consts::LN_2.sqrt();
        Self {
            centres: DVector::from_fn(rules, |l, _| v_min + spacing * l as f64),
            sigmas: DVector::from_element(rules, sigma),
        }
    }

    /// Number of rules.
    pub fn len(&self) -> usize {
        self.centres.len()
    }

    /// True when there are no rules.
    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// Membership of `v` in rule `l`.
    pub fn membership(&self, l: usize, v: f64) -> f64 {
        let d = (v - self.centres[l]) / self.sigmas[l];
        (-d * d).exp()
    }

    /// Writes the fuzzy basis functions xi(v) into `xi` (length M) without allocating.
    /// Far outside the range every membership underflows; then the nearest rule takes all.
    pub fn basis_into(&self, v: f64, xi: &mut DVector<f64>) {
        let mut sum = 0.0;
        for l in 0..self.len() {
            let mu = self.membership(l, v);
            xi[l] = mu;
            sum += mu;
        }
        if sum > f64::MIN_POSITIVE {
            *xi /= sum;
        } else {
            xi.fill(0.0);
            let nearest = self
                .centres
                .iter()
                .enumerate()
                .min_by(|a, b| (a.1 - v).abs().total_cmp(&(b.1 - v).abs()))
                .map(|(l, _)| l)
                .unwrap_or(0);
            xi[nearest] = 1.0;
        }
    }

    /// How many rules each side of its largest entry the basis xi(v) reaches, for v in
    /// `[lo, hi]`: beyond them its entries hold less than `f64::EPSILON` of its mass
    /// together. Gaussian rules ordered by centre, each crossing its neighbours at 0.5,
    /// reach 4; unordered or very wide rules reach further (up to M - 1). Takes
    /// `(min(8 M, 4096) + M) M` memberships: for `create`, not for a tick.
    pub fn reach(&self, lo: f64, hi: f64) -> usize {
        let m = self.len();
        let points = (8 * m).clamp(2, 4096);
        let grid = (0..points).map(|i| lo + (hi - lo) * i as f64 / (points - 1) as f64);
        let mut xi = DVector::zeros(m);
        let mut reach = 0;
        for v in grid.chain(
            self.centres
                .iter()
                .copied()
                .filter(|c| (lo..=hi).contains(c)),
        ) {
            self.basis_into(v, &mut xi);
            let peak = xi.iamax();
            // Widen the window while what lies outside it is more than EPSILON of the mass.
            let mut h = reach;
            loop {
                let (a, b) = (peak.saturating_sub(h), (peak + h).min(m - 1));
                let outside: f64 = xi.rows(0, a).sum() + xi.rows(b + 1, m - 1 - b).sum();
                if outside <= f64::EPSILON || (a == 0 && b == m - 1) {
                    break;
                }
                h += 1;
            }
            reach = h;
        }
        reach
    }

    /// xi(v), allocating (for offline use).
    pub fn basis(&self, v: f64) -> DVector<f64> {
        let mut xi = DVector::zeros(self.len());
        self.basis_into(v, &mut xi);
        xi
    }
}

impl Partition {
    /// The best weights theta* for `curve` on `[lo, hi]`: least squares over `points`
    /// evenly spaced samples (the reference of the Lyapunov function V).
    pub fn best_weights(
        &self,
        curve: impl Fn(f64) -> f64,
        lo: f64,
        hi: f64,
        points: usize,
    ) -> DVector<f64> {
        let m = self.len();
        let mut gram = nalgebra::DMatrix::<f64>::zeros(m, m);
        let mut rhs = DVector::<f64>::zeros(m);
        let mut xi = DVector::zeros(m);
        for i in 0..points.max(2) {
            let v = lo + (hi - lo) * i as f64 / (points.max(2) - 1) as f64;
            self.basis_into(v, &mut xi);
            gram.ger(1.0, &xi, &xi, 1.0);
            rhs.axpy(curve(v), &xi, 1.0);
        }
        for l in 0..m {
            gram[(l, l)] += 1e-9;
        }
        gram.cholesky().map(|c| c.solve(&rhs)).unwrap_or(rhs)
    }
}

impl Partition {
    /// The largest `|F_hat(v) - F(v)| / |F(v)|` with weights `theta` over `points` evenly
    /// spaced samples of `[lo, hi]`: how closely the rules match `curve` there.
    pub fn worst_relative_error(
        &self,
        theta: &DVector<f64>,
        curve: impl Fn(f64) -> f64,
        lo: f64,
        hi: f64,
        points: usize,
    ) -> f64 {
        let points = points.max(2);
        (0..points)
            .map(|i| {
                let v = lo + (hi - lo) * i as f64 / (points - 1) as f64;
                let truth = curve(v);
                (self.basis(v).dot(theta) - truth).abs() / truth.abs()
            })
            .fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbours_cross_at_one_half_and_basis_sums_to_one() {
        let p = Partition::uniform(13, -0.2, 1.0);
        let midpoint = 0.5 * (p.centres[3] + p.centres[4]);
        assert!((p.membership(3, midpoint) - 0.5).abs() < 1e-12);
        assert!((p.membership(4, midpoint) - 0.5).abs() < 1e-12);
        for v in [-5.0, -0.2, 0.0, 0.3, 0.77, 1.0, 40.0] {
            let xi = p.basis(v);
            assert!((xi.sum() - 1.0).abs() < 1e-12, "at {v}");
            assert!(xi.iter().all(|x| *x >= 0.0));
        }
        assert_eq!(p.basis(40.0)[12], 1.0);
    }

    #[test]
    fn ordered_rules_reach_a_few_neighbours_and_unordered_ones_further() {
        for m in [13, 50, 200] {
            let p = Partition::uniform(m, -0.2, 1.0);
            assert_eq!(p.reach(-0.2, 1.0), 4, "{m} rules");
        }
        // Two rules swapped: a basis peaking at one has its neighbour's mass far away.
        let mut p = Partition::uniform(50, -0.2, 1.0);
        p.centres.swap_rows(3, 40);
        assert!(p.reach(-0.2, 1.0) >= 36, "{}", p.reach(-0.2, 1.0));
    }
}
