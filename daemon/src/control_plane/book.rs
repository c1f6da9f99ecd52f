//! The model book: which instances the daemon created, which one is active, the live
//! values in force, a latched fault, rollbacks and swap counts. It changes only as the
//! loop's [`Report`]s say, in [`ModelBook::absorb`], so `status` shows what the loop did,
//! never what the control thread hoped it would do.

use std::collections::BTreeMap;
use std::time::Instant;

use tribo_plugin_api::host::Library;
use tribo_protocol::control::{FaultSince, ModelInfo, RollbackRecord, SwapCounts};
use tribo_protocol::{EventSample, event_kind};

use crate::config::ControlParams;
use crate::cycle::models::{Report, ShadowReport};
use crate::guard::crash::ActiveModel;

/// Rollbacks kept for `status`.
const ROLLBACKS_KEPT: usize = 16;

/// A model instance the daemon created, as `status` describes it.
#[derive(Debug, Clone)]
pub struct ModelRecord {
    pub library: Library,
    /// The parameters as given (its files named, not resolved).
    pub params_toml: String,
    /// How it came: `config`, `swap`, `set`, `reload`.
    pub origin: &'static str,
}

impl ModelRecord {
    fn info(&self, generation: u64) -> ModelInfo {
        let lib = &self.library;
        ModelInfo {
            generation,
            name: lib.name().to_owned(),
            version: lib.version().to_owned(),
            path: lib.path().display().to_string(),
            loaded_from: lib.loaded_from().display().to_string(),
            sha256: lib.sha256().to_owned(),
            state_format: lib.state_format().to_owned(),
            params: self.params_toml.clone(),
            origin: self.origin.to_owned(),
        }
    }
}

/// The active model's latched fault, as the loop reported it.
#[derive(Debug, Clone, PartialEq)]
pub struct Fault {
    pub cause: String,
    pub generation: u64,
    pub tick: u64,
}

impl Fault {
    pub fn since(&self) -> FaultSince {
        FaultSince {
            generation: self.generation,
            tick: self.tick,
        }
    }
}

/// What absorbing one report asks of the control thread.
#[derive(Debug, Default)]
pub struct Absorbed {
    /// Tell the observers.
    pub event: Option<EventSample>,
    /// The active model changed (or was confirmed): the crash memory follows.
    pub switched: bool,
}

/// The control thread's account of the models and live values.
#[derive(Debug)]
pub struct ModelBook {
    models: BTreeMap<u64, ModelRecord>,
    active: Option<u64>,
    previous: Option<u64>,
    next_generation: u64,
    /// The live values in force: the start's, then each `SetApplied`'s.
    pub live: ControlParams,
    pub fault: Option<Fault>,
    /// Why the configured model did not start (quarantined): shown in `status` until a
    /// model is swapped in.
    pub quarantined: Option<String>,
    pub rollbacks: Vec<RollbackRecord>,
    pub swaps: SwapCounts,
    /// `model adapt off`, as the loop last reported.
    pub adaptation_held: bool,
    started: Instant,
}

impl ModelBook {
    /// The book at start: the configured model as generation 1, if it loaded.
    pub fn new(
        first: Option<ModelRecord>,
        live: ControlParams,
        quarantined: Option<String>,
    ) -> Self {
        let active = first.as_ref().map(|_| 1);
        Self {
            models: first.into_iter().map(|m| (1, m)).collect(),
            active,
            previous: None,
            next_generation: 2,
            live,
            fault: None,
            quarantined,
            rollbacks: Vec::new(),
            swaps: SwapCounts {
                done: 0,
                refused: 0,
            },
            adaptation_held: false,
            started: Instant::now(),
        }
    }

    pub fn uptime_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// Writes down a new instance under a new generation, which it returns.
    pub fn add(&mut self, record: ModelRecord) -> u64 {
        let generation = self.next_generation;
        self.next_generation += 1;
        self.models.insert(generation, record);
        generation
    }

    pub fn get(&self, generation: u64) -> Option<&ModelRecord> {
        self.models.get(&generation)
    }

