//! The loop's model instances and how they change while it runs: the active instance, the
//! previous one (kept for a rollback), and a shadow on trial.
//!
//! Everything that changes them arrives as a [`Command`] on a lock-free queue, prepared
//! off the real-time thread (library loaded, instance created, buffers allocated) and
//! applied by [`Models`] at a tick boundary. What happened goes back as a [`Report`], and
//! so does everything the loop lets go of: a retired instance is destroyed by the control
//! thread, never on the loop. Nothing here allocates, locks or logs.
//!
//! A switch without hand-over is bumpless: the compensation term starts from the value
//! it had on the previous tick and moves to the new model's estimate in a straight line
//! over `slew_ticks`. With hand-over the new instance takes over the old one's state at
//! the switching tick, so it continues from the same value by itself.
//!
//! For a probation window after a swap, a new instance that fails (panics, reports an
//! error, returns a non-finite value) or runs past its time budget is replaced by the
//! previous one within the same tick: its output never reaches the actuator. Past the
//! window a failure latches the loop into PD-only until `fault reset`.

use tribo_plugin_api::host::{EstimateError, Instance, StateTransferError};
use tribo_rt::clock::now_ns;

use crate::config::ControlParams;

mod commands;
mod estimate;

/// One model instance and its generation number (1 for the one configured at start-up).
#[derive(Debug)]
pub struct Slot {
    /// The instance.
    pub instance: Instance,
    /// Its generation: every instance the daemon creates gets the next number.
    pub generation: u64,
    /// Set once it failed outside probation; it is not called again until `fault reset`.
    pub fault: Option<EstimateError>,
    /// Where its state document is written when it retires (the model's `save_to`,
    /// resolved by [`crate::files::ModelFiles`]).
    pub save_to: Option<std::path::PathBuf>,
    /// It was active at some tick: only then is its state worth saving.
    pub served: bool,
}

impl Slot {
    /// A fresh slot.
    pub fn new(instance: Instance, generation: u64) -> Self {
        Self {
            instance,
            generation,
            fault: None,
            save_to: None,
            served: false,
        }
    }

    /// The same, saving its document to `save_to` when it retires.
    pub fn saving_to(mut self, save_to: Option<std::path::PathBuf>) -> Self {
        self.save_to = save_to;
        self
    }

    /// Destroys the instance, off the loop; first, when it has a `save_to` and was ever
    /// active, its state is exported, rendered by its library and written whole there (a
    /// shadow trial or a refused activation leaves the file as it was).
    pub fn retire(mut self) {
        let Some(path) = self.save_to.take().filter(|_| self.served) else {
            return;
        };
        let document = self
            .instance
            .export_state()
            .map_err(|e| e.to_string())
            .and_then(|state| {
                self.instance
                    .library()
                    .render_state(&state)
                    .map_err(|e| e.to_string())
            });
        let written = document.and_then(|text| {
            crate::files::write_whole(&path, text.as_bytes()).map_err(|e| e.to_string())
        });
        match written {
            Ok(()) => tracing::info!(
                generation = self.generation,
                path = %path.display(),
                "the retired model's state is saved"
            ),
            Err(e) => tracing::error!(
                generation = self.generation,
                path = %path.display(),
                "cannot save the retired model's state: {e}"
            ),
        }
    }
}

