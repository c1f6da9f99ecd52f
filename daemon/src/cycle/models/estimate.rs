//! The per-tick side of [`Models`]: the active estimate under probation and budget, the
//! shadow's trial beside it, and the bumpless transfer. Nothing here allocates, locks or
//! logs.

use tribo_plugin_api::TickInput;

use super::*;

impl Models {
    /// Promotes a shadow whose trial ended well; call at the tick boundary.
    pub fn boundary(&mut self, tick: u64) {
        if self.shadow.as_ref().is_some_and(|s| s.ticks_left == 0) {
            let shadow = self.shadow.take().expect("checked above");
            let mut report = shadow.report;
            report.mean_difference_n = shadow.sum_difference_n / report.ticks.max(1) as f64;
            self.switch(
                shadow.slot,
                shadow.handover,
                shadow.expect_active,
                shadow.state_buffer,
                tick,
                Some(report),
            );
        }
    }

    /// Calls the active model, timing it: the result, the time, and whether the time is
    /// over budget. A model in a host is over budget only when its answer did not come
    /// within it ([`EstimateError::Late`]): its wait is bounded, so a late answer never
    /// delays the actuator, and the time also holds two context switches.
    pub(super) fn call_active(
        &mut self,
        input: &TickInput,
    ) -> Option<(Result<f64, EstimateError>, u64, bool)> {
        let slot = self.active.as_mut()?;
        if slot.fault.is_some() {
            return None;
        }
        let started = now_ns();
        let result = slot.instance.estimate(input);
        let took_ns = now_ns().saturating_sub(started);
        let over = over_budget(&slot.instance, &result, took_ns, self.budget_ns);
        Some((result, took_ns, over))
    }

    /// This tick's compensation term.
    pub fn estimate(&mut self, input: &TickInput, tick: u64) -> Estimate {
        let mut out = Estimate::default();
        let mut raw = None;
        let mut held = false;
        // At most two rounds: the active model, and the previous one if probation rolls
        // back to it.
        for _ in 0..2 {
            let Some((result, took_ns, over)) = self.call_active(input) else {
                break;
            };
            if over {
                self.overruns += 1;
            }
            if result == Err(EstimateError::Late) {
                self.host_late += 1;
            }
            let cause = match result {
                // A model host's late answer, in probation or after: the loop holds on for
                // the tick (below); the actuator was not delayed past the budget. Too many
                // in a row and the host is ended (`guard::host`): the next call is a
                // fault, which probation rolls back.
                Err(EstimateError::Late) => {
                    held = true;
                    raw = Some(self.held_estimate(input));
                    break;
                }
                Err(e) => Some(Cause::Fault(e)),
                Ok(_) if self.probation_left > 0 && over => Some(Cause::Overrun {
                    took_ns,
                    budget_ns: self.budget_ns,
                }),
                Ok(_) => None,
            };
            let Some(cause) = cause else {
                raw = result.ok();
                self.last_slip_sign = tribo_plugin_api::sgn(input.slip_velocity_m_per_s);
                break;
            };
            if self.probation_left > 0 && self.roll_back(tick, Some(cause)).is_ok() {
                continue;
            }
            if let Cause::Fault(e) = cause {
                let slot = self.active.as_mut().expect("it was just called");
                slot.fault = Some(e);
                out.new_fault = Some(e);
                let generation = slot.generation;
                self.probation_left = 0;
                self.report(Report::Faulted {
                    generation,
                    tick,
                    cause,
                });
                break;
            }
            // An overrun with nothing to roll back to: the value is finite; use it.
            raw = result.ok();
            break;
        }
        self.probation_left = self.probation_left.saturating_sub(1);
        out.held = held;
        out.fallback = self.active.as_ref().is_some_and(|s| s.fault.is_some());
        let Some(raw) = raw else {
            self.last_applied_n = 0.0;
            self.offset_ticks_left = 0;
            self.transfer_pending = false;
            return out;
        };
        self.last_raw_n = raw;
        let mut value = raw;
        if self.transfer_pending {
            self.transfer_pending = false;
            self.offset_n = self.last_applied_n - raw;
            self.offset_step_n = self.offset_n / f64::from(self.slew_ticks);
            self.offset_ticks_left = self.slew_ticks;
        }
        if self.offset_ticks_left > 0 {
            // Tick j of the transfer applies (1 - j/slew) of the offset: the first tick
            // continues from the last value, the last one is the model's own.
            self.offset_ticks_left -= 1;
            value += self.offset_step_n * f64::from(self.offset_ticks_left);
        }
        self.last_applied_n = value;
        out.value_n = value;
        out
    }

    /// A tick without the model host's answer: the last estimate while the slip keeps the
    /// sign it had then (friction keeps its direction, so the last value stays the best
    /// guess), PD only (0) once the sign changes, since a held value of the wrong sign
    /// would push the block the way it already slips.
    fn held_estimate(&self, input: &TickInput) -> f64 {
        if tribo_plugin_api::sgn(input.slip_velocity_m_per_s) == self.last_slip_sign {
            self.last_raw_n
        } else {
            0.0
        }
    }

    /// Runs the shadow on this tick's input, after the actuator was served.
    pub fn shadow_tick(&mut self, input: &TickInput) {
        let Some(shadow) = self.shadow.as_mut() else {
            return;
        };
        let started = now_ns();
        let result = shadow.slot.instance.estimate(input);
        let took_ns = now_ns().saturating_sub(started);
        let r = &mut shadow.report;
        r.ticks += 1;
        r.max_estimate_ns = r.max_estimate_ns.max(took_ns);
        let over = over_budget(&shadow.slot.instance, &result, took_ns, self.budget_ns);
        let refused = match result {
            // A host's late answer: nothing to compare this tick (too many in a row end the
            // host, and the next call refuses the trial).
            Err(EstimateError::Late) => None,
            Err(e) => Some(Cause::Fault(e)),
            Ok(_) if over => Some(Cause::Overrun {
                took_ns,
                budget_ns: self.budget_ns,
            }),
            Ok(f) => {
                let d = (f - self.last_raw_n).abs();
                r.max_difference_n = r.max_difference_n.max(d);
                shadow.sum_difference_n += d;
                None
            }
        };
        shadow.ticks_left = shadow.ticks_left.saturating_sub(1);
        if let Some(cause) = refused {
            self.end_shadow(cause);
        }
    }

    /// Ends the running shadow trial, refused for `cause`.
    pub(super) fn end_shadow(&mut self, cause: Cause) {
        let Some(mut shadow) = self.shadow.take() else {
            return;
        };
        shadow.report.refused = Some(cause);
        shadow.report.mean_difference_n =
            shadow.sum_difference_n / shadow.report.ticks.max(1) as f64;
        let generation = shadow.slot.generation;
        let report = shadow.report;
        self.give_back(shadow.state_buffer);
        self.retire(shadow.slot);
        self.report(Report::ShadowRefused { generation, report });
    }
}

/// Whether a call that gave `result` after `took_ns` is over `budget_ns`: by its time in
/// this process, by lateness alone in a host.
fn over_budget(
    instance: &tribo_plugin_api::host::Instance,
    result: &Result<f64, EstimateError>,
    took_ns: u64,
    budget_ns: u64,
) -> bool {
    if instance.library().is_mapped_here() {
        took_ns > budget_ns
    } else {
        *result == Err(EstimateError::Late)
    }
}
