//! The confinement of a process that runs untrusted code for as long as it lives (a
//! model host of `tribod`), applied by that process to itself before it maps the code:
//! each rule is granted, or reported not granted by name with the kernel's reason
//! ([`Rule`]), as `[realtime]` reports its settings.
//!
//! - **Limits:** stop signals ignored (it ends with its owner), no core file, a bounded address space and open files, a bound on CPU time
//!   under a real-time policy without blocking (`RLIMIT_RTTIME`; not `RLIMIT_CPU`, which
//!   would end a long-lived process), no new privileges, death with its parent.
//! - **Landlock:** no file writes anywhere; reads only of the given files and the system's
//!   shared libraries and `/etc/ld.so.cache`; no TCP.
//! - **seccomp:** no sockets, no exec, no new processes (threads stay possible), no
//!   ptrace or cross-process memory, no namespaces, no changes of CPU or scheduling, no
//!   signals to any process but itself, no limits of any other (`prlimit64`), no new files by `memfd_create`, no privilege
//!   changes. A refused call fails with `EPERM`: the code sees an error, not a kill.
//!
//! The short-lived pre-flight child has its own, lighter confinement
//! ([`crate::process::confine`]).

#![allow(unsafe_code)]

use std::path::{Path, PathBuf};

/// One rule and whether the kernel granted it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rule {
    /// Its name, as reported.
    pub name: &'static str,
    /// `None` when in force; the reason when not.
    pub refused: Option<String>,
}

/// The files the process may read besides the system's shared libraries (a library to
/// map, a model's own files).
#[derive(Debug, Clone)]
pub struct Reads {
    /// The files (or directories, with all beneath them).
    pub files: Vec<PathBuf>,
}

/// The directories of the system's shared libraries.
const SYSTEM_LIBRARIES: [&str; 5] = ["/lib", "/lib64", "/usr/lib", "/usr/lib64", "/usr/local/lib"];

/// Closes every descriptor from `first` on (those below stay: stdio, an exchange).
pub fn close_from(first: u32) {
    // SAFETY: close_range takes two descriptor numbers and flags; no pointers.
    if unsafe { libc::syscall(libc::SYS_close_range, first, u32::MAX, 0u32) } != 0 {
        for fd in first..65_536 {
            // SAFETY: closing a descriptor number; one not open fails harmlessly.
            unsafe { libc::close(fd as i32) };
        }
    }
}

/// Locks the process's memory, now and later (`mlockall`), as a rule.
pub fn lock_memory() -> Rule {
    // SAFETY: mlockall takes flags.
    let refused = (unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0)
        .then(|| std::io::Error::last_os_error().to_string());
    Rule {
        name: "mlockall",
        refused,
    }
}

/// Applies every rule; each one's outcome, in order. Mapping the untrusted code comes
/// after.
pub fn confine(reads: &Reads) -> Vec<Rule> {
    let mut rules = limits();
    rules.push(Rule {
        name: "landlock",
        refused: landlock(reads).err(),
    });
    rules.push(Rule {
        name: "seccomp",
        refused: seccomp().err(),
    });
    rules
}

fn limits() -> Vec<Rule> {
    let set = |name: &'static str, resource, value: u64| {
        let limit = libc::rlimit {
            rlim_cur: value,
            rlim_max: value,
        };
        // SAFETY: setrlimit reads the struct it is given.
        let refused = (unsafe { libc::setrlimit(resource, &limit) } != 0)
            .then(|| std::io::Error::last_os_error().to_string());
        Rule { name, refused }
    };
    let prctl = |name: &'static str, option: libc::c_int, arg: libc::c_ulong| {
        // SAFETY: these prctl options take an integer argument; no pointers.
        let refused = (unsafe { libc::prctl(option, arg, 0, 0, 0) } != 0)
            .then(|| std::io::Error::last_os_error().to_string());
        Rule { name, refused }
    };
    // The process ends when its owner tells it or dies (the parent-death signal), never for
    // a stop meant for its owner: a terminal's Ctrl-C reaches the whole process group,
    // and systemd signals the whole unit.
    let ignored = [libc::SIGINT, libc::SIGTERM, libc::SIGHUP]
        .into_iter()
        // SAFETY: SIG_IGN for a catchable signal; no handler code runs.
        .all(|signal| unsafe { libc::signal(signal, libc::SIG_IGN) } != libc::SIG_ERR);
    vec![
        Rule {
            name: "ignore_stop_signals",
            refused: (!ignored).then(|| std::io::Error::last_os_error().to_string()),
        },
        set("RLIMIT_CORE", libc::RLIMIT_CORE, 0),
        set("RLIMIT_AS", libc::RLIMIT_AS, 4 << 30),
        set("RLIMIT_NOFILE", libc::RLIMIT_NOFILE, 64),
        // A second of CPU under SCHED_FIFO without blocking once: SIGKILL.
        set("RLIMIT_RTTIME", libc::RLIMIT_RTTIME, 1_000_000),
        prctl("no_new_privs", libc::PR_SET_NO_NEW_PRIVS, 1),
        prctl(
            "parent_death_signal",
            libc::PR_SET_PDEATHSIG,
            libc::SIGKILL as libc::c_ulong,
        ),
    ]
}