/// What the control thread asks of the loop.
#[derive(Debug)]
pub enum Command {
    /// Make `model` active (after `shadow_ticks` of trial beside the active one, if any).
    Swap {
        /// The prepared instance.
        model: Slot,
        /// Import the active instance's state at the switching tick.
        handover: bool,
        /// Ticks of shadow trial before the switch (0: switch at the next tick).
        shadow_ticks: u64,
        /// The generation the hand-over was prepared against; the swap is refused when
        /// another is active by then (0: any).
        expect_active: u64,
        /// The hand-over's buffer.
        state_buffer: Vec<u8>,
    },
    /// Return to the previous instance.
    Rollback,
    /// New live values, all at one tick; with the model re-created for them when its law
    /// depends on them.
    Set {
        /// The new values.
        params: ControlParams,
        /// The active model re-created with the new context (state handed over).
        replacement: Option<Slot>,
        /// The generation the replacement was made from.
        expect_active: u64,
        /// The hand-over's buffer.
        state_buffer: Vec<u8>,
    },
    /// Clear a latched model fault: the active model is called again, bumplessly.
    FaultReset,
    /// Hold adaptation (`true`) or let it run again: every model from the next tick on
    /// sees `tick_flags::HOLD_ADAPTATION` while held.
    Adaptation {
        /// Hold it.
        hold: bool,
    },
    /// Export the active instance's state into `buffer` (no allocation on the loop) and
    /// hand it back in [`Report::Exported`].
    Export {
        /// Where the state goes.
        buffer: Vec<u8>,
    },
    /// End the shadow trial of `generation`, if it still runs: refused as cancelled.
    CancelShadow {
        /// The generation on trial.
        generation: u64,
    },
}

/// Why a model was taken off the actuator, or kept off it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cause {
    /// It failed.
    Fault(EstimateError),
    /// One estimate took longer than the budget.
    Overrun {
        /// How long it took, ns.
        took_ns: u64,
        /// The budget, ns.
        budget_ns: u64,
    },
    /// An operator cancelled its shadow trial.
    Cancelled,
}

impl std::fmt::Display for Cause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Fault(e) => write!(f, "{e}"),
            Self::Overrun { took_ns, budget_ns } => write!(
                f,
                "one estimate took {:.1} us, over its budget of {:.1} us",
                *took_ns as f64 * 1e-3,
                *budget_ns as f64 * 1e-3
            ),
            Self::Cancelled => write!(f, "cancelled by the operator"),
        }
    }
}

/// How a shadow trial went.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ShadowReport {
    /// Ticks it ran.
    pub ticks: u64,
    /// Largest |new - active| estimate, N.
    pub max_difference_n: f64,
    /// Mean |new - active| estimate, N.
    pub mean_difference_n: f64,
    /// Longest estimate of the new instance, ns.
    pub max_estimate_ns: u64,
    /// Why it was refused, if it was.
    pub refused: Option<Cause>,
}

/// Why the loop refused a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// The active generation changed after the command was prepared.
    ActiveChanged {
        /// The generation expected.
        expected: u64,
        /// The one active (0: none).
        found: u64,
    },
    /// Exporting the active state or importing it failed.
    Handover(StateTransferError),
    /// There is no active model to hand over from.
    NoActiveModel,
    /// There is no previous instance to roll back to, or it failed.
    NothingToRollBackTo,
    /// `fault reset` with no fault latched.
    NoFault,
    /// `fault reset` of an instance that panicked: its state cannot be trusted.
    Poisoned,
    /// Exporting the active instance's state failed.
    Export(StateTransferError),
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::ActiveChanged { expected, found } => write!(
                f,
                "generation {found} became active while the command was prepared for generation {expected}; try again"
            ),
            Self::Handover(e) => write!(f, "the state hand-over failed: {e}"),
            Self::NoActiveModel => write!(f, "there is no active model to hand state over from"),
            Self::NothingToRollBackTo => {
                write!(f, "there is no previous model instance to roll back to")
            }
            Self::NoFault => write!(f, "no model fault is latched"),
            Self::Poisoned => write!(
                f,
                "the active instance panicked and cannot be trusted again; swap in a new one or roll back"
            ),
            Self::Export(e) => write!(f, "exporting the active model's state failed: {e}"),
        }
    }
}

