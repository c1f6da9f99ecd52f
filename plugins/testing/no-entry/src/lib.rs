//! A test library that is a valid shared object but no tribo plugin: it exports no
//! `tribo_plugin_entry`.

// `#[no_mangle]` counts as unsafe code, so this crate cannot forbid it.

/// Something else entirely.
#[unsafe(no_mangle)]
pub extern "C" fn not_a_tribo_plugin() -> i32 {
    42
}