    pub fn active(&self) -> Option<u64> {
        self.active
    }

    pub fn active_record(&self) -> Option<&ModelRecord> {
        self.active.and_then(|g| self.models.get(&g))
    }

    pub fn info(&self, generation: Option<u64>) -> Option<ModelInfo> {
        generation.and_then(|g| self.models.get(&g).map(|m| m.info(g)))
    }

    pub fn active_info(&self) -> Option<ModelInfo> {
        self.info(self.active)
    }

    pub fn previous_info(&self) -> Option<ModelInfo> {
        self.info(self.previous)
    }

    /// The active model, for the crash memory.
    pub fn active_model(&self) -> Option<ActiveModel> {
        self.active_record()
            .map(|m| ActiveModel::of(&m.library, self.active.unwrap_or(0), m.origin))
    }

    /// Counts a refused swap; the event tells the observers why.
    pub fn swap_refused(&mut self, generation: u64, why: &str) -> EventSample {
        self.swaps.refused += 1;
        EventSample::new(event_kind::SWAP_REFUSED, 0, generation, why)
    }

    /// Takes in one report from the loop. Destroying what it carries is the caller's.
    pub fn absorb(&mut self, report: &Report) -> Absorbed {
        let switched = switches(report);
        let event = match *report {
            Report::Activated {
                generation,
                tick,
                handover,
                ..
            } => Some(self.activated(generation, tick, handover)),
            Report::ShadowRefused { generation, report } => {
                let why = format!(
                    "swap refused after its shadow trial: {}",
                    shadow_text(&report)
                );
                tracing::warn!(generation, "{why}");
                Some(self.swap_refused(generation, &why))
            }
            Report::Refused { generation, why } => {
                tracing::warn!(?generation, "the loop refused a command: {why}");
                generation
                    .map(|g| self.swap_refused(g, &format!("the loop refused the swap: {why}")))
            }
            Report::RolledBack {
                from,
                to,
                tick,
                cause,
                ..
            } => Some(self.rolled_back(from, to, tick, cause.map(|c| c.to_string()))),
            Report::Faulted {
                generation,
                tick,
                cause,
            } => {
                // The loop's event log (the writer thread) says it once, as it happens.
                tracing::debug!(generation, tick, "fault latched: {cause}");
                self.fault = Some(Fault {
                    cause: cause.to_string(),
                    generation,
                    tick,
                });
                None
            }
            Report::SetApplied {
                tick,
                params,
                replaced_by,
                ..
            } => {
                self.set_applied(tick, params, replaced_by);
                None
            }
            Report::FaultCleared { generation, tick } => {
                self.fault = None;
                let text = "model fault cleared; compensation resumes";
                tracing::info!(generation, tick, "{text}");
                Some(EventSample::new(
                    event_kind::FAULT_RESET,
                    tick,
                    generation,
                    text,
                ))
            }
            Report::AdaptationSet { tick, hold } => {
                self.adaptation_held = hold;
                if hold {
                    tracing::info!(tick, "adaptation held");
                } else {
                    tracing::info!(tick, "adaptation resumed");
                }
                None
            }
            // Answered where a request waits for them.
            Report::SensorCleared { .. }
            | Report::SensorStillStale { .. }
            | Report::Exported { .. }
            | Report::Retired(_)
            | Report::Buffer(_) => None,
        };
        Absorbed { event, switched }
    }

    fn set_applied(&mut self, tick: u64, params: ControlParams, replaced_by: Option<u64>) {
        self.live = params;
        if let Some(generation) = replaced_by {
            self.active = Some(generation);
        }
        tracing::info!(
            tick,
            x_ref_m = params.x_ref_m,
            kp_n_per_m = params.kp_n_per_m,
            kd_n_s_per_m = params.kd_n_s_per_m,
            u_max_n = params.u_max_n,
            "live values set"
        );
    }

    fn activated(&mut self, generation: u64, tick: u64, handover: bool) -> EventSample {
        if self.active != Some(generation) {
            self.previous = self.active;
        }
        self.active = Some(generation);
        self.fault = None;
        self.quarantined = None;
        self.swaps.done += 1;
        tracing::info!(generation, tick, handover, "model swapped in");
        EventSample::new(
            event_kind::SWAP,
            tick,
            generation,
            &format!("model generation {generation} swapped in (handover: {handover})"),
        )
    }