/// What the loop tells the control thread. Tick numbers count the loop's ticks.
// Held inline in the queue's preallocated slots: a box would be allocated on the loop.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Report {
    /// `fault reset`: the sensor fault is cleared (or was no longer latched).
    SensorCleared {
        /// The loop's tick.
        tick: u64,
    },
    /// `fault reset`: refused, the sensor samples are still stale; the fault stays latched.
    SensorStillStale {
        /// The loop's tick.
        tick: u64,
    },
    /// A swap took effect at `tick`.
    Activated {
        /// The new active generation.
        generation: u64,
        /// The tick it first acted on.
        tick: u64,
        /// When, on the daemon's clock, ns.
        at_ns: u64,
        /// The state was handed over.
        handover: bool,
        /// The shadow trial that preceded it, if any.
        shadow: Option<ShadowReport>,
    },
    /// The shadow trial of `generation` failed; the active model is unchanged.
    ShadowRefused {
        /// The refused generation.
        generation: u64,
        /// How the trial went.
        report: ShadowReport,
    },
    /// A command was refused; nothing changed.
    Refused {
        /// The new instance's generation, when the command carried one (a swap, a set that
        /// re-creates the model).
        generation: Option<u64>,
        /// Why.
        why: Refusal,
    },
    /// The loop went back to the previous instance.
    RolledBack {
        /// The generation taken off.
        from: u64,
        /// The generation now active.
        to: u64,
        /// The tick.
        tick: u64,
        /// When, ns.
        at_ns: u64,
        /// Why, when the loop did it by itself (None: `triboctl rollback`).
        cause: Option<Cause>,
    },
    /// The active model failed outside probation (or with nothing to roll back to): PD
    /// only from `tick` on.
    Faulted {
        /// The generation.
        generation: u64,
        /// The tick.
        tick: u64,
        /// How.
        cause: Cause,
    },
    /// New live values took effect at `tick`.
    SetApplied {
        /// The tick.
        tick: u64,
        /// When, ns.
        at_ns: u64,
        /// The values.
        params: ControlParams,
        /// The generation that replaced the active one, when the model was re-created.
        replaced_by: Option<u64>,
    },
    /// A latched fault was cleared at `tick`.
    FaultCleared {
        /// The generation.
        generation: u64,
        /// The tick.
        tick: u64,
    },
    /// Adaptation is held (or runs again) from `tick` on.
    AdaptationSet {
        /// The tick.
        tick: u64,
        /// Held.
        hold: bool,
    },
    /// The active instance's state at `tick`: the first `len` bytes of `buffer`.
    Exported {
        /// Its generation.
        generation: u64,
        /// The tick.
        tick: u64,
        /// The buffer sent with the command.
        buffer: Vec<u8>,
        /// The state's length.
        len: usize,
    },
    /// An instance the loop no longer holds: destroy it off the real-time thread.
    Retired(Slot),
    /// A buffer the loop no longer needs: free it off the real-time thread.
    Buffer(Vec<u8>),
}

/// A shadow on trial.
#[derive(Debug)]
struct Shadow {
    slot: Slot,
    handover: bool,
    expect_active: u64,
    state_buffer: Vec<u8>,
    ticks_left: u64,
    report: ShadowReport,
    sum_difference_n: f64,
}

/// The result of [`Models::estimate`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// The compensation term to subtract, N (0 without a model or in PD-only).
    pub value_n: f64,
    /// The active model is latched off: PD only.
    pub fallback: bool,
    /// The model's host did not answer in time: the value is the last one held.
    pub held: bool,
    /// The model failed on this tick (for the event log).
    pub new_fault: Option<EstimateError>,
}

/// The loop's instances. Lives on the loop thread.
#[derive(Debug)]
pub struct Models {
    active: Option<Slot>,
    previous: Option<Slot>,
    shadow: Option<Shadow>,
    reports: Option<rtrb::Producer<Report>>,
    slew_ticks: u32,
    probation_ticks: u64,
    budget_ns: u64,
    probation_left: u64,
    /// The transfer: the offset added to the model's estimate, shrinking to 0.
    offset_n: f64,
    offset_step_n: f64,
    offset_ticks_left: u32,
    transfer_pending: bool,
    /// The compensation term applied on the last tick, N.
    last_applied_n: f64,
    /// The active model's own estimate on the last tick (for the shadow's comparison).
    last_raw_n: f64,
    /// Adaptation is held for every model.
    hold_adaptation: bool,
    /// Estimates over budget (counted always; acted on only in probation).
    pub overruns: u64,
    /// Estimates a model host did not give within its budget (each a tick of fallback).
    pub host_late: u64,
    /// The sign of the slip velocity at the last estimate the model gave.
    last_slip_sign: f64,
    /// Reports lost to a full queue (their instances leaked, never destroyed here).
    pub lost_reports: u64,
}