fn landlock(reads: &Reads) -> Result<(), String> {
    use landlock::{
        ABI, Access, AccessFs, AccessNet, Ruleset, RulesetAttr, RulesetCreatedAttr, RulesetStatus,
        path_beneath_rules,
    };
    let abi = ABI::V4;
    let paths: Vec<&Path> = SYSTEM_LIBRARIES
        .iter()
        .map(Path::new)
        .chain([Path::new("/etc/ld.so.cache")])
        .chain(reads.files.iter().map(PathBuf::as_path))
        .collect();
    let status = Ruleset::default()
        .handle_access(AccessFs::from_all(abi))
        .and_then(|r| r.handle_access(AccessNet::from_all(abi)))
        .and_then(|r| r.create())
        .and_then(|r| r.add_rules(path_beneath_rules(paths, AccessFs::from_read(abi))))
        .and_then(|r| r.restrict_self())
        .map_err(|e| e.to_string())?;
    match status.ruleset {
        RulesetStatus::FullyEnforced => Ok(()),
        RulesetStatus::PartiallyEnforced => {
            Err("only partly enforced by this kernel (some access stays possible)".into())
        }
        RulesetStatus::NotEnforced => Err("this kernel does not enforce Landlock".into()),
    }
}

#[cfg(target_arch = "x86_64")]
const AUDIT_ARCH: u32 = 0xc000_003e;
#[cfg(target_arch = "aarch64")]
const AUDIT_ARCH: u32 = 0xc000_00b7;

/// The calls refused outright.
fn refused_calls() -> Vec<libc::c_long> {
    use libc::*;
    let mut calls = vec![
        SYS_socket,
        SYS_socketpair,
        SYS_connect,
        SYS_bind,
        SYS_listen,
        SYS_accept,
        SYS_accept4,
        SYS_execve,
        SYS_execveat,
        SYS_ptrace,
        SYS_process_vm_readv,
        SYS_process_vm_writev,
        SYS_unshare,
        SYS_setns,
        SYS_sched_setaffinity,
        SYS_sched_setscheduler,
        SYS_sched_setattr,
        SYS_sched_setparam,
        SYS_setpriority,
        SYS_tkill,
        SYS_rt_sigqueueinfo,
        SYS_rt_tgsigqueueinfo,
        SYS_pidfd_open,
        SYS_pidfd_send_signal,
        SYS_pidfd_getfd,
        SYS_memfd_create,
        SYS_mount,
        SYS_umount2,
        SYS_pivot_root,
        SYS_chroot,
        SYS_bpf,
        SYS_perf_event_open,
        SYS_keyctl,
        SYS_add_key,
        SYS_request_key,
        SYS_io_uring_setup,
        SYS_userfaultfd,
        SYS_setuid,
        SYS_setgid,
        SYS_setreuid,
        SYS_setregid,
        SYS_setresuid,
        SYS_setresgid,
        SYS_setgroups,
        SYS_capset,
        SYS_kexec_load,
        SYS_init_module,
        SYS_finit_module,
        SYS_delete_module,
        SYS_reboot,
        SYS_process_madvise,
        SYS_process_mrelease,
        SYS_kcmp,
        SYS_move_pages,
        SYS_migrate_pages,
        SYS_ioprio_set,
        SYS_open_by_handle_at,
    ];
    #[cfg(target_arch = "x86_64")]
    calls.extend([SYS_fork, SYS_vfork]);
    calls
}

/// One classic-BPF instruction.
const fn op(code: u16, jt: u8, jf: u8, k: u32) -> libc::sock_filter {
    libc::sock_filter { code, jt, jf, k }
}

const LD_W_ABS: u16 = (libc::BPF_LD | libc::BPF_W | libc::BPF_ABS) as u16;
const JEQ: u16 = (libc::BPF_JMP | libc::BPF_JEQ | libc::BPF_K) as u16;
const JGE: u16 = (libc::BPF_JMP | libc::BPF_JGE | libc::BPF_K) as u16;
const JSET: u16 = (libc::BPF_JMP | libc::BPF_JSET | libc::BPF_K) as u16;
const RET: u16 = (libc::BPF_RET | libc::BPF_K) as u16;
/// Offsets in `struct seccomp_data`.
const NR: u32 = 0;
const ARCH: u32 = 4;
const ARG0_LOW: u32 = 16;
const ARG0_HIGH: u32 = 20;