    /// A rollback: on request (`cause` None), the generation taken off stays the target
    /// of the next; on probation it does not, since it failed.
    fn rolled_back(&mut self, from: u64, to: u64, tick: u64, cause: Option<String>) -> EventSample {
        self.active = Some(to);
        self.previous = if cause.is_some() { None } else { Some(from) };
        self.fault = None;
        let text = match &cause {
            Some(why) => {
                tracing::error!(
                    from,
                    to,
                    tick,
                    "model generation {from} rolled back on probation: {why}"
                );
                format!("generation {from} rolled back to {to} on probation: {why}")
            }
            None => {
                tracing::info!(from, to, tick, "rolled back on request");
                format!("generation {from} rolled back to {to} on request")
            }
        };
        if self.rollbacks.len() == ROLLBACKS_KEPT {
            self.rollbacks.remove(0);
        }
        self.rollbacks.push(RollbackRecord {
            from_generation: from,
            to_generation: to,
            tick,
            automatic: cause.is_some(),
            cause,
            uptime_s: self.uptime_s(),
        });
        EventSample::new(event_kind::ROLLBACK, tick, to, &text)
    }
}

/// Whether `report` changes (or confirms) the active model: the crash memory follows.
fn switches(report: &Report) -> bool {
    matches!(
        report,
        Report::Activated { .. }
            | Report::ShadowRefused { .. }
            | Report::RolledBack { .. }
            | Report::SetApplied {
                replaced_by: Some(_),
                ..
            }
    ) || matches!(
        report,
        Report::Refused {
            generation: Some(_),
            ..
        }
    )
}