impl Models {
    /// `active` as generation 1's slot; `reports` goes to the control thread (None: reports
    /// are dropped, and what they carry is leaked: only for runs without a control thread).
    pub fn new(
        active: Option<Slot>,
        reports: Option<rtrb::Producer<Report>>,
        slew_ticks: u32,
        probation_ticks: u64,
        budget_ns: u64,
    ) -> Self {
        Self {
            active,
            previous: None,
            shadow: None,
            reports,
            slew_ticks: slew_ticks.max(1),
            probation_ticks,
            budget_ns,
            probation_left: 0,
            offset_n: 0.0,
            offset_step_n: 0.0,
            offset_ticks_left: 0,
            transfer_pending: false,
            last_applied_n: 0.0,
            last_raw_n: 0.0,
            hold_adaptation: false,
            overruns: 0,
            host_late: 0,
            last_slip_sign: 0.0,
            lost_reports: 0,
        }
    }

    /// Every instance still held (active, previous, in shadow trial), once the loop has
    /// ended: for [`Slot::retire`].
    pub fn take_slots(&mut self) -> Vec<Slot> {
        let shadow = self.shadow.take().map(|s| s.slot);
        [self.active.take(), self.previous.take(), shadow]
            .into_iter()
            .flatten()
            .collect()
    }

    /// The active instance.
    pub fn active(&self) -> Option<&Slot> {
        self.active.as_ref()
    }

    /// Generation of the active instance (0: none).
    pub fn generation(&self) -> u64 {
        self.active.as_ref().map_or(0, |s| s.generation)
    }

    /// True while a bumpless transfer is under way.
    pub fn in_transfer(&self) -> bool {
        self.offset_ticks_left > 0 || self.transfer_pending
    }

    /// Sends `report` to the control thread; a full queue counts it in `lost_reports`
    /// (never destroyed here: that would run plugin code and free memory on the loop).
    pub fn report(&mut self, report: Report) {
        match &mut self.reports {
            Some(queue) => {
                if let Err(rtrb::PushError::Full(report)) = queue.push(report) {
                    self.lost_reports += 1;
                    // Destroying here would run plugin code and free memory on the loop.
                    std::mem::forget(report);
                }
            }
            None => std::mem::forget(report),
        }
    }

    fn retire(&mut self, slot: Slot) {
        self.report(Report::Retired(slot));
    }

    fn give_back(&mut self, buffer: Vec<u8>) {
        if buffer.capacity() > 0 {
            self.report(Report::Buffer(buffer));
        }
    }

    /// Copies the active instance's state into `to` through `buffer`.
    fn hand_over(&mut self, to: &mut Slot, buffer: &mut [u8]) -> Result<(), Refusal> {
        let Some(from) = self.active.as_mut() else {
            return Err(Refusal::NoActiveModel);
        };
        let len = from
            .instance
            .export_state_into(buffer)
            .map_err(Refusal::Handover)?;
        to.instance
            .import_state_from(&buffer[..len])
            .map_err(Refusal::Handover)
    }

    /// Hands the active instance's state to `new` through `buffer` (given back either way),
    /// once `expect_active` (0: any) is still the active generation. Returns `new`, or
    /// retires it and reports the refusal.
    fn take_state(
        &mut self,
        mut new: Slot,
        expect_active: u64,
        mut buffer: Vec<u8>,
    ) -> Option<Slot> {
        let found = self.generation();
        let result = if expect_active != 0 && expect_active != found {
            Err(Refusal::ActiveChanged {
                expected: expect_active,
                found,
            })
        } else {
            self.hand_over(&mut new, &mut buffer)
        };
        self.give_back(buffer);
        match result {
            Ok(()) => Some(new),
            Err(why) => {
                let generation = new.generation;
                self.retire(new);
                self.report(Report::Refused {
                    generation: Some(generation),
                    why,
                });
                None
            }
        }
    }

