//! A test library that exports `tribo_plugin_entry` as a data object, not a function: a
//! host that called it would jump into data. The pre-flight's static checks refuse it.

// `#[no_mangle]` counts as unsafe code, so this crate cannot forbid it.

/// Bytes where the entry function should be (`ud2` instructions, were they ever run).
#[unsafe(no_mangle)]
#[used]
pub static tribo_plugin_entry: [u8; 16] =
    [0x0f, 0x0b, 0x0f, 0x0b, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
