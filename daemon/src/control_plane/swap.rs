//! `swap` and `rollback`.
//!
//! A swap is prepared here entirely (private copy of the library, pre-flight, load, ABI
//! check, instance created for the live values), then handed to the loop. It is a
//! [`Job`]: while it waits for the loop (its shadow trial), reading requests are answered,
//! changing ones refused as busy, and `swap --cancel` ends it.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use tribo_plugin_api::host::{Instance, Library};
use tribo_protocol::control::{RollbackAnswer, ShadowSummary, StageCosts, SwapAnswer};
use tribo_rt::clock::now_ns;

use super::book::{ModelRecord, shadow_text};
use super::job::Job;
use super::{ControlError, Manager, ms};
use crate::files::ModelFiles;
use crate::models::{Command, Report, ShadowReport, Slot};
use crate::preflight;

/// A swap as asked for.
#[derive(Debug, Clone)]
pub struct Order {
    pub plugin: PathBuf,
    /// Its parameters (None: the active model's, when it is a build of the same model).
    pub params: Option<String>,
    /// The SHA-256 the library must have.
    pub pin: Option<String>,
    pub handover: bool,
    pub shadow_ticks: u64,
}

/// A library that passed its pre-flight, and its instance.
struct Prepared {
    library: Library,
    /// The parameters as given.
    params_toml: String,
    save_to: Option<PathBuf>,
    instance: Instance,
    /// How long `create` took here.
    create: Duration,
    /// How long the trial took.
    trial: Duration,
}

/// How the loop answered a swap.
enum Outcome {
    Active(u64, Option<ShadowReport>),
    Shadow(ShadowReport),
    Refused(String),
}

impl Manager {
    /// A swap, as a job.
    pub(super) fn swap(
        &mut self,
        order: Order,
        origin: &'static str,
    ) -> Result<SwapAnswer, ControlError> {
        self.job = Some(Job::new(
            if origin == "reload" { "reload" } else { "swap" },
            order.plugin.display().to_string(),
            order.shadow_ticks,
        ));
        let answer = self.swap_job(order, origin);
        self.job = None;
        answer
    }

    fn swap_job(&mut self, order: Order, origin: &'static str) -> Result<SwapAnswer, ControlError> {
        let received = now_ns();
        tracing::info!(
            plugin = %order.plugin.display(),
            order.handover,
            order.shadow_ticks,
            origin,
            "swap requested"
        );
        let Prepared {
            library,
            params_toml,
            save_to,
            instance,
            create,
            trial,
        } = self.admit(&order)?;
        let expect_active = self.book.active().unwrap_or(0);
        let warnings = instance.warnings().to_vec();
        let cost = library.load_cost();
        let generation = self.book.add(ModelRecord {
            library,
            params_toml,
            origin,
        });
        // Before the switching tick: a death from here on is blamed on the new model.
        let record = &self.book.get(generation).expect("just added").library;
        self.crash.activate(Some(crate::crash::ActiveModel::of(
            record, generation, origin,
        )));
        let prepared = now_ns();
        if let Some(job) = &mut self.job {
            job.ticks_at_send = Some(self.figures.counted.ticks.load(Ordering::Relaxed));
            job.generation = Some(generation);
        }
        let command = Command::Swap {
            model: Slot::new(instance, generation).saving_to(save_to),
            handover: order.handover,
            shadow_ticks: order.shadow_ticks,
            expect_active,
            state_buffer: self.state_buffer(order.handover),
        };
        let sent = now_ns();
        let outcome = self.ask(command, order.shadow_ticks, |r| match r {
            Report::Activated {
                generation: g,
                at_ns,
                shadow,
                ..
            } if *g == generation => Some(Outcome::Active(*at_ns, *shadow)),
            Report::ShadowRefused {
                generation: g,
                report,
            } if *g == generation => Some(Outcome::Shadow(*report)),
            Report::Refused { generation: g, why } if *g == Some(generation) => {
                Some(Outcome::Refused(why.to_string()))
            }
            _ => None,
        });
        let (at_ns, shadow) = self.outcome(outcome)?;
        Ok(SwapAnswer {
            generation,
            model: self.book.info(Some(generation)).expect("just added"),
            handover: order.handover,
            shadow: shadow.map(|s| ShadowSummary {
                ticks: s.ticks,
                max_difference_n: s.max_difference_n,
                mean_difference_n: s.mean_difference_n,
                max_estimate_us: s.max_estimate_ns as f64 * 1e-3,
            }),
            prepare_ms: ms(prepared - received),
            stages_ms: StageCosts {
                copy_and_hash: cost.copy_and_hash.as_secs_f64() * 1e3,
                preflight: trial.as_secs_f64() * 1e3,
                map_and_check: cost.map_and_check.as_secs_f64() * 1e3,
                create: create.as_secs_f64() * 1e3,
            },
            switch_ms: ms(at_ns.saturating_sub(sent)),
            total_ms: ms(at_ns.saturating_sub(received)),
            warnings,
        })
    }