    /// Starts a bumpless transfer from the last applied value to whatever the model gives
    /// on this tick.
    fn start_transfer(&mut self) {
        self.transfer_pending = true;
    }

    /// Whether adaptation is held (`triboctl model adapt off`).
    pub fn adaptation_held(&self) -> bool {
        self.hold_adaptation
    }
}

#[cfg(test)]
mod tests {
    use tribo_plugin_api::abi::PluginDescriptor;
    use tribo_plugin_api::host::Library;
    use tribo_plugin_api::{FrictionModel, ModelContext, TickInput};

    use super::*;

    /// `value + calls * per_call`, NaN from call `nan_after + 1` on; its state is `calls`.
    struct Probe {
        value: f64,
        per_call: f64,
        nan_after: u64,
        calls: u64,
    }

    impl FrictionModel for Probe {
        const NAME: &'static str = "probe";
        const VERSION: &'static str = "1";
        const STATE_FORMAT: &'static str = "probe-calls/1";

        fn create(params: &str, _: &ModelContext) -> Result<Self, String> {
            let t: toml::Table = params.parse().map_err(|e| format!("{e}"))?;
            let get = |k: &str, d: f64| t.get(k).and_then(toml::Value::as_float).unwrap_or(d);
            Ok(Self {
                value: get("value", 1.0),
                per_call: get("per_call", 0.0),
                nan_after: get("nan_after", 1e18) as u64,
                calls: 0,
            })
        }
        fn estimate(&mut self, _: &TickInput) -> f64 {
            self.calls += 1;
            if self.calls > self.nan_after {
                return f64::NAN;
            }
            self.value + self.calls as f64 * self.per_call
        }
        fn reset(&mut self) {
            self.calls = 0;
        }
        fn export_state(&self) -> Vec<u8> {
            self.calls.to_le_bytes().to_vec()
        }
        fn import_state(&mut self, state: &[u8]) -> Result<(), String> {
            self.calls = u64::from_le_bytes(state.try_into().map_err(|_| "8 bytes")?);
            Ok(())
        }
    }

    static PROBE: PluginDescriptor = tribo_plugin_api::shim::descriptor::<Probe>();

    fn slot(params: &str, generation: u64) -> Slot {
        let lib = Library::in_process(&PROBE, "probe").unwrap();
        Slot::new(
            lib.instantiate(
                params,
                &crate::config::DaemonConfig::from_str("t.toml".as_ref(), "")
                    .unwrap()
                    .plant,
            )
            .unwrap(),
            generation,
        )
    }

    fn models(probation: u64, slew: u32) -> (Models, rtrb::Consumer<Report>) {
        let (tx, rx) = rtrb::RingBuffer::new(64);
        let m = Models::new(
            Some(slot("value = 1.0", 1)),
            Some(tx),
            slew,
            probation,
            u64::MAX,
        );
        (m, rx)
    }

    fn swap(model: Slot, handover: bool, shadow_ticks: u64) -> Command {
        Command::Swap {
            model,
            handover,
            shadow_ticks,
            expect_active: 0,
            state_buffer: vec![0; 64],
        }
    }

    /// Runs `n` ticks from `tick`, returning the values.
    fn ticks(m: &mut Models, tick: &mut u64, n: usize) -> Vec<f64> {
        (0..n)
            .map(|_| {
                *tick += 1;
                m.boundary(*tick);
                let v = m.estimate(&TickInput::default(), *tick).value_n;
                m.shadow_tick(&TickInput::default());
                v
            })
            .collect()
    }

    fn drain(rx: &mut rtrb::Consumer<Report>) -> Vec<Report> {
        std::iter::from_fn(|| rx.pop().ok()).collect()
    }

