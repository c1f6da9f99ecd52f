//! Where the build put the C plugin's shared objects (`coulomb.c`, compiled by `build.rs`
//! against `plugins/api/include/tribo_plugin.h`). Nothing of this crate is Rust but these
//! paths: the libraries are C from their first byte to their last.

#![forbid(unsafe_code)]

/// The Coulomb model in C: a plugin that passes the conformance suite.
pub const LIBRARY: &str = env!("TRIBO_C_PLUGIN");

/// The same with `reset` left NULL in its descriptor: refused at load.
pub const NULL_RESET: &str = env!("TRIBO_C_PLUGIN_NULL_RESET");

/// The same with a name that claims 2^40 bytes: refused at load.
pub const LONG_NAME: &str = env!("TRIBO_C_PLUGIN_LONG_NAME");
