//! Figures of merit from the plant's ground truth, as the report and the tests measure
//! them: how the error answers a step of the belt speed.
//!
//! Every figure is taken from the true error `e = x - x_ref` of the plant's trace, never
//! from the noisy measurement.

/// The error bound the figures count time against, m (10 um).
pub const BACK_UNDER_M: f64 = 1e-5;

/// The time after which |e| stays below [`BACK_UNDER_M`] to the end of the trace, s (0 when
/// it always was); `None` when the last row is not below it.
pub fn settled(time_s: &[f64], error_m: &[f64]) -> Option<f64> {
    match error_m.iter().rposition(|e| e.abs() >= BACK_UNDER_M) {
        None => Some(0.0),
        Some(i) if i + 1 < error_m.len() => Some(time_s[i + 1]),
        Some(_) => None,
    }
}

/// How the error answered one step of the belt speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepFigures {
    /// When the belt stepped, s.
    pub at_s: f64,
    /// The speed before and after, m/s.
    pub speeds_m_per_s: (f64, f64),
    /// The largest |e| from the step to the next, m.
    pub peak_m: f64,
    /// From the step until |e| stays below [`BACK_UNDER_M`] up to the next step, s; `None`
    /// when it is not below it by then.
    pub back_under_s: Option<f64>,
    /// |mean e| over the last second before the next step (or the end), m.
    pub steady_m: f64,
    /// RMS e over that second, m.
    pub steady_rms_m: f64,
}

/// The figures of every step of the belt speed in a trace (`time_s`, the true error and
/// the belt speed, row by row). A step is a change of the belt speed by more than 1 mm/s
/// from one row to the next: a sweep changes it far less.
pub fn steps(time_s: &[f64], error_m: &[f64], belt_m_per_s: &[f64]) -> Vec<StepFigures> {
    let n = time_s.len().min(error_m.len()).min(belt_m_per_s.len());
    let starts: Vec<usize> = (1..n)
        .filter(|&i| (belt_m_per_s[i] - belt_m_per_s[i - 1]).abs() > 1e-3)
        .collect();
    starts
        .iter()
        .enumerate()
        .map(|(k, &start)| {
            let end = starts.get(k + 1).copied().unwrap_or(n);
            let at_s = time_s[start];
            let e = &error_m[start..end];
            let peak_m = e.iter().map(|e| e.abs()).fold(0.0, f64::max);
            let back_under_s = settled(&time_s[start..end], e).map(|t| (t - at_s).max(0.0));
            let last = time_s[end - 1];
            let tail: Vec<f64> = (start..end)
                .filter(|&i| time_s[i] > last - 1.0)
                .map(|i| error_m[i])
                .collect();
            let count = tail.len().max(1) as f64;
            StepFigures {
                at_s,
                speeds_m_per_s: (belt_m_per_s[start - 1], belt_m_per_s[start]),
                peak_m,
                back_under_s,
                steady_m: (tail.iter().sum::<f64>() / count).abs(),
                steady_rms_m: (tail.iter().map(|e| e * e).sum::<f64>() / count).sqrt(),
            }
        })
        .collect()
}

/// The worst of each figure over `steps`: peak, time back under 10 um (`None` when one
/// step never got back), steady error.
pub fn worst(steps: &[StepFigures]) -> Option<(f64, Option<f64>, f64)> {
    let first = steps.first()?;
    Some(steps.iter().fold(
        (first.peak_m, first.back_under_s, first.steady_m),
        |(peak, back, steady), s| {
            (
                peak.max(s.peak_m),
                back.zip(s.back_under_s).map(|(a, b)| a.max(b)),
                steady.max(s.steady_m),
            )
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_is_measured_from_the_belt_speed_column() {
        // 1 kHz, a step at 1 s: the error jumps to 50 um and decays by 1e-3 per tick.
        let time: Vec<f64> = (0..3000).map(|i| i as f64 * 1e-3).collect();
        let belt: Vec<f64> = time
            .iter()
            .map(|t| if *t < 1.0 { 0.3 } else { 0.6 })
            .collect();
        let error: Vec<f64> = time
            .iter()
            .map(|t| {
                if *t < 1.0 {
                    0.0
                } else {
                    5e-5 * (-(t - 1.0) * 10.0).exp()
                }
            })
            .collect();
        let s = steps(&time, &error, &belt);
        assert_eq!(s.len(), 1);
        assert_eq!(s[0].at_s, 1.0);
        assert_eq!(s[0].speeds_m_per_s, (0.3, 0.6));
        assert!((s[0].peak_m - 5e-5).abs() < 1e-12);
        // 5e-5 exp(-10 t) < 1e-5 once t > ln(5)/10 = 0.161 s.
        assert!(
            (s[0].back_under_s.unwrap() - 0.161).abs() < 2e-3,
            "{:?}",
            s[0]
        );
        assert!(s[0].steady_m < 1e-8);
        // A sweep is no step.
        let sweep: Vec<f64> = time.iter().map(|t| 0.05 + t * 0.0158).collect();
        assert!(steps(&time, &error, &sweep).is_empty());
        // Never back under 10 um before the trace ends.
        let stuck: Vec<f64> = time
            .iter()
            .map(|t| if *t < 1.0 { 0.0 } else { 2e-5 })
            .collect();
        assert_eq!(steps(&time, &stuck, &belt)[0].back_under_s, None);
        assert_eq!(worst(&steps(&time, &stuck, &belt)).unwrap().1, None);
    }
}
