//! The pre-flight: every plugin library runs once in a short-lived child process before
//! `tribod` maps it.
//!
//! A library's code runs as soon as it is mapped (its constructors), and any of its
//! functions can fault, exit the process or never return. In the daemon, each of those
//! takes the control loop down. So the parent stages a private copy (hashed, headers
//! checked: [`Staged::copy`]), and a child (`tribod --probe COPY`, confined by
//! [`tribo_rt::process`], on no iceoryx2 service) maps that very copy and calls every
//! function of the descriptor: create, a short grid of estimates, diagnostics, reset,
//! export and import, destroy. The child names each step on its stdout before it starts
//! it; the parent gives each step [`Settings::step_limit`]. A child that dies or hangs is
//! a refusal that names the step and what happened ([`TrialError`]). Only then does the
//! parent map the copy ([`Staged::map`]): the bytes tried are the bytes loaded.
//!
//! The grid is a smoke test, at most 101 calls per instance: it proves the functions
//! return, not that the model is good. A model that returns NaN or panics (caught by the
//! plugin's shim) is a finding, logged; probation catches it live (`docs/hot-swap.md`).

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use tribo_plugin_api::ModelContext;
use tribo_plugin_api::host::{Instance, Library, LoadStep, Staged};
use tribo_rt::ExitCode;

use crate::files::ModelFiles;

/// A step of the trial, as the child names it on its stdout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// `dlopen`: mapping the file, running its constructors.
    Map,
    /// Calling the entry function.
    Entry,
    /// Reading the descriptor.
    Descriptor,
    /// `create`.
    Create,
    /// The grid of `estimate` calls.
    Estimate,
    /// `diagnostics`.
    Diagnostics,
    /// `reset`.
    Reset,
    /// `export_state`.
    Export,
    /// `import_state`.
    Import,
    /// `render_state`, when the library has one.
    Render,
    /// `destroy`.
    Destroy,
    /// The child's exit (the library's destructors run here).
    Exit,
}

const STEPS: [(Step, &str); 12] = [
    (Step::Map, "map"),
    (Step::Entry, "entry"),
    (Step::Descriptor, "descriptor"),
    (Step::Create, "create"),
    (Step::Estimate, "estimate"),
    (Step::Diagnostics, "diagnostics"),
    (Step::Reset, "reset"),
    (Step::Export, "export_state"),
    (Step::Import, "import_state"),
    (Step::Render, "render_state"),
    (Step::Destroy, "destroy"),
    (Step::Exit, "exit"),
];

impl Step {
    /// The step's name on the wire between child and parent.
    pub fn name(self) -> &'static str {
        STEPS
            .iter()
            .find(|(s, _)| *s == self)
            .map(|(_, n)| *n)
            .unwrap_or("?")
    }

    fn from_name(name: &str) -> Option<Self> {
        STEPS.iter().find(|(_, n)| *n == name).map(|(s, _)| *s)
    }

    /// Where in the library a death at this step happened, for a refusal.
    fn place(self) -> &'static str {
        match self {
            Step::Map => "while mapping the library (its constructors run here)",
            Step::Entry => "in the entry function",
            Step::Descriptor => "while reading the descriptor",
            Step::Create => "in create",
            Step::Estimate => "in estimate",
            Step::Diagnostics => "in diagnostics",
            Step::Reset => "in reset",
            Step::Export => "in export_state",
            Step::Import => "in import_state",
            Step::Render => "in render_state",
            Step::Destroy => "in destroy",
            Step::Exit => "at exit (the library's destructors)",
        }
    }
}

/// How the trial runs.
#[derive(Debug, Clone)]
pub struct Settings {
    /// The program to run as the child: `tribod` itself.
    pub program: PathBuf,
    /// The longest any one step may take.
    pub step_limit: Duration,
    /// Under `isolation = "process"`: the hosts a passed library is mapped in, instead of
    /// this process.
    pub hosts: Option<crate::guard::host::Settings>,
}

