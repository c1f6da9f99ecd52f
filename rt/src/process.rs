//! What a process does about the untrusted code it runs: a short-lived child confined to
//! run it ([`confine`]: no core dump, bounded CPU time, address space and open files, none
//! of the parent's descriptors, death with its parent), an end at once when that code
//! holds a thread ([`exit_now`]), and a word on stderr when that code ends the process
//! through `exit` ([`warn_on_exit`]); and what a process that holds secrets does against
//! the other processes of its user ([`forbid_dumping`]).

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

/// Forbids this process and its children every write to the file system from now on
/// (Landlock: creating, writing, truncating, renaming and removing files, anywhere),
/// whatever its user may write. Descriptors open already (the pipes to a parent) keep
/// working. `Ok(None)` when in force; `Ok(Some(why))` when this kernel cannot enforce it
/// (the caller says so by name); `Err` when asking failed.
pub fn forbid_writes() -> Result<Option<String>, String> {
    use landlock::{ABI, AccessFs, Ruleset, RulesetAttr, RulesetStatus};
    let status = Ruleset::default()
        .handle_access(AccessFs::from_write(ABI::V4))
        .and_then(|r| r.create())
        .and_then(|r| r.restrict_self())
        .map_err(|e| format!("Landlock: {e}"))?;
    Ok(match status.ruleset {
        RulesetStatus::FullyEnforced => None,
        RulesetStatus::PartiallyEnforced => Some(
            "Landlock is only partly enforced by this kernel: some writes stay possible".into(),
        ),
        RulesetStatus::NotEnforced => {
            Some("this kernel does not enforce Landlock: writes stay possible".into())
        }
    })
}

