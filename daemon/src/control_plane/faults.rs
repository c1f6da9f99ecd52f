//! `fault reset` and `quarantine list|clear`.

use tribo_protocol::control::{FaultResetAnswer, FaultSince, QuarantineAnswer};
use tribo_protocol::{EventSample, event_kind};

use super::{ControlError, Manager};
use crate::cycle::models::{Command, Report};
use crate::cycle::tick::LoopCommand;

impl Manager {
    /// `fault reset`: the sensor fault first (cleared only when the samples are fresh), then
    /// the model's.
    pub(super) fn fault_reset(&mut self) -> Result<FaultResetAnswer, ControlError> {
        self.drain();
        let sensor = self
            .figures
            .sensor_fault
            .load(std::sync::atomic::Ordering::Relaxed);
        if !sensor && self.book.fault.is_none() {
            return Err("fault reset refused: no fault is latched".into());
        }
        let mut answer = FaultResetAnswer::default();
        if sensor {
            // The loop takes it on every tick, controlled or not: no answer means no tick.
            let fresh = self.ask(LoopCommand::SensorReset, 0, |r| match r {
                Report::SensorCleared { .. } => Some(true),
                Report::SensorStillStale { .. } => Some(false),
                _ => None,
            })?;
            // Not left pending: a reset applies when asked, not whenever samples return.
            if !fresh {
                return Err(ControlError::Faulted("fault reset refused: the sensor samples are still stale (is the plant running?); the sensor fault stays latched".into()));
            }
            answer.sensor_fault_cleared = true;
            tracing::info!("sensor fault cleared by fault reset");
        }
        if self.book.fault.is_none() {
            return Ok(answer);
        }
        let (generation, tick) = self
            .ask(Command::FaultReset, 0, |r| match r {
                Report::FaultCleared { generation, tick } => Some(Ok((*generation, *tick))),
                Report::Refused {
                    generation: None,
                    why,
                } => Some(Err(why.to_string())),
                _ => None,
            })?
            .map_err(ControlError::by_loop("fault reset refused: "))?;
        answer.model_fault_cleared = Some(FaultSince { generation, tick });
        Ok(answer)
    }

    /// `quarantine list` (`None`) or `quarantine clear SHA`.
    pub(super) fn quarantine(&self, clear: Option<&str>) -> Result<QuarantineAnswer, ControlError> {
        let quarantine = self.crash.quarantine();
        let cleared = clear.map(|sha| quarantine.clear(sha)).transpose()?;
        if let Some(sha) = clear {
            self.announce(EventSample::new(
                event_kind::QUARANTINE,
                0,
                0,
                &format!("quarantine of library {sha} lifted by an operator"),
            ));
        }
        Ok(QuarantineAnswer {
            cleared,
            quarantined: quarantine.list()?,
        })
    }
}