impl Settings {
    /// The pre-flight as `cfg` asks for it (its step limit, and model hosts under
    /// isolation).
    pub fn of(cfg: &crate::config::DaemonConfig) -> Result<Self, TrialError> {
        let mut settings = Self::locate(cfg.swap.trial_step)?;
        settings.hosts = crate::guard::host::Settings::of(cfg, &settings.program);
        Ok(settings)
    }

    /// `tribod` with `step_limit`: this process when it is `tribod`, else the `tribod`
    /// binary beside it or one directory up (a test or benchmark using this crate).
    pub fn locate(step_limit: Duration) -> Result<Self, TrialError> {
        let me = std::env::current_exe()
            .map_err(|e| TrialError::Spawn(format!("cannot find this program: {e}")))?;
        if me.file_name().is_some_and(|n| n == "tribod") {
            return Ok(Self {
                program: me,
                step_limit,
                hosts: None,
            });
        }
        me.ancestors()
            .skip(1)
            .take(2)
            .map(|dir| dir.join("tribod"))
            .find(|p| p.is_file())
            .map(|program| Self {
                program,
                step_limit,
                hosts: None,
            })
            .ok_or_else(|| {
                TrialError::Spawn(format!(
                    "the pre-flight runs the tribod binary, and none is beside {}",
                    me.display()
                ))
            })
    }
}

/// What a passed trial found and cost.
#[derive(Debug, Clone, Default)]
pub struct TrialReport {
    /// Wall time of the whole trial, child start to exit.
    pub cost: Duration,
    /// What the grid showed that probation would also see (NaN, a caught panic, an
    /// error status); none refuses the library.
    pub findings: Vec<String>,
    /// The parameters the model was created with, its files resolved.
    pub files: ModelFiles,
    /// What the child read of the descriptor.
    pub described: Option<crate::guard::host::Described>,
}

/// Why a trial refused a library.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TrialError {
    /// The child could not be started.
    #[error("the pre-flight could not run: {0}")]
    Spawn(String),
    /// The child refused the library itself (a load or create error), with its reason.
    #[error("{0}")]
    Refused(String),
    /// The host refused the files the model's parameters name.
    #[error(transparent)]
    Files(crate::files::FileError),
    /// The child was killed by a signal.
    #[error("{}", signal_text(*.signal, *.step))]
    Signal {
        /// The step it was in.
        step: Step,
        /// The signal.
        signal: i32,
    },
    /// The library made the child exit.
    #[error("{}", exit_text(*.status, *.step))]
    Exited {
        /// The step it was in.
        step: Step,
        /// The exit status.
        status: i32,
    },
    /// A step did not finish in time; the child was killed.
    #[error("{} did not return within {} ms", .step.name(), .limit.as_millis())]
    Hung {
        /// The step.
        step: Step,
        /// Its limit.
        limit: Duration,
    },
}

fn signal_name(signal: i32) -> String {
    let name = match signal {
        4 => "SIGILL",
        5 => "SIGTRAP",
        6 => "SIGABRT",
        7 => "SIGBUS",
        8 => "SIGFPE",
        9 => "SIGKILL",
        11 => "SIGSEGV",
        24 => "SIGXCPU",
        31 => "SIGSYS",
        n => return format!("signal {n}"),
    };
    name.to_owned()
}

fn signal_text(signal: i32, step: Step) -> String {
    let name = signal_name(signal);
    match (step, signal) {
        (Step::Map, 7) => format!("{name} while mapping the library: the file is truncated"),
        (Step::Entry, 11) => {
            format!("{name} in the entry function: the entry symbol is not a function")
        }
        (_, 24) => format!("{name} {}: it used up its CPU time", step.place()),
        _ => format!("{name} {}", step.place()),
    }
}

fn exit_text(status: i32, step: Step) -> String {
    match step {
        Step::Map => format!("the library's constructor exited with status {status}"),
        _ => format!(
            "the library ended the process with status {status} {}",
            step.place()
        ),
    }
}

