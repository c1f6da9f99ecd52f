//! One tick of the loop, top to bottom, without an endpoint: a sample (and what the loop's
//! mode knows of it) goes in, the actuator sample comes out, and the trace row, the
//! counters and the live figures are written on the way. Both loop modes call [`Tick::run`];
//! the realtime mode and the timer baseline account their releases with
//! [`Tick::release`]. Nothing here allocates, locks, blocks or logs: events go to the
//! writer thread as [`Event`]s, reports to the control thread as [`Report`]s.
//!
//! ```text
//! Tick::admit      the sample gate, on arrival (refusals counted by kind, logged when they start)
//! Tick::run        1 freshness and the sensor fault (realtime: age against max_sensor_age_ms)
//!                  2 the loop's commands: sensor reset at once, a model command kept for
//!                    the next controlled tick
//!                  3 usable sample: the law and the model (Controller::tick), compute time,
//!                    fault events, saturation, the error window, the weights every N ticks;
//!                    otherwise zero force, flagged SENSOR_STALE
//!                  4 the actuator sample, the tick count, the trace row
//! (the caller sends the actuator sample)
//! Tick::finish     a shadow on trial runs on the same input; the live figures are published
//! ```

use std::sync::Arc;
use std::sync::atomic::Ordering;

use tribo_protocol::{ActuatorSample, LOCKSTEP_TIMED_EVERY, SensorSample, actuator_flags};
use tribo_rt::clock::{Release, now_ns};

use crate::config::{DaemonConfig, SensorRecovery};
use crate::cycle::figures::{Figures, Stats};
use crate::cycle::law::{Controller, TickOutcome};
use crate::cycle::models::{self, Report, Slot};
use crate::cycle::samples::{SampleGate, SampleRefusal, Verdict};
use crate::writer::{Event, MAX_WEIGHTS, Recorder, TraceRecord, WeightsRecord};

/// What the control thread asks of the loop.
// Held inline in the queue's preallocated slots: a box would be freed on the loop.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum LoopCommand {
    /// A change of model or live values, taken at the next controlled tick.
    Model(models::Command),
    /// `triboctl fault reset` of a latched sensor fault: cleared at once when the samples
    /// are fresh again, refused (and not left pending) when they are not.
    SensorReset,
}

impl From<models::Command> for LoopCommand {
    fn from(command: models::Command) -> Self {
        Self::Model(command)
    }
}

/// What the loop's mode knows of the sample a tick answers.
#[derive(Debug, Clone, Copy)]
pub struct Arrival {
    /// The sample: in lockstep the one that just came, in realtime the newest admitted.
    pub sample: SensorSample,
    /// It passed the gate.
    pub admitted: bool,
    /// Its age at the tick, checked against `max_sensor_age_ms` (realtime); `None` when
    /// every sample is answered as it comes (lockstep).
    pub age_ns: Option<u64>,
    /// Time since the previous tick, s, for the law.
    pub period_s: f64,
}

/// The settings one tick reads, copied out of the config.
#[derive(Debug, Clone, Copy)]
struct Settings {
    max_sensor_age_ns: u64,
    sensor_recovery: SensorRecovery,
    weights_every_ticks: u64,
    nominal_period_s: f64,
}

/// The loop's working set: everything one tick touches, allocated before the first tick.
pub struct Tick {
    settings: Settings,
    controller: Controller,
    commands: Option<rtrb::Consumer<LoopCommand>>,
    /// A model command popped on a tick that could not take it (no usable sample).
    pending: Option<models::Command>,
    recorder: Recorder,
    stats: Stats,
    gate: SampleGate,
    /// The last sample was refused (refusals are logged when they start).
    refusing: bool,
    /// The sensor fault is latched: zero force until fresh samples (and, with
    /// `sensor_recovery = "manual"`, `triboctl fault reset`).
    sensor_latched: bool,
    previous_plant_time: Option<f64>,
    actuator_sequence: u64,
    weights: WeightsRecord,
    live: Arc<Figures>,
    /// The tick's trace row, queued by [`Tick::finish`] once the command is out.
    row: Option<TraceRecord>,
    /// The tick's timings, recorded by [`Tick::finish`] once the command is out.
    measured: Measured,
}

/// What a tick measured, kept for [`Tick::finish`]: recording it is no part of the round
/// trip.
#[derive(Debug, Default)]
struct Measured {
    sensor_age_ns: Option<u64>,
    compute_ns: Option<u64>,
    sensor_to_command_ns: Option<u64>,
}

