//! The control law (method section 3), one tick at a time:
//!
//! ```text
//! e = x - x_ref,  z = [e, e']
//! u = k x_ref - [Kp, Kd] z - F_hat(v_r),   v_r = v0 - x'
//! u = clamp(u, -u_max, u_max)
//! ```
//!
//! [`Controller::tick`] is the real-time path: no allocation, no lock, no I/O, no logging.
//! Time comes in with the sample; faults come out in the [`TickOutcome`] for the
//! non-real-time side to report. The friction model's instances, and how they are swapped
//! while the loop runs, are [`crate::cycle::models`]'s.

use nalgebra::{RowVector2, Vector2};
use tribo_plugin_api::TickInput;
use tribo_plugin_api::abi::tick_flags;
use tribo_plugin_api::host::{EstimateError, Instance};
use tribo_protocol::{SensorSample, actuator_flags};

use crate::config::{ControlParams, Law};
use crate::cycle::models::{Command, Models, Report, Slot};

/// The result of one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickOutcome {
    /// Force to command, N.
    pub force_n: f64,
    /// Friction estimate subtracted, N (0 when none).
    pub estimate_n: f64,
    /// Position error, m.
    pub error_m: f64,
    /// [`actuator_flags`] bits.
    pub flags: u32,
    /// Set on the tick where the model first failed.
    pub new_fault: Option<EstimateError>,
}

/// The PD law with a friction-compensation plugin.
#[derive(Debug)]
pub struct Controller {
    params: ControlParams,
    gains: RowVector2<f64>,
    models: Models,
    ticks: u64,
    last_input: Option<TickInput>,
    /// The force commanded on the previous tick (NaN when that tick was not controlled).
    last_force_n: f64,
}

impl Controller {
    /// A controller with an optional model instance (generation 1) and no reports.
    pub fn new(params: ControlParams, model: Option<Instance>) -> Self {
        let models = Models::new(model.map(|m| Slot::new(m, 1)), None, 1, 0, u64::MAX);
        Self::with_models(params, models)
    }

    /// A controller over `models`, whose commands [`Controller::tick`] takes.
    pub fn with_models(params: ControlParams, models: Models) -> Self {
        Self {
            gains: RowVector2::new(params.kp_n_per_m, params.kd_n_s_per_m),
            params,
            models,
            ticks: 0,
            last_input: None,
            last_force_n: f64::NAN,
        }
    }

    /// Sends `report` to the control thread (never blocks; a full queue counts it lost).
    pub fn report(&mut self, report: Report) {
        self.models.report(report);
    }

    /// The models.
    pub fn models(&self) -> &Models {
        &self.models
    }

    /// The models, to take their instances once the loop has ended.
    pub fn models_mut(&mut self) -> &mut Models {
        &mut self.models
    }

    /// The active model's latched failure, if it failed.
    pub fn model_fault(&self) -> Option<EstimateError> {
        self.models.active().and_then(|s| s.fault)
    }

    /// Generation of the active model instance (0 when there is none).
    pub fn model_id(&self) -> u64 {
        self.models.generation()
    }

    /// The active model instance, if any (for its error text, off the real-time path).
    pub fn model(&self) -> Option<&Instance> {
        self.models.active().map(|s| &s.instance)
    }

    /// The tick boundary: applies `command`, if any, and promotes a finished shadow.
    fn boundary(&mut self, command: Option<Command>) {
        if let Some(command) = command
            && let Some(params) = self.models.apply(command, self.ticks)
        {
            self.gains = RowVector2::new(params.kp_n_per_m, params.kd_n_s_per_m);
            self.params = ControlParams {
                law: self.params.law,
                stiffness_n_per_m: self.params.stiffness_n_per_m,
                ..params
            };
        }
        self.models.boundary(self.ticks);
    }

