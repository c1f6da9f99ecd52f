//! Latency histograms both processes keep: preallocated HDR histograms (1 ns to 60 s,
//! 3 significant digits) that record without allocating, and their percentile summary.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// A preallocated latency histogram in nanoseconds.
#[derive(Debug, Clone)]
pub struct Latency(Histogram<u64>);

/// Percentiles of a histogram, ns.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Percentiles {
    /// Samples recorded.
    pub count: u64,
    /// Smallest.
    pub min: u64,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: u64,
    /// 90th percentile.
    pub p90: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p99_9: u64,
    /// 99.99th percentile.
    pub p99_99: u64,
    /// Largest.
    pub max: u64,
}

impl Default for Latency {
    fn default() -> Self {
        Self::new()
    }
}

impl Latency {
    /// An empty histogram; allocates its buckets now, never later.
    pub fn new() -> Self {
        Self(Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("valid bounds"))
    }

    /// Records `ns` (clamped into the range). Allocation-free.
    pub fn record(&mut self, ns: u64) {
        self.0.saturating_record(ns.max(1));
    }

    /// Samples recorded.
    pub fn count(&self) -> u64 {
        self.0.len()
    }

    /// The percentile summary.
    pub fn percentiles(&self) -> Percentiles {
        let h = &self.0;
        if h.is_empty() {
            return Percentiles::default();
        }
        Percentiles {
            count: h.len(),
            min: h.min(),
            mean: h.mean(),
            p50: h.value_at_quantile(0.5),
            p90: h.value_at_quantile(0.9),
            p99: h.value_at_quantile(0.99),
            p99_9: h.value_at_quantile(0.999),
            p99_99: h.value_at_quantile(0.9999),
            max: h.max(),
        }
    }

    /// Counts per bucket of `width_ns`, from 0 up to the largest value seen (off the
    /// real-time path: allocates).
    pub fn buckets(&self, width_ns: u64) -> Vec<(u64, u64)> {
        if self.0.is_empty() {
            return Vec::new();
        }
        self.0
            .iter_linear(width_ns)
            .map(|v| {
                (
                    v.value_iterated_to() + 1 - width_ns,
                    v.count_since_last_iteration(),
                )
            })
            .collect()
    }

    /// Every recorded value (at histogram resolution) with its count.
    pub fn recorded(&self) -> Vec<(u64, u64)> {
        self.0
            .iter_recorded()
            .map(|v| (v.value_iterated_to(), v.count_at_value()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_ordered_and_counted() {
        let mut h = Latency::new();
        for ns in 1..=10_000u64 {
            h.record(ns * 100);
        }
        let p = h.percentiles();
        assert_eq!(p.count, 10_000);
        assert!(p.min <= p.p50 && p.p50 <= p.p90 && p.p90 <= p.p99 && p.p99 <= p.p99_9);
        assert!(p.p99_9 <= p.p99_99 && p.p99_99 <= p.max);
        assert!((p.p50 as f64 - 500_000.0).abs() < 1_000.0);
        let total: u64 = h.buckets(100_000).iter().map(|b| b.1).sum();
        assert_eq!(total, 10_000);
    }
}