impl Tick {
    /// The working set for `cfg`'s loop.
    pub fn new(
        cfg: &DaemonConfig,
        controller: Controller,
        commands: Option<rtrb::Consumer<LoopCommand>>,
        recorder: Recorder,
        stats: Stats,
        live: Arc<Figures>,
    ) -> Self {
        Self {
            settings: Settings {
                max_sensor_age_ns: cfg.loop_.max_sensor_age_ns,
                sensor_recovery: cfg.faults.sensor_recovery,
                weights_every_ticks: cfg.trace.weights_every_ticks,
                nominal_period_s: cfg.period_s(),
            },
            controller,
            commands,
            pending: None,
            recorder,
            stats,
            gate: SampleGate::new(cfg.faults.max_belt_speed_m_per_s),
            refusing: false,
            sensor_latched: false,
            previous_plant_time: None,
            actuator_sequence: 0,
            weights: WeightsRecord {
                time_s: 0.0,
                model_generation: 0,
                len: 0,
                values: [0.0; MAX_WEIGHTS],
            },
            live,
            row: None,
            measured: Measured::default(),
        }
    }

    /// Runs `sample` through the gate on arrival, after `overtaken` older samples read
    /// unused with it (counted as skipped, not as gaps): counts what it finds and says
    /// whether to use it.
    pub fn admit(&mut self, sample: &SensorSample, overtaken: u64) -> bool {
        let verdict = self.gate.check(sample, overtaken);
        self.stats.counters.sequence_gaps = self.gate.lost();
        match verdict {
            Verdict::Accepted { restarted } => {
                if restarted {
                    self.stats.counters.plant_restarts += 1;
                    self.previous_plant_time = None;
                    self.recorder.event(Event::PlantRestarted {
                        sequence: sample.sequence,
                    });
                }
                self.refusing = false;
                true
            }
            Verdict::Refused(kind) => {
                let c = &mut self.stats.counters;
                c.invalid_samples += 1;
                match kind {
                    SampleRefusal::NonFinite => c.refused_non_finite += 1,
                    SampleRefusal::TimeNotAdvancing => c.refused_time += 1,
                    SampleRefusal::BeltSpeedOutOfRange => c.refused_belt_speed += 1,
                }
                // Logged when refusals start, not for each of a run of them.
                if !self.refusing {
                    self.refusing = true;
                    self.recorder.event(Event::InvalidSample {
                        sequence: sample.sequence,
                        kind,
                    });
                }
                false
            }
        }
    }

    /// The period to hand the law in lockstep: the plant-time difference to the previous
    /// admitted sample when known, else the nominal period.
    pub fn plant_period(&mut self, sample: &SensorSample) -> f64 {
        let period = match self.previous_plant_time {
            Some(prev) if sample.plant_time_s > prev => sample.plant_time_s - prev,
            _ => self.settings.nominal_period_s,
        };
        self.previous_plant_time = Some(sample.plant_time_s);
        period
    }

    /// Accounts one release of the pacer (realtime and the timer baseline): deadline
    /// misses so far (`missed`) and their cause, given when the previous tick ended.
    pub fn release(&mut self, release: &Release, missed: u64, previous_end_ns: u64) {
        self.stats.counters.deadline_misses = missed;
        self.stats.count_miss_cause(release, previous_end_ns);
    }

    /// Measures a release that is a tick: its wake-up latency and its period's error.
    pub fn measure_release(&mut self, release: &Release, period_ns: u64) {
        self.stats.latency.wake_up.record(release.latency_ns);
        self.stats
            .latency
            .wake_up_over_time
            .record(release.scheduled_ns, release.latency_ns);
        self.live.wake_up.record(release.latency_ns);
        if let Some(interval) = release.interval_ns {
            self.stats
                .latency
                .period_error
                .record(interval.abs_diff(period_ns));
        }
    }

    /// The loop's heartbeat (the systemd watchdog pings only while it moves).
    pub fn beat(&self) {
        self.live.beat();
    }

    /// The samples the last admitted one came after unanswered: read unused behind it or
    /// lost on the way (see [`SampleGate::passed_over`]).
    pub fn passed_over(&self) -> u64 {
        self.gate.passed_over()
    }

    /// Counts `n` samples a realtime tick drained unused (overtaken by a newer one).
    pub fn skipped(&mut self, n: u64) {
        self.stats.counters.skipped_samples += n;
    }

