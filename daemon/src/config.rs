//! `tribod`'s config file: raw TOML structs (`deny_unknown_fields`), then validated values
//! whose problems name their key and line. Every key is described in `docs/config.md`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use tribo_plugin_api::ModelContext;
use tribo_protocol::control::{LiveKey, LiveValues};
use tribo_rt::clock::Overrun;
use tribo_rt::config::{ConfigError, IpcSection, Validator, parse_file, parse_str};

/// The longest timeout a config may set, ms (a day).
const MAX_TIMEOUT_MS: u64 = 86_400_000;

/// How the control loop is paced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LoopMode {
    /// Answer every sensor sample as it arrives (with a lockstep plant: deterministic).
    Lockstep,
    /// Own fixed-rate timer; each tick uses the newest sensor sample.
    Realtime,
    /// The same absolute-deadline loop with no IPC and no model: the timer baseline of a
    /// measurement run (what cyclictest measures).
    Timer,
}

pub use tribo_rt::wait::Wait;

/// What releases a realtime tick (`[loop] release`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReleasedBy {
    /// The loop's own absolute-deadline timer; each tick answers the newest sample
    /// (free-running, or phase-locked with `phase_lock_offset_us`).
    #[default]
    Timer,
    /// The arrival of each sensor sample: the tick computes at once and publishes its
    /// command. The timer stays as the deadline: no sample within the period plus
    /// `max_sensor_age_ms` is a stale tick.
    Sample,
}