/// Makes this process non-dumpable (`PR_SET_DUMPABLE` 0), for one that holds secrets: its
/// `/proc/<pid>` files (`mem`, `environ`, `maps`, its descriptors) become root's, and
/// neither `ptrace` nor `process_vm_readv` by another process of the same user reaches its
/// memory; no core file is written of it. Call it before the first secret is read.
pub fn forbid_dumping() -> Result<(), String> {
    // SAFETY: PR_SET_DUMPABLE takes an integer; no pointers.
    if unsafe { libc::prctl(libc::PR_SET_DUMPABLE, 0 as libc::c_ulong) } != 0 {
        return Err(format!(
            "PR_SET_DUMPABLE: {}",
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
        // Under systemd, at the journal's error priority.
        let prefix = if crate::logging::to_journal() {
            crate::logging::ERROR_PREFIX
        } else {
            ""
        };
        for part in [prefix, message] {
            // SAFETY: writes a static buffer to fd 2; no allocation, no lock (an exit
            // handler may run while another thread holds any of them).
            unsafe { libc::write(2, part.as_ptr().cast(), part.len()) };
        }
    }
    if EXIT_ARMED.load(Ordering::Relaxed) {
        Line::new()
            .text("exit in_untrusted ")
            .decimal(i64::from(in_untrusted()))
            .commit();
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

/// Where the evidence of this process's end goes: a descriptor opened before any of it can
/// be needed (an exit or signal handler may not open files), -1 until then.
static EVIDENCE_FD: std::sync::atomic::AtomicI32 = std::sync::atomic::AtomicI32::new(-1);
/// Tells whether the calling thread is inside untrusted code; set once.
static IN_UNTRUSTED: OnceLock<fn() -> bool> = OnceLock::new();

/// The signals a fault of code raises, and `abort`'s; each is recorded before it ends the
/// process.
pub const FATAL: [libc::c_int; 5] = [
    libc::SIGSEGV,
    libc::SIGBUS,
    libc::SIGILL,
    libc::SIGFPE,
    libc::SIGABRT,
];

/// The handlers these replaced (Rust's own stack-overflow handler, for SIGSEGV and SIGBUS),
/// called after the record is written, so that their behaviour is kept.
static PREVIOUS: [std::sync::atomic::AtomicUsize; 4] =
    [const { std::sync::atomic::AtomicUsize::new(0) }; 4];

/// From now on, how this process ends is written to `file` (at offset 0, replacing what
/// was there, then `fsync`ed) by whatever ends it, as one line of text that
/// [`Evidence::parse`] reads back at the next start:
///
/// - a fault signal (SIGSEGV, SIGBUS, SIGILL, SIGFPE) or SIGABRT: the signal, its `si_code` (positive:
///   raised by the kernel for an instruction that faulted; zero or negative: sent by a
///   process, `kill` or `tgkill`), the sender's pid, the fault address and the program
///   counter of the instruction, and whether the thread was inside untrusted code
///   (`in_untrusted`, which must be async-signal-safe). The handler runs on the thread's
///   alternate signal stack, writes with `write(2)` and `fsync(2)` only, then lets the
///   signal end the process as it would have: a fault re-executes and faults again under
///   the previous handler or the default action, a sent signal is raised again;
/// - `exit(3)` while [`warn_on_exit`] is armed: whether the calling thread was inside
///   untrusted code.
///
/// The caller keeps `file` open for the life of the process (it is leaked here).
pub fn record_ends(file: std::fs::File, in_untrusted: fn() -> bool) -> Result<(), String> {
    use std::os::fd::IntoRawFd;
    let _ = IN_UNTRUSTED.set(in_untrusted);
    let old = EVIDENCE_FD.swap(file.into_raw_fd(), Ordering::SeqCst);
    if old >= 0 {
        // SAFETY: the descriptor this module owned, replaced above.
        unsafe { libc::close(old) };
        return Ok(());
    }
    for (signal, previous) in FATAL.iter().zip(&PREVIOUS) {
        // SAFETY: a zeroed sigaction is valid; the handler is async-signal-safe (it reads
        // statics, formats into a stack buffer and calls write, fsync, sigaction, raise).
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_fatal as *const () as usize;
            action.sa_flags = libc::SA_SIGINFO | libc::SA_ONSTACK;
            libc::sigemptyset(&mut action.sa_mask);
            let mut old: libc::sigaction = std::mem::zeroed();
            if libc::sigaction(*signal, &action, &mut old) != 0 {
                return Err(format!(
                    "cannot handle signal {signal}: {}",
                    std::io::Error::last_os_error()
                ));
            }
            if old.sa_flags & libc::SA_SIGINFO != 0
                && old.sa_sigaction != libc::SIG_DFL
                && old.sa_sigaction != libc::SIG_IGN
            {
                previous.store(old.sa_sigaction, Ordering::SeqCst);
            }
        }
    }
    Ok(())
}

/// A fixed-size line buffer for the handlers: no allocation.
struct Line {
    buf: [u8; 192],
    len: usize,
}

impl Line {
    fn new() -> Self {
        Self {
            buf: [0; 192],
            len: 0,
        }
    }
    fn text(&mut self, s: &str) -> &mut Self {
        for &b in s.as_bytes() {
            if self.len < self.buf.len() {
                self.buf[self.len] = b;
                self.len += 1;
            }
        }
        self
    }
    fn decimal(&mut self, v: i64) -> &mut Self {
        if v < 0 {
            self.text("-");
        }
        let mut digits = [0u8; 20];
        let mut n = v.unsigned_abs();
        let mut i = digits.len();
        loop {
            i -= 1;
            digits[i] = b'0' + (n % 10) as u8;
            n /= 10;
            if n == 0 {
                break;
            }
        }
        let s = core::str::from_utf8(&digits[i..]).unwrap_or("?");
        self.text(s)
    }
    fn hex(&mut self, v: u64) -> &mut Self {
        self.text("0x");
        let mut started = false;
        for shift in (0..16).rev() {
            let nibble = ((v >> (shift * 4)) & 0xf) as u8;
            if nibble != 0 || started || shift == 0 {
                started = true;
                let c = [b"0123456789abcdef"[nibble as usize]];
                self.text(core::str::from_utf8(&c).unwrap_or("?"));
            }
        }
        self
    }
    /// Replaces the evidence file's contents with this line, durably.
    fn commit(&mut self) {
        self.text("\n");
        let fd = EVIDENCE_FD.load(Ordering::SeqCst);
        if fd < 0 {
            return;
        }
        // SAFETY: writes our own stack buffer to a descriptor this module owns; ftruncate,
        // pwrite and fsync are async-signal-safe.
        unsafe {
            libc::ftruncate(fd, 0);
            libc::pwrite(fd, self.buf.as_ptr().cast(), self.len, 0);
            libc::fsync(fd);
        }
    }
}

fn in_untrusted() -> bool {
    IN_UNTRUSTED.get().is_some_and(|f| f())
}

/// The program counter of the interrupted instruction, from the signal's context.
///
/// # Safety
/// `context` is the `ucontext_t` the kernel passed to an SA_SIGINFO handler.
unsafe fn program_counter(context: *mut libc::c_void) -> u64 {
    if context.is_null() {
        return 0;
    }
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: per the caller, a valid ucontext_t.
        let uc = unsafe { &*context.cast::<libc::ucontext_t>() };
        uc.uc_mcontext.gregs[libc::REG_RIP as usize] as u64
    }
    #[cfg(target_arch = "aarch64")]
    {
        // SAFETY: per the caller, a valid ucontext_t.
        let uc = unsafe { &*context.cast::<libc::ucontext_t>() };
        uc.uc_mcontext.pc
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        0
    }
}

extern "C" fn on_fatal(
    signal: libc::c_int,
    info: *mut libc::siginfo_t,
    context: *mut libc::c_void,
) {
    // SAFETY: the kernel passes a valid siginfo_t and ucontext_t to an SA_SIGINFO handler.
    let (code, sender, address, pc) = unsafe {
        let info = &*info;
        let sender = if info.si_code <= 0 { info.si_pid() } else { 0 };
        (
            info.si_code,
            sender,
            info.si_addr() as u64,
            program_counter(context),
        )
    };
    Line::new()
        .text("signal ")
        .decimal(signal.into())
        .text(" code ")
        .decimal(code.into())
        .text(" sender ")
        .decimal(sender.into())
        .text(" addr ")
        .hex(address)
        .text(" pc ")
        .hex(pc)
        .text(" in_untrusted ")
        .decimal(i64::from(in_untrusted()))
        .commit();
    let slot = FATAL.iter().position(|s| *s == signal).unwrap_or(0);
    let previous = PREVIOUS[slot].load(Ordering::SeqCst);
    if code > 0 && previous != 0 {
        // A fault: the previous handler decides (Rust's reports a stack overflow, else
        // restores the default action and returns, and the instruction faults again).
        // SAFETY: `previous` is the SA_SIGINFO handler that was installed before ours.
        let previous: extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void) =
            unsafe { std::mem::transmute(previous) };
        previous(signal, info, context);
        return;
    }
    // SAFETY: restoring the default action and raising the signal again (blocked until
    // this handler returns) are async-signal-safe; the process then ends by `signal`.
    unsafe {
        libc::signal(signal, libc::SIG_DFL);
        if code <= 0 {
            libc::raise(signal);
        }
    }
}

/// How the previous process ended, as its handlers recorded it ([`record_ends`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Evidence {
    /// A fault signal.
    Signal {
        /// The signal number.
        signal: i32,
        /// `si_code`: positive when the kernel raised it for a faulting instruction.
        code: i32,
        /// The sending process, for a sent signal (0 when the kernel raised it).
        sender: i32,
        /// The fault address.
        address: u64,
        /// The program counter of the interrupted instruction.
        pc: u64,
        /// The thread was inside untrusted code.
        in_untrusted: bool,
    },
    /// `exit(3)` while the process was not expecting to end.
    Exit {
        /// The calling thread was inside untrusted code.
        in_untrusted: bool,
    },
}

