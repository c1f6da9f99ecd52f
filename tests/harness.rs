//! Helpers for tribo's end-to-end tests: finding the built binaries and plugins, unique
//! iceoryx2 instance names, child processes that are killed when a test fails, and trace
//! parsing.
//!
//! The binaries and plugin libraries must be built first (`cargo build --workspace`, which
//! `cargo xtask test` does); the helpers say so when they are missing.

use std::net::TcpListener;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

pub use tempfile::TempDir;
use tribo_protocol::control::{Refused, Request, Response, StatsAnswer, StatusAnswer};
pub use tribo_rt::ExitCode;
use tribo_rt::control::ControlClient;

/// The directory holding `tribod`, `tribo-plant` and the plugin `.so` files: the profile
/// directory of the running test executable (`target/<profile>/deps/..`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test executable has a path");
    let deps = exe
        .parent()
        .expect("the test executable is in target/<profile>/deps");
    deps.parent().expect("deps has a parent").to_owned()
}

fn built(name: &str) -> PathBuf {
    let path = bin_dir().join(name);
    assert!(
        path.is_file(),
        "{} is not built; run `cargo build --workspace` first (or `cargo xtask test`)",
        path.display()
    );
    path
}

/// Path of the `tribod` binary.
pub fn tribod() -> PathBuf {
    built("tribod")
}

/// Path of the `tribo-plant` binary.
pub fn tribo_plant() -> PathBuf {
    built("tribo-plant")
}

/// Path of plugin `name` (`stribeck`, `coulomb`, `test_misbehave`, ...).
pub fn plugin(name: &str) -> PathBuf {
    built(&format!("libtribo_plugin_{name}.so"))
}

/// [`plugin`]'s path as text, for a config or a command line.
pub fn so(name: &str) -> String {
    plugin(name).display().to_string()
}

/// Stops `daemon` with SIGTERM (watchdog 30 s) and checks that it ended well.
pub fn stop(daemon: Proc) -> Finished {
    daemon.signal("TERM");
    let out = daemon.wait(Duration::from_secs(30));
    assert!(out.status.success(), "{}\n{}", out.stdout, out.stderr);
    out
}

