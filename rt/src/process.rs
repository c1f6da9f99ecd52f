//! What a process does about the untrusted code it runs: a short-lived child confined to
//! run it ([`confine`]: no core dump, bounded CPU time, address space and open files, none
//! of the parent's descriptors, death with its parent), an end at once when that code
//! holds a thread ([`exit_now`]), and a word on stderr when that code ends the process
//! through `exit` ([`warn_on_exit`]).

#![allow(unsafe_code)]

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

/// What a confined child may use.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// CPU seconds before the kernel sends SIGXCPU (then SIGKILL).
    pub cpu_s: u64,
    /// Bytes of address space.
    pub address_space_bytes: u64,
    /// Open file descriptors.
    pub open_files: u64,
}

/// Applies `limits` to this process, turns off core dumps, closes every inherited
/// descriptor but stdin, stdout and stderr, and asks the kernel to kill it when its parent
/// dies (so a hung child never outlives the daemon that waits for it).
/// Returns the first setting refused, by name.
pub fn confine(limits: Limits) -> Result<(), String> {
    let set = |what: &str, resource, value: u64| {
        let limit = libc::rlimit {
            rlim_cur: value,
            rlim_max: value,
        };
        // SAFETY: setrlimit reads the struct it is given; no other preconditions.
        if unsafe { libc::setrlimit(resource, &limit) } == 0 {
            Ok(())
        } else {
            Err(format!("{what}: {}", std::io::Error::last_os_error()))
        }
    };
    // Nothing the parent had open reaches the untrusted code (its shared-memory segments,
    // its sockets): every descriptor past stderr is closed.
    // SAFETY: close_range takes two descriptor numbers and flags; no pointers.
    if unsafe { libc::syscall(libc::SYS_close_range, 3u32, u32::MAX, 0u32) } != 0 {
        // A kernel before 5.9: one by one.
        for fd in 3..65_536 {
            // SAFETY: closing a descriptor number; one not open fails harmlessly.
            unsafe { libc::close(fd) };
        }
    }
    set("RLIMIT_CORE", libc::RLIMIT_CORE, 0)?;
    set("RLIMIT_CPU", libc::RLIMIT_CPU, limits.cpu_s)?;
    set("RLIMIT_AS", libc::RLIMIT_AS, limits.address_space_bytes)?;
    set("RLIMIT_NOFILE", libc::RLIMIT_NOFILE, limits.open_files)?;
    // SAFETY: PR_SET_PDEATHSIG takes a signal number; no pointers.
    if unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) } != 0 {
        return Err(format!(
            "PR_SET_PDEATHSIG: {}",
            std::io::Error::last_os_error()
        ));
    }
    Ok(())
}

/// Ends this process at once with `code`: no destructors, no `atexit` handlers, no
/// flushing. For a process whose other thread is stuck inside foreign code that may hold
/// any lock an orderly exit would need.
pub fn exit_now(code: i32) -> ! {
    // SAFETY: `_exit` takes a status and does not return; no other preconditions.
    unsafe { libc::_exit(code) }
}

static EXIT_ARMED: AtomicBool = AtomicBool::new(false);
static EXIT_MESSAGE: OnceLock<&'static str> = OnceLock::new();

extern "C" fn on_exit() {
    if EXIT_ARMED.load(Ordering::Relaxed)
        && let Some(message) = EXIT_MESSAGE.get()
    {
        // SAFETY: writes a static buffer to fd 2; no allocation, no lock (an exit handler
        // may run while another thread holds any of them).
        unsafe { libc::write(2, message.as_ptr().cast(), message.len()) };
    }
}

/// From now until [`expect_exit`], an end of this process through `exit(3)` (a library
/// that calls it, say, even with status 0) first writes `message` to stderr: otherwise it
/// would vanish without a word. The first call registers the handler and fixes the
/// message.
pub fn warn_on_exit(message: &'static str) {
    if EXIT_MESSAGE.set(message).is_ok() {
        // SAFETY: registers a handler that only reads statics and writes to fd 2.
        unsafe { libc::atexit(on_exit) };
    }
    EXIT_ARMED.store(true, Ordering::Relaxed);
}

/// The process may now end through `exit` without [`warn_on_exit`]'s message.
pub fn expect_exit() {
    EXIT_ARMED.store(false, Ordering::Relaxed);
}
