//! One run's figures: what the measurement records of each window, and what the plot
//! draws.

use serde::Serialize;
use tribo_rt::stats::Percentiles;

/// One run's figures.
#[derive(Debug, Clone, Serialize)]
pub struct Run {
    /// Run name.
    pub name: String,
    /// Ticks run.
    pub ticks: u64,
    /// Releases the run's duration holds.
    pub expected_ticks: u64,
    /// Deadline misses.
    pub deadline_misses: u64,
    /// Ticks whose sensor sample was stale (IPC runs).
    pub stale_ticks: u64,
    /// Wake-up latency, ns.
    pub wake_up_ns: Percentiles,
    /// Period error, ns.
    pub period_error_ns: Percentiles,
    /// Control compute time, ns.
    pub compute_ns: Percentiles,
    /// Sensor age at use, ns.
    pub sensor_age_ns: Percentiles,
    /// Sensor-to-actuator latency, ns (IPC runs): the plant's sample sent to the answer
    /// applied, the plant applying each command the moment it arrives
    /// (`[run] apply = "on_arrival"`).
    pub sensor_to_actuator_ns: Option<Percentiles>,
    /// Its histogram: (value ns, count).
    pub sensor_to_actuator_recorded: Vec<(u64, u64)>,
    /// Wake-up latency histogram: (value ns, count).
    pub wake_up_recorded: Vec<(u64, u64)>,
    /// The worst wake-up latency of each slice of the run: (`CLOCK_MONOTONIC` ns the slice
    /// began, worst ns), in time order (the windows of a kind one after the other).
    pub wake_up_over_time: Vec<(u64, u64)>,
    /// How long one of those slices is, s.
    pub over_time_slice_s: f64,
    /// The daemon's config as run.
    pub daemon_config: String,
    /// The plant's config as run (IPC runs).
    pub plant_config: Option<String>,
    /// The daemon's real-time settings and whether each was granted.
    pub realtime_granted: serde_json::Value,
}