/// Runs the trial of the library at `file` in `context`. Once the child has read the
/// descriptor it names the model, and `params_for` gives the parameters (TOML) to create
/// it with, their files resolved by the host (or why they are refused: the child is
/// killed before it creates anything); [`TrialReport::files`] holds them.
pub fn trial(
    settings: &Settings,
    file: &Path,
    params_for: impl FnOnce(&str) -> Result<ModelFiles, crate::files::FileError>,
    context: &ModelContext,
) -> Result<TrialReport, TrialError> {
    let started = Instant::now();
    let mut child = child_command(&settings.program, "--probe", file, context)
        .spawn()
        .map_err(|e| TrialError::Spawn(format!("{}: {e}", settings.program.display())))?;
    let stdout = child.stdout.take().expect("stdout is piped");
    let from_child = read_lines(stdout, "tribod-preflight")
        .map_err(|e| TrialError::Spawn(format!("cannot start the reader thread: {e}")))?;
    let mut talk = Conversation {
        stdin: child.stdin.take(),
        params_for: Some(params_for),
        files: ModelFiles::default(),
        host_refusal: None,
        step: None,
        findings: Vec::new(),
        described: None,
        refusal: None,
        // Starting the child is not a step of the library's; it gets a longer limit.
        deadline: Instant::now() + settings.step_limit.max(Duration::from_secs(5)),
    };
    let heard = talk.listen(&mut child, &from_child, settings.step_limit);
    let status = wait_until(&mut child, talk.deadline);
    if let Some(why) = talk.host_refusal {
        return Err(TrialError::Files(why));
    }
    heard?;
    let step = talk.step.unwrap_or(Step::Map);
    use std::os::unix::process::ExitStatusExt;
    let Some(status) = status else {
        return Err(TrialError::Hung {
            step,
            limit: settings.step_limit,
        });
    };
    if let Some(signal) = status.signal() {
        return Err(TrialError::Signal { step, signal });
    }
    match (status.code(), talk.refusal) {
        (_, Some(reason)) => Err(TrialError::Refused(reason)),
        (Some(0), None) if step == Step::Exit => Ok(TrialReport {
            cost: started.elapsed(),
            findings: talk.findings,
            files: talk.files,
            described: talk.described,
        }),
        (code, None) => Err(TrialError::Exited {
            step,
            status: code.unwrap_or(-1),
        }),
    }
}

/// What the trial child has said so far, and what the host answered.
struct Conversation<F> {
    stdin: Option<std::process::ChildStdin>,
    params_for: Option<F>,
    files: ModelFiles,
    /// The host refused the model's parameters (its files).
    host_refusal: Option<crate::files::FileError>,
    step: Option<Step>,
    findings: Vec<String>,
    described: Option<crate::guard::host::Described>,
    refusal: Option<String>,
    /// The current step's end.
    deadline: Instant,
}

