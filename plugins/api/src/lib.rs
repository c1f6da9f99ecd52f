//! The plugin API of tribo: how a friction model plugs into `tribod`.
//!
//! - [`abi`]: the C ABI, the only thing that crosses the library boundary.
//! - [`FrictionModel`]: the safe trait a plugin author implements, and
//!   [`export_friction_model!`] which generates every unsafe shim from it.
//! - `host` (feature `host`): loading and calling a plugin library from the daemon.
//! - [`conformance`]: the suite every friction model must pass, run on a model type
//!   directly or on a loaded library through the ABI.
//!
//! A minimal plugin:
//!
//! ```
//! use tribo_plugin_api::{FrictionModel, abi::{ModelContext, TickInput}};
//!
//! /// Pure viscous friction, F = c v.
//! struct Viscous { c: f64 }
//!
//! impl FrictionModel for Viscous {
//!     const NAME: &'static str = "viscous";
//!     const VERSION: &'static str = "1.0.0";
//!     const STATE_FORMAT: &'static str = "viscous-none/1";
//!     fn create(params: &str, _ctx: &ModelContext) -> Result<Self, String> {
//!         let c = if params.trim().is_empty() { 1.0 } else {
//!             params.trim().strip_prefix("c =").ok_or("expected `c = <number>`")?
//!                 .trim().parse().map_err(|e| format!("c: {e}"))?
//!         };
//!         Ok(Self { c })
//!     }
//!     fn estimate(&mut self, input: &TickInput) -> f64 { self.c * input.slip_velocity_m_per_s }
//!     fn reset(&mut self) {}
//!     fn export_state(&self) -> Vec<u8> { Vec::new() }
//!     fn import_state(&mut self, state: &[u8]) -> Result<(), String> {
//!         if state.is_empty() { Ok(()) } else { Err("viscous has no state".into()) }
//!     }
//! }
//!
//! tribo_plugin_api::export_friction_model!(Viscous);
//! # let ctx = tribo_plugin_api::conformance::default_context();
//! # tribo_plugin_api::conformance::check(|| Viscous::create("", &ctx).unwrap(), true).unwrap();
//! ```

pub mod abi;
#[cfg(feature = "host")]
pub mod calls;
pub mod conformance;
#[cfg(feature = "host")]
pub mod elf;
#[cfg(feature = "host")]
pub mod host;
#[doc(hidden)]
pub mod shim;

pub use abi::{ABI_VERSION, ModelContext, TickInput};

/// A friction model, as a plugin author writes it.
///
/// `estimate` runs on the real-time thread once per control tick: it must not allocate,
/// lock, block or log. Everything else runs off that thread.
pub trait FrictionModel: Send + Sized + 'static {
    /// Model name, for example `stribeck`.
    const NAME: &'static str;
    /// Model version.
    const VERSION: &'static str;
    /// Name and version of the state format of [`FrictionModel::export_state`].
    const STATE_FORMAT: &'static str;
    /// True when the estimate never feeds energy in: `F(v) v >= 0` for every input.
    const PASSIVE: bool = true;
    /// True when the estimate depends on the tick history (on-line adaptation).
    const ADAPTIVE: bool = false;
    /// True when the law depends on the controller's gains or reference (the context's
    /// `kp_n_per_m`, `kd_n_s_per_m`, `x_ref_m`, `u_max_n`); see `model_flags::USES_GAINS`.
    const USES_GAINS: bool = false;
    /// True when [`FrictionModel::render_state`] gives a document of the state (the
    /// descriptor's `render_state` is null otherwise).
    const RENDERS_STATE: bool = false;

    /// Creates the model from its TOML parameter table (as text; may be empty) and the
    /// plant and controller constants. The error names the offending parameter.
    fn create(params: &str, context: &ModelContext) -> Result<Self, String>;
    /// The friction estimate for this tick, N.
    fn estimate(&mut self, input: &TickInput) -> f64;
    /// Back to the state right after `create`.
    fn reset(&mut self);
    /// The state (for example learnt weights) as bytes in [`FrictionModel::STATE_FORMAT`].
    fn export_state(&self) -> Vec<u8>;
    /// Writes the state of [`FrictionModel::export_state`] straight into the host's `buf`:
    /// `Ok(len)`, or `Err(needed)` when `buf` is too short. The hand-over calls it on the
    /// switching tick, so a model whose state may be handed over should implement it
    /// without allocating; the default calls `export_state` and copies.
    fn export_state_into(&self, buf: &mut [u8]) -> Result<usize, usize> {
        let state = self.export_state();
        let out = buf.get_mut(..state.len()).ok_or(state.len())?;
        out.copy_from_slice(&state);
        Ok(state.len())
    }
    /// Replaces the state with bytes from `export_state`, or says why it cannot. Called on
    /// the switching tick of a hand-over: keep it free of allocation where the state fits
    /// the instance (only a refusal's message may allocate).
    fn import_state(&mut self, state: &[u8]) -> Result<(), String>;
    /// Warnings about a configuration that was accepted but looks wrong; reported by the
    /// host when the instance is created.
    fn warnings(&self) -> Vec<String> {
        Vec::new()
    }
    /// Writes internal values (for an adaptive model its weights) into `out`, returns how
    /// many the model has (it may be more than `out.len()`). Runs on the real-time thread:
    /// no allocation.
    fn diagnostics(&self, out: &mut [f64]) -> usize {
        let _ = out;
        0
    }
    /// A document of an exported state as text (for example a rulebase file), or why
    /// these bytes have none. Needs no instance: the host calls it off the real-time
    /// thread, on any thread. Used only when [`FrictionModel::RENDERS_STATE`] is set.
    fn render_state(state: &[u8]) -> Result<String, String> {
        let _ = state;
        Err(format!("the {} model's state has no document", Self::NAME))
    }
}

/// Exports `$model` (a [`FrictionModel`]) as this library's tribo plugin: generates the
/// `tribo_plugin_entry` symbol and its descriptor. Use it once per `cdylib`.
#[macro_export]
macro_rules! export_friction_model {
    ($model:ty) => {
        /// The tribo plugin entry point.
        #[unsafe(no_mangle)]
        pub extern "C" fn tribo_plugin_entry() -> *const $crate::abi::PluginDescriptor {
            static DESCRIPTOR: $crate::abi::PluginDescriptor = $crate::shim::descriptor::<$model>();
            &DESCRIPTOR
        }
    };
}

/// `import_state` for a model without state (whose `export_state` is empty): accepts only
/// the empty state, and names `model` when refusing anything else.
pub fn import_no_state(model: &str, state: &[u8]) -> Result<(), String> {
    if state.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "the {model} model has no state, got {} bytes",
            state.len()
        ))
    }
}

/// The sign function of the friction laws: `sgn(0) = 0`.
pub fn sgn(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}
