//! A test library whose constructor ends the process with status 7 the moment it is
//! mapped: a host that `dlopen`ed it in its own process would vanish without a word.
//! The pre-flight maps it in a child, and refuses it naming the constructor and status.

// `#[no_mangle]` and `#[link_section]` count as unsafe code, so this crate cannot forbid it.

unsafe extern "C" {
    fn _exit(status: i32) -> !;
}

extern "C" fn leave() {
    // SAFETY: `_exit` ends the process at once; it has no preconditions.
    unsafe { _exit(7) }
}

/// Run by the dynamic loader when the library is mapped.
#[used]
#[unsafe(link_section = ".init_array")]
static CONSTRUCTOR: extern "C" fn() = leave;

/// It would be a plugin, were it ever to get this far.
#[unsafe(no_mangle)]
pub extern "C" fn tribo_plugin_entry() -> *const u8 {
    core::ptr::null()
}