impl<F: FnOnce(&str) -> Result<ModelFiles, crate::files::FileError>> Conversation<F> {
    /// Reads the child's lines until it closes its stdout (Ok) or a step outlasts
    /// `step_limit` (the child killed).
    fn listen(
        &mut self,
        child: &mut std::process::Child,
        from_child: &mpsc::Receiver<String>,
        step_limit: Duration,
    ) -> Result<(), TrialError> {
        loop {
            let left = self.deadline.saturating_duration_since(Instant::now());
            match from_child.recv_timeout(left) {
                Ok(line) => {
                    let (word, rest) = line.split_once(' ').unwrap_or((&line, ""));
                    match word {
                        "step" => {
                            self.step = Step::from_name(rest);
                            self.deadline = Instant::now() + step_limit;
                        }
                        "finding" => self.findings.push(rest.to_owned()),
                        "described" => self.described = serde_json::from_str(rest).ok(),
                        "model" => self.give_params(child, rest),
                        "refused" => self.refusal = Some(rest.to_owned()),
                        _ => {}
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    let _ = child.kill();
                    return Err(TrialError::Hung {
                        step: self.step.unwrap_or(Step::Map),
                        limit: step_limit,
                    });
                }
                // Stdout closed: the child has exited (or closed it, and exits next).
                Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
            }
        }
    }

    /// The parameters for the model the child names go in whole, then stdin closes: the
    /// child reads to the end. A child that is gone by now fails its next step.
    fn give_params(&mut self, child: &mut std::process::Child, model: &str) {
        let (Some(f), Some(mut pipe)) = (self.params_for.take(), self.stdin.take()) else {
            return;
        };
        match f(model) {
            Ok(resolved) => {
                self.files = resolved;
                let _ = pipe.write_all(self.files.params.as_bytes());
            }
            // Killed before its stdin closes: it never creates the model with no
            // parameters.
            Err(why) => {
                let _ = child.kill();
                self.host_refusal = Some(why);
            }
        }
    }
}

/// Waits for `child` until `deadline`; kills it after. `None` when it had to be killed.
fn wait_until(
    child: &mut std::process::Child,
    deadline: Instant,
) -> Option<std::process::ExitStatus> {
    loop {
        match child.try_wait() {
            Ok(Some(status)) => return Some(status),
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(2)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    }
}

/// `tribod` in one of its child roles (`--probe`, `--model-host`) on `file` in `context`:
/// stdin and stdout piped, stderr shared, and none of systemd's notification variables
/// (only the daemon itself speaks to systemd).
pub(crate) fn child_command(
    program: &Path,
    role: &str,
    file: &Path,
    context: &ModelContext,
) -> Command {
    let mut command = Command::new(program);
    command
        .arg(role)
        .arg(file)
        .arg("--probe-context")
        .arg(context_arg(context))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC");
    command
}

/// The lines a child writes to `stdout`, on a channel, read by a thread named `name`.
/// The thread is never joined (a grandchild could hold the pipe open): it ends when the
/// pipe closes or the receiver goes.
pub(crate) fn read_lines(
    stdout: std::process::ChildStdout,
    name: &str,
) -> std::io::Result<mpsc::Receiver<String>> {
    let (lines, received) = mpsc::channel();
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if lines.send(line).is_err() {
                    break;
                }
            }
        })?;
    Ok(received)
}

/// The context as the child's argument: the nine fields in declaration order, exact.
fn context_arg(c: &ModelContext) -> String {
    [
        c.mass_kg,
        c.stiffness_n_per_m,
        c.normal_force_n,
        c.belt_speed_m_per_s,
        c.kp_n_per_m,
        c.kd_n_s_per_m,
        c.x_ref_m,
        c.u_max_n,
        c.period_s,
    ]
    .map(|x| format!("{x:?}"))
    .join(",")
}

/// Reads the context as the parent wrote it for `--probe-context` (nine numbers).
pub fn parse_context(text: &str) -> Result<ModelContext, String> {
    let values = text
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<Vec<_>, _>>()?;
    let [m, k, n, v0, kp, kd, x_ref, u_max, period] = values[..] else {
        return Err(format!("expected 9 numbers, got {}", values.len()));
    };
    Ok(ModelContext {
        mass_kg: m,
        stiffness_n_per_m: k,
        normal_force_n: n,
        belt_speed_m_per_s: v0,
        kp_n_per_m: kp,
        kd_n_s_per_m: kd,
        x_ref_m: x_ref,
        u_max_n: u_max,
        period_s: period,
    })
}