    /// A release of the timer baseline: counted as a tick, published at once.
    pub fn idle(&mut self) {
        self.stats.counters.ticks += 1;
        self.live.publish(&self.stats);
    }

    /// One tick: the command answering `arrival`, with the trace row and the counters
    /// written. The caller sends the command, then calls [`Tick::finish`].
    pub fn run(&mut self, arrival: &Arrival) -> ActuatorSample {
        let sample = &arrival.sample;
        let fresh = arrival
            .age_ns
            .is_none_or(|age| age <= self.settings.max_sensor_age_ns);
        if arrival.age_ns.is_some() {
            self.sensor_fault(fresh);
        }
        self.take_commands(fresh);
        // In lockstep only a timed sample's tick reads the clock; the others send at their
        // sample's timestamp (tribo_protocol::LOCKSTEP_TIMED_EVERY).
        let timed =
            arrival.age_ns.is_some() || sample.sequence.is_multiple_of(LOCKSTEP_TIMED_EVERY);
        let (outcome, sent_ns) = if arrival.admitted && fresh && !self.sensor_latched {
            let (outcome, timing) = self.control(sample, arrival.period_s, timed);
            // A lockstep sample's age is taken where the control starts: one clock read
            // fewer on the round trip.
            self.measured.sensor_age_ns = arrival
                .age_ns
                .or_else(|| timing.map(|(started, _)| started.saturating_sub(sample.timestamp_ns)));
            self.measured.compute_ns = timing.map(|(started, ended)| ended.saturating_sub(started));
            let sent_ns = timing.map_or(sample.timestamp_ns, |(_, ended)| ended);
            (outcome, sent_ns)
        } else {
            if arrival.age_ns.is_some() {
                self.stats.counters.stale_ticks += 1;
            }
            self.controller.uncontrolled();
            let outcome = TickOutcome {
                force_n: 0.0,
                estimate_n: 0.0,
                error_m: 0.0,
                flags: actuator_flags::SENSOR_STALE,
                new_fault: None,
            };
            (outcome, if timed { now_ns() } else { sample.timestamp_ns })
        };
        let command = ActuatorSample {
            sequence: self.actuator_sequence,
            sensor_sequence: sample.sequence,
            sensor_timestamp_ns: sample.timestamp_ns,
            // The control's end: the command is written to shared memory next.
            send_timestamp_ns: sent_ns,
            force_n: outcome.force_n,
            friction_estimate_n: outcome.estimate_n,
            model_instance: self.controller.model_id(),
            flags: outcome.flags,
            reserved: 0,
        };
        self.actuator_sequence += 1;
        self.stats.counters.ticks += 1;
        self.measured.sensor_to_command_ns =
            timed.then(|| sent_ns.saturating_sub(sample.timestamp_ns));
        self.row = Some(TraceRecord {
            time_s: sample.plant_time_s,
            position_m: sample.position_m,
            velocity_m_per_s: sample.velocity_m_per_s,
            error_m: outcome.error_m,
            force_n: outcome.force_n,
            estimate_n: outcome.estimate_n,
            belt_speed_m_per_s: sample.belt_speed_m_per_s,
            measured_friction_n: sample.measured_friction_n,
            sensor_sequence: sample.sequence,
            flags: outcome.flags,
            model_generation: self.controller.model_id(),
            tick: command.sequence,
            sent_ns: command.send_timestamp_ns,
        });
        command
    }

    /// After the command went out: the tick's timings are recorded, the trace row is
    /// queued, a shadow on trial runs on the same input, and the live figures are
    /// published.
    pub fn finish(&mut self) {
        let measured = std::mem::take(&mut self.measured);
        if let Some(age) = measured.sensor_age_ns {
            self.stats.latency.sensor_age.record(age);
        }
        if let Some(compute) = measured.compute_ns {
            self.stats.latency.compute.record(compute);
            self.live.compute.record(compute);
        }
        if let Some(latency) = measured.sensor_to_command_ns {
            self.live.sensor_to_command.record(latency);
        }
        if let Some(row) = self.row.take() {
            self.recorder.row(row);
        }
        self.controller.after_tick();
        self.publish();
    }

