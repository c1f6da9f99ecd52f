//! A test plugin whose descriptor claims ABI version 999: the host must refuse it before
//! touching anything else in the descriptor.

// `#[no_mangle]` counts as unsafe code, so this crate cannot forbid it.

use tribo_plugin_api::abi::PluginDescriptor;
use tribo_plugin_api::{FrictionModel, ModelContext, TickInput};

/// A model that is never called.
pub struct Never;

impl FrictionModel for Never {
    const NAME: &'static str = "wrong-abi";
    const VERSION: &'static str = env!("CARGO_PKG_VERSION");
    const STATE_FORMAT: &'static str = "none/1";
    fn create(_params: &str, _context: &ModelContext) -> Result<Self, String> {
        Ok(Self)
    }
    fn estimate(&mut self, _input: &TickInput) -> f64 {
        0.0
    }
    fn reset(&mut self) {}
    fn export_state(&self) -> Vec<u8> {
        Vec::new()
    }
    fn import_state(&mut self, _state: &[u8]) -> Result<(), String> {
        Ok(())
    }
}

static DESCRIPTOR: PluginDescriptor = PluginDescriptor {
    abi_version: 999,
    ..tribo_plugin_api::shim::descriptor::<Never>()
};

/// The entry point, with a descriptor of the wrong version.
#[unsafe(no_mangle)]
pub extern "C" fn tribo_plugin_entry() -> *const PluginDescriptor {
    &DESCRIPTOR
}