    /// One control tick on `sample`, `period_s` after the previous one, at `time_s`,
    /// taking `command` (from the control thread) at its boundary.
    pub fn tick(
        &mut self,
        sample: &SensorSample,
        time_s: f64,
        period_s: f64,
        command: Option<Command>,
    ) -> TickOutcome {
        self.boundary(command);
        self.ticks += 1;
        let p = &self.params;
        let z = Vector2::new(sample.position_m - p.x_ref_m, sample.velocity_m_per_s);
        if p.law == Law::OpenLoop {
            self.last_force_n = 0.0;
            return TickOutcome {
                force_n: 0.0,
                estimate_n: 0.0,
                error_m: z.x,
                flags: actuator_flags::OPEN_LOOP,
                new_fault: None,
            };
        }
        let input = TickInput {
            time_s,
            period_s,
            slip_velocity_m_per_s: sample.belt_speed_m_per_s - sample.velocity_m_per_s,
            position_m: sample.position_m,
            velocity_m_per_s: sample.velocity_m_per_s,
            error_m: z.x,
            error_rate_m_per_s: z.y,
            measured_friction_n: sample.measured_friction_n,
            previous_force_n: self.last_force_n,
            flags: if self.models.adaptation_held() {
                tick_flags::HOLD_ADAPTATION
            } else {
                0
            },
            reserved: 0,
        };
        self.last_input = Some(input);
        let estimate = self.models.estimate(&input, self.ticks);
        let mut flags = 0;
        if estimate.fallback {
            flags |= actuator_flags::PD_ONLY_FALLBACK | actuator_flags::MODEL_FAULT;
        }
        if estimate.held {
            flags |= actuator_flags::MODEL_HELD;
        }
        if self.models.in_transfer() {
            flags |= actuator_flags::MODEL_TRANSFER;
        }
        let p = &self.params;
        let u = p.stiffness_n_per_m * p.x_ref_m - (self.gains * z).x - estimate.value_n;
        let force = u.clamp(-p.u_max_n, p.u_max_n);
        if force != u {
            flags |= actuator_flags::SATURATED;
        }
        self.last_force_n = force;
        TickOutcome {
            force_n: force,
            estimate_n: estimate.value_n,
            error_m: z.x,
            flags,
            new_fault: estimate.new_fault,
        }
    }

    /// A tick the loop answered without the law (zero force on a stale or refused
    /// sample): the next tick's model sees no previous command.
    pub fn uncontrolled(&mut self) {
        self.last_force_n = f64::NAN;
    }

    /// After the command went out: a shadow on trial runs on the same input.
    pub fn after_tick(&mut self) {
        if let Some(input) = self.last_input.take() {
            self.models.shadow_tick(&input);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(law: Law) -> ControlParams {
        ControlParams {
            law,
            x_ref_m: 0.001,
            kp_n_per_m: 763.0,
            kd_n_s_per_m: 10.7,
            u_max_n: 50.0,
            stiffness_n_per_m: 763.0,
        }
    }

    fn sample(x: f64, v: f64) -> SensorSample {
        SensorSample {
            sequence: 0,
            timestamp_ns: 0,
            plant_time_s: 0.0,
            position_m: x,
            velocity_m_per_s: v,
            belt_speed_m_per_s: 0.3,
            measured_friction_n: f64::NAN,
            flags: 0,
            reserved: 0,
        }
    }

    #[test]
    fn pd_law_with_feed_forward() {
        let mut c = Controller::new(params(Law::Pd), None);
        let out = c.tick(&sample(0.003, 0.01), 0.0, 1e-3, None);
        let expected = 763.0 * 0.001 - 763.0 * 0.002 - 10.7 * 0.01;
        assert!((out.force_n - expected).abs() < 1e-12);
        assert_eq!(out.flags, 0);
        assert_eq!(c.model_id(), 0);
    }

    #[test]
    fn the_model_sees_the_force_commanded_on_the_previous_tick() {
        let mut c = Controller::new(params(Law::Pd), None);
        let first = c.tick(&sample(0.003, 0.01), 0.0, 1e-3, None);
        assert!(c.last_input.unwrap().previous_force_n.is_nan());
        c.tick(&sample(1.0, 0.0), 1e-3, 1e-3, None);
        assert_eq!(c.last_input.unwrap().previous_force_n, first.force_n);
        // The clamped force, as sent.
        c.tick(&sample(0.0, 0.0), 2e-3, 1e-3, None);
        assert_eq!(c.last_input.unwrap().previous_force_n, -50.0);
        c.uncontrolled();
        c.tick(&sample(0.0, 0.0), 3e-3, 1e-3, None);
        assert!(c.last_input.unwrap().previous_force_n.is_nan());
    }

    #[test]
    fn output_is_clamped_and_flagged() {
        let mut c = Controller::new(params(Law::Pd), None);
        let out = c.tick(&sample(1.0, 0.0), 0.0, 1e-3, None);
        assert_eq!(out.force_n, -50.0);
        assert_ne!(out.flags & actuator_flags::SATURATED, 0);
    }

    #[test]
    fn open_loop_commands_nothing() {
        let mut c = Controller::new(params(Law::OpenLoop), None);
        let out = c.tick(&sample(0.01, 0.2), 0.0, 1e-3, None);
        assert_eq!(out.force_n, 0.0);
        assert_eq!(out.flags, actuator_flags::OPEN_LOOP);
    }
}