impl Evidence {
    /// Reads one line of [`record_ends`]'s; `None` when it is not one (an empty file).
    pub fn parse(line: &str) -> Option<Self> {
        let words: Vec<&str> = line.split_whitespace().collect();
        let field = |name: &str| {
            words
                .iter()
                .position(|w| *w == name)
                .and_then(|i| words.get(i + 1))
                .copied()
        };
        let number = |name: &str| field(name)?.parse::<i64>().ok();
        let hex = |name: &str| u64::from_str_radix(field(name)?.strip_prefix("0x")?, 16).ok();
        let in_untrusted = number("in_untrusted")? != 0;
        match *words.first()? {
            "signal" => Some(Self::Signal {
                signal: i32::try_from(number("signal")?).ok()?,
                code: i32::try_from(number("code")?).ok()?,
                sender: i32::try_from(number("sender")?).ok()?,
                address: hex("addr")?,
                pc: hex("pc")?,
                in_untrusted,
            }),
            "exit" => Some(Self::Exit { in_untrusted }),
            _ => None,
        }
    }

    /// True for a signal the kernel raised for an instruction that faulted.
    pub fn is_fault(&self) -> bool {
        matches!(self, Self::Signal { code, .. } if *code > 0)
    }
}

/// The name of a signal number (`SIGSEGV`), for messages.
pub fn signal_name(signal: i32) -> String {
    match signal {
        libc::SIGSEGV => "SIGSEGV".into(),
        libc::SIGBUS => "SIGBUS".into(),
        libc::SIGILL => "SIGILL".into(),
        libc::SIGFPE => "SIGFPE".into(),
        libc::SIGKILL => "SIGKILL".into(),
        libc::SIGTERM => "SIGTERM".into(),
        libc::SIGABRT => "SIGABRT".into(),
        other => format!("signal {other}"),
    }
}