/// Which control law runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Law {
    /// Zero force always: the plant's own behaviour (the limit cycle).
    OpenLoop,
    /// PD on the position error minus the friction estimate, clamped (method section 3).
    Pd,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Raw {
    ipc: IpcSection,
    #[serde(rename = "loop")]
    loop_: RawLoop,
    plant: RawPlant,
    control: RawControl,
    friction_model: Option<RawModel>,
    trace: RawTrace,
    telemetry: RawTelemetry,
    summary: RawSummary,
    realtime: tribo_rt::realtime::RawRealtime,
    swap: RawSwap,
    limits: RawLimits,
    faults: RawFaults,
    security: RawSecurity,
    paths: RawPaths,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawPaths {
    models: Option<PathBuf>,
    traces: Option<PathBuf>,
}

/// The directories a command's file names live in (`[paths]`): see [`crate::files`].
#[derive(Debug, Clone, PartialEq)]
pub struct PathsConfig {
    /// Rulebases and state documents (`rulebase`, `save_to`, `model save`).
    pub models: PathBuf,
    /// Recordings (`record start`).
    pub traces: PathBuf,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawSecurity {
    plugin_dirs: Option<Vec<PathBuf>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawFaults {
    max_belt_speed_m_per_s: f64,
    sensor_recovery: SensorRecovery,
    loop_stall_ms: u64,
    state_dir: Option<PathBuf>,
}
impl Default for RawFaults {
    fn default() -> Self {
        Self {
            max_belt_speed_m_per_s: 5.0,
            sensor_recovery: SensorRecovery::Automatic,
            loop_stall_ms: 2000,
            state_dir: None,
        }
    }
}

/// What ends a latched sensor fault once fresh samples come again.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SensorRecovery {
    /// Fresh samples alone.
    Automatic,
    /// Fresh samples and `triboctl fault reset`.
    Manual,
}

/// Fault handling (`[faults]`).
#[derive(Debug, Clone, PartialEq)]
pub struct FaultConfig {
    /// A sample with a larger |belt speed| is refused, m/s.
    pub max_belt_speed_m_per_s: f64,
    /// How a sensor fault ends.
    pub sensor_recovery: SensorRecovery,
    /// The supervisor ends the process when the loop has not moved for this long.
    pub loop_stall: std::time::Duration,
    /// Where the crash memory and the quarantine are kept (`crate::guard::crash`).
    pub state_dir: PathBuf,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawSwap {
    stage_dir: Option<PathBuf>,
    slew_ticks: u32,
    probation_ms: f64,
    budget_us: Option<f64>,
    activation_timeout_ms: u64,
    state_buffer_kib: usize,
    trial_step_ms: u64,
}
impl Default for RawSwap {
    fn default() -> Self {
        Self {
            stage_dir: None,
            slew_ticks: 100,
            probation_ms: 2000.0,
            budget_us: None,
            activation_timeout_ms: 2000,
            state_buffer_kib: 1024,
            trial_step_ms: 1000,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawLimits {
    x_ref_m: [f64; 2],
    kp_n_per_m: [f64; 2],
    kd_n_s_per_m: [f64; 2],
    u_max_n: [f64; 2],
}
impl Default for RawLimits {
    fn default() -> Self {
        Self {
            x_ref_m: [-0.02, 0.02],
            kp_n_per_m: [0.0, 5000.0],
            kd_n_s_per_m: [0.0, 100.0],
            u_max_n: [1.0, 100.0],
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawLoop {
    mode: LoopMode,
    rate_hz: f64,
    max_sensor_age_ms: f64,
    startup_timeout_ms: u64,
    sensor_timeout_ms: u64,
    exit_on_end_of_run: bool,
    overrun: Overrun,
    duration_s: Option<f64>,
    phase_lock_offset_us: Option<f64>,
    wait: Wait,
    release: ReleasedBy,
    spin_margin_us: f64,
}
impl Default for RawLoop {
    fn default() -> Self {
        Self {
            mode: LoopMode::Lockstep,
            rate_hz: 1000.0,
            max_sensor_age_ms: 5.0,
            startup_timeout_ms: 10_000,
            sensor_timeout_ms: 10_000,
            exit_on_end_of_run: true,
            overrun: Overrun::Skip,
            duration_s: None,
            phase_lock_offset_us: None,
            wait: Wait::Event,
            release: ReleasedBy::Timer,
            spin_margin_us: 50.0,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawPlant {
    mass_kg: f64,
    stiffness_n_per_m: f64,
    normal_force_n: f64,
    belt_speed_m_per_s: f64,
}
impl Default for RawPlant {
    fn default() -> Self {
        Self {
            mass_kg: 0.6,
            stiffness_n_per_m: 763.0,
            normal_force_n: 15.0,
            belt_speed_m_per_s: 0.3,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawControl {
    law: Law,
    x_ref_m: f64,
    kp_n_per_m: f64,
    kd_n_s_per_m: f64,
    u_max_n: f64,
}
impl Default for RawControl {
    fn default() -> Self {
        Self {
            law: Law::Pd,
            x_ref_m: 0.0,
            kp_n_per_m: 763.0,
            kd_n_s_per_m: 10.7,
            u_max_n: 50.0,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawModel {
    plugin: PathBuf,
    #[serde(default)]
    search_dirs: Vec<PathBuf>,
    #[serde(default)]
    params: toml::Table,
    #[serde(default)]
    sha256: Option<String>,
    #[serde(default)]
    isolation: Isolation,
    #[serde(default)]
    host_budget_us: Option<f64>,
}

/// Where a model runs (`[friction_model] isolation`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Isolation {
    /// In `tribod`, called on the loop's thread.
    #[default]
    None,
    /// In a confined model host process per instance (`guard::host`).
    Process,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawTelemetry {
    rate_hz: f64,
}
impl Default for RawTelemetry {
    fn default() -> Self {
        Self { rate_hz: 100.0 }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawTrace {
    path: Option<PathBuf>,
    queue_rows: usize,
    weights_path: Option<PathBuf>,
    weights_every_ticks: u64,
}
impl Default for RawTrace {
    fn default() -> Self {
        Self {
            path: None,
            queue_rows: 65_536,
            weights_path: None,
            weights_every_ticks: 10,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct RawSummary {
    window_s: f64,
    json_path: Option<PathBuf>,
    stats_path: Option<PathBuf>,
}
impl Default for RawSummary {
    fn default() -> Self {
        Self {
            window_s: 5.0,
            json_path: None,
            stats_path: None,
        }
    }
}

/// The controller's constants, validated.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ControlParams {
    /// Law.
    pub law: Law,
    /// Position reference, m.
    pub x_ref_m: f64,
    /// Proportional gain, N/m.
    pub kp_n_per_m: f64,
    /// Derivative gain, N s/m.
    pub kd_n_s_per_m: f64,
    /// Actuator limit, N.
    pub u_max_n: f64,
    /// Nominal spring stiffness (for the `k x_ref` feed-forward), N/m.
    pub stiffness_n_per_m: f64,
}

/// How hot swaps are prepared and watched (`[swap]`).
#[derive(Debug, Clone, PartialEq)]
pub struct SwapConfig {
    /// Where private copies of plugin libraries are written before loading.
    pub stage_dir: PathBuf,
    /// Ticks over which the change of the compensation term is spread (bumpless transfer).
    pub slew_ticks: u32,
    /// Ticks after a swap in which a failing or slow model is rolled back by itself.
    pub probation_ticks: u64,
    /// Time budget of one estimate, ns.
    pub budget_ns: u64,
    /// How long the control thread waits for the loop to take a command, ms.
    pub activation_timeout_ms: u64,
    /// Capacity of the buffer a state hand-over goes through, bytes.
    pub state_buffer_bytes: usize,
    /// The longest one step of a library's pre-flight may take (`crate::guard::preflight`).
    pub trial_step: std::time::Duration,
}

/// Bounds of the values `triboctl set` may change (`[limits]`); `set` cannot change them.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Limits {
    /// Position reference, m.
    pub x_ref_m: [f64; 2],
    /// Proportional gain, N/m.
    pub kp_n_per_m: [f64; 2],
    /// Derivative gain, N s/m.
    pub kd_n_s_per_m: [f64; 2],
    /// Actuator limit, N.
    pub u_max_n: [f64; 2],
}

impl Limits {
    /// The bounds of `key`.
    pub fn bound(&self, key: LiveKey) -> [f64; 2] {
        match key {
            LiveKey::XRefM => self.x_ref_m,
            LiveKey::KpNPerM => self.kp_n_per_m,
            LiveKey::KdNSPerM => self.kd_n_s_per_m,
            LiveKey::UMaxN => self.u_max_n,
        }
    }

    /// Every bound, by key (as `status` shows them).
    pub fn by_key(&self) -> BTreeMap<LiveKey, [f64; 2]> {
        LiveKey::ALL.map(|k| (k, self.bound(k))).into()
    }

    /// The live values of `params` with their keys and bounds.
    pub fn bounds(&self, params: &ControlParams) -> [(&'static str, f64, [f64; 2]); 4] {
        let live = params.live();
        LiveKey::ALL.map(|k| (k.name(), live.get(k), self.bound(k)))
    }

    /// Every live value of `params` outside its bounds, as `key = value` and the bounds.
    pub fn violations(&self, params: &ControlParams) -> Vec<String> {
        self.bounds(params)
            .into_iter()
            .filter(|(_, v, [lo, hi])| !(v.is_finite() && *lo <= *v && *v <= *hi))
            .map(|(key, v, [lo, hi])| format!("{key} = {v} is outside [limits] [{lo}, {hi}]"))
            .collect()
    }
}

impl ControlParams {
    /// The values `triboctl set` may change.
    pub fn live(&self) -> LiveValues {
        LiveValues {
            x_ref_m: self.x_ref_m,
            kp_n_per_m: self.kp_n_per_m,
            kd_n_s_per_m: self.kd_n_s_per_m,
            u_max_n: self.u_max_n,
        }
    }

    /// These parameters with the live values `live`.
    pub fn with_live(&self, live: LiveValues) -> Self {
        Self {
            x_ref_m: live.x_ref_m,
            kp_n_per_m: live.kp_n_per_m,
            kd_n_s_per_m: live.kd_n_s_per_m,
            u_max_n: live.u_max_n,
            ..*self
        }
    }

    /// The model context of `base` with these gains, reference and limit.
    pub fn context(&self, base: &ModelContext) -> ModelContext {
        ModelContext {
            kp_n_per_m: self.kp_n_per_m,
            kd_n_s_per_m: self.kd_n_s_per_m,
            x_ref_m: self.x_ref_m,
            u_max_n: self.u_max_n,
            ..*base
        }
    }
}

/// The friction-model plugin to load.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelConfig {
    /// Resolved path of the library.
    pub plugin: PathBuf,
    /// The `[friction_model.params]` table as TOML text.
    pub params_toml: String,
    /// The pinned SHA-256 of the library, if any.
    pub sha256: Option<String>,
    /// Where the model runs.
    pub isolation: Isolation,
    /// Under isolation, the longest the realtime loop waits for an estimate, ns (no
    /// budget in lockstep).
    pub host_budget_ns: u64,
}

/// How the loop runs (`[loop]`).
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// Pacing.
    pub mode: LoopMode,
    /// Tick rate (realtime) or nominal period (lockstep), Hz.
    pub rate_hz: f64,
    /// Realtime: oldest sensor sample still used, ns.
    pub max_sensor_age_ns: u64,
    /// How long to wait for the first sensor sample, ms.
    pub startup_timeout_ms: u64,
    /// Lockstep: how long the plant may stay silent mid-run, ms.
    pub sensor_timeout_ms: u64,
    /// Exit when the plant signals the end of its run.
    pub exit_on_end_of_run: bool,
    /// Overrun policy of the realtime and timer loops.
    pub overrun: Overrun,
    /// Stop after this long, s (None: until a signal or the plant's end of run).
    pub duration_s: Option<f64>,
    /// Realtime: phase-lock the tick to the plant's sample timestamps plus this, ns.
    pub phase_lock_offset_ns: Option<i64>,
    /// How the loop waits for a sample: lockstep, and realtime released by the sample.
    pub wait: Wait,
    /// Realtime: what releases a tick.
    pub release: ReleasedBy,
    /// Released by the sample with `wait = "spin"`: the loop blocks until this long before
    /// the next sample is due, and spins from there, ns.
    pub spin_margin_ns: u64,
}

impl LoopConfig {
    /// The tick period (realtime) or the nominal one (lockstep), ns.
    pub fn period_ns(&self) -> u64 {
        (1e9 / self.rate_hz).round() as u64
    }
}

/// What the daemon records (`[trace]`).
#[derive(Debug, Clone, PartialEq)]
pub struct TraceConfig {
    /// Where the trace goes, if anywhere.
    pub path: Option<PathBuf>,
    /// Capacity of the trace queue, rows.
    pub queue_rows: usize,
    /// Where the model's weights go, if anywhere.
    pub weights_path: Option<PathBuf>,
    /// A weight snapshot every this many ticks.
    pub weights_every_ticks: u64,
}

/// What the writer thread publishes for local observers (`[telemetry]`): the feeds
/// `tribo/<instance>/telemetry` and `tribo/<instance>/events`.
#[derive(Debug, Clone, PartialEq)]
pub struct TelemetryConfig {
    /// Telemetry samples per second of plant time, decimated from the loop's rows (0: no
    /// telemetry; events are published anyway).
    pub rate_hz: f64,
}

/// How the run is summarised (`[summary]`).
#[derive(Debug, Clone, PartialEq)]
pub struct SummaryConfig {
    /// Window of the steady-state summary, s.
    pub window_s: f64,
    /// Where the summary JSON goes, if anywhere.
    pub json_path: Option<PathBuf>,
    /// Where live statistics are rewritten every second, if anywhere.
    pub stats_path: Option<PathBuf>,
}

/// A validated daemon config: one value per section, each comparable, so that a reload
/// can tell section by section what changed.
#[derive(Debug, Clone)]
pub struct DaemonConfig {
    /// The file it came from.
    pub file: PathBuf,
    /// `[ipc] instance`: the service instance prefix.
    pub instance: String,
    /// `[loop]` (`loop` is a keyword).
    pub loop_: LoopConfig,
    /// Real-time settings of the loop thread.
    pub realtime: tribo_rt::realtime::RealtimeConfig,
    /// Constants handed to the model.
    pub plant: ModelContext,
    /// The control law's constants.
    pub control: ControlParams,
    /// The plugin, if any.
    pub friction_model: Option<ModelConfig>,
    /// `[trace]`.
    pub trace: TraceConfig,
    /// `[telemetry]`.
    pub telemetry: TelemetryConfig,
    /// `[summary]`.
    pub summary: SummaryConfig,
    /// Hot swaps.
    pub swap: SwapConfig,
    /// Bounds of the live values.
    pub limits: Limits,
    /// Fault handling.
    pub faults: FaultConfig,
    /// Where commands' files live.
    pub paths: PathsConfig,
    /// Where plugins may be loaded from, and by whom they must be owned.
    pub security: crate::policy::PluginPolicy,
}

/// What the command line overrides in the config file; re-applied when SIGHUP reloads it.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--instance`.
    pub instance: Option<String>,
    /// `--trace`.
    pub trace: Option<PathBuf>,
    /// `--weights`.
    pub weights: Option<PathBuf>,
    /// `--summary-json`.
    pub summary_json: Option<PathBuf>,
}

impl Overrides {
    /// Applies the overrides to `cfg`.
    pub fn apply(&self, cfg: &mut DaemonConfig) {
        if let Some(instance) = &self.instance {
            cfg.instance.clone_from(instance);
        }
        if let Some(trace) = &self.trace {
            cfg.trace.path = Some(trace.clone());
        }
        if let Some(weights) = &self.weights {
            cfg.trace.weights_path = Some(weights.clone());
        }
        if let Some(json) = &self.summary_json {
            cfg.summary.json_path = Some(json.clone());
        }
    }
}

impl DaemonConfig {
    /// Reads and validates `file`.
    pub fn load(file: &Path) -> Result<Self, ConfigError> {
        let (raw, src) = parse_file::<Raw>(file)?;
        validate(file, &src, raw)
    }

    /// Validates config text as if read from `file` (relative plugin paths resolve
    /// against its directory).
    pub fn from_str(file: &Path, src: &str) -> Result<Self, ConfigError> {
        validate(file, src, parse_str::<Raw>(file, src)?)
    }

    /// Nominal period, s.
    pub fn period_s(&self) -> f64 {
        1.0 / self.loop_.rate_hz
    }
}

/// Where a plugin named without a directory is looked for: the configured search
/// directories (relative to the config file), then the directory of the running `tribod`
/// (where cargo puts the workspace's plugins).
fn resolve_plugin(file: &Path, plugin: &Path, search_dirs: &[PathBuf]) -> Result<PathBuf, String> {
    let base = file.parent().unwrap_or(Path::new("."));
    if plugin.is_absolute() || plugin.components().count() > 1 {
        let path = base.join(plugin);
        return if path.is_file() {
            Ok(path)
        } else {
            Err(format!("plugin file {} does not exist", path.display()))
        };
    }
    let mut dirs: Vec<PathBuf> = search_dirs.iter().map(|d| base.join(d)).collect();
    if let Some(exe_dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_owned))
    {
        dirs.push(exe_dir);
    }
    dirs.iter()
        .map(|d| d.join(plugin))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            let looked: Vec<String> = dirs.iter().map(|d| d.display().to_string()).collect();
            format!(
                "plugin {} not found in {}",
                plugin.display(),
                looked.join(", ")
            )
        })
}

fn validate(file: &Path, src: &str, raw: Raw) -> Result<DaemonConfig, ConfigError> {
    let mut v = Validator::new(file, src);
    let instance = raw.ipc.clone().validate(&mut v);
    let loop_ = validate_loop(&mut v, &raw.loop_);
    for (key, value) in [
        ("swap.activation_timeout_ms", raw.swap.activation_timeout_ms),
        ("swap.trial_step_ms", raw.swap.trial_step_ms),
        ("faults.loop_stall_ms", raw.faults.loop_stall_ms),
    ] {
        timeout(&mut v, key, value);
    }
    let p = &raw.plant;
    let c = &raw.control;
    let control = ControlParams {
        law: c.law,
        x_ref_m: v.finite("control.x_ref_m", c.x_ref_m),
        kp_n_per_m: v.non_negative("control.kp_n_per_m", c.kp_n_per_m),
        kd_n_s_per_m: v.non_negative("control.kd_n_s_per_m", c.kd_n_s_per_m),
        u_max_n: v.positive("control.u_max_n", c.u_max_n),
        stiffness_n_per_m: v.positive("plant.stiffness_n_per_m", p.stiffness_n_per_m),
    };
    let plant = ModelContext {
        mass_kg: v.positive("plant.mass_kg", p.mass_kg),
        stiffness_n_per_m: control.stiffness_n_per_m,
        normal_force_n: v.non_negative("plant.normal_force_n", p.normal_force_n),
        belt_speed_m_per_s: v.finite("plant.belt_speed_m_per_s", p.belt_speed_m_per_s),
        kp_n_per_m: control.kp_n_per_m,
        kd_n_s_per_m: control.kd_n_s_per_m,
        x_ref_m: control.x_ref_m,
        u_max_n: control.u_max_n,
        period_s: 1.0 / loop_.rate_hz,
    };
    let friction_model = raw
        .friction_model
        .as_ref()
        .and_then(|m| validate_model(&mut v, file, m, loop_.rate_hz));
    let (trace, telemetry, summary) = validate_outputs(&mut v, &raw);
    let realtime = tribo_rt::realtime::RealtimeConfig::validate(&mut v, "realtime", &raw.realtime);
    let (faults, paths) = validate_faults(&mut v, &raw);
    let swap = validate_swap(&mut v, &raw.swap, loop_.rate_hz, &faults.state_dir);
    let limits = validate_limits(&mut v, &raw.limits, &control);
    let security = validate_security(&mut v, file, &raw, friction_model.as_ref());
    v.finish(DaemonConfig {
        file: file.to_owned(),
        instance,
        loop_,
        realtime,
        plant,
        control,
        friction_model,
        trace,
        telemetry,
        summary,
        swap,
        limits,
        faults,
        paths,
        security,
    })
}

/// A timeout in milliseconds: at least 1, at most a day.
fn timeout(v: &mut Validator, key: &str, value: u64) {
    if value == 0 || value > MAX_TIMEOUT_MS {
        v.problem(
            key,
            format!("must be in [1, {MAX_TIMEOUT_MS}] (a day), got {value}"),
        );
    }
}

fn validate_loop(v: &mut Validator, l: &RawLoop) -> LoopConfig {
    let rate_hz = v.in_range("loop.rate_hz", l.rate_hz, 1.0, 100_000.0);
    let age_ms = v.positive("loop.max_sensor_age_ms", l.max_sensor_age_ms);
    timeout(v, "loop.startup_timeout_ms", l.startup_timeout_ms);
    timeout(v, "loop.sensor_timeout_ms", l.sensor_timeout_ms);
    if let Some(d) = l.duration_s {
        v.positive("loop.duration_s", d);
    }
    if let Some(offset) = l.phase_lock_offset_us {
        v.in_range(
            "loop.phase_lock_offset_us",
            offset,
            0.0,
            1e6 / rate_hz.max(1.0),
        );
        if l.mode != LoopMode::Realtime {
            v.problem(
                "loop.phase_lock_offset_us",
                "only applies to mode = \"realtime\"",
            );
        }
        if l.release == ReleasedBy::Sample {
            v.problem(
                "loop.phase_lock_offset_us",
                "phase locking moves a timer's releases; with release = \"sample\" the sample releases each tick",
            );
        }
    }
    if l.release == ReleasedBy::Sample && l.mode != LoopMode::Realtime {
        v.problem("loop.release", "only applies to mode = \"realtime\"");
    }
    let margin_us = v.in_range(
        "loop.spin_margin_us",
        l.spin_margin_us,
        0.0,
        1e6 / rate_hz.max(1.0),
    );
    LoopConfig {
        mode: l.mode,
        rate_hz,
        max_sensor_age_ns: (age_ms * 1e6) as u64,
        startup_timeout_ms: l.startup_timeout_ms,
        sensor_timeout_ms: l.sensor_timeout_ms,
        exit_on_end_of_run: l.exit_on_end_of_run,
        overrun: l.overrun,
        duration_s: l.duration_s,
        phase_lock_offset_ns: l.phase_lock_offset_us.map(|us| (us * 1e3) as i64),
        wait: l.wait,
        release: l.release,
        spin_margin_ns: (margin_us * 1e3) as u64,
    }
}

fn validate_model(
    v: &mut Validator,
    file: &Path,
    m: &RawModel,
    rate_hz: f64,
) -> Option<ModelConfig> {
    // Below the period: the loop must keep its rate whatever the host does. The default
    // leaves most of the period to the rest of the tick.
    let period_us = 1e6 / rate_hz;
    let host_budget_us = match m.host_budget_us {
        Some(b) => v.in_range("friction_model.host_budget_us", b, 1.0, 0.9 * period_us),
        None => 0.3 * period_us,
    };
    let params_toml = match toml::to_string(&m.params) {
        Ok(s) => s,
        Err(e) => {
            v.problem("friction_model.params", e.to_string());
            String::new()
        }
    };
    if let Some(pin) = &m.sha256
        && !(pin.len() == 64 && pin.chars().all(|c| c.is_ascii_hexdigit()))
    {
        v.problem(
            "friction_model.sha256",
            format!("must be 64 hex digits, got {pin:?}"),
        );
    }
    match resolve_plugin(file, &m.plugin, &m.search_dirs) {
        Ok(plugin) => Some(ModelConfig {
            plugin,
            params_toml,
            sha256: m.sha256.clone(),
            isolation: m.isolation,
            host_budget_ns: (host_budget_us * 1e3) as u64,
        }),
        Err(message) => {
            v.problem("friction_model.plugin", message);
            None
        }
    }
}

/// `[trace]`, `[telemetry]` and `[summary]`.
fn validate_outputs(v: &mut Validator, raw: &Raw) -> (TraceConfig, TelemetryConfig, SummaryConfig) {
    if raw.trace.queue_rows < 16 {
        v.problem(
            "trace.queue_rows",
            format!("must be >= 16, got {}", raw.trace.queue_rows),
        );
    }
    // Bounded by the loop's rate only when that rate is itself valid: a bad
    // `loop.rate_hz` is one problem, reported once.
    let loop_rate = raw.loop_.rate_hz;
    let loop_rate_valid = (1.0..=100_000.0).contains(&loop_rate);
    let telemetry = raw.telemetry.rate_hz;
    if !(telemetry.is_finite() && telemetry >= 0.0 && (!loop_rate_valid || telemetry <= loop_rate))
    {
        v.problem(
            "telemetry.rate_hz",
            format!(
                "must be in [0, loop.rate_hz = {loop_rate}] (0: no telemetry), got {telemetry}"
            ),
        );
    }
    if raw.trace.weights_every_ticks == 0 {
        v.problem("trace.weights_every_ticks", "must be >= 1");
    }
    let window_s = v.positive("summary.window_s", raw.summary.window_s);
    (
        TraceConfig {
            path: raw.trace.path.clone(),
            queue_rows: raw.trace.queue_rows,
            weights_path: raw.trace.weights_path.clone(),
            weights_every_ticks: raw.trace.weights_every_ticks.max(1),
        },
        TelemetryConfig { rate_hz: telemetry },
        SummaryConfig {
            window_s,
            json_path: raw.summary.json_path.clone(),
            stats_path: raw.summary.stats_path.clone(),
        },
    )
}

/// `[security]`: the directories plugins may come from.
fn validate_security(
    v: &mut Validator,
    file: &Path,
    raw: &Raw,
    model: Option<&ModelConfig>,
) -> crate::policy::PluginPolicy {
    let base = file.parent().unwrap_or(Path::new("."));
    let plugin_dirs: Vec<PathBuf> = match &raw.security.plugin_dirs {
        Some(dirs) => {
            for d in dirs {
                if !base.join(d).is_dir() {
                    v.problem(
                        "security.plugin_dirs",
                        format!("{} is not a directory", base.join(d).display()),
                    );
                }
            }
            dirs.iter().map(|d| base.join(d)).collect()
        }
        // Without the key: where the config looks for plugins, the directory of the
        // configured plugin, and the tribod binary's.
        None => raw
            .friction_model
            .iter()
            .flat_map(|m| m.search_dirs.iter().map(|d| base.join(d)))
            .chain(model.and_then(|m| m.plugin.parent()).map(Path::to_owned))
            .chain(
                std::env::current_exe()
                    .ok()
                    .and_then(|e| e.parent().map(Path::to_owned)),
            )
            .collect(),
    };
    crate::policy::PluginPolicy::new(&plugin_dirs)
}

/// `[faults]` and `[paths]`, whose relative directories are inside the state directory.
fn validate_faults(v: &mut Validator, raw: &Raw) -> (FaultConfig, PathsConfig) {
    let state_dir = own_dir_at(
        v,
        "faults.state_dir",
        raw.faults.state_dir.as_ref(),
        default_state_dir,
    );
    let in_state = |given: &Option<PathBuf>, default: &str| {
        let path = given.clone().unwrap_or_else(|| PathBuf::from(default));
        if path.is_absolute() {
            path
        } else {
            state_dir.join(path)
        }
    };
    let paths = PathsConfig {
        models: in_state(&raw.paths.models, "models"),
        traces: in_state(&raw.paths.traces, "traces"),
    };
    let faults = FaultConfig {
        max_belt_speed_m_per_s: v.positive(
            "faults.max_belt_speed_m_per_s",
            raw.faults.max_belt_speed_m_per_s,
        ),
        sensor_recovery: raw.faults.sensor_recovery,
        loop_stall: std::time::Duration::from_millis(raw.faults.loop_stall_ms),
        state_dir,
    };
    (faults, paths)
}

impl DaemonConfig {
    /// The directories of `[paths]`, made where missing (see [`crate::files`]).
    pub fn dirs(&self) -> Result<crate::files::Dirs, crate::files::FileError> {
        crate::files::Dirs::open(&self.paths.models, &self.paths.traces)
    }
}

/// The directory at `key`: the one `given`, else the `default`; a problem unless it is a
/// directory of this user's own ([`crate::policy::own_dir`]). Empty when there is none.
fn own_dir_at(
    v: &mut Validator,
    key: &str,
    given: Option<&PathBuf>,
    default: impl FnOnce() -> Result<PathBuf, String>,
) -> PathBuf {
    let dir = match given.cloned().map_or_else(default, Ok) {
        Ok(dir) => dir,
        Err(why) => {
            v.problem(key, why);
            return PathBuf::new();
        }
    };
    if !dir.is_dir() {
        v.problem(key, format!("{} is not a directory", dir.display()));
    } else if let Err(why) = crate::policy::own_dir(&dir) {
        v.problem(key, why.to_string());
    }
    dir
}

/// The default staging directory: systemd's `RuntimeDirectory=` when set, else the user's
/// runtime directory's `tribod` (`$XDG_RUNTIME_DIR`), else `stage` in the state
/// directory; the last two made, private, where missing.
fn default_stage_dir(state_dir: &Path) -> Result<PathBuf, String> {
    if let Some(dir) = first_of("RUNTIME_DIRECTORY") {
        return Ok(dir);
    }
    let dir = match absolute_var("XDG_RUNTIME_DIR") {
        Some(runtime) => runtime.join("tribod"),
        None if state_dir.as_os_str().is_empty() => {
            return Err("no state directory to put it in: set it".into());
        }
        None => state_dir.join("stage"),
    };
    made_private(dir)
}

/// The default state directory: systemd's `StateDirectory=` when set, else the user's own
/// (`$XDG_STATE_HOME/tribod`, or `~/.local/state/tribod`), made, private, where missing.
/// Never a directory every user of the machine shares: another user could make it first.
fn default_state_dir() -> Result<PathBuf, String> {
    if let Some(dir) = first_of("STATE_DIRECTORY") {
        return Ok(dir);
    }
    let base = absolute_var("XDG_STATE_HOME")
        .or_else(|| absolute_var("HOME").map(|home| home.join(".local/state")))
        .ok_or("no STATE_DIRECTORY, XDG_STATE_HOME or HOME to put it in: set it")?;
    made_private(base.join("tribod"))
}

/// `dir`, made (mode 0700, parents too) where missing.
fn made_private(dir: PathBuf) -> Result<PathBuf, String> {
    use std::os::unix::fs::DirBuilderExt;
    if !dir.exists() {
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(&dir)
            .map_err(|e| format!("cannot make {}: {e}", dir.display()))?;
    }
    Ok(dir)
}

/// The environment variable `var` as a path, when it is set to an absolute one.
fn absolute_var(var: &str) -> Option<PathBuf> {
    std::env::var_os(var)
        .map(PathBuf::from)
        .filter(|p| p.is_absolute())
}

/// The first directory of the list in the environment variable `var`, when set.
fn first_of(var: &str) -> Option<PathBuf> {
    std::env::var_os(var).and_then(|dirs| {
        std::env::split_paths(&dirs)
            .next()
            .filter(|d| !d.as_os_str().is_empty())
    })
}

/// The largest `[swap] budget_us`, 10 s.
const MAX_BUDGET_US: f64 = 1e7;

fn validate_swap(v: &mut Validator, raw: &RawSwap, rate_hz: f64, state_dir: &Path) -> SwapConfig {
    let period_us = 1e6 / rate_hz.max(1.0);
    if raw.slew_ticks == 0 {
        v.problem("swap.slew_ticks", "must be >= 1 (1 means no slew)");
    }
    let probation_ms = v.non_negative("swap.probation_ms", raw.probation_ms);
    let budget_us = match raw.budget_us {
        // Up to 10 s: a budget past the period tolerates late ticks and refuses only a
        // model that hangs (what a host whose scheduler stalls for 100 ms and more needs).
        Some(b) => v.in_range("swap.budget_us", b, 0.1, MAX_BUDGET_US),
        None => 0.2 * period_us,
    };
    if raw.state_buffer_kib == 0 || raw.state_buffer_kib > 65_536 {
        v.problem(
            "swap.state_buffer_kib",
            format!("must be in [1, 65536], got {}", raw.state_buffer_kib),
        );
    }
    let stage_dir = own_dir_at(v, "swap.stage_dir", raw.stage_dir.as_ref(), || {
        default_stage_dir(state_dir)
    });
    SwapConfig {
        stage_dir,
        slew_ticks: raw.slew_ticks.max(1),
        probation_ticks: (probation_ms * 1e-3 * rate_hz).round() as u64,
        budget_ns: (budget_us * 1e3) as u64,
        activation_timeout_ms: raw.activation_timeout_ms,
        state_buffer_bytes: raw.state_buffer_kib.saturating_mul(1024),
        trial_step: std::time::Duration::from_millis(raw.trial_step_ms),
    }
}

fn validate_limits(v: &mut Validator, raw: &RawLimits, control: &ControlParams) -> Limits {
    let limits = Limits {
        x_ref_m: raw.x_ref_m,
        kp_n_per_m: raw.kp_n_per_m,
        kd_n_s_per_m: raw.kd_n_s_per_m,
        u_max_n: raw.u_max_n,
    };
    let mut sound = true;
    for (key, _, [lo, hi]) in limits.bounds(control) {
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            sound = false;
            v.problem(
                &format!("limits.{key}"),
                format!("must be [low, high] with finite low <= high, got [{lo}, {hi}]"),
            );
        }
    }
    if limits.kp_n_per_m[0] < 0.0 || limits.kd_n_s_per_m[0] < 0.0 || limits.u_max_n[0] <= 0.0 {
        v.problem(
            "limits",
            "gains must stay >= 0 and u_max_n > 0: the low bounds of kp_n_per_m and kd_n_s_per_m must be >= 0, that of u_max_n > 0",
        );
    }
    if sound {
        for (key, value, [lo, hi]) in limits.bounds(control) {
            // A value already refused on its own is not reported twice.
            let refused = match key {
                "u_max_n" => value <= 0.0,
                "kp_n_per_m" | "kd_n_s_per_m" => value < 0.0,
                _ => false,
            };
            if value.is_finite() && !refused && !(lo <= value && value <= hi) {
                v.problem(
                    &format!("control.{key}"),
                    format!("{value} is outside [limits] {key} = [{lo}, {hi}]"),
                );
            }
        }
    }
    limits
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(src: &str) -> Result<DaemonConfig, ConfigError> {
        DaemonConfig::from_str(Path::new("/nonexistent/tribod.toml"), src)
    }

    #[test]
    fn empty_config_is_pd_at_the_method_defaults() {
        let c = load("").unwrap();
        assert_eq!(c.control.law, Law::Pd);
        assert_eq!(c.control.kd_n_s_per_m, 10.7);
        assert!(c.friction_model.is_none());
    }

    #[test]
    fn release_by_the_sample_is_realtime_and_not_phase_locked() {
        let c =
            load("[loop]\nmode = \"realtime\"\nrelease = \"sample\"\nwait = \"spin\"\n").unwrap();
        assert_eq!(c.loop_.release, ReleasedBy::Sample);
        assert_eq!(c.loop_.spin_margin_ns, 50_000);
        let keys = |src: &str| -> Vec<String> {
            load(src)
                .unwrap_err()
                .problems
                .into_iter()
                .map(|p| p.key)
                .collect()
        };
        assert_eq!(keys("[loop]\nrelease = \"sample\"\n"), ["loop.release"]);
        assert_eq!(
            keys(
                "[loop]\nmode = \"realtime\"\nrelease = \"sample\"\nphase_lock_offset_us = 200.0\n"
            ),
            ["loop.phase_lock_offset_us"]
        );
        assert_eq!(
            keys("[loop]\nmode = \"realtime\"\nrelease = \"sample\"\nspin_margin_us = 2000.0\n"),
            ["loop.spin_margin_us"]
        );
        assert_eq!(keys("[loop]\nrelease = \"later\"\n"), ["loop.release"]);
    }

    #[test]
    fn every_problem_is_reported_with_key_and_line() {
        let err =
            load("[loop]\nrate_hz = 0\n[control]\nkp_n_per_m = nan\n[plant]\nmass_kg = -0.6\n")
                .unwrap_err();
        let keys: Vec<_> = err
            .problems
            .iter()
            .map(|p| (p.key.as_str(), p.line))
            .collect();
        assert_eq!(
            keys,
            [
                ("loop.rate_hz", Some(2)),
                ("control.kp_n_per_m", Some(4)),
                ("plant.mass_kg", Some(6))
            ]
        );
    }

    #[test]
    fn missing_plugin_names_the_key_and_where_it_looked() {
        let err = load("[friction_model]\nplugin = \"libnope.so\"\n").unwrap_err();
        let p = &err.problems[0];
        assert_eq!(p.key, "friction_model.plugin");
        assert_eq!(p.line, Some(2));
        assert!(
            p.message.contains("libnope.so not found in"),
            "{}",
            p.message
        );
    }

    #[test]
    fn a_huge_state_buffer_or_timeout_is_refused_not_overflowed() {
        let err = load(
            "[swap]\nstate_buffer_kib = 9223372036854775807\nactivation_timeout_ms = 9223372036854775807\n[loop]\nstartup_timeout_ms = 9223372036854775807\n",
        )
        .unwrap_err();
        let keys: Vec<_> = err.problems.iter().map(|p| p.key.as_str()).collect();
        for key in [
            "swap.state_buffer_kib",
            "swap.activation_timeout_ms",
            "loop.startup_timeout_ms",
        ] {
            assert!(keys.contains(&key), "{key} not refused: {err}");
        }
    }

    #[test]
    fn unknown_keys_are_refused() {
        let err = load("[control]\nkp = 1.0\n").unwrap_err();
        assert_eq!(err.problems[0].key, "control.kp");
        assert_eq!(err.problems[0].line, Some(2));
    }
}
