//! A job: a changing request that waits for the loop (a swap's shadow trial). It is state,
//! not a wait: the control thread's one loop goes on answering, every report from the loop
//! is offered to the job, and the job ends when the loop's answer comes, its deadline
//! passes or the daemon stops. Its client is answered then. Meanwhile reading requests
//! are answered, changing ones refused as busy, and `swap-cancel` passed on to the loop.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use tribo_protocol::control::{CancelAnswer, JobStatus, Response, SwapAnswer};
use tribo_rt::control::Incoming;

use super::{Answer, ControlError, Manager};
use crate::config::ModelConfig;
use crate::cycle::models::{Command, Report, ShadowReport};

/// How the loop answered a swap.
pub enum Outcome {
    /// Active from the tick at this time (ns), after its shadow trial if it had one.
    Active(u64, Option<ShadowReport>),
    /// Refused by its shadow trial (or cancelled during it); the active model is unchanged.
    Shadow(ShadowReport),
    /// Refused by the loop before it switched.
    Refused(String),
}

/// A swap sent to the loop: what its answer reports beside the loop's.
pub struct Sent {
    /// The state handed over from the active model.
    pub handover: bool,
    /// When the request came, ns.
    pub received: u64,
    /// When the model was prepared (loaded, created), ns.
    pub prepared: u64,
    /// When the command went to the loop, ns.
    pub sent: u64,
    /// The loop's tick count when it was sent: the trial began there.
    pub ticks: u64,
    /// What copying, hashing, mapping and checking the library cost.
    pub cost: tribo_plugin_api::host::LoadCost,
    /// How long the instance's `create` took.
    pub create: Duration,
    /// How long the pre-flight took.
    pub trial: Duration,
    /// What the instance warned of at its creation.
    pub warnings: Vec<String>,
}

/// Who waits for a job's end.
pub enum Waiting {
    /// A client's request, answered when the job ends.
    Client(Incoming),
    /// A SIGHUP reload: the model config it takes on when the swap succeeds.
    Reload(Option<ModelConfig>),
}

/// A changing request in progress: a swap sent to the loop, waiting for its answer.
pub struct Job {
    pub command: &'static str,
    pub subject: String,
    pub started: Instant,
    pub shadow_ticks: u64,
    /// The generation on trial.
    pub generation: u64,
    /// `swap-cancel` asked for it.
    pub cancel: bool,
    /// The loop was told.
    pub cancel_sent: bool,
    /// Until when the loop's answer is waited for.
    pub deadline: Instant,
    /// The loop's answer, once it came.
    pub outcome: Option<Outcome>,
    /// The swap's figures so far.
    pub sent: Sent,
    /// Who is answered at the end.
    pub waiting: Waiting,
}

impl Job {
    /// Takes the loop's answer to this job from `report`, if it is one.
    pub fn offer(&mut self, report: &Report) {
        let generation = self.generation;
        let outcome = match report {
            Report::Activated {
                generation: g,
                at_ns,
                shadow,
                ..
            } if *g == generation => Outcome::Active(*at_ns, *shadow),
            Report::ShadowRefused {
                generation: g,
                report,
            } if *g == generation => Outcome::Shadow(*report),
            Report::Refused { generation: g, why } if *g == Some(generation) => {
                Outcome::Refused(why.to_string())
            }
            _ => return,
        };
        self.outcome = Some(outcome);
    }
}

impl Manager {
    /// While a job runs: `swap-cancel` is its, and a changing request is refused as busy.
    /// `None`: no job stands in the request's way.
    pub(super) fn during_job(
        &mut self,
        cancel: bool,
        changes: Option<&'static str>,
    ) -> Option<Answer> {
        let job = self.job.as_mut()?;
        if cancel {
            job.cancel = true;
            tracing::info!(subject = %job.subject, "swap cancel requested");
            return Some(Ok(Response::Cancel(CancelAnswer {
                cancelled: job.command.to_owned(),
                subject: job.subject.clone(),
            })
            .to_json()));
        }
        changes.map(|request| {
            Err(ControlError::Busy {
                job: format!("{} of {}", job.command, job.subject),
                request,
            })
        })
    }

    /// Moves the job on: a cancel asked for goes to the loop, once; the job ends with the
    /// loop's answer, at its deadline, or (`stopping`) now.
    pub(super) fn advance_job(&mut self, stopping: bool) {
        let Some(job) = &mut self.job else { return };
        if job.cancel && !job.cancel_sent {
            let generation = job.generation;
            job.cancel_sent = self
                .commands
                .push(Command::CancelShadow { generation }.into())
                .is_ok();
        }
        let Some(job) = &mut self.job else { return };
        let outcome = match job.outcome.take() {
            Some(outcome) => Ok(outcome),
            None if stopping => Err(ControlError::Stopping),
            None if Instant::now() > job.deadline => Err(self.not_taken()),
            None => return,
        };
        let job = self.job.take().expect("a job");
        let answer = self.swap_ended(&job, outcome);
        self.conclude(job.waiting, answer);
    }

    /// Tells whoever waits for a swap how it ended.
    pub(super) fn conclude(&mut self, waiting: Waiting, answer: Result<SwapAnswer, ControlError>) {
        let answer = answer.map(|a| Response::Swap(Box::new(a)).to_json());
        match waiting {
            Waiting::Client(incoming) => incoming.answer(answer.map_err(Into::into)),
            Waiting::Reload(model) => match answer {
                Ok(answer) => {
                    tracing::info!("SIGHUP: [friction_model] swapped in: {answer}");
                    self.cfg.friction_model = model;
                }
                Err(why) => tracing::error!("SIGHUP: [friction_model] not swapped in: {why}"),
            },
        }
    }

    /// The job in progress, as `status` shows it.
    pub(super) fn job_status(&self) -> Option<JobStatus> {
        self.job.as_ref().map(|j| {
            let done = self
                .figures
                .counted
                .ticks
                .load(Ordering::Relaxed)
                .saturating_sub(j.sent.ticks)
                .min(j.shadow_ticks);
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

/// How long the control thread sleeps between passes: short while a job awaits the
/// loop's answer, 1 ms for a second after a request (a client's next one answered as
/// quickly), then 10 ms. The thread runs beside the loop's peer (in lockstep, the plant on
/// the other CPU), and each wake-up there preempts it.
pub fn idle(job: Option<&Job>, since_request: Duration) -> Duration {
    if job.is_some() {
        Duration::from_micros(100)
    } else if since_request < Duration::from_secs(1) {
        Duration::from_millis(1)
    } else {
        Duration::from_millis(10)
    }
}