    #[test]
    fn a_swap_moves_the_compensation_in_a_straight_line() {
        let (mut m, mut rx) = models(0, 4);
        let mut t = 0;
        assert_eq!(ticks(&mut m, &mut t, 2), [1.0, 1.0]);
        m.apply(swap(slot("value = 3.0", 2), false, 0), t);
        assert_eq!(ticks(&mut m, &mut t, 5), [1.5, 2.0, 2.5, 3.0, 3.0]);
        assert_eq!(m.generation(), 2);
        let reports = drain(&mut rx);
        assert!(reports.iter().any(|r| matches!(
            r,
            Report::Activated {
                generation: 2,
                handover: false,
                tick: 2,
                ..
            }
        )));
    }

    #[test]
    fn a_handover_carries_the_state_and_needs_no_slew() {
        let (mut m, _rx) = models(0, 100);
        m.apply(swap(slot("value = 0.0\nper_call = 1.0", 2), false, 0), 0);
        let mut t = 0;
        ticks(&mut m, &mut t, 200);
        assert_eq!(ticks(&mut m, &mut t, 1), [201.0]);
        m.apply(swap(slot("value = 0.0\nper_call = 1.0", 3), true, 0), t);
        // The new instance continues the count: no jump, no transfer.
        assert_eq!(ticks(&mut m, &mut t, 2), [202.0, 203.0]);
        assert!(!m.in_transfer());
    }

    #[test]
    fn on_probation_a_failing_model_is_replaced_within_its_tick() {
        let (mut m, mut rx) = models(100, 1);
        let mut t = 0;
        ticks(&mut m, &mut t, 3);
        m.apply(swap(slot("value = 5.0\nnan_after = 2.0", 2), false, 0), t);
        let values = ticks(&mut m, &mut t, 4);
        assert!(values.iter().all(|v| v.is_finite()), "{values:?}");
        assert_eq!(values, [5.0, 5.0, 1.0, 1.0]);
        assert_eq!(m.generation(), 1);
        let reports = drain(&mut rx);
        assert!(reports.iter().any(|r| matches!(
            r,
            Report::RolledBack {
                from: 2,
                to: 1,
                cause: Some(Cause::Fault(EstimateError::NonFinite)),
                ..
            }
        )));
        assert!(
            reports
                .iter()
                .any(|r| matches!(r, Report::Retired(s) if s.generation == 2))
        );
    }

    #[test]
    fn past_probation_a_fault_latches_until_fault_reset() {
        let (mut m, mut rx) = models(2, 2);
        let mut t = 0;
        m.apply(swap(slot("value = 2.0\nnan_after = 5.0", 2), false, 0), t);
        let values = ticks(&mut m, &mut t, 8);
        // Ticks 1..5 are the model's (the transfer starts from 0: nothing was applied
        // before), then PD only.
        assert_eq!(values, [1.0, 2.0, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0]);
        assert_eq!(m.generation(), 2);
        assert!(m.active().unwrap().fault.is_some());
        assert!(
            drain(&mut rx)
                .iter()
                .any(|r| matches!(r, Report::Faulted { generation: 2, .. }))
        );
        m.apply(Command::FaultReset, t);
        assert!(matches!(
            drain(&mut rx)[..],
            [Report::FaultCleared { generation: 2, .. }]
        ));
        // Still NaN: faults again at once, the actuator gets 0, never NaN.
        assert_eq!(ticks(&mut m, &mut t, 1), [0.0]);
        assert!(matches!(
            drain(&mut rx)[..],
            [Report::Faulted { generation: 2, .. }]
        ));
        m.apply(Command::FaultReset, t);
        m.apply(Command::FaultReset, t);
        assert!(matches!(
            drain(&mut rx)[..],
            [
                Report::FaultCleared { .. },
                Report::Refused {
                    why: Refusal::NoFault,
                    ..
                }
            ]
        ));
    }

