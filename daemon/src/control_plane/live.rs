//! `set` of live values, and the SIGHUP reload that sets what changed in the file.

use std::collections::BTreeMap;

use tribo_protocol::control::{LiveKey, SetAnswer};
use tribo_rt::clock::now_ns;

use super::book::ModelRecord;
use super::job::Waiting;
use super::swap::{self, Order};
use super::{ControlError, Manager, ms};
use crate::config::{ControlParams, DaemonConfig, ModelConfig};
use crate::cycle::models::{Command, Report, Slot};
use crate::files::ModelFiles;

impl Manager {
    /// Validates new live values against `[limits]`: every problem is named.
    fn merge(&self, values: &BTreeMap<LiveKey, f64>) -> Result<ControlParams, ControlError> {
        if values.is_empty() {
            return Err(ControlError::Refused(format!(
                "refused, nothing changed: nothing to set; the live values are {}",
                LiveKey::list()
            )));
        }
        let mut live = self.book.live.live();
        for (&key, &value) in values {
            live.set(key, value);
        }
        let params = self.book.live.with_live(live);
        let problems = self.cfg.limits.violations(&params);
        if problems.is_empty() {
            Ok(params)
        } else {
            Err(ControlError::Refused(format!(
                "refused, nothing changed: {}",
                problems.join("; ")
            )))
        }
    }

    /// A model whose law depends on the live values, re-created for `params`: it takes over
    /// the active instance's state at the same tick.
    fn recreate_for(&mut self, params: &ControlParams) -> Result<Option<Slot>, ControlError> {
        let Some(record) = self
            .book
            .active_record()
            .filter(|m| m.library.uses_gains())
            .cloned()
        else {
            return Ok(None);
        };
        let refused = |e: &dyn std::fmt::Display| {
            ControlError::Refused(format!(
                "refused, nothing changed: re-creating the model for the new values{e}"
            ))
        };
        let context = params.context(&self.cfg.plant);
        let files = ModelFiles::resolve(&record.params_toml, &self.dirs)
            .map_err(|e| refused(&format!(": {e}")))?;
        let instance = record
            .library
            .instantiate(&files.params, &context)
            .map_err(|e| refused(&format!(" failed: {e}")))?;
        let generation = self.book.add(ModelRecord {
            origin: "set",
            ..record
        });
        Ok(Some(
            Slot::new(instance, generation).saving_to(files.save_to),
        ))
    }

    /// `set KEY=VALUE...`: the values at one tick, within `[limits]`.
    pub(super) fn set(
        &mut self,
        values: &BTreeMap<LiveKey, f64>,
    ) -> Result<SetAnswer, ControlError> {
        let received = now_ns();
        self.drain();
        let params = self.merge(values)?;
        let expect_active = self.book.active().unwrap_or(0);
        let replacement = self.recreate_for(&params)?;
        let replaced = replacement.as_ref().map(|s| s.generation);
        let command = Command::Set {
            params,
            state_buffer: self.state_buffer(replacement.is_some()),
            replacement,
            expect_active,
        };
        let (tick, at_ns, applied) = self
            .ask(command, 0, |r| match r {
                Report::SetApplied {
                    tick,
                    at_ns,
                    params,
                    ..
                } => Some(Ok((*tick, *at_ns, *params))),
                Report::Refused { generation, why } if *generation == replaced => {
                    Some(Err(why.to_string()))
                }
                _ => None,
            })?
            .map_err(ControlError::by_loop("the loop refused the set: "))?;
        Ok(SetAnswer {
            tick,
            live: applied.live(),
            model_recreated_as_generation: replaced,
            total_ms: ms(at_ns.saturating_sub(received)),
        })
    }

