//! A job: a changing request that waits for the loop (a swap's shadow trial). While it
//! waits, reading requests are answered, changing ones refused as busy, and `swap-cancel`
//! passed on to the loop.

use std::sync::atomic::Ordering;
use std::time::Instant;

use tribo_protocol::control::{CancelAnswer, JobStatus, Request, Response};

use super::{Answer, ControlError, Manager};
use crate::models::Command;

/// A changing request in progress: while it waits for the loop, reading requests are
/// answered and changing ones refused as busy.
#[derive(Debug, Clone)]
pub struct Job {
    pub command: &'static str,
    pub subject: String,
    pub started: Instant,
    pub shadow_ticks: u64,
    /// The loop's tick count when the trial began (the swap sent).
    pub ticks_at_send: Option<u64>,
    /// The generation on trial, once sent.
    pub generation: Option<u64>,
    /// `swap-cancel` asked for it.
    pub cancel: bool,
    /// The loop was told.
    pub cancel_sent: bool,
}

impl Job {
    /// A job of `command` on `subject`, with its shadow trial's length.
    pub fn new(command: &'static str, subject: String, shadow_ticks: u64) -> Self {
        Self {
            command,
            subject,
            started: Instant::now(),
            shadow_ticks,
            ticks_at_send: None,
            generation: None,
            cancel: false,
            cancel_sent: false,
        }
    }
}

impl Manager {
    /// A request that came while a job waits: reading ones are answered, changing ones
    /// refused as busy.
    pub(super) fn answer_during_job(&mut self, text: &str) -> Answer {
        match serde_json::from_str::<Request>(text) {
            Ok(Request::SwapCancel) => {
                let job = self.job.as_mut().ok_or(ControlError::NoJob)?;
                job.cancel = true;
                tracing::info!(subject = %job.subject, "swap cancel requested");
                Ok(Response::Cancel(CancelAnswer {
                    cancelled: job.command.to_owned(),
                    subject: job.subject.clone(),
                })
                .to_json())
            }
            Ok(request) if request.changes_rig() => Err(ControlError::Busy {
                job: self
                    .job
                    .as_ref()
                    .map_or_else(String::new, |j| format!("{} of {}", j.command, j.subject)),
                request: request.name(),
            }),
            _ => self.answer(text),
        }
    }

    /// Sends a cancel the job was asked for to the loop, once, when its trial runs.
    pub(super) fn pass_on_cancel(&mut self) {
        let Some(job) = &self.job else { return };
        let (true, false, Some(generation)) = (job.cancel, job.cancel_sent, job.generation) else {
            return;
        };
        let sent = self
            .commands
            .push(Command::CancelShadow { generation }.into())
            .is_ok();
        if sent && let Some(job) = &mut self.job {
            job.cancel_sent = true;
        }
    }

    /// The job in progress, as `status` shows it.
    pub(super) fn job_status(&self) -> Option<JobStatus> {
        self.job.as_ref().map(|j| {
            let done = j.ticks_at_send.map_or(0, |at| {
                self.figures
                    .counted
                    .ticks
                    .load(Ordering::Relaxed)
                    .saturating_sub(at)
                    .min(j.shadow_ticks)
            });
            JobStatus {
                command: j.command.to_owned(),
                subject: j.subject.clone(),
                running_s: j.started.elapsed().as_secs_f64(),
                shadow_ticks: j.shadow_ticks,
                shadow_ticks_done: done,
            }
        })
    }
}
