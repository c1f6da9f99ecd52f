//! `swap` and `rollback`.
//!
//! A swap is prepared here entirely (private copy of the library, pre-flight, load, ABI
//! check, instance created for the live values), then handed to the loop. It is a
//! [`Job`]: while the loop runs its shadow trial, reading requests are answered, changing
//! ones refused as busy, and `swap --cancel` ends it.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use tribo_plugin_api::host::{Instance, Library};
use tribo_protocol::control::{RollbackAnswer, ShadowSummary, StageCosts, SwapAnswer};
use tribo_rt::clock::now_ns;

use super::book::{ModelRecord, shadow_text};
use super::job::{Job, Outcome, Sent, Waiting};
use super::{ControlError, Manager, ms};
use crate::cycle::models::{Command, Report, Slot};
use crate::files::ModelFiles;
use crate::guard::preflight;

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

impl Manager {
    /// Starts a swap: prepared here, then sent to the loop as the job whose end `waiting`
    /// hears of. Refused at once (and `waiting` told) when it cannot be sent.
    pub(super) fn swap(&mut self, order: Order, origin: &'static str, waiting: Waiting) {
        let started = Instant::now();
        tracing::info!(
            plugin = %order.plugin.display(),
            order.handover,
            order.shadow_ticks,
            origin,
            "swap requested"
        );
        match self.send(&order, origin) {
            Ok((generation, sent)) => {
                self.job = Some(Job {
                    command: if origin == "reload" { "reload" } else { "swap" },
                    subject: order.plugin.display().to_string(),
                    started,
                    shadow_ticks: order.shadow_ticks,
                    generation,
                    cancel: false,
                    cancel_sent: false,
                    deadline: Instant::now() + self.timeout(order.shadow_ticks),
                    outcome: None,
                    sent,
                    waiting,
                })
            }
            Err(refused) => self.conclude(waiting, Err(refused)),
        }
    }

    /// Prepares the order's model and sends it to the loop: its generation, and the
    /// figures its answer reports.
    fn send(&mut self, order: &Order, origin: &'static str) -> Result<(u64, Sent), ControlError> {
        let received = now_ns();
        let Prepared {
            library,
            params_toml,
            save_to,
            instance,
            create,
            trial,
        } = self.admit(order)?;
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
        self.crash
            .activate(Some(crate::guard::crash::ActiveModel::of(
                record, generation, origin,
            )));
        let prepared = now_ns();
        let command = Command::Swap {
            model: Slot::new(instance, generation).saving_to(save_to),
            handover: order.handover,
            shadow_ticks: order.shadow_ticks,
            expect_active,
            state_buffer: self.state_buffer(order.handover),
        };
        self.drain();
        let ticks = self.figures.counted.ticks.load(Ordering::Relaxed);
        let sent = now_ns();
        if self.commands.push(command.into()).is_err() {
            // Never sent: the crash memory goes back to the model still active.
            self.record_active();
            return Err(ControlError::QueueFull);
        }
        let sent = Sent {
            handover: order.handover,
            received,
            prepared,
            sent,
            ticks,
            cost,
            create,
            trial,
            warnings,
        };
        Ok((generation, sent))
    }

    /// The answer to a swap that has ended with `outcome`.
    pub(super) fn swap_ended(
        &self,
        job: &Job,
        outcome: Result<Outcome, ControlError>,
    ) -> Result<SwapAnswer, ControlError> {
        let (at_ns, shadow) = match outcome? {
            Outcome::Active(at_ns, shadow) => (at_ns, shadow),
            Outcome::Refused(why) => {
                return Err(ControlError::by_loop("the loop refused the swap: ")(why));
            }
            Outcome::Shadow(report) => {
                return Err(ControlError::Refused(format!(
                    "refused after its shadow trial; the active model is unchanged: {}",
                    shadow_text(&report)
                )));
            }
        };
        let s = &job.sent;
        Ok(SwapAnswer {
            generation: job.generation,
            model: self.book.info(Some(job.generation)).expect("just added"),
            handover: s.handover,
            shadow: shadow.map(|s| ShadowSummary {
                ticks: s.ticks,
                max_difference_n: s.max_difference_n,
                mean_difference_n: s.mean_difference_n,
                max_estimate_us: s.max_estimate_ns as f64 * 1e-3,
            }),
            prepare_ms: ms(s.prepared - s.received),
            stages_ms: StageCosts {
                copy_and_hash: s.cost.copy_and_hash.as_secs_f64() * 1e3,
                preflight: s.trial.as_secs_f64() * 1e3,
                map_and_check: s.cost.map_and_check.as_secs_f64() * 1e3,
                create: s.create.as_secs_f64() * 1e3,
            },
            switch_ms: ms(at_ns.saturating_sub(s.sent)),
            total_ms: ms(at_ns.saturating_sub(s.received)),
            warnings: s.warnings.clone(),
        })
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