/// A shadow trial's refusal, in words.
pub fn shadow_text(report: &ShadowReport) -> String {
    let cause = report
        .refused
        .map_or_else(|| "replaced by another swap".to_owned(), |c| c.to_string());
    format!(
        "{cause} (after {} ticks; largest difference to the active estimate {:.4} N, mean {:.4} N, slowest estimate {:.1} us)",
        report.ticks,
        report.max_difference_n,
        report.mean_difference_n,
        report.max_estimate_ns as f64 * 1e-3
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Law;
    use crate::cycle::models::{Cause, Refusal};

    fn params(kp: f64) -> ControlParams {
        ControlParams {
            law: Law::Pd,
            x_ref_m: 0.0,
            kp_n_per_m: kp,
            kd_n_s_per_m: 1.0,
            u_max_n: 1.0,
            stiffness_n_per_m: 1.0,
        }
    }

    /// A book whose configured model is generation 1 (no library: the book only counts).
    fn book() -> ModelBook {
        let mut book = ModelBook::new(None, params(1.0), Some("quarantined".into()));
        book.active = Some(1);
        book
    }

    fn activated(generation: u64, tick: u64) -> Report {
        Report::Activated {
            generation,
            tick,
            at_ns: 0,
            handover: false,
            shadow: None,
        }
    }

    fn rolled_back(from: u64, to: u64, cause: Option<Cause>) -> Report {
        Report::RolledBack {
            from,
            to,
            tick: 9,
            at_ns: 0,
            cause,
        }
    }

    #[test]
    fn an_activation_makes_the_active_model_the_previous_and_clears_what_was_latched() {
        let mut book = book();
        book.absorb(&Report::Faulted {
            generation: 1,
            tick: 5,
            cause: Cause::Cancelled,
        });
        assert_eq!(
            book.fault.as_ref().map(Fault::since),
            Some(FaultSince {
                generation: 1,
                tick: 5
            })
        );
        let absorbed = book.absorb(&activated(2, 7));
        assert!(absorbed.switched);
        let event = absorbed.event.unwrap();
        assert_eq!(
            (event.kind, event.tick, event.model_generation),
            (event_kind::SWAP, 7, 2)
        );
        assert_eq!((book.active, book.previous), (Some(2), Some(1)));
        assert_eq!((book.fault.clone(), book.quarantined.clone()), (None, None));
        assert_eq!(
            book.swaps,
            SwapCounts {
                done: 1,
                refused: 0
            }
        );
        // The same generation again (a confirmation) keeps the rollback target.
        book.absorb(&activated(2, 8));
        assert_eq!(book.previous, Some(1));
    }

    #[test]
    fn a_rollback_on_request_keeps_a_target_and_one_on_probation_does_not() {
        let mut book = book();
        book.absorb(&activated(2, 1));
        let event = book.absorb(&rolled_back(2, 1, None)).event.unwrap();
        assert_eq!(event.text(), "generation 2 rolled back to 1 on request");
        assert_eq!((book.active, book.previous), (Some(1), Some(2)));
        book.absorb(&activated(3, 2));
        book.absorb(&rolled_back(
            3,
            1,
            Some(Cause::Overrun {
                took_ns: 2000,
                budget_ns: 1000,
            }),
        ));
        assert_eq!((book.active, book.previous), (Some(1), None));
        let last = book.rollbacks.last().unwrap();
        assert!(last.automatic);
        assert_eq!(
            last.cause.as_deref(),
            Some("one estimate took 2.0 us, over its budget of 1.0 us")
        );
    }

    #[test]
    fn only_the_last_rollbacks_are_kept() {
        let mut book = book();
        for i in 0..(ROLLBACKS_KEPT as u64 + 3) {
            book.absorb(&rolled_back(i + 2, 1, None));
        }
        assert_eq!(book.rollbacks.len(), ROLLBACKS_KEPT);
        assert_eq!(book.rollbacks[0].from_generation, 5);
    }

    #[test]
    fn a_refusal_counts_as_a_refused_swap_only_when_it_carries_a_generation() {
        let mut book = book();
        let plain = book.absorb(&Report::Refused {
            generation: None,
            why: Refusal::NoFault,
        });
        assert!(!plain.switched && plain.event.is_none());
        let swap = book.absorb(&Report::Refused {
            generation: Some(4),
            why: Refusal::NoActiveModel,
        });
        assert!(swap.switched);
        assert_eq!(swap.event.unwrap().kind, event_kind::SWAP_REFUSED);
        book.absorb(&Report::ShadowRefused {
            generation: 5,
            report: ShadowReport {
                refused: Some(Cause::Cancelled),
                ..ShadowReport::default()
            },
        });
        assert_eq!(
            book.swaps,
            SwapCounts {
                done: 0,
                refused: 2
            }
        );
        assert_eq!(book.active, Some(1));
    }

    #[test]
    fn the_live_values_are_the_loops_and_a_recreated_model_becomes_active() {
        let mut book = book();
        let absorbed = book.absorb(&Report::SetApplied {
            tick: 3,
            at_ns: 0,
            params: params(7.0),
            replaced_by: Some(6),
        });
        assert!(absorbed.switched);
        assert_eq!(book.live, params(7.0));
        assert_eq!(book.active, Some(6));
        book.absorb(&Report::SetApplied {
            tick: 4,
            at_ns: 0,
            params: params(8.0),
            replaced_by: None,
        });
        assert_eq!((book.live.kp_n_per_m, book.active), (8.0, Some(6)));
    }

    #[test]
    fn a_cleared_fault_is_told_and_adaptation_follows_the_loop() {
        let mut book = book();
        book.absorb(&Report::Faulted {
            generation: 1,
            tick: 5,
            cause: Cause::Cancelled,
        });
        let event = book
            .absorb(&Report::FaultCleared {
                generation: 1,
                tick: 6,
            })
            .event
            .unwrap();
        assert_eq!(event.kind, event_kind::FAULT_RESET);
        assert_eq!(book.fault, None);
        book.absorb(&Report::AdaptationSet {
            tick: 1,
            hold: true,
        });
        assert!(book.adaptation_held);
        book.absorb(&Report::AdaptationSet {
            tick: 2,
            hold: false,
        });
        assert!(!book.adaptation_held);
    }
}