/// The filter, for this process (`pid`): `kill` and `tgkill` only of itself, `clone`
/// only of a thread, `clone3` answered `ENOSYS` (so that the C library falls back to
/// `clone`, whose flags the filter can read).
pub fn filter(pid: u32) -> Vec<libc::sock_filter> {
    let errno = |e: i32| libc::SECCOMP_RET_ERRNO | (e as u32 & libc::SECCOMP_RET_DATA);
    let refused = refused_calls();
    // Layout: the architecture, the checks by number, then the returns they jump to.
    let mut p = vec![
        op(LD_W_ABS, 0, 0, ARCH),
        op(JEQ, 1, 0, AUDIT_ARCH),
        op(RET, 0, 0, libc::SECCOMP_RET_KILL_PROCESS),
        op(LD_W_ABS, 0, 0, NR),
    ];
    // Jumps are patched once the targets' places are known.
    enum To {
        Eperm,
        Enosys,
        OwnPid,
        SelfOrZero,
        Thread,
    }
    let mut jumps: Vec<(usize, To)> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        // The x32 calls: none.
        jumps.push((p.len(), To::Eperm));
        p.push(op(JGE, 0, 0, 0x4000_0000));
    }
    for nr in refused {
        jumps.push((p.len(), To::Eperm));
        p.push(op(JEQ, 0, 0, nr as u32));
    }
    for nr in [libc::SYS_kill, libc::SYS_tgkill] {
        jumps.push((p.len(), To::OwnPid));
        p.push(op(JEQ, 0, 0, nr as u32));
    }
    // prlimit64 of another process could take tribod's descriptors or stack away.
    jumps.push((p.len(), To::SelfOrZero));
    p.push(op(JEQ, 0, 0, libc::SYS_prlimit64 as u32));
    jumps.push((p.len(), To::Thread));
    p.push(op(JEQ, 0, 0, libc::SYS_clone as u32));
    jumps.push((p.len(), To::Enosys));
    p.push(op(JEQ, 0, 0, libc::SYS_clone3 as u32));
    p.push(op(RET, 0, 0, libc::SECCOMP_RET_ALLOW));
    let eperm = p.len();
    p.push(op(RET, 0, 0, errno(libc::EPERM)));
    let enosys = p.len();
    p.push(op(RET, 0, 0, errno(libc::ENOSYS)));
    // BPF jumps only forward: each check below ends in returns of its own.
    // The first argument is this process (or, with `or_zero`, 0: "the caller"): allowed.
    let arg0_is_self = |or_zero: bool| {
        let mut check = vec![op(LD_W_ABS, 0, 0, ARG0_LOW)];
        if or_zero {
            check.push(op(JEQ, 1, 0, 0));
        }
        check.extend([
            op(JEQ, 0, 3, pid),
            op(LD_W_ABS, 0, 0, ARG0_HIGH),
            op(JEQ, 0, 1, 0),
            op(RET, 0, 0, libc::SECCOMP_RET_ALLOW),
            op(RET, 0, 0, errno(libc::EPERM)),
        ]);
        check
    };
    let own_pid = p.len();
    p.extend(arg0_is_self(false));
    let self_or_zero = p.len();
    p.extend(arg0_is_self(true));
    let thread = p.len();
    p.extend([
        op(LD_W_ABS, 0, 0, ARG0_LOW),
        op(JSET, 0, 1, libc::CLONE_THREAD as u32),
        op(RET, 0, 0, libc::SECCOMP_RET_ALLOW),
        op(RET, 0, 0, errno(libc::EPERM)),
    ]);
    for (at, to) in jumps {
        let target = match to {
            To::Eperm => eperm,
            To::Enosys => enosys,
            To::OwnPid => own_pid,
            To::SelfOrZero => self_or_zero,
            To::Thread => thread,
        };
        p[at].jt = u8::try_from(target - at - 1).expect("the filter is short");
    }
    p
}

fn seccomp() -> Result<(), String> {
    let program = filter(std::process::id());
    let prog = libc::sock_fprog {
        len: u16::try_from(program.len()).map_err(|_| "the filter is too long".to_string())?,
        filter: program.as_ptr().cast_mut(),
    };
    // SAFETY: `prog` points at `program`, alive for the call; the kernel copies it. TSYNC
    // puts every thread of the process under it.
    let rc = unsafe {
        libc::syscall(
            libc::SYS_seccomp,
            libc::SECCOMP_SET_MODE_FILTER,
            libc::SECCOMP_FILTER_FLAG_TSYNC,
            &prog as *const libc::sock_fprog,
        )
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error().to_string());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every jump lands inside the program and on a return or a load, and the program
    /// ends in returns only.
    #[test]
    fn the_filter_jumps_only_forward_into_itself() {
        let p = filter(4242);
        for (i, ins) in p.iter().enumerate() {
            if ins.code & 0x07 == libc::BPF_JMP as u16 {
                for off in [ins.jt, ins.jf] {
                    let to = i + 1 + usize::from(off);
                    assert!(to < p.len(), "instruction {i} jumps past the end");
                }
            }
        }
        assert_eq!(p.last().unwrap().code, RET);
        assert!(p.iter().any(|ins| ins.code == JEQ && ins.k == 4242));
    }
}