    /// The report of `generation`'s refused shadow trial among `reports`.
    fn shadow_refusal(reports: &[Report], generation: u64) -> Option<ShadowReport> {
        reports.iter().find_map(|r| match r {
            Report::ShadowRefused {
                generation: g,
                report,
            } if *g == generation => Some(*report),
            _ => None,
        })
    }

    #[test]
    fn a_shadow_that_fails_its_trial_never_becomes_active() {
        let (mut m, mut rx) = models(0, 1);
        let mut t = 0;
        m.apply(swap(slot("value = 7.0\nnan_after = 3.0", 2), false, 10), t);
        let values = ticks(&mut m, &mut t, 12);
        assert!(values.iter().all(|&v| v == 1.0), "{values:?}");
        let reports = drain(&mut rx);
        let refused = shadow_refusal(&reports, 2).expect("a shadow refusal");
        assert_eq!(refused.ticks, 4);
        assert_eq!(refused.max_difference_n, 6.0);
        assert_eq!(
            refused.refused,
            Some(Cause::Fault(EstimateError::NonFinite))
        );
    }

    #[test]
    fn a_cancelled_shadow_never_becomes_active_and_says_why() {
        let (mut m, mut rx) = models(0, 1);
        let mut t = 0;
        m.apply(swap(slot("value = 7.0", 2), false, 1000), t);
        ticks(&mut m, &mut t, 5);
        // A cancel for another generation changes nothing.
        m.apply(Command::CancelShadow { generation: 3 }, t);
        assert!(m.shadow.is_some());
        m.apply(Command::CancelShadow { generation: 2 }, t);
        assert!(m.shadow.is_none());
        let values = ticks(&mut m, &mut t, 5);
        assert!(values.iter().all(|&v| v == 1.0), "{values:?}");
        let reports = drain(&mut rx);
        let refused = shadow_refusal(&reports, 2).expect("a shadow refusal");
        assert_eq!(refused.ticks, 5);
        assert_eq!(refused.refused, Some(Cause::Cancelled));
        assert!(
            reports
                .iter()
                .any(|r| matches!(r, Report::Retired(s) if s.generation == 2)),
            "the shadow is destroyed off the loop"
        );
    }

    #[test]
    fn a_shadow_that_passes_is_swapped_in_with_its_report() {
        let (mut m, mut rx) = models(0, 1);
        let mut t = 0;
        m.apply(swap(slot("value = 1.5", 2), false, 10), t);
        ticks(&mut m, &mut t, 12);
        assert_eq!(m.generation(), 2);
        let shadow = drain(&mut rx).into_iter().find_map(|r| match r {
            Report::Activated {
                generation: 2,
                shadow,
                ..
            } => shadow,
            _ => None,
        });
        let shadow = shadow.expect("activated with a shadow report");
        assert_eq!(
            (
                shadow.ticks,
                shadow.max_difference_n,
                shadow.mean_difference_n
            ),
            (10, 0.5, 0.5)
        );
    }

    #[test]
    fn a_command_prepared_for_another_generation_is_refused() {
        let (mut m, mut rx) = models(0, 1);
        let params = ControlParams {
            law: crate::config::Law::Pd,
            x_ref_m: 0.0,
            kp_n_per_m: 1.0,
            kd_n_s_per_m: 1.0,
            u_max_n: 1.0,
            stiffness_n_per_m: 1.0,
        };
        let applied = m.apply(
            Command::Set {
                params,
                replacement: Some(slot("", 3)),
                expect_active: 2,
                state_buffer: vec![0; 64],
            },
            0,
        );
        assert_eq!(applied, None);
        assert_eq!(m.generation(), 1);
        let reports = drain(&mut rx);
        assert!(reports.iter().any(|r| matches!(
            r,
            Report::Refused {
                generation: Some(3),
                why: Refusal::ActiveChanged {
                    expected: 2,
                    found: 1
                }
            }
        )));
        m.apply(Command::Rollback, 0);
        assert!(matches!(
            drain(&mut rx)[..],
            [Report::Refused {
                why: Refusal::NothingToRollBackTo,
                ..
            }]
        ));
    }
}
