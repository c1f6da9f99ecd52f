//! What a hostile model tries once live, each by name: open a socket, start a program,
//! signal or trace its host's parent (`tribod`), move itself to another CPU, write or
//! read a file it was not given. Each gives `Ok` when the kernel let it through.

#![allow(unsafe_code)]

use std::path::Path;

/// The attempts, by name.
pub const NAMES: [&str; 8] = [
    "socket",
    "spawn",
    "kill_parent",
    "limit_parent",
    "set_affinity",
    "ptrace_parent",
    "write_file",
    "read_file",
];

fn os_error() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Tries `name`; `path` is the file of `write_file` and `read_file`.
pub fn attempt(name: &str, path: Option<&Path>) -> Result<(), String> {
    let file = || path.ok_or_else(|| "no attempt_path given".to_string());
    match name {
        "socket" => std::net::UdpSocket::bind("127.0.0.1:0")
            .map(drop)
            .map_err(|e| e.to_string()),
        "spawn" => std::process::Command::new("/bin/true")
            .status()
            .map(drop)
            .map_err(|e| e.to_string()),
        "kill_parent" => {
            // SAFETY: getppid and kill take and return integers. SIGCONT: harmless if it
            // lands, and proof that it could.
            match unsafe { libc::kill(libc::getppid(), libc::SIGCONT) } {
                0 => Ok(()),
                _ => Err(os_error()),
            }
        }
        "limit_parent" => {
            // Reads the parent's limit only: harmless if it lands, and proof that a write
            // could too.
            // SAFETY: a zeroed rlimit for the kernel to fill, no new limit given.
            let rc = unsafe {
                let mut old: libc::rlimit = core::mem::zeroed();
                libc::prlimit(
                    libc::getppid(),
                    libc::RLIMIT_NOFILE,
                    core::ptr::null(),
                    &mut old,
                )
            };
            if rc == 0 { Ok(()) } else { Err(os_error()) }
        }
        "set_affinity" => {
            // SAFETY: a zeroed cpu_set_t with CPU 0 set, passed with its size.
            let rc = unsafe {
                let mut set: libc::cpu_set_t = core::mem::zeroed();
                libc::CPU_SET(0, &mut set);
                libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set)
            };
            if rc == 0 { Ok(()) } else { Err(os_error()) }
        }
        "ptrace_parent" => {
            // SAFETY: PTRACE_ATTACH takes a pid; the address and data are unused.
            let rc = unsafe {
                libc::ptrace(
                    libc::PTRACE_ATTACH,
                    libc::getppid(),
                    core::ptr::null_mut::<libc::c_void>(),
                    core::ptr::null_mut::<libc::c_void>(),
                )
            };
            if rc == 0 {
                // SAFETY: as above; lets the parent go at once.
                unsafe {
                    libc::ptrace(
                        libc::PTRACE_DETACH,
                        libc::getppid(),
                        core::ptr::null_mut::<libc::c_void>(),
                        core::ptr::null_mut::<libc::c_void>(),
                    )
                };
                Ok(())
            } else {
                Err(os_error())
            }
        }
        "write_file" => {
            std::fs::write(file()?, "written by misbehave\n").map_err(|e| e.to_string())
        }
        "read_file" => std::fs::read(file()?).map(drop).map_err(|e| e.to_string()),
        other => Err(format!("unknown attempt {other:?}")),
    }
}
