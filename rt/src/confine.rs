//! Limits for a short-lived child that runs untrusted code (the plugin pre-flight): no
//! core dump, bounded CPU time, address space and open files, none of the parent's
//! descriptors, and death with its parent.

#![allow(unsafe_code)]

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