    /// The law and the model on a usable sample, with what they leave to account, and
    /// when `timed` the clock where the computation started and where it ended.
    fn control(
        &mut self,
        sample: &SensorSample,
        period_s: f64,
        timed: bool,
    ) -> (TickOutcome, Option<(u64, u64)>) {
        let started = timed.then(now_ns);
        let outcome =
            self.controller
                .tick(sample, sample.plant_time_s, period_s, self.pending.take());
        let timing = started.map(|started| (started, now_ns()));
        if let Some(kind) = outcome.new_fault {
            self.recorder.event(Event::ModelFault {
                tick: self.stats.counters.ticks,
                kind,
            });
        }
        if outcome.flags & actuator_flags::SATURATED != 0 {
            self.stats.counters.saturated_ticks += 1;
        }
        self.stats.on_tick(sample.position_m, outcome.error_m);
        if self.recorder.records_weights()
            && self
                .stats
                .counters
                .ticks
                .is_multiple_of(self.settings.weights_every_ticks)
            && let Some(model) = self.controller.model()
        {
            let n = model.diagnostics(&mut self.weights.values);
            self.weights.len = n.min(MAX_WEIGHTS);
            self.weights.time_s = sample.plant_time_s;
            self.weights.model_generation = self.controller.model_id();
            self.recorder.weights(&self.weights);
        }
        (outcome, timing)
    }

    /// The sensor fault: latched when the sample gets too old (logged once), cleared by
    /// itself when samples are fresh again with `sensor_recovery = "automatic"`.
    fn sensor_fault(&mut self, fresh: bool) {
        let tick = self.stats.counters.ticks;
        if !fresh && !self.sensor_latched {
            self.sensor_latched = true;
            self.stats.counters.sensor_faults += 1;
            self.live.sensor_fault.store(true, Ordering::Relaxed);
            self.recorder.event(Event::SensorStale { tick });
        }
        if fresh
            && self.sensor_latched
            && self.settings.sensor_recovery == SensorRecovery::Automatic
        {
            self.clear_sensor_fault();
        }
    }

    fn clear_sensor_fault(&mut self) {
        self.sensor_latched = false;
        self.live.sensor_fault.store(false, Ordering::Relaxed);
        self.recorder.event(Event::SensorRecovered {
            tick: self.stats.counters.ticks,
        });
    }

    /// Takes the loop's commands: every sensor reset at once; one model command, kept
    /// for the next controlled tick.
    fn take_commands(&mut self, fresh: bool) {
        loop {
            let Some(queue) = self.commands.as_mut() else {
                return;
            };
            match queue.peek() {
                Ok(LoopCommand::SensorReset) => {
                    let _ = queue.pop();
                    self.sensor_reset(fresh);
                }
                Ok(LoopCommand::Model(_)) if self.pending.is_none() => {
                    if let Ok(LoopCommand::Model(command)) = queue.pop() {
                        self.pending = Some(command);
                    }
                }
                _ => return,
            }
        }
    }

    /// `fault reset` of the sensor fault: cleared when the samples are fresh, refused
    /// when they are not; either way the control thread hears of it.
    fn sensor_reset(&mut self, fresh: bool) {
        let tick = self.stats.counters.ticks;
        if self.sensor_latched && !fresh {
            self.controller.report(Report::SensorStillStale { tick });
            return;
        }
        if self.sensor_latched {
            self.clear_sensor_fault();
        }
        self.controller.report(Report::SensorCleared { tick });
    }

    /// Publishes the live figures, the model's fault among them: the loop is the only
    /// writer of what it holds (a swap, rollback or reset clears a fault by changing what
    /// the loop holds, never by a write from another thread).
    fn publish(&mut self) {
        let models = self.controller.models();
        let c = &mut self.stats.counters;
        c.lost_trace_rows = self.recorder.lost_rows();
        c.model_overruns = models.overruns;
        c.model_host_late = models.host_late;
        c.lost_events = self.recorder.dropped_events + models.lost_reports;
        self.live.publish(&self.stats);
        self.live.publish_model_fault(self.controller.model_fault());
    }

    /// The counters so far.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// The end of the loop: the statistics (with the events and reports lost to full
    /// queues counted in), the model's fault in words, the trace rows dropped, and the
    /// instances still held (to be retired off the loop).
    pub fn into_parts(mut self) -> (Stats, Option<String>, u64, Vec<Slot>) {
        self.publish();
        let fault = self.controller.model_fault().map(|kind| {
            let detail = self
                .controller
                .model()
                .map(|m| m.last_error())
                .unwrap_or_default();
            if detail.is_empty() {
                kind.to_string()
            } else {
                format!("{kind}: {detail}")
            }
        });
        let slots = self.controller.models_mut().take_slots();
        (self.stats, fault, self.recorder.dropped_rows, slots)
    }
}