    /// SIGHUP: re-reads the config file. A changed `[friction_model]` is swapped in, changed
    /// live values are set; an invalid file is refused and the running configuration stays.
    pub(super) fn reload(&mut self) {
        let file = self.cfg.file.clone();
        let mut new = match DaemonConfig::load(&file) {
            Ok(new) => new,
            Err(e) => {
                tracing::error!(
                    file = %file.display(),
                    "SIGHUP: the config is invalid; the running configuration stays: {e}"
                );
                return;
            }
        };
        self.overrides.apply(&mut new);
        tracing::info!(file = %file.display(), "SIGHUP: reloading the config");
        let restart_only = needs_restart(&self.cfg, &new);
        if !restart_only.is_empty() {
            tracing::warn!(
                "SIGHUP: {} changed; that takes a restart, not applied",
                restart_only.join(", ")
            );
        }
        if new.security != self.cfg.security {
            self.cfg.security = new.security.clone();
            tracing::info!(
                "SIGHUP: [security] applied: every later swap and reload is checked against it"
            );
        }
        self.reload_live(&new);
        if new.friction_model != self.cfg.friction_model {
            self.reload_model(&new);
        }
    }

    /// The live values the file changed (against the file as last loaded: a value an
    /// operator `set` since then stays unless the file changed it).
    fn reload_live(&mut self, new: &DaemonConfig) {
        let (old, wanted) = (self.cfg.control.live(), new.control.live());
        let changed = LiveKey::ALL
            .into_iter()
            .filter(|&k| wanted.get(k) != old.get(k))
            .map(|k| (k, wanted.get(k)))
            .collect::<BTreeMap<_, _>>();
        if changed.is_empty() {
            return;
        }
        match self.set(&changed) {
            Ok(_) => self.cfg.control = new.control,
            Err(why) => tracing::error!("SIGHUP: [control] not applied: {why}"),
        }
    }

    fn reload_model(&mut self, new: &DaemonConfig) {
        let Some(ModelConfig {
            plugin,
            params_toml,
            sha256,
            isolation,
            host_budget_ns,
        }) = &new.friction_model
        else {
            tracing::warn!(
                "SIGHUP: [friction_model] was removed; running without a model takes a restart, not applied"
            );
            return;
        };
        let hosting = |c: &DaemonConfig| {
            c.friction_model
                .as_ref()
                .map(|m| (m.isolation, m.host_budget_ns))
        };
        if hosting(&self.cfg) != Some((*isolation, *host_budget_ns))
            && self.cfg.friction_model.is_some()
        {
            tracing::warn!(
                "SIGHUP: [friction_model] isolation and host_budget_us take a restart, not applied"
            );
            return;
        }
        let order = Order {
            plugin: swap::absolute(plugin),
            params: Some(params_toml.clone()),
            pin: sha256.clone(),
            handover: false,
            shadow_ticks: 0,
        };
        self.swap(order, "reload", Waiting::Reload(new.friction_model.clone()));
    }
}

/// The sections of `new` that differ from `old` and take a restart: every section but the
/// live values of `[control]`, `[friction_model]` and `[security]`, which a reload applies.
/// Each section is one value compared whole; the destructuring is exhaustive, so a new
/// section cannot be left out of a reload without a word.
fn needs_restart(old: &DaemonConfig, new: &DaemonConfig) -> Vec<&'static str> {
    let DaemonConfig {
        file: _,
        instance,
        loop_,
        realtime,
        plant,
        control,
        friction_model: _,
        trace,
        telemetry,
        summary,
        swap,
        limits,
        faults,
        paths,
        security: _,
    } = new;
    [
        ("[ipc]", *instance == old.instance),
        ("[loop]", *loop_ == old.loop_),
        ("[realtime]", *realtime == old.realtime),
        ("[plant]", *plant == old.plant),
        // Its other values are live; its stiffness is [plant]'s.
        ("[control] law", control.law == old.control.law),
        ("[trace]", *trace == old.trace),
        ("[telemetry]", *telemetry == old.telemetry),
        ("[summary]", *summary == old.summary),
        ("[swap]", *swap == old.swap),
        ("[limits]", *limits == old.limits),
        ("[faults]", *faults == old.faults),
        ("[paths]", *paths == old.paths),
    ]
    .into_iter()
    .filter(|(_, same)| !same)
    .map(|(name, _)| name)
    .collect()
}