    /// What the loop's answer to a swap means for the request.
    fn outcome(
        &mut self,
        outcome: Result<Outcome, ControlError>,
    ) -> Result<(u64, Option<ShadowReport>), ControlError> {
        match outcome {
            Ok(Outcome::Active(at_ns, shadow)) => Ok((at_ns, shadow)),
            Ok(Outcome::Refused(why)) => {
                Err(ControlError::by_loop("the loop refused the swap: ")(why))
            }
            Ok(Outcome::Shadow(report)) => Err(ControlError::Refused(format!(
                "refused after its shadow trial; the active model is unchanged: {}",
                shadow_text(&report)
            ))),
            Err(e) => {
                // Never sent: the crash memory goes back to the model still active.
                if matches!(e, ControlError::QueueFull) {
                    self.record_active();
                }
                Err(e)
            }
        }
    }

    /// The order's library, prepared and checked; a refusal is counted and told.
    fn admit(&mut self, order: &Order) -> Result<Prepared, ControlError> {
        self.drain();
        let prepared = self
            .prepare(order)
            .and_then(|p| self.check_handover(order, &p.library).map(|()| p));
        prepared.map_err(|why| {
            self.swap_refused(0, &why);
            ControlError::Refused(why)
        })
    }

    /// The buffer a hand-over exports into, allocated here (never on the loop).
    pub(super) fn state_buffer(&self, needed: bool) -> Vec<u8> {
        if needed {
            vec![0; self.cfg.swap.state_buffer_bytes]
        } else {
            Vec::new()
        }
    }

    /// `--handover` needs an active model whose state the new one reads.
    fn check_handover(&self, order: &Order, library: &Library) -> Result<(), String> {
        if !order.handover {
            return Ok(());
        }
        let Some(active) = self.book.active_record() else {
            return Err("--handover: there is no active model to take state from".into());
        };
        let (from, to) = (active.library.state_format(), library.state_format());
        if from == to {
            return Ok(());
        }
        Err(format!(
            "--handover: the active {} exports state format {from:?}, the new {} reads {to:?}; they differ, so the state cannot be handed over (swap without --handover)",
            active.library.name(),
            library.name()
        ))
    }

    /// Loads the order's plugin from a private copy, after its pre-flight, and creates an
    /// instance for the live values.
    fn prepare(&self, order: &Order) -> Result<Prepared, String> {
        let plugin = order.plugin.as_path();
        if !plugin.is_absolute() {
            return Err(format!(
                "the plugin path {} is not absolute (triboctl makes it so)",
                plugin.display()
            ));
        }
        let refused = |e: &dyn std::fmt::Display| format!("refused before anything changed: {e}");
        let file = self
            .cfg
            .security
            .check(plugin)
            .map_err(|reason| refused(&format!("plugin {}: {reason}", plugin.display())))?;
        let settings = self.preflight.as_ref().map_err(|e| refused(e))?;
        let context = self.book.live.context(&self.cfg.plant);
        let mut given = String::new();
        let (library, trial) = preflight::load(
            settings,
            &file,
            &self.cfg.swap.stage_dir,
            order.pin.as_deref(),
            |name| {
                given = self.params_for(name, order.params.as_ref());
                ModelFiles::resolve(&given, &self.dirs)
            },
            &context,
            |staged| self.crash.quarantine().gate(staged.sha256()),
        )
        .map_err(|e| refused(&e))?;
        // Its code is mapped: a fault in it from now on (in create, a shadow trial, a live
        // tick) is evidence the next start can read.
        self.crash.note_mapped();
        let created = Instant::now();
        let instance = library
            .instantiate(&trial.files.params, &context)
            .map_err(|e| refused(&e))?;
        let create = created.elapsed();
        for warning in instance.warnings() {
            tracing::warn!(model = library.name(), "{warning}");
        }
        Ok(Prepared {
            library,
            params_toml: given,
            save_to: trial.files.save_to,
            instance,
            create,
            trial: trial.cost,
        })
    }

    /// The parameters for model `name`: as given, else (a new build of the active model)
    /// the active ones, else none.
    fn params_for(&self, name: &str, given: Option<&String>) -> String {
        given.cloned().unwrap_or_else(|| {
            self.book
                .active_record()
                .filter(|active| active.library.name() == name)
                .map(|active| active.params_toml.clone())
                .unwrap_or_default()
        })
    }

    /// `rollback`: back to the previous instance at one tick.
    pub(super) fn rollback(&mut self) -> Result<RollbackAnswer, ControlError> {
        let received = now_ns();
        let (from, to, at_ns) = self
            .ask(Command::Rollback, 0, |r| match r {
                Report::RolledBack {
                    from,
                    to,
                    at_ns,
                    cause: None,
                    ..
                } => Some(Ok((*from, *to, *at_ns))),
                Report::Refused {
                    generation: None,
                    why,
                } => Some(Err(why.to_string())),
                _ => None,
            })?
            .map_err(ControlError::by_loop(""))?;
        Ok(RollbackAnswer {
            from_generation: from,
            generation: to,
            model: self.book.info(Some(to)),
            total_ms: ms(at_ns.saturating_sub(received)),
        })
    }
}

/// The path of a plugin a reload names, made absolute.
pub fn absolute(plugin: &Path) -> PathBuf {
    std::path::absolute(plugin).unwrap_or_else(|_| plugin.to_owned())
}
