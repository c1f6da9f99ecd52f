//! What the benches that take two sides in turns report over their rounds: a median and
//! its 95 % percentile-bootstrap interval.

#![allow(dead_code)]

pub fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The 95 % percentile-bootstrap interval of the median (a fixed-seed generator: the same
/// rounds give the same interval).
pub fn interval(values: &[f64]) -> (f64, f64) {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut medians: Vec<f64> = (0..2000)
        .map(|_| {
            let resample: Vec<f64> = (0..values.len())
                .map(|_| values[(next() % values.len() as u64) as usize])
                .collect();
            median(&resample)
        })
        .collect();
    medians.sort_by(f64::total_cmp);
    (medians[50], medians[1949])
}

/// Each round's `a / b`.
pub fn ratios(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(a, b)| a / b).collect()
}

/// `values`' median and its 95 % bootstrap interval, as "m [95 % bootstrap low, high]",
/// each multiplied by `scale` and printed with `decimals` decimals.
pub fn with_interval(values: &[f64], scale: f64, decimals: usize) -> String {
    let (low, high) = interval(values);
    format!(
        "{:.decimals$} [95 % bootstrap {:.decimals$}, {:.decimals$}]",
        scale * median(values),
        scale * low,
        scale * high
    )
}

/// CPUs for the two sides, the measuring side's first, where the host has two.
pub fn two_cpus() -> Option<(usize, usize)> {
    std::thread::available_parallelism()
        .is_ok_and(|n| n.get() >= 2)
        .then_some((0, 1))
}