/// The child's side (`tribod --probe FILE --probe-context CONTEXT`, parameters on stdin):
/// confines itself, then maps `file` and calls every function, naming each step first.
pub fn probe(file: &Path, context: &ModelContext) -> ExitCode {
    let limits = tribo_rt::process::Limits {
        cpu_s: 10,
        address_space_bytes: 4 << 30,
        open_files: 64,
    };
    if let Err(e) = tribo_rt::process::confine(limits) {
        println!("refused the pre-flight cannot confine itself: {e}");
        return ExitCode::Failed;
    }
    // A trial has nothing to write: the host keeps a model's save paths to itself
    // (`files::ModelFiles`), so a write here is the library's own doing, and fails.
    match tribo_rt::process::forbid_writes() {
        Ok(None) => {}
        Ok(Some(why)) => println!("finding the trial cannot forbid file writes: {why}"),
        Err(e) => {
            println!("refused the pre-flight cannot forbid file writes: {e}");
            return ExitCode::Failed;
        }
    }
    let step = |s: Step| {
        println!("step {}", s.name());
        let _ = std::io::stdout().flush();
    };
    let library = Library::load_observed(file, &mut |s| {
        step(match s {
            LoadStep::Map => Step::Map,
            LoadStep::Entry => Step::Entry,
            LoadStep::Descriptor => Step::Descriptor,
        })
    });
    let library = match library {
        Ok(library) => library,
        Err(e) => return refuse(e),
    };
    let described = crate::guard::host::Described::of(&library);
    println!(
        "described {}",
        serde_json::to_string(&described).expect("plain data")
    );
    println!("model {}", library.name());
    let _ = std::io::stdout().flush();
    let mut params = String::new();
    if let Err(e) = std::io::Read::read_to_string(&mut std::io::stdin(), &mut params) {
        println!("refused the parameters are not UTF-8 text: {e}");
        return ExitCode::Usage;
    }
    step(Step::Create);
    let make = || library.instantiate(&params, context);
    let (mut first, mut second) = match make().and_then(|a| Ok((a, make()?))) {
        Ok(pair) => pair,
        Err(e) => return refuse(e),
    };
    step(Step::Estimate);
    let mut finding = |what: String| println!("finding {what}");
    grid(&mut first, &mut finding);
    step(Step::Diagnostics);
    let mut weights = [0.0; 64];
    first.diagnostics(&mut weights);
    step(Step::Reset);
    if let Err(e) = first.reset() {
        finding(format!("reset failed: {e}"));
    }
    step(Step::Export);
    let state = first.export_state();
    step(Step::Import);
    match &state {
        Ok(state) => {
            if let Err(e) = second.import_state(state) {
                finding(e.to_string());
            }
        }
        Err(e) => finding(e.to_string()),
    }
    // `model save` calls it in the daemon: tried here first, on the state just exported.
    if library.renders_state()
        && let Ok(state) = &state
    {
        step(Step::Render);
        if let Err(e) = library.render_state(state) {
            finding(e.to_string());
        }
    }
    step(Step::Destroy);
    drop((first, second));
    step(Step::Exit);
    ExitCode::Ok
}

fn refuse(e: impl std::fmt::Display) -> ExitCode {
    println!("refused {e}");
    ExitCode::Plugin
}

/// 101 estimates over slip velocities -1..1 m/s; the first finding of each kind is reported.
fn grid(instance: &mut Instance, finding: &mut impl FnMut(String)) {
    let mut reported = false;
    for i in -50..=50 {
        let v = f64::from(i) * 0.02;
        let input = tribo_plugin_api::TickInput {
            time_s: f64::from(i + 50) * 1e-3,
            period_s: 1e-3,
            slip_velocity_m_per_s: v,
            velocity_m_per_s: 0.3 - v,
            measured_friction_n: f64::NAN,
            ..Default::default()
        };
        if let Err(e) = instance.estimate(&input)
            && !reported
        {
            reported = true;
            finding(format!("estimate at v_r = {v} m/s: {e}"));
        }
    }
}