/// A child process held by a pidfd: its end learnt from the kernel exactly, and a signal
/// that can never reach another process that reused its pid.
#[derive(Debug)]
pub struct Pidfd {
    pid: u32,
    fd: std::os::fd::OwnedFd,
}

/// How a child ended, as `waitid` says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChildEnd {
    /// `si_code`: `CLD_EXITED`, `CLD_KILLED` or `CLD_DUMPED`.
    pub code: i32,
    /// The exit status, or the signal.
    pub status: i32,
}

impl ChildEnd {
    /// True for an exit (with any status); false for a signal.
    pub fn exited(&self) -> bool {
        self.code == libc::CLD_EXITED
    }
}

impl std::fmt::Display for ChildEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.code {
            libc::CLD_EXITED => write!(f, "exited with status {}", self.status),
            libc::CLD_DUMPED => write!(
                f,
                "was killed by {} (core dumped)",
                signal_name(self.status)
            ),
            _ => write!(f, "was killed by {}", signal_name(self.status)),
        }
    }
}

impl Pidfd {
    /// A pidfd of `pid`, an unreaped child of this process (so that its pid cannot have
    /// been reused): only [`Pidfd::wait`] may reap it from now on.
    pub fn open(pid: u32) -> std::io::Result<Self> {
        use std::os::fd::FromRawFd;
        // SAFETY: pidfd_open takes a pid and flags; returns a new descriptor or -1.
        let fd = unsafe { libc::syscall(libc::SYS_pidfd_open, pid as libc::pid_t, 0) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: a new descriptor, owned from here on.
        let fd = unsafe { std::os::fd::OwnedFd::from_raw_fd(fd as i32) };
        Ok(Self { pid, fd })
    }

    /// The child's pid.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Blocks until the child ends and reaps it.
    pub fn wait(&self) -> std::io::Result<ChildEnd> {
        use std::os::fd::AsRawFd;
        loop {
            // SAFETY: a zeroed siginfo_t is valid for waitid to fill.
            let mut info: libc::siginfo_t = unsafe { core::mem::zeroed() };
            // SAFETY: waitid(P_PIDFD) on our pidfd, `info` writable.
            let rc = unsafe {
                libc::waitid(
                    libc::P_PIDFD,
                    self.fd.as_raw_fd() as libc::id_t,
                    &mut info,
                    libc::WEXITED,
                )
            };
            if rc == 0 {
                return Ok(ChildEnd {
                    code: info.si_code,
                    // SAFETY: waitid filled a SIGCHLD siginfo, whose si_status is set.
                    status: unsafe { info.si_status() },
                });
            }
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() != Some(libc::EINTR) {
                return Err(e);
            }
        }
    }

    /// Sends SIGKILL to the child (never to a process that took its pid after it).
    pub fn kill(&self) -> std::io::Result<()> {
        use std::os::fd::AsRawFd;
        // SAFETY: pidfd_send_signal on our pidfd with a null info.
        let rc = unsafe {
            libc::syscall(
                libc::SYS_pidfd_send_signal,
                self.fd.as_raw_fd(),
                libc::SIGKILL,
                core::ptr::null::<libc::siginfo_t>(),
                0u32,
            )
        };
        if rc != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }
}

/// Makes `fd` the child's descriptor `target` (it must not be one of the child's stdio)
/// when `command` spawns; the parent's copy stays close-on-exec.
pub fn hand_over_fd(command: &mut std::process::Command, fd: i32, target: i32) {
    use std::os::unix::process::CommandExt;
    // SAFETY: between fork and exec only dup2 or fcntl, both async-signal-safe; dup2 gives
    // a copy without close-on-exec, and fcntl clears it on a descriptor already in place.
    unsafe {
        command.pre_exec(move || {
            let rc = if fd == target {
                libc::fcntl(target, libc::F_SETFD, 0)
            } else {
                libc::dup2(fd, target)
            };
            if rc < 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
}

/// Moves process `pid` to `cpu` (if given), under SCHED_FIFO at `fifo_priority` with
/// `SCHED_RESET_ON_FORK` (if given) or else at nice 1, one step below a loop at the default
/// nice 0 (a larger step would let a busy neighbour starve it; where the kernel refuses
/// to raise one that runs at a higher nice, it stays there, below the loop still); the
/// first setting the
/// kernel refuses, by name.
pub fn place(pid: u32, cpu: Option<usize>, fifo_priority: Option<i32>) -> Result<(), String> {
    let pid = pid as libc::pid_t;
    if let Some(cpu) = cpu {
        // SAFETY: a zeroed cpu_set_t with one CPU set, passed with its size.
        let rc = unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(pid, size_of::<libc::cpu_set_t>(), &set)
        };
        if rc != 0 {
            return Err(format!(
                "sched_setaffinity to CPU {cpu}: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    let (what, rc) = match fifo_priority {
        Some(priority) => {
            let param = libc::sched_param {
                sched_priority: priority,
            };
            // SAFETY: sched_setscheduler reads `param`.
            let rc = unsafe {
                libc::sched_setscheduler(pid, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param)
            };
            ("SCHED_FIFO", rc)
        }
        None => {
            // SAFETY: getpriority and setpriority take integers (errno tells a nice of -1
            // from an error; a failed read leaves the nice alone).
            let rc = unsafe {
                *libc::__errno_location() = 0;
                let nice = libc::getpriority(libc::PRIO_PROCESS, pid as libc::id_t);
                let known = *libc::__errno_location() == 0;
                let rc = libc::setpriority(libc::PRIO_PROCESS, pid as libc::id_t, 1);
                // Refused a raise from a higher nice (no RLIMIT_NICE for it): still below.
                if rc != 0 && known && nice > 1 { 0 } else { rc }
            };
            ("nice 1", rc)
        }
    };
    if rc != 0 {
        return Err(format!("{what}: {}", std::io::Error::last_os_error()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_handlers_line_reads_back() {
        let mut line = Line::new();
        line.text("signal ")
            .decimal(11)
            .text(" code ")
            .decimal(-6)
            .text(" sender ")
            .decimal(4242)
            .text(" addr ")
            .hex(0x10)
            .text(" pc ")
            .hex(0x7f12_3456_789a)
            .text(" in_untrusted ")
            .decimal(1);
        let text = core::str::from_utf8(&line.buf[..line.len]).unwrap();
        assert_eq!(
            text,
            "signal 11 code -6 sender 4242 addr 0x10 pc 0x7f123456789a in_untrusted 1"
        );
        let evidence = Evidence::parse(text).unwrap();
        assert_eq!(
            evidence,
            Evidence::Signal {
                signal: 11,
                code: -6,
                sender: 4242,
                address: 0x10,
                pc: 0x7f12_3456_789a,
                in_untrusted: true
            }
        );
        assert!(!evidence.is_fault());
        assert_eq!(
            Evidence::parse("exit in_untrusted 0"),
            Some(Evidence::Exit {
                in_untrusted: false
            })
        );
        assert_eq!(Evidence::parse(""), None);
        assert_eq!(Evidence::parse("signal 11 code"), None);
    }
}
