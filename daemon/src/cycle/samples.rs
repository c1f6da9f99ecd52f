//! What the loop accepts from the plant: [`SampleGate`] checks every sensor sample before
//! the law, the model or the actuator sees it. A refused sample is counted by kind and
//! otherwise ignored; the loop keeps running on the last good one (while it is fresh).
//!
//! Allocation-free: it runs on the real-time path.

use tribo_protocol::SensorSample;

/// Why a sample was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleRefusal {
    /// A value is NaN or infinite.
    NonFinite,
    /// Its timestamp is not after the last accepted one (repeated or backwards).
    TimeNotAdvancing,
    /// The belt speed is beyond `[faults] max_belt_speed_m_per_s`.
    BeltSpeedOutOfRange,
}

impl SampleRefusal {
    /// A short name, for logs and counters.
    pub fn name(self) -> &'static str {
        match self {
            Self::NonFinite => "non-finite value",
            Self::TimeNotAdvancing => "timestamp not after the previous sample's",
            Self::BeltSpeedOutOfRange => "belt speed out of range",
        }
    }
}

/// What [`SampleGate::check`] decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Use it.
    Accepted {
        /// Its sequence went backwards while time advanced: a new plant run began.
        restarted: bool,
    },
    /// Do not use it.
    Refused(SampleRefusal),
}

/// The checks, and what they remember of the last accepted sample.
#[derive(Debug, Clone)]
pub struct SampleGate {
    max_belt_speed_m_per_s: f64,
    /// Sequence and timestamp of the last accepted sample.
    last: Option<(u64, u64)>,
    /// The highest sequence seen, accepted or not.
    seen: Option<u64>,
    /// Sequence numbers never seen (samples lost on the way).
    lost: u64,
    /// The samples between the one seen before the last checked and the last checked:
    /// overtaken unread or lost on the way.
    passed_over: u64,
}

impl SampleGate {
    /// A gate refusing belt speeds beyond `max_belt_speed_m_per_s`.
    pub fn new(max_belt_speed_m_per_s: f64) -> Self {
        Self {
            max_belt_speed_m_per_s,
            last: None,
            seen: None,
            lost: 0,
            passed_over: 0,
        }
    }

    /// Sequence numbers that never arrived so far (a refused sample did arrive).
    pub fn lost(&self) -> u64 {
        self.lost
    }

    /// The samples between the last checked and the one seen before it, whether a
    /// newer one overtook them unread or they were lost on the way (0 for the first).
    pub fn passed_over(&self) -> u64 {
        self.passed_over
    }

    /// Checks `sample`, which came after `overtaken` others that were read but not
    /// checked (a drain's older samples); an accepted one becomes the reference for the
    /// next.
    pub fn check(&mut self, sample: &SensorSample, overtaken: u64) -> Verdict {
        self.passed_over = overtaken;
        match self.seen {
            Some(seen) if sample.sequence > seen => {
                let between = sample.sequence - seen - 1;
                self.lost += between.saturating_sub(overtaken);
                self.passed_over = between;
                self.seen = Some(sample.sequence);
            }
            Some(_) => {}
            None => self.seen = Some(sample.sequence),
        }
        if !sample.is_finite() {
            return Verdict::Refused(SampleRefusal::NonFinite);
        }
        if sample.belt_speed_m_per_s.abs() > self.max_belt_speed_m_per_s {
            return Verdict::Refused(SampleRefusal::BeltSpeedOutOfRange);
        }
        let restarted = match self.last {
            Some((_, timestamp)) if sample.timestamp_ns <= timestamp => {
                return Verdict::Refused(SampleRefusal::TimeNotAdvancing);
            }
            Some((sequence, _)) => sample.sequence <= sequence,
            None => false,
        };
        if restarted {
            self.seen = Some(sample.sequence);
        }
        self.last = Some((sample.sequence, sample.timestamp_ns));
        Verdict::Accepted { restarted }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn sample(sequence: u64, timestamp_ns: u64) -> SensorSample {
        SensorSample {
            sequence,
            timestamp_ns,
            plant_time_s: sequence as f64 * 1e-3,
            position_m: 0.001,
            velocity_m_per_s: 0.0,
            belt_speed_m_per_s: 0.3,
            measured_friction_n: f64::NAN,
            flags: 0,
            reserved: 0,
        }
    }

    #[test]
    fn each_kind_is_refused_and_leaves_the_reference_alone() {
        let mut g = SampleGate::new(2.0);
        let ok = Verdict::Accepted { restarted: false };
        assert_eq!(g.check(&sample(0, 100), 0), ok);
        let mut nan = sample(1, 200);
        nan.position_m = f64::NAN;
        assert_eq!(g.check(&nan, 0), Verdict::Refused(SampleRefusal::NonFinite));
        let mut fast = sample(1, 200);
        fast.belt_speed_m_per_s = -2.5;
        assert_eq!(
            g.check(&fast, 0),
            Verdict::Refused(SampleRefusal::BeltSpeedOutOfRange)
        );
        assert_eq!(
            g.check(&sample(1, 100), 0),
            Verdict::Refused(SampleRefusal::TimeNotAdvancing)
        );
        assert_eq!(
            g.check(&sample(1, 50), 0),
            Verdict::Refused(SampleRefusal::TimeNotAdvancing)
        );
        assert_eq!(g.check(&sample(1, 200), 0), ok);
        // The refused samples arrived: no sequence number was lost so far.
        assert_eq!(g.lost(), 0);
        assert_eq!(g.check(&sample(5, 300), 0), ok);
        assert_eq!(g.lost(), 3);
        // A new plant run: sequence from 0 again, time still advancing.
        assert_eq!(
            g.check(&sample(0, 400), 0),
            Verdict::Accepted { restarted: true }
        );
        assert_eq!(g.check(&sample(1, 500), 0), ok);
        assert_eq!(g.lost(), 3);
    }

    #[test]
    fn samples_a_drain_read_are_passed_over_not_lost() {
        let mut g = SampleGate::new(2.0);
        let ok = Verdict::Accepted { restarted: false };
        // The first drain held samples from before the loop began: nothing is lost.
        assert_eq!(g.check(&sample(4, 100), 4), ok);
        assert_eq!((g.lost(), g.passed_over()), (0, 4));
        // 5..=9 read unused behind 10.
        assert_eq!(g.check(&sample(10, 200), 5), ok);
        assert_eq!((g.lost(), g.passed_over()), (0, 5));
        // Of 11..=15, three read unused behind 16 and two lost on the way (a full buffer).
        assert_eq!(g.check(&sample(16, 300), 3), ok);
        assert_eq!((g.lost(), g.passed_over()), (2, 5));
        assert_eq!(g.check(&sample(17, 400), 0), ok);
        assert_eq!((g.lost(), g.passed_over()), (2, 0));
    }
}
