//! The C ABI itself: every type that crosses the boundary between `tribod` and a plugin.
//!
//! Only `#[repr(C)]` structs of plain numbers, byte pointers with lengths and `extern "C"`
//! function pointers cross it. A plugin exports one symbol, [`ENTRY_SYMBOL`], a function
//! returning a pointer to a static [`PluginDescriptor`]. The host reads
//! [`PluginDescriptor::abi_version`] (the first field) before anything else, then compares
//! the recorded struct sizes with its own.

use core::ffi::c_void;

/// Version of this ABI. Bump it on any change of a type in this module.
pub const ABI_VERSION: u32 = 2;

/// Name of the entry function every plugin exports (`tribo_plugin_entry`).
pub const ENTRY_SYMBOL: &str = "tribo_plugin_entry";

/// Signature of the entry function.
pub type EntryFn = unsafe extern "C" fn() -> *const PluginDescriptor;

/// Status codes returned by the plugin's functions.
pub mod status {
    /// Success.
    pub const OK: i32 = 0;
    /// The call failed; the instance's error text says why.
    pub const ERROR: i32 = 1;
    /// The model panicked. The instance is poisoned: every later call returns `PANICKED`.
    pub const PANICKED: i32 = 2;
    /// The host's buffer is too small; the needed length was written.
    pub const BUFFER_TOO_SMALL: i32 = 3;
    /// A null pointer or invalid argument was passed.
    pub const INVALID_ARGUMENT: i32 = 4;
}

/// Bits of [`PluginDescriptor::flags`].
pub mod model_flags {
    /// The model is passive: its estimate never feeds energy in (`F(v) * v >= 0`).
    pub const PASSIVE: u32 = 1 << 0;
    /// The model adapts on-line (its output depends on the tick history).
    pub const ADAPTIVE: u32 = 1 << 1;
    /// The law depends on the controller's gains or reference in [`ModelContext`]: when
    /// they change the host re-creates the instance with the new context and hands the
    /// state over.
    ///
    /// [`ModelContext`]: super::ModelContext
    pub const USES_GAINS: u32 = 1 << 2;
}

/// Bits of [`TickInput::flags`]: what the host asks of the model on this tick.
pub mod tick_flags {
    /// Hold adaptation: return the estimate and leave what was learnt as it is (an
    /// adaptive model's weights and memory; its signal filters may run on). Set while an
    /// operator has frozen adaptation (`triboctl model adapt off`).
    pub const HOLD_ADAPTATION: u32 = 1 << 0;
}

/// The longest descriptor string (`name`, `version`, `state_format`) a host reads, bytes:
/// a longer one is refused before a byte of it is touched.
pub const MAX_DESCRIPTOR_STRING: usize = 4096;

/// A borrowed UTF-8 string: pointer and length, no terminator.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct StrRef {
    /// First byte.
    pub ptr: *const u8,
    /// Length in bytes.
    pub len: usize,
}

impl StrRef {
    /// Refers to a static string.
    pub const fn from_static(s: &'static str) -> Self {
        Self {
            ptr: s.as_ptr(),
            len: s.len(),
        }
    }
}

/// Plant and controller constants a model may use, handed to `create`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelContext {
    /// Block mass, kg.
    pub mass_kg: f64,
    /// Spring stiffness, N/m.
    pub stiffness_n_per_m: f64,
    /// Normal load on the contact, N.
    pub normal_force_n: f64,
    /// Nominal belt speed, m/s.
    pub belt_speed_m_per_s: f64,
    /// Proportional gain, N/m.
    pub kp_n_per_m: f64,
    /// Derivative gain, N s/m.
    pub kd_n_s_per_m: f64,
    /// Position reference, m.
    pub x_ref_m: f64,
    /// Actuator limit, N.
    pub u_max_n: f64,
    /// Nominal control period, s.
    pub period_s: f64,
}

/// What the model sees each tick.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickInput {
    /// Time since the start of the run, s.
    pub time_s: f64,
    /// The real period since the previous tick, s.
    pub period_s: f64,
    /// Relative slip velocity `v_r = v0 - x'`, m/s.
    pub slip_velocity_m_per_s: f64,
    /// Measured position, m.
    pub position_m: f64,
    /// Measured velocity, m/s.
    pub velocity_m_per_s: f64,
    /// Tracking error `e = x - x_ref`, m.
    pub error_m: f64,
    /// Error rate `e'`, m/s.
    pub error_rate_m_per_s: f64,
    /// Force-sensor reading, N; NaN when there is none.
    pub measured_friction_n: f64,
    /// The actuator force the host commanded on the previous tick, N, as sent (after the
    /// clamp, a swap's bumpless offset or a PD-only fallback): the force that acted over
    /// the period that just ended. NaN on the first tick and after a tick the host did not
    /// control.
    pub previous_force_n: f64,
    /// [`tick_flags`] bits.
    pub flags: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// What the model returns each tick.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickOutput {
    /// Friction estimate `F_hat(v_r)`, N, acting on the block along the belt's relative motion.
    pub friction_n: f64,
    /// Model-defined flags. The host reads none of them today: write zero.
    pub flags: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// `create(params, params_len, context, out_instance, err, err_cap, err_len) -> status`.