/// An instance name no other test (or test run) uses.
pub fn unique_instance(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    format!(
        "test-{}-{tag}-{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    )
}

/// A child process that is stopped when dropped, so a failing test leaves nothing running.
pub struct Proc {
    child: Option<Child>,
    name: String,
    /// The command line, as a shell would show it.
    command: String,
    stdout: PathBuf,
    stderr: PathBuf,
}

/// How a process ended.
#[derive(Debug)]
pub struct Finished {
    /// The command line that ran.
    pub command: String,
    /// Exit status.
    pub status: ExitStatus,
    /// Everything it printed on stdout.
    pub stdout: String,
    /// Everything it printed on stderr.
    pub stderr: String,
}

impl Finished {
    /// The exit code (None when killed by a signal).
    pub fn code(&self) -> Option<i32> {
        self.status.code()
    }

    /// Whether it exited with `code`.
    pub fn is(&self, code: ExitCode) -> bool {
        self.code() == Some(code as i32)
    }

    /// Asserts that it exited with `code`; else panics with the command and its output.
    #[track_caller]
    pub fn ended(&self, code: ExitCode) -> &Self {
        if !self.is(code) {
            self.fail(&format!("expected exit {} ({code:?})", code as i32));
        }
        self
    }

    /// Asserts that it succeeded (exit 0).
    #[track_caller]
    pub fn succeeded(&self) -> &Self {
        self.ended(ExitCode::Ok)
    }

    /// Asserts that its stderr says `needle`.
    #[track_caller]
    pub fn says(&self, needle: &str) -> &Self {
        if !self.stderr.contains(needle) {
            self.fail(&format!("expected stderr to say {needle:?}"));
        }
        self
    }

    /// Asserts that it exited with `code` and that its stderr says why: `needle`.
    #[track_caller]
    pub fn refused(&self, code: ExitCode, needle: &str) -> &Self {
        self.ended(code).says(needle)
    }

    #[track_caller]
    fn fail(&self, expected: &str) -> ! {
        panic!(
            "{expected}\ncommand: {}\nended: {}\n--- stdout\n{}\n--- stderr\n{}",
            self.command, self.status, self.stdout, self.stderr
        )
    }
}

impl Proc {
    /// Starts `program` with `args`, output captured into files in `dir`.
    pub fn spawn(dir: &Path, name: &str, program: &Path, args: &[&str]) -> Self {
        Self::spawn_env(dir, name, program, args, &[])
    }

    /// [`Proc::spawn`] with extra environment variables. `STATE_DIRECTORY` is `dir`
    /// unless `env` says otherwise, as systemd's `StateDirectory=` would set it: each
    /// test's crash memory and quarantine stay in its own directory.
    pub fn spawn_env(
        dir: &Path,
        name: &str,
        program: &Path,
        args: &[&str],
        env: &[(&str, &str)],
    ) -> Self {
        let stdout = dir.join(format!("{name}.stdout"));
        let stderr = dir.join(format!("{name}.stderr"));
        let child = Command::new(program)
            .args(args)
            .env("STATE_DIRECTORY", dir)
            .envs(env.iter().copied())
            .current_dir(dir)
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout).expect("stdout file"))
            .stderr(std::fs::File::create(&stderr).expect("stderr file"))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", program.display()));
        let command = std::iter::once(program.display().to_string())
            .chain(args.iter().map(|a| (*a).to_owned()))
            .collect::<Vec<_>>()
            .join(" ");
        Self {
            child: Some(child),
            name: name.to_owned(),
            command,
            stdout,
            stderr,
        }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("running").id()
    }

    /// Sends `signal` (for example `libc`'s SIGTERM number) with `kill(1)`.
    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .args([&format!("-{signal}"), &self.pid().to_string()])
            .status()
            .expect("kill runs");
        assert!(status.success(), "kill -{signal} {} failed", self.name);
    }

    /// True while the process runs.
    pub fn is_running(&mut self) -> bool {
        matches!(
            self.child.as_mut().expect("not waited for").try_wait(),
            Ok(None)
        )
    }

    /// Waits for the process to end; kills it and panics with its output after `watchdog`.
    pub fn wait(mut self, watchdog: Duration) -> Finished {
        let start = Instant::now();
        let mut child = self.child.take().expect("waited once");
        loop {
            if let Some(status) = child.try_wait().expect("try_wait") {
                return Finished {
                    command: std::mem::take(&mut self.command),
                    status,
                    stdout: std::fs::read_to_string(&self.stdout).unwrap_or_default(),
                    stderr: std::fs::read_to_string(&self.stderr).unwrap_or_default(),
                };
            }
            if start.elapsed() > watchdog {
                let _ = child.kill();
                let _ = child.wait();
                panic!(
                    "{} still running after the {watchdog:?} watchdog; stdout:\n{}\nstderr:\n{}",
                    self.name,
                    std::fs::read_to_string(&self.stdout).unwrap_or_default(),
                    std::fs::read_to_string(&self.stderr).unwrap_or_default()
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for Proc {
    /// SIGTERM first, so the process removes its iceoryx2 nodes (a killed one leaves a dead
    /// node that every later start-up cleans up), SIGKILL after 5 s.
    fn drop(&mut self) {
        if let Some(child) = &mut self.child {
            if matches!(child.try_wait(), Ok(None)) {
                let _ = Command::new("kill")
                    .args(["-TERM", &child.id().to_string()])
                    .status();
                let deadline = Instant::now() + Duration::from_secs(5);
                while matches!(child.try_wait(), Ok(None)) && Instant::now() < deadline {
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Runs a binary to completion (watchdog 60 s).
pub fn run(dir: &Path, name: &str, program: &Path, args: &[&str]) -> Finished {
    Proc::spawn(dir, name, program, args).wait(Duration::from_secs(60))
}

/// Writes `text` to `dir/name` and returns the path as a string.
pub fn write(dir: &Path, name: &str, text: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, text).expect("write test file");
    path.to_str().expect("UTF-8 temp path").to_owned()
}

/// A parsed CSV trace: its header and rows of numbers.
#[derive(Debug, Clone)]
pub struct Trace {
    /// Column names.
    pub header: Vec<String>,
    /// Rows, each value parsed as f64.
    pub rows: Vec<Vec<f64>>,
}

impl Trace {
    /// Reads a CSV trace.
    pub fn read(path: &Path) -> Self {
        let text = std::fs::read_to_string(path)
            .unwrap_or_else(|e| panic!("cannot read trace {}: {e}", path.display()));
        let mut lines = text.lines();
        let header = lines
            .next()
            .expect("a header line")
            .split(',')
            .map(str::to_owned)
            .collect();
        let rows = lines
            .map(|l| {
                l.split(',')
                    .map(|v| v.parse().expect("numeric cell"))
                    .collect()
            })
            .collect();
        Self { header, rows }
    }

    /// The values of column `name`.
    pub fn column(&self, name: &str) -> Vec<f64> {
        let i = self
            .header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column {name} in {:?}", self.header));
        self.rows.iter().map(|r| r[i]).collect()
    }

    /// Rows whose `time_s` is at least `t`.
    pub fn since(&self, t: f64) -> Self {
        let i = self
            .header
            .iter()
            .position(|h| h == "time_s")
            .expect("a time_s column");
        Self {
            header: self.header.clone(),
            rows: self.rows.iter().filter(|r| r[i] >= t).cloned().collect(),
        }
    }
}

/// A config for a test, built as TOML values and written by the `toml` crate: a path or a
/// string is quoted as TOML quotes it, and two parts that set the same section merge
/// instead of repeating it. Raw text stays only where an error's line is the point, raw
/// bytes where a hostile file is.
///
/// ```
/// use tribo_tests::Toml;
/// let body = Toml::new()
///     .set("friction_model.plugin", "/opt/tribo/libtribo_plugin_stribeck.so")
///     .set("friction_model.params.nan_after_calls", 500)
///     .set("limits.kp_n_per_m", [100.0, 2000.0]);
/// assert!(body.text().contains("[friction_model.params]\nnan_after_calls = 500"));
/// ```
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Toml(toml::Table);

impl Toml {
    /// An empty config: every section at its defaults.
    pub fn new() -> Self {
        Self::default()
    }

    /// `key` (dotted: `swap.budget_us`, `friction_model.params.nan_after_calls`) set to
    /// `value`.
    pub fn set(mut self, key: &str, value: impl Into<TomlValue>) -> Self {
        let (tables, last) = key.rsplit_once('.').map_or(("", key), |(t, l)| (t, l));
        let mut table = &mut self.0;
        for name in tables.split('.').filter(|n| !n.is_empty()) {
            table = table
                .entry(name)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .unwrap_or_else(|| panic!("{key}: {name} is a value, not a section"));
        }
        table.insert(last.to_owned(), value.into().0);
        self
    }

    /// Every key `other` sets, set here too (sections merged).
    pub fn with(mut self, other: Toml) -> Self {
        merge(&mut self.0, other.0);
        self
    }

    /// `[friction_model] plugin`: the plugin `name` of this build.
    pub fn model(self, name: &str) -> Self {
        self.set("friction_model.plugin", so(name))
    }

    /// `[swap]` budgets no stall of a VM reaches (stalls of up to 190 ms have been
    /// measured, and a pre-flight step once took over a second beside a CPU-bound process
    /// with two tests running): tests that swap use them unless a budget itself is under
    /// test, so a stall during a pre-flight, a shadow trial or a probation never looks
    /// like a slow or hung model.
    pub fn calm(self) -> Self {
        self.set("swap.budget_us", 5_000_000.0)
            .set("swap.trial_step_ms", 30_000)
    }

    /// `[trace] path`.
    pub fn traced(self, path: &str) -> Self {
        self.set("trace.path", path)
    }

    /// The text, as a file holds it.
    pub fn text(&self) -> String {
        toml::to_string(&self.0).expect("a table of TOML values")
    }
}

fn merge(into: &mut toml::Table, from: toml::Table) {
    for (key, value) in from {
        match (into.get_mut(&key), value) {
            (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge(a, b),
            (_, value) => {
                into.insert(key, value);
            }
        }
    }
}

/// A value [`Toml::set`] takes: a number, a string, a path, a bool, or an array of them.
pub struct TomlValue(toml::Value);

macro_rules! toml_values {
    ($($t:ty),*) => {$(
        impl From<$t> for TomlValue {
            fn from(v: $t) -> Self {
                Self(toml::Value::from(v))
            }
        }
    )*};
}
toml_values!(i64, f64, bool, &str, String);

impl From<i32> for TomlValue {
    fn from(v: i32) -> Self {
        Self(toml::Value::Integer(v.into()))
    }
}

impl From<u64> for TomlValue {
    fn from(v: u64) -> Self {
        Self(toml::Value::Integer(
            i64::try_from(v).expect("a TOML integer"),
        ))
    }
}

impl From<usize> for TomlValue {
    fn from(v: usize) -> Self {
        Self::from(v as u64)
    }
}

impl From<&Path> for TomlValue {
    fn from(v: &Path) -> Self {
        Self(toml::Value::String(v.display().to_string()))
    }
}

impl From<&PathBuf> for TomlValue {
    fn from(v: &PathBuf) -> Self {
        Self::from(v.as_path())
    }
}

impl From<&String> for TomlValue {
    fn from(v: &String) -> Self {
        Self::from(v.as_str())
    }
}

impl From<toml::Table> for TomlValue {
    fn from(v: toml::Table) -> Self {
        Self(toml::Value::Table(v))
    }
}

impl From<PathBuf> for TomlValue {
    fn from(v: PathBuf) -> Self {
        Self::from(v.as_path())
    }
}

impl<T: Into<TomlValue>, const N: usize> From<[T; N]> for TomlValue {
    fn from(v: [T; N]) -> Self {
        Self(toml::Value::Array(
            v.into_iter().map(|x| x.into().0).collect(),
        ))
    }
}

impl<T: Into<TomlValue>> From<Vec<T>> for TomlValue {
    fn from(v: Vec<T>) -> Self {
        Self(toml::Value::Array(
            v.into_iter().map(|x| x.into().0).collect(),
        ))
    }
}

/// A plugin's parameters as its parameters file holds them (the plugin reads TOML text).
pub fn params(text: &str) -> toml::Table {
    toml::from_str(text).unwrap_or_else(|e| panic!("parameters {text:?}: {e}"))
}

/// A bridge's `[bridge]` section: rig "live", serving `instance`.
pub fn bridge_config(instance: &str) -> Toml {
    Toml::new()
        .set("bridge.rig", "live")
        .set("bridge.instances", [instance])
}

/// A plant config for tests: the method defaults plus `extra`, on `instance`.
pub fn plant_config(instance: &str, duration_s: f64, extra: Toml) -> String {
    Toml::new()
        .set("ipc.instance", instance)
        .set("run.duration_s", duration_s)
        .with(extra)
        .text()
}

/// A daemon config for tests: `body` on `instance`.
pub fn daemon_config(instance: &str, body: Toml) -> String {
    Toml::new().set("ipc.instance", instance).with(body).text()
}

/// `[paths]` naming `dir` as the daemon's models and traces directory: where `rulebase`,
/// `save_to`, `model save` and `record start` may name files.
pub fn paths_in(dir: &Path) -> Toml {
    Toml::new()
        .set("paths.models", dir)
        .set("paths.traces", dir)
}

/// A lockstep run of one plant and one daemon process to completion.
pub struct PairRun {
    /// The plant's trace.
    pub plant_trace: Trace,
    /// The daemon's trace.
    pub daemon_trace: Trace,
    /// The daemon's summary.
    pub summary: serde_json::Value,
    /// The plant process.
    pub plant: Finished,
    /// The daemon process.
    pub daemon: Finished,
}

/// Starts `tribo-plant` and `tribod` on the given configs (written into `dir`), their
/// traces written to `plant.EXT` and `daemon.EXT` (`ext`: `csv` or `mcap`) and the daemon's
/// summary to `summary.json`, and waits for both; panics with their output when either
/// fails.
pub fn run_pair_traced(
    dir: &Path,
    plant_toml: &str,
    daemon_toml: &str,
    ext: &str,
) -> (Finished, Finished) {
    let (plant, daemon) = spawn_pair_traced(dir, plant_toml, daemon_toml, ext);
    let daemon = daemon.wait(Duration::from_secs(120));
    let plant = plant.wait(Duration::from_secs(30));
    assert!(
        daemon.status.success() && plant.status.success(),
        "daemon: {:?}\n{}\n{}\nplant: {:?}\n{}\n{}",
        daemon.status,
        daemon.stdout,
        daemon.stderr,
        plant.status,
        plant.stdout,
        plant.stderr
    );
    (plant, daemon)
}

/// Starts `tribo-plant` and `tribod` on the given configs (written into `dir` as
/// `plant.toml` and `daemon.toml`), each tracing to `NAME.EXT`, the daemon's summary to
/// `summary.json`, and returns them running.
pub fn spawn_pair_traced(
    dir: &Path,
    plant_toml: &str,
    daemon_toml: &str,
    ext: &str,
) -> (Proc, Proc) {
    let plant_cfg = write(dir, "plant.toml", plant_toml);
    let daemon_cfg = write(dir, "daemon.toml", daemon_toml);
    let (plant_trace, daemon_trace) = (format!("plant.{ext}"), format!("daemon.{ext}"));
    let plant = Proc::spawn(
        dir,
        "plant",
        &tribo_plant(),
        &[&plant_cfg, "--trace", &plant_trace],
    );
    let daemon = Proc::spawn(
        dir,
        "daemon",
        &tribod(),
        &[
            &daemon_cfg,
            "--trace",
            &daemon_trace,
            "--summary-json",
            "summary.json",
        ],
    );
    (plant, daemon)
}

/// Starts `tribo-plant` and `tribod` on the given configs (written into `dir`) and waits
/// for both; panics with their output when either fails.
pub fn run_pair(dir: &Path, plant_toml: &str, daemon_toml: &str) -> PairRun {
    let (plant, daemon) = run_pair_traced(dir, plant_toml, daemon_toml, "csv");
    let summary = std::fs::read_to_string(dir.join("summary.json")).expect("summary written");
    PairRun {
        plant_trace: Trace::read(&dir.join("plant.csv")),
        daemon_trace: Trace::read(&dir.join("daemon.csv")),
        summary: serde_json::from_str(&summary).expect("summary is JSON"),
        plant,
        daemon,
    }
}

/// Runs `triboctl` with `args` to completion.
pub fn triboctl(dir: &Path, args: &[&str]) -> Finished {
    run(dir, "triboctl", &bin_dir().join("triboctl"), args)
}

/// The JSON a successful `triboctl --json` printed; panics with its output otherwise.
pub fn json(out: &Finished) -> serde_json::Value {
    assert!(out.status.success(), "{}\n{}", out.stdout, out.stderr);
    serde_json::from_str(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", out.stdout))
}

/// `triboctl --instance INSTANCE --json ARGS...`, run to completion.
pub fn ctl(dir: &Path, instance: &str, args: &[&str]) -> Finished {
    let mut all = vec!["--instance", instance, "--json"];
    all.extend_from_slice(args);
    triboctl(dir, &all)
}

/// The daemon on an instance, asked over its control service with the protocol's own
/// types: the tests that are not about `triboctl` use it instead of spawning `triboctl`
/// and reading its JSON.
pub struct Client {
    instance: String,
    inner: ControlClient,
}

/// How long one answer may take (a VM stalls for up to 190 ms; a swap's answer waits for
/// its shadow trial).
const ANSWER_WATCHDOG: Duration = Duration::from_secs(60);

impl Client {
    /// Connects to the daemon on `instance`; `None` while no daemon serves it.
    pub fn connect(instance: &str) -> Option<Self> {
        ControlClient::connect(instance).ok().map(|inner| Self {
            instance: instance.to_owned(),
            inner,
        })
    }

    /// Waits (watchdog 30 s) until the daemon on `instance` answers `status` (a service
    /// left behind by a dead daemon is there, but answers nothing).
    pub fn wait_for(instance: &str) -> Self {
        eventually(
            &format!("tribod answering on instance {instance}"),
            Duration::from_secs(30),
            || {
                Self::connect(instance).filter(|c| {
                    c.inner
                        .call(&Request::Status, Duration::from_secs(2))
                        .is_ok_and(|answer| answer.is_ok())
                })
            },
        )
    }

    /// Asks: the answer, or the daemon's refusal. A failed exchange (no daemon, no answer
    /// within a minute) panics.
    pub fn ask(&self, request: &Request) -> Result<Response, Refused> {
        self.inner
            .call(request, ANSWER_WATCHDOG)
            .unwrap_or_else(|e| panic!("{} on instance {}: {e}", request.name(), self.instance))
    }

    /// `status`.
    pub fn status(&self) -> StatusAnswer {
        match self.ask(&Request::Status) {
            Ok(Response::Status(status)) => *status,
            other => panic!("status on {}: {other:?}", self.instance),
        }
    }

    /// `stats`.
    pub fn stats(&self) -> StatsAnswer {
        match self.ask(&Request::Stats) {
            Ok(Response::Stats(stats)) => *stats,
            other => panic!("stats on {}: {other:?}", self.instance),
        }
    }
}

/// The running daemon's `status`.
pub fn status(instance: &str) -> StatusAnswer {
    Client::wait_for(instance).status()
}

/// The active model's name in `status`.
pub fn model_name(status: &StatusAnswer) -> Option<&str> {
    status.model.as_ref().map(|m| m.name.as_str())
}

/// The running daemon's `stats`.
pub fn stats(instance: &str) -> StatsAnswer {
    Client::wait_for(instance).stats()
}

/// Reads a JSON file (a summary, a report).
pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// What an [`eventually`] check gives: `true` or `Some(value)` once what it waits for has
/// happened.
pub trait Happened {
    /// What the wait returns.
    type Value;
    /// `Some` once it has happened.
    fn happened(self) -> Option<Self::Value>;
}

impl Happened for bool {
    type Value = ();
    fn happened(self) -> Option<()> {
        self.then_some(())
    }
}

impl<T> Happened for Option<T> {
    type Value = T;
    fn happened(self) -> Option<T> {
        self
    }
}

/// The one wait for an event: polls `check` (every 10 ms at first, backing off to 200 ms)
/// until it says the event has happened, and returns what it gave then; panics naming
/// `what` after `watchdog`. A test waits for what it needs to see, never for a time.
#[track_caller]
pub fn eventually<H: Happened>(
    what: &str,
    watchdog: Duration,
    check: impl FnMut() -> H,
) -> H::Value {
    eventually_else(what, watchdog, check, String::new)
}

/// [`eventually`], with `context` (logs, the last answer) in the panic.
#[track_caller]
pub fn eventually_else<H: Happened>(
    what: &str,
    watchdog: Duration,
    mut check: impl FnMut() -> H,
    context: impl FnOnce() -> String,
) -> H::Value {
    let deadline = Instant::now() + watchdog;
    let mut pause = Duration::from_millis(10);
    loop {
        if let Some(value) = check().happened() {
            return value;
        }
        if Instant::now() >= deadline {
            panic!("never saw {what} within {watchdog:?}\n{}", context());
        }
        std::thread::sleep(pause);
        pause = (pause * 2).min(Duration::from_millis(200));
    }
}

/// The watchdog of most waits: far beyond anything a stalled VM takes.
pub const WATCHDOG: Duration = Duration::from_secs(60);

/// Starts a realtime `tribo-plant` on `instance` for 600 s, config and ground-truth trace
/// in `dir` as `NAME.toml` and `NAME.csv`.
pub fn spawn_realtime_plant(dir: &Path, instance: &str, name: &str) -> Proc {
    let cfg = write(
        dir,
        &format!("{name}.toml"),
        &plant_config(instance, 600.0, Toml::new().set("run.mode", "realtime")),
    );
    Proc::spawn(
        dir,
        name,
        &tribo_plant(),
        &[&cfg, "--trace", &format!("{name}.csv")],
    )
}

/// Starts a realtime plant and a realtime daemon on `instance` with `daemon_body` (TOML;
/// the `[loop]` section is given here, so `daemon_body` must not repeat it) and waits until
/// the daemon answers `status`.
pub fn running_pair(dir: &Path, instance: &str, daemon_body: Toml) -> (Proc, Proc) {
    let plant = spawn_realtime_plant(dir, instance, "plant");
    let body = Toml::new()
        .set("loop.mode", "realtime")
        .set("loop.max_sensor_age_ms", 50.0)
        .with(daemon_body);
    let daemon = spawn_daemon(dir, instance, body);
    Client::wait_for(instance);
    (plant, daemon)
}

/// Starts `tribod` as "daemon" in `dir` on `instance`, its config `daemon.toml` holding
/// `body`.
fn spawn_daemon(dir: &Path, instance: &str, body: Toml) -> Proc {
    let cfg = write(dir, "daemon.toml", &daemon_config(instance, body));
    Proc::spawn(dir, "daemon", &tribod(), &[&cfg])
}

/// Starts a lockstep plant (an hour of simulated time: the test ends it) and a lockstep
/// daemon on `instance` with `daemon_body` (TOML; the `[loop]` section is given here), and
/// waits until the daemon has controlled `ticks` samples. In lockstep every sample is
/// answered and time is the plant's: what the trace shows does not depend on the host's
/// scheduling, only where a command from outside lands does.
pub fn lockstep_pair(dir: &Path, instance: &str, daemon_body: Toml, ticks: u64) -> (Proc, Proc) {
    let plant_cfg = write(
        dir,
        "plant.toml",
        &plant_config(instance, 3600.0, Toml::new()),
    );
    let plant = Proc::spawn(dir, "plant", &tribo_plant(), &[&plant_cfg]);
    let body = Toml::new().set("loop.mode", "lockstep").with(daemon_body);
    let daemon = spawn_daemon(dir, instance, body);
    wait_for_ticks(dir, instance, ticks);
    (plant, daemon)
}

/// The daemon's tick count (its `stats`).
pub fn ticks(instance: &str) -> u64 {
    stats(instance).counted.ticks
}

/// Waits (watchdog 60 s) until the daemon on `instance` has run `ticks` ticks; on the
/// watchdog, the panic shows the end of every process log in `dir`.
pub fn wait_for_ticks(dir: &Path, instance: &str, ticks: u64) {
    let ran = catch_unwind(AssertUnwindSafe(|| {
        let mut client = None;
        eventually(&format!("{ticks} ticks on {instance}"), WATCHDOG, || {
            if client.is_none() {
                client = Client::connect(instance);
            }
            let stats = client
                .as_ref()
                .and_then(|c| c.inner.call(&Request::Stats, Duration::from_secs(5)).ok());
            matches!(stats, Some(Ok(Response::Stats(s))) if s.counted.ticks >= ticks)
        })
    }));
    if let Err(panic) = ran {
        eprintln!("{}", logs(dir));
        resume_unwind(panic);
    }
}

/// The last 40 lines of every `*.stderr` file in `dir`, for a failing test's message.
pub fn logs(dir: &Path) -> String {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "stderr"))
        .collect();
    files.sort();
    let mut out = String::new();
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        out += &format!("==> {} <==\n", file.display());
        for line in &lines[lines.len().saturating_sub(40)..] {
            out += line;
            out.push('\n');
        }
    }
    out
}

/// Waits (watchdog 60 s) until the text a process wrote to `dir/NAME.stderr` contains
/// `needle`, and returns that text.
pub fn wait_for_log(dir: &Path, name: &str, needle: &str) -> String {
    let path = dir.join(format!("{name}.stderr"));
    eventually(
        &format!("{needle:?} in {}", path.display()),
        WATCHDOG,
        || {
            std::fs::read_to_string(&path)
                .ok()
                .filter(|text| text.contains(needle))
        },
    )
}

/// The identification run of the experiment set (`configs/experiments/00-identification.toml`:
/// PD holds the block while the belt sweeps 0.05 -> 1 m/s in 38 s and the force sensor,
/// noise 0.05 N, records F) in `dir/ident`, mined by the real `tribo-mine` into
/// `dir/rules.toml` (13 rules on [0.05, 1] m/s, ridge-refined). Returns the rulebase's
/// path and `tribo-mine`'s run.
pub fn mine_identification_rules(dir: &Path) -> (PathBuf, Finished) {
    let instance = unique_instance("ident");
    let ident = dir.join("ident");
    std::fs::create_dir(&ident).unwrap();
    run_pair(
        &ident,
        &plant_config(
            &instance,
            40.0,
            Toml::new()
                .set("plant.initial_position_m", 0.0)
                .set("plant.initial_velocity_m_per_s", 0.0)
                .set("belt.profile", "sweep")
                .set("belt.from_m_per_s", 0.05)
                .set("belt.to_m_per_s", 1.0)
                .set("belt.start_s", 2.0)
                .set("belt.end_s", 40.0)
                .set("sensor.force_sensor", true)
                .set("sensor.force_noise_n", 0.05)
                .set("sensor.seed", 11),
        ),
        &daemon_config(&instance, Toml::new().set("control.law", "pd")),
    );
    let mine = run(
        dir,
        "mine",
        &bin_dir().join("tribo-mine"),
        &[
            "ident/plant.csv",
            "--output",
            "rules.toml",
            "--v-min",
            "0.05",
            "--v-max",
            "1.0",
            "--ridge",
            "1e-3",
        ],
    );
    assert!(mine.status.success(), "{}", mine.stderr);
    (dir.join("rules.toml"), mine)
}

/// A port nobody listens on now.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// A file of secrets, mode 0600: a bridge refuses one that others may read.
pub fn secret_file(dir: &Path, name: &str, text: &str) -> String {
    use std::os::unix::fs::PermissionsExt;
    let path = write(dir, name, text);
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    path
}

/// `GET path` on `addr` with an HTTP client (watchdog 30 s): the body when the answer is
/// 200, `None` for any other answer or none.
pub fn http_get(addr: &str, path: &str) -> Option<String> {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(30)))
        .build()
        .into();
    agent
        .get(&format!("http://{addr}{path}"))
        .call()
        .ok()?
        .body_mut()
        .read_to_string()
        .ok()
}