/// Stages `path`, runs the trial on the staged copy, and maps that copy only if it
/// passed: what every load of `tribod` goes through (start, `--check`, swap, reload).
/// `gate` sees the staged copy's hash first (the quarantine) and may refuse it.
pub fn load(
    settings: &Settings,
    path: &Path,
    stage_dir: &Path,
    pin: Option<&str>,
    params_for: impl FnOnce(&str) -> Result<ModelFiles, crate::files::FileError>,
    context: &ModelContext,
    gate: impl FnOnce(&Staged) -> Result<(), crate::guard::crash::QuarantineError>,
) -> Result<(Library, TrialReport), PreflightError> {
    let staged = Staged::copy(path, stage_dir, pin)?;
    gate(&staged).map_err(|reason| PreflightError::Gate {
        path: path.to_owned(),
        reason,
    })?;
    let report = trial(settings, staged.file(), params_for, context).map_err(|reason| {
        // The child names the file it mapped, the staged copy; the operator knows the
        // original.
        let reason = match reason {
            TrialError::Refused(text) => TrialError::Refused(text.replace(
                &staged.file().display().to_string(),
                &path.display().to_string(),
            )),
            other => other,
        };
        PreflightError::Trial {
            path: path.to_owned(),
            reason,
        }
    })?;
    for finding in &report.findings {
        tracing::warn!(plugin = %path.display(), "pre-flight: {finding}");
    }
    let Some(hosts) = &settings.hosts else {
        return Ok((staged.map()?, report));
    };
    // Under isolation this process never maps it: hosts do, on the staged copy.
    let described = report
        .described
        .clone()
        .ok_or_else(|| PreflightError::Trial {
            path: path.to_owned(),
            reason: TrialError::Refused("the pre-flight child did not describe the library".into()),
        })?;
    let library = crate::guard::host::Spawner::library(hosts.clone(), staged, path, described);
    Ok((library, report))
}

/// Why [`load`] refused a library.
#[derive(Debug, thiserror::Error)]
pub enum PreflightError {
    /// Staging or the static checks refused it, or mapping it in this process failed.
    #[error(transparent)]
    Load(#[from] tribo_plugin_api::host::LoadError),
    /// Refused before the trial (it is quarantined).
    #[error("plugin {path}: {reason}")]
    Gate {
        /// The path given.
        path: PathBuf,
        /// Why.
        reason: crate::guard::crash::QuarantineError,
    },
    /// The trial in the child refused it.
    #[error("plugin {path}: refused by the pre-flight: {reason}")]
    Trial {
        /// The path given.
        path: PathBuf,
        /// What happened in the child.
        reason: TrialError,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_context_crosses_to_the_child_exactly() {
        let c = ModelContext {
            mass_kg: 0.6,
            stiffness_n_per_m: 763.0,
            normal_force_n: 15.0,
            belt_speed_m_per_s: 0.1 + 0.2,
            kp_n_per_m: 1e-300,
            kd_n_s_per_m: -10.7,
            x_ref_m: 0.0,
            u_max_n: 50.0,
            period_s: 1e-3,
        };
        assert_eq!(parse_context(&context_arg(&c)).unwrap(), c);
        assert!(parse_context("1,2,3").unwrap_err().contains("expected 9"));
        assert!(
            parse_context("1,2,x,4,5,6,7,8,9")
                .unwrap_err()
                .contains("\"x\"")
        );
    }

    #[test]
    fn every_step_has_a_name_and_back() {
        for (step, name) in STEPS {
            assert_eq!(step.name(), name);
            assert_eq!(Step::from_name(name), Some(step));
        }
    }

    #[test]
    fn refusals_say_what_happened_where() {
        let bus = TrialError::Signal {
            step: Step::Map,
            signal: 7,
        };
        assert_eq!(
            bus.to_string(),
            "SIGBUS while mapping the library: the file is truncated"
        );
        let exit = TrialError::Exited {
            step: Step::Map,
            status: 7,
        };
        assert_eq!(
            exit.to_string(),
            "the library's constructor exited with status 7"
        );
        let hung = TrialError::Hung {
            step: Step::Estimate,
            limit: Duration::from_secs(1),
        };
        assert_eq!(hung.to_string(), "estimate did not return within 1000 ms");
    }
}