/// `params` is a TOML table as UTF-8 text. On failure the error text is written to `err`
/// (truncated to `err_cap`) and its full length to `err_len`. On success `err` may hold
/// warnings for the operator (one per line; `err_len` 0 when there are none).
pub type CreateFn = unsafe extern "C" fn(
    params: *const u8,
    params_len: usize,
    context: *const ModelContext,
    out_instance: *mut *mut c_void,
    err: *mut u8,
    err_cap: usize,
    err_len: *mut usize,
) -> i32;

/// `destroy(instance)`: frees the instance. Never called twice.
pub type DestroyFn = unsafe extern "C" fn(instance: *mut c_void);

/// `estimate(instance, input, output) -> status`: one tick. Must not allocate or block.
pub type EstimateFn = unsafe extern "C" fn(
    instance: *mut c_void,
    input: *const TickInput,
    output: *mut TickOutput,
) -> i32;

/// `reset(instance) -> status`: back to the state right after `create`.
pub type ResetFn = unsafe extern "C" fn(instance: *mut c_void) -> i32;

/// `export_state(instance, buf, cap, len) -> status`: writes the state's bytes; with a
/// buffer that is too small returns `BUFFER_TOO_SMALL` and the needed length in `len`.
pub type ExportStateFn =
    unsafe extern "C" fn(instance: *mut c_void, buf: *mut u8, cap: usize, len: *mut usize) -> i32;

/// `import_state(instance, buf, len) -> status`: replaces the state with exported bytes.
pub type ImportStateFn =
    unsafe extern "C" fn(instance: *mut c_void, buf: *const u8, len: usize) -> i32;

/// `render_state(state, len, out, cap, out_len) -> status`: writes a document of an
/// exported state as UTF-8 text (for the neuro-fuzzy model, the rulebase file its
/// `rulebase` parameter loads). It needs no instance, so the host may call it on any
/// thread. With a buffer that is too small returns `BUFFER_TOO_SMALL` and the needed
/// length in `out_len`; on `ERROR` the buffer holds the reason (`out_len` its length).
pub type RenderStateFn = unsafe extern "C" fn(
    state: *const u8,
    state_len: usize,
    out: *mut u8,
    cap: usize,
    out_len: *mut usize,
) -> i32;

/// `last_error(instance, buf, cap) -> full length`: the text of the instance's last error.
pub type LastErrorFn =
    unsafe extern "C" fn(instance: *mut c_void, buf: *mut u8, cap: usize) -> usize;

/// `diagnostics(instance, out, cap) -> count`: writes up to `cap` of the model's internal
/// values (for an adaptive model its weights) into `out` and returns how many it has.
/// Real-time safe: no allocation. Returns 0 for a model without such values.
pub type DiagnosticsFn =
    unsafe extern "C" fn(instance: *mut c_void, out: *mut f64, cap: usize) -> usize;

/// The static table a plugin's entry function points to.
#[repr(C)]
#[derive(Debug)]
pub struct PluginDescriptor {
    /// Must be [`ABI_VERSION`]. Always the first field.
    pub abi_version: u32,
    /// `size_of::<PluginDescriptor>()` as the plugin was built.
    pub descriptor_size: u32,
    /// `size_of::<ModelContext>()` as the plugin was built.
    pub context_size: u32,
    /// `size_of::<TickInput>()` as the plugin was built.
    pub input_size: u32,
    /// `size_of::<TickOutput>()` as the plugin was built.
    pub output_size: u32,
    /// [`model_flags`] bits.
    pub flags: u32,
    /// Model name, for example `stribeck`.
    pub name: StrRef,
    /// Model version, for example the crate version.
    pub version: StrRef,
    /// Name and version of the exported state's format; two instances can hand state
    /// over only when these are equal.
    pub state_format: StrRef,
    /// See [`CreateFn`]; null (`None`) is refused at load.
    pub create: Option<CreateFn>,
    /// See [`DestroyFn`]; null (`None`) is refused at load.
    pub destroy: Option<DestroyFn>,
    /// See [`EstimateFn`]; null (`None`) is refused at load.
    pub estimate: Option<EstimateFn>,
    /// See [`ResetFn`]; null (`None`) is refused at load.
    pub reset: Option<ResetFn>,
    /// See [`ExportStateFn`]; null (`None`) is refused at load.
    pub export_state: Option<ExportStateFn>,
    /// See [`ImportStateFn`]; null (`None`) is refused at load.
    pub import_state: Option<ImportStateFn>,
    /// See [`LastErrorFn`]; null (`None`) is refused at load.
    pub last_error: Option<LastErrorFn>,
    /// See [`DiagnosticsFn`]; null (`None`) is refused at load.
    pub diagnostics: Option<DiagnosticsFn>,
    /// See [`RenderStateFn`]; null (`None`): the model's state has no document.
    pub render_state: Option<RenderStateFn>,
}

// SAFETY: a descriptor is immutable static data; its pointers refer to static strings.
unsafe impl Sync for PluginDescriptor {}

/// Sizes of the exchanged structs as this build sees them, in descriptor order.
pub const fn expected_sizes() -> [(&'static str, u32); 4] {
    [
        ("PluginDescriptor", size_of::<PluginDescriptor>() as u32),
        ("ModelContext", size_of::<ModelContext>() as u32),
        ("TickInput", size_of::<TickInput>() as u32),
        ("TickOutput", size_of::<TickOutput>() as u32),
    ]
}
