//! The commands side of [`Models`]: swaps, rollbacks, live values, fault reset and
//! exports, applied at a tick boundary. Nothing here allocates, locks or logs.

use tribo_rt::clock::now_ns;

use super::*;
use crate::config::ControlParams;

impl Models {
    /// Makes `new` active at `tick`: the old active becomes the previous one.
    pub(super) fn switch(
        &mut self,
        new: Slot,
        handover: bool,
        expect_active: u64,
        buffer: Vec<u8>,
        tick: u64,
        shadow: Option<ShadowReport>,
    ) {
        let new = if handover {
            match self.take_state(new, expect_active, buffer) {
                Some(new) => new,
                None => return,
            }
        } else {
            self.give_back(buffer);
            new
        };
        let generation = new.generation;
        if let Some(older) = self.previous.take() {
            self.retire(older);
        }
        let mut new = new;
        new.served = true;
        self.previous = self.active.replace(new);
        self.probation_left = self.probation_ticks;
        self.offset_ticks_left = 0;
        self.transfer_pending = false;
        if !handover {
            self.start_transfer();
        }
        self.report(Report::Activated {
            generation,
            tick,
            at_ns: now_ns(),
            handover,
            shadow,
        });
    }

    /// Goes back to the previous instance at `tick`; the active one is kept as the next
    /// rollback's target unless it failed.
    pub(super) fn roll_back(&mut self, tick: u64, cause: Option<Cause>) -> Result<(), Refusal> {
        if self.previous.as_ref().is_none_or(|p| p.fault.is_some()) {
            return Err(Refusal::NothingToRollBackTo);
        }
        let restored = self.previous.take().expect("checked above");
        let to = restored.generation;
        let left = self.active.replace(restored);
        let from = left.as_ref().map_or(0, |s| s.generation);
        match (left, cause) {
            (Some(failed), Some(_)) => self.retire(failed),
            (left, None) => self.previous = left,
            (None, Some(_)) => {}
        }
        self.probation_left = 0;
        self.offset_ticks_left = 0;
        self.start_transfer();
        self.report(Report::RolledBack {
            from,
            to,
            tick,
            at_ns: now_ns(),
            cause,
        });
        Ok(())
    }

    /// Applies one command at the boundary before `tick`. Returns new live values to use
    /// from this tick on, if the command set them.
    pub fn apply(&mut self, command: Command, tick: u64) -> Option<ControlParams> {
        match command {
            Command::Swap {
                model,
                handover,
                shadow_ticks: 0,
                expect_active,
                state_buffer,
            } => self.switch(model, handover, expect_active, state_buffer, tick, None),
            Command::Swap {
                model,
                handover,
                shadow_ticks,
                expect_active,
                state_buffer,
            } => self.start_shadow(Shadow {
                slot: model,
                handover,
                expect_active,
                state_buffer,
                ticks_left: shadow_ticks,
                report: ShadowReport::default(),
                sum_difference_n: 0.0,
            }),
            Command::Rollback => {
                if let Err(why) = self.roll_back(tick, None) {
                    self.report(Report::Refused {
                        generation: None,
                        why,
                    });
                }
            }
            Command::Set {
                params,
                replacement,
                expect_active,
                state_buffer,
            } => return self.set(params, replacement, expect_active, state_buffer, tick),
            Command::FaultReset => self.reset_fault(tick),
            Command::Adaptation { hold } => {
                self.hold_adaptation = hold;
                self.report(Report::AdaptationSet { tick, hold });
            }
            Command::CancelShadow { generation } => {
                if self
                    .shadow
                    .as_ref()
                    .is_some_and(|s| s.slot.generation == generation)
                {
                    self.end_shadow(Cause::Cancelled);
                }
            }
            Command::Export { buffer } => self.export(buffer, tick),
        }
        None
    }

    /// A new shadow trial; one still on trial is refused as replaced.
    pub(super) fn start_shadow(&mut self, shadow: Shadow) {
        if let Some(old) = self.shadow.take() {
            let generation = old.slot.generation;
            self.give_back(old.state_buffer);
            self.retire(old.slot);
            self.report(Report::ShadowRefused {
                generation,
                report: old.report,
            });
        }
        self.shadow = Some(shadow);
    }

    /// New live values, with the model re-created for them when its law uses them.
    pub(super) fn set(
        &mut self,
        params: ControlParams,
        replacement: Option<Slot>,
        expect_active: u64,
        state_buffer: Vec<u8>,
        tick: u64,
    ) -> Option<ControlParams> {
        let replaced_by = replacement.as_ref().map(|r| r.generation);
        if let Some(replacement) = replacement {
            let mut replacement = self.take_state(replacement, expect_active, state_buffer)?;
            replacement.fault = self.active.as_ref().and_then(|a| a.fault);
            replacement.served = true;
            if let Some(old) = self.active.replace(replacement) {
                self.retire(old);
            }
        } else {
            self.give_back(state_buffer);
        }
        self.report(Report::SetApplied {
            tick,
            at_ns: now_ns(),
            params,
            replaced_by,
        });
        Some(params)
    }

    /// `fault reset` of the active model: refused when none is latched or it panicked.
    pub(super) fn reset_fault(&mut self, tick: u64) {
        let result = match self.active.as_mut() {
            None => Err(Refusal::NoFault),
            Some(slot) if slot.fault.is_none() => Err(Refusal::NoFault),
            Some(slot) if slot.instance.is_poisoned() => Err(Refusal::Poisoned),
            Some(slot) => {
                slot.fault = None;
                Ok(slot.generation)
            }
        };
        match result {
            Ok(generation) => {
                self.start_transfer();
                self.report(Report::FaultCleared { generation, tick });
            }
            Err(why) => self.report(Report::Refused {
                generation: None,
                why,
            }),
        }
    }

    /// The active state into `buffer`, sent back with it.
    pub(super) fn export(&mut self, mut buffer: Vec<u8>, tick: u64) {
        let exported = match self.active.as_mut() {
            None => Err(Refusal::NoActiveModel),
            Some(slot) => slot
                .instance
                .export_state_into(&mut buffer)
                .map(|len| (slot.generation, len))
                .map_err(Refusal::Export),
        };
        match exported {
            Ok((generation, len)) => self.report(Report::Exported {
                generation,
                tick,
                buffer,
                len,
            }),
            Err(why) => {
                self.give_back(buffer);
                self.report(Report::Refused {
                    generation: None,
                    why,
                });
            }
        }
    }
}
