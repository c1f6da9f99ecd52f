//! `model adapt on|off` and `model save NAME`.

use std::path::Path;

use tribo_protocol::control::{AdaptAnswer, SaveAnswer};

use super::{ControlError, Manager};
use crate::cycle::models::{Command, Report};
use crate::files::Place;

impl Manager {
    /// `model adapt on|off`: holds or resumes adaptation at one tick.
    pub(super) fn adapt(&mut self, adapt: bool) -> Result<AdaptAnswer, ControlError> {
        let tick = self.ask(Command::Adaptation { hold: !adapt }, 0, |r| match r {
            Report::AdaptationSet { tick, .. } => Some(*tick),
            _ => None,
        })?;
        Ok(AdaptAnswer {
            tick,
            adapting: adapt,
        })
    }

    /// `model save NAME`: the active state, exported on the loop into a buffer allocated
    /// here, rendered by its library here, and written whole (a temporary file renamed).
    pub(super) fn save(&mut self, given: &Path) -> Result<SaveAnswer, ControlError> {
        let path = self
            .dirs
            .to_write(Place::Models, given)
            .map_err(|e| format!("model save {e}"))?;
        let path = path.as_path();
        let refused =
            |why: String| ControlError::Refused(format!("model save {}: {why}", path.display()));
        self.drain();
        if self.book.active().is_none() {
            return Err(refused("there is no active model".into()));
        }
        let buffer = vec![0; self.cfg.swap.state_buffer_bytes];
        let (generation, tick, state) = self
            .ask(Command::Export { buffer }, 0, |r| match r {
                Report::Exported {
                    generation,
                    tick,
                    buffer,
                    len,
                } => Some(Ok((*generation, *tick, buffer[..*len].to_vec()))),
                Report::Refused {
                    generation: None,
                    why,
                } => Some(Err(why.to_string())),
                _ => None,
            })?
            .map_err(refused)?;
        // The generation the loop exported (a probation rollback may have changed it):
        // every generation keeps its record.
        let library = &self
            .book
            .get(generation)
            .ok_or_else(|| {
                refused(format!(
                    "the loop exported generation {generation}, which this daemon never created"
                ))
            })?
            .library;
        let document = library
            .render_state(&state)
            .map_err(|e| refused(e.to_string()))?;
        crate::files::write_whole(path, document.as_bytes())
            .map_err(|e| refused(format!("cannot write it: {e}")))?;
        tracing::info!(
            path = %path.display(),
            generation,
            tick,
            "learnt state of {} saved",
            library.name()
        );
        Ok(SaveAnswer {
            saved: path.display().to_string(),
            model: library.name().to_owned(),
            generation,
            tick,
            bytes: document.len(),
        })
    }
}
