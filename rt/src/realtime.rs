//! Real-time setup shared by `tribod` and `tribo-plant`: scheduling policy and priority,
//! CPU affinity, locked memory with a prefaulted stack, timer slack, and holding
//! `/dev/cpu_dma_latency`; plus the host facts that matter for latency (`--doctor`).
//!
//! Every setting reports whether it was granted. With `require_rt = true` a setting that
//! was not granted is an error: a rig never runs silently without what it asked for.

#![allow(unsafe_code)]

use std::fs::File;
use std::io::Write;

use serde::{Deserialize, Serialize};

use crate::config::Validator;

/// Scheduling policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Policy {
    /// SCHED_OTHER: the default time-sharing policy (priority ignored).
    Other,
    /// SCHED_FIFO.
    Fifo,
    /// SCHED_RR.
    Rr,
}

/// The `[realtime]` section as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawRealtime {
    policy: Policy,
    priority: i32,
    cpu: Option<usize>,
    lock_memory: bool,
    stack_prefault_kib: usize,
    timer_slack_ns: Option<u64>,
    cpu_dma_latency_us: Option<i32>,
    require_rt: bool,
}

impl Default for RawRealtime {
    fn default() -> Self {
        Self {
            policy: Policy::Other,
            priority: 0,
            cpu: None,
            lock_memory: false,
            stack_prefault_kib: 256,
            timer_slack_ns: None,
            cpu_dma_latency_us: None,
            require_rt: false,
        }
    }
}

/// A validated real-time request.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RealtimeConfig {
    /// Policy of the loop thread.
    pub policy: Policy,
    /// Priority (1..99 for FIFO and RR).
    pub priority: i32,
    /// The CPU the loop thread is pinned to.
    pub cpu: Option<usize>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE).
    pub lock_memory: bool,
    /// Stack to prefault after locking, bytes.
    pub stack_prefault_bytes: usize,
    /// Timer slack of the loop thread, ns.
    pub timer_slack_ns: Option<u64>,
    /// Value held in /dev/cpu_dma_latency, us.
    pub cpu_dma_latency_us: Option<i32>,
    /// Refuse to start when any setting is not granted.
    pub require_rt: bool,
}

impl RealtimeConfig {
    /// Validates the raw section; `section` is its TOML name (`realtime`).
    pub fn validate(v: &mut Validator, section: &str, raw: &RawRealtime) -> Self {
        if raw.policy != Policy::Other {
            v.in_range(&format!("{section}.priority"), raw.priority, 1, 99);
        }
        if raw.stack_prefault_kib > 64 * 1024 {
            v.problem(
                &format!("{section}.stack_prefault_kib"),
                "must be <= 65536 (64 MiB)",
            );
        }
        if let Some(us) = raw.cpu_dma_latency_us {
            v.in_range(&format!("{section}.cpu_dma_latency_us"), us, 0, 1_000_000);
        }
        Self {
            policy: raw.policy,
            priority: raw.priority,
            cpu: raw.cpu,
            lock_memory: raw.lock_memory,
            stack_prefault_bytes: raw.stack_prefault_kib * 1024,
            timer_slack_ns: raw.timer_slack_ns,
            cpu_dma_latency_us: raw.cpu_dma_latency_us,
            require_rt: raw.require_rt,
        }
    }

    /// True when nothing beyond the defaults is asked for.
    pub fn is_default(&self) -> bool {
        self.policy == Policy::Other
            && self.cpu.is_none()
            && !self.lock_memory
            && self.timer_slack_ns.is_none()
            && self.cpu_dma_latency_us.is_none()
    }
}

/// One setting and whether it was granted.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Granted {
    /// Setting name.
    pub setting: &'static str,
    /// What was asked for.
    pub requested: String,
    /// `None` when granted, else why not.
    pub refused: Option<String>,
}

/// Holds what must stay held while the loop runs (the cpu_dma_latency file).
#[derive(Debug, Default)]
pub struct Guard {
    _dma_latency: Option<File>,
}

/// A setting was not granted and `require_rt` is set.
#[derive(Debug, Clone, thiserror::Error)]
#[error("real-time settings not granted and require_rt = true: {}", .0.iter().map(|g| format!("{} {} ({})", g.setting, g.requested, g.refused.as_deref().unwrap_or(""))).collect::<Vec<_>>().join("; "))]
pub struct NotGranted(pub Vec<Granted>);

fn errno() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Touches `bytes` of stack so that, with memory locked, the loop never page-faults on it.
#[inline(never)]
fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 64 * 1024;
    fn touch(left: usize) {
        let mut page = [0u8; CHUNK];
        std::hint::black_box(&mut page);
        if left > CHUNK {
            touch(left - CHUNK);
        }
    }
    touch(bytes);
}

/// Applies `request` to the calling thread (and, for memory locking, the process).
/// Returns what was granted; with `require_rt` any refusal is an error.
pub fn apply(request: &RealtimeConfig) -> Result<(Guard, Vec<Granted>), NotGranted> {
    let mut report = Vec::new();
    let mut guard = Guard::default();
    let mut record = |setting: &'static str, requested: String, result: Result<(), String>| {
        report.push(Granted {
            setting,
            requested,
            refused: result.err(),
        })
    };

    // The process's CPUs, remembered before this thread narrows its own.
    let _ = process_cpus();
    if let Some(cpu) = request.cpu {
        let result = if cpu >= libc::CPU_SETSIZE as usize {
            Err(format!("CPU {cpu} is beyond CPU_SETSIZE"))
        } else {
            // SAFETY: a zeroed cpu_set_t is valid; CPU_SET stays within it (checked above);
            // sched_setaffinity reads exactly size_of::<cpu_set_t>() bytes.
            let rc = unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_SET(cpu, &mut set);
                libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set)
            };
            if rc == 0 { Ok(()) } else { Err(errno()) }
        };
        record("cpu affinity", format!("CPU {cpu}"), result);
    }
    if request.policy != Policy::Other {
        let policy = match request.policy {
            Policy::Fifo => libc::SCHED_FIFO,
            Policy::Rr => libc::SCHED_RR,
            Policy::Other => libc::SCHED_OTHER,
        };
        let param = libc::sched_param {
            sched_priority: request.priority,
        };
        // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
        let rc = unsafe { libc::sched_setscheduler(0, policy, &param) };
        record(
            "scheduling",
            format!("{:?} priority {}", request.policy, request.priority),
            if rc == 0 { Ok(()) } else { Err(errno()) },
        );
    }
    if request.lock_memory {
        // SAFETY: mlockall has no memory-safety preconditions.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        let result = if rc == 0 {
            prefault_stack(request.stack_prefault_bytes);
            Ok(())
        } else {
            Err(errno())
        };
        record(
            "memory lock",
            format!(
                "mlockall, {} KiB stack prefaulted",
                request.stack_prefault_bytes / 1024
            ),
            result,
        );
    }
    if let Some(ns) = request.timer_slack_ns {
        // SAFETY: PR_SET_TIMERSLACK takes an unsigned long value and no pointers.
        let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) };
        record(
            "timer slack",
            format!("{ns} ns"),
            if rc == 0 { Ok(()) } else { Err(errno()) },
        );
    }
    if let Some(us) = request.cpu_dma_latency_us {
        let result = File::options()
            .write(true)
            .open("/dev/cpu_dma_latency")
            .and_then(|mut f| {
                f.write_all(&us.to_ne_bytes())?;
                Ok(f)
            })
            .map(|f| guard._dma_latency = Some(f))
            .map_err(|e| e.to_string());
        record(
            "cpu_dma_latency",
            format!("{us} us (held while running)"),
            result,
        );
    }

    let refused: Vec<Granted> = report
        .iter()
        .filter(|g| g.refused.is_some())
        .cloned()
        .collect();
    if request.require_rt && !refused.is_empty() {
        return Err(NotGranted(refused));
    }
    Ok((guard, report))
}

/// What matters for latency on this host.
#[derive(Debug, Clone, Serialize)]
pub struct HostFacts {
    /// `uname -r`.
    pub kernel_release: String,
    /// `uname -v`.
    pub kernel_version: String,
    /// PREEMPT_RT, PREEMPT, PREEMPT_DYNAMIC, or none, as far as can be told.
    pub preemption: String,
    /// `/proc/sys/kernel/sched_rt_runtime_us` and `sched_rt_period_us`: -1 means no RT
    /// throttling.
    pub rt_throttling: String,
    /// Frequency governor per CPU (empty when cpufreq is absent, as on most VMs).
    pub governors: Vec<String>,
    /// `/sys/devices/system/cpu/isolated`.
    pub isolated_cpus: String,
    /// Online CPUs.
    pub cpus: usize,
    /// SMT siblings of the chosen CPU.
    pub smt_siblings: Option<String>,
    /// RLIMIT_MEMLOCK soft limit, bytes (None: unlimited).
    pub memlock_limit: Option<u64>,
    /// RLIMIT_RTPRIO soft limit.
    pub rtprio_limit: Option<u64>,
    /// Effective user id.
    pub euid: u32,
    /// Whether each requested setting can be granted, and why not.
    pub can_grant: Vec<Granted>,
}

fn read(path: &str) -> Option<String> {
    std::fs::read_to_string(path)
        .ok()
        .map(|s| s.trim().to_owned())
}

fn rlimit(resource: libc::__rlimit_resource_t) -> Option<u64> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `r` is a valid, writable rlimit.
    let rc = unsafe { libc::getrlimit(resource, &mut r) };
    (rc == 0 && r.rlim_cur != libc::RLIM_INFINITY).then_some(r.rlim_cur)
}

fn uname() -> (String, String) {
    // SAFETY: a zeroed utsname is valid and uname fills it with NUL-terminated strings.
    let mut u: libc::utsname = unsafe { std::mem::zeroed() };
    // SAFETY: `u` is a valid, writable utsname.
    if unsafe { libc::uname(&mut u) } != 0 {
        return (String::new(), String::new());
    }
    let field = |f: &[libc::c_char]| {
        let bytes: Vec<u8> = f
            .iter()
            .take_while(|c| **c != 0)
            .map(|c| *c as u8)
            .collect();
        String::from_utf8_lossy(&bytes).into_owned()
    };
    (field(&u.release), field(&u.version))
}

/// `--doctor`: prints the host facts for `request`; [`crate::ExitCode::NotGranted`] when a
/// setting cannot be granted and `require_rt` is set.
pub fn doctor(request: &RealtimeConfig) -> crate::ExitCode {
    let facts = HostFacts::gather(request);
    println!("{facts}");
    let refused = facts.can_grant.iter().any(|g| g.refused.is_some());
    if refused && request.require_rt {
        crate::ExitCode::NotGranted
    } else {
        crate::ExitCode::Ok
    }
}

impl HostFacts {
    /// Reads the host facts and checks whether `request` can be granted.
    pub fn gather(request: &RealtimeConfig) -> Self {
        let (kernel_release, kernel_version) = uname();
        let preemption = if read("/sys/kernel/realtime").as_deref() == Some("1")
            || kernel_version.contains("PREEMPT_RT")
        {
            "PREEMPT_RT".to_owned()
        } else if let Some(mode) = read("/sys/kernel/debug/sched/preempt") {
            format!("PREEMPT_DYNAMIC ({mode})")
        } else if kernel_version.contains("PREEMPT_DYNAMIC") {
            "PREEMPT_DYNAMIC".to_owned()
        } else if kernel_version.contains("PREEMPT") {
            "PREEMPT".to_owned()
        } else {
            "none (voluntary or server)".to_owned()
        };
        let rt_throttling = format!(
            "runtime {} us per {} us",
            read("/proc/sys/kernel/sched_rt_runtime_us").unwrap_or_else(|| "?".into()),
            read("/proc/sys/kernel/sched_rt_period_us").unwrap_or_else(|| "?".into())
        );
        let cpus = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let governors = (0..cpus)
            .filter_map(|c| {
                read(&format!(
                    "/sys/devices/system/cpu/cpu{c}/cpufreq/scaling_governor"
                ))
                .map(|g| format!("cpu{c}: {g}"))
            })
            .collect();
        let smt_siblings = request.cpu.and_then(|c| {
            read(&format!(
                "/sys/devices/system/cpu/cpu{c}/topology/thread_siblings_list"
            ))
        });
        let memlock_limit = rlimit(libc::RLIMIT_MEMLOCK);
        let rtprio_limit = rlimit(libc::RLIMIT_RTPRIO);
        // SAFETY: geteuid has no preconditions.
        let euid = unsafe { libc::geteuid() };

        let mut can_grant = Vec::new();
        let mut check = |setting: &'static str, requested: String, refused: Option<String>| {
            can_grant.push(Granted {
                setting,
                requested,
                refused,
            })
        };
        if let Some(cpu) = request.cpu {
            check(
                "cpu affinity",
                format!("CPU {cpu}"),
                (cpu >= cpus).then(|| format!("this host has CPUs 0..{}", cpus - 1)),
            );
        }
        if request.policy != Policy::Other {
            let allowed = euid == 0 || rtprio_limit.is_none_or(|l| request.priority as u64 <= l);
            check(
                "scheduling",
                format!("{:?} priority {}", request.policy, request.priority),
                (!allowed)
                    .then(|| format!("RLIMIT_RTPRIO is {rtprio_limit:?} and the user is not root")),
            );
        }
        if request.lock_memory {
            check(
                "memory lock",
                "mlockall".to_owned(),
                (euid != 0 && memlock_limit.is_some())
                    .then(|| format!("RLIMIT_MEMLOCK is {memlock_limit:?} bytes")),
            );
        }
        if let Some(us) = request.cpu_dma_latency_us {
            // SAFETY: the path is a valid NUL-terminated string.
            let writable =
                unsafe { libc::access(c"/dev/cpu_dma_latency".as_ptr(), libc::W_OK) } == 0;
            check(
                "cpu_dma_latency",
                format!("{us} us"),
                (!writable).then(|| "/dev/cpu_dma_latency is not writable".to_owned()),
            );
        }
        Self {
            kernel_release,
            kernel_version,
            preemption,
            rt_throttling,
            governors,
            isolated_cpus: read("/sys/devices/system/cpu/isolated").unwrap_or_default(),
            cpus,
            smt_siblings,
            memlock_limit,
            rtprio_limit,
            euid,
            can_grant,
        }
    }
}

impl std::fmt::Display for HostFacts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "kernel           {} {}",
            self.kernel_release, self.kernel_version
        )?;
        writeln!(f, "preemption       {}", self.preemption)?;
        writeln!(f, "RT throttling    {}", self.rt_throttling)?;
        writeln!(
            f,
            "CPU governors    {}",
            if self.governors.is_empty() {
                "no cpufreq (fixed or virtualised)".to_owned()
            } else {
                self.governors.join(", ")
            }
        )?;
        writeln!(
            f,
            "CPUs             {} online, isolated: {}",
            self.cpus,
            if self.isolated_cpus.is_empty() {
                "none"
            } else {
                &self.isolated_cpus
            }
        )?;
        if let Some(s) = &self.smt_siblings {
            writeln!(f, "SMT siblings     {s}")?;
        }
        let limit = |l: Option<u64>| l.map_or("unlimited".to_owned(), |v| v.to_string());
        writeln!(f, "RLIMIT_MEMLOCK   {}", limit(self.memlock_limit))?;
        writeln!(f, "RLIMIT_RTPRIO    {}", limit(self.rtprio_limit))?;
        write!(f, "euid             {}", self.euid)?;
        for g in &self.can_grant {
            write!(
                f,
                "\n{:<16} {}: {}",
                g.setting,
                g.requested,
                g.refused
                    .as_deref()
                    .map_or("can be granted".to_owned(), |r| format!(
                        "NOT grantable: {r}"
                    ))
            )?;
        }
        Ok(())
    }
}

/// Lowers the calling thread's scheduling weight to `nice` (0 to 19) so that its bursts
/// of work (loading a plugin, hashing and copying it) yield to the loop thread on a shared
/// CPU. Returns the OS's error when refused; the thread then keeps its weight.
pub fn lower_this_thread(nice: i32) -> std::io::Result<()> {
    // SAFETY: gettid has no preconditions.
    let tid = unsafe { libc::gettid() };
    // SAFETY: setpriority on this thread's id (Linux applies nice per thread).
    let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice.clamp(0, 19)) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// The CPUs this process was given (its unit's `CPUAffinity=`, a `taskset`), read the
/// first time it is asked for: [`apply`] asks before it pins the loop, so a helper thread
/// that the pinned loop thread spawned still finds the whole set.
fn process_cpus() -> libc::cpu_set_t {
    static CPUS: std::sync::OnceLock<CpuSet> = std::sync::OnceLock::new();
    CPUS.get_or_init(|| {
        // SAFETY: a zeroed cpu_set_t is valid; sched_getaffinity writes exactly
        // size_of::<cpu_set_t>() bytes into it.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set) != 0 {
                // Unknown: every CPU the set can name; the kernel narrows it on use.
                for cpu in 0..libc::CPU_SETSIZE as usize {
                    libc::CPU_SET(cpu, &mut set);
                }
            }
            CpuSet(set)
        }
    })
    .0
}

/// A `cpu_set_t` that may sit in a static (plain bits).
struct CpuSet(libc::cpu_set_t);
// SAFETY: a cpu_set_t is an array of integers, read only after its one initialisation.
unsafe impl Sync for CpuSet {}
// SAFETY: as above.
unsafe impl Send for CpuSet {}

/// Makes the calling thread a housekeeping thread, whatever it inherited: SCHED_OTHER at
/// nice 0's priority, on every CPU the process was given but `loop_cpu`. A thread
/// inherits its creator's policy, priority and affinity, so a helper spawned from the
/// pinned FIFO loop would otherwise share the loop's CPU at the loop's priority, where it
/// never runs while the loop does: a supervisor that cannot supervise. Its work in the
/// kernel (mapping and locking a plugin's pages, file I/O) then never delays the loop's
/// wake-up either. Refused, with the reason, when no other CPU is left; the policy is set
/// first, so a refusal of the CPU still leaves the thread at SCHED_OTHER.
pub fn housekeeping_thread(loop_cpu: Option<usize>) -> Result<(), String> {
    let param = libc::sched_param { sched_priority: 0 };
    // Only a thread that inherited another policy changes it (a unit's system-call filter
    // may refuse the call even where it would change nothing).
    // SAFETY: sched_getscheduler on the calling thread has no preconditions.
    let policy = unsafe { libc::sched_getscheduler(0) };
    if policy != libc::SCHED_OTHER {
        // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread. Lowering a
        // thread's own policy needs no privilege.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) };
        if rc != 0 {
            return Err(format!("SCHED_OTHER: {}", errno()));
        }
    }
    let mut set = process_cpus();
    if let Some(cpu) = loop_cpu {
        if cpu >= libc::CPU_SETSIZE as usize {
            return Err(format!("CPU {cpu} is beyond CPU_SETSIZE"));
        }
        // SAFETY: a zeroed cpu_set_t is valid; sched_getaffinity writes exactly its size,
        // and CPU_ISSET reads within it (cpu checked above).
        let already_off = unsafe {
            let mut now: libc::cpu_set_t = std::mem::zeroed();
            libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut now) == 0
                && !libc::CPU_ISSET(cpu, &now)
        };
        if already_off {
            // Off the loop's CPU already (a unit's CPUAffinity=, say, whose system-call
            // filter may refuse the call that would change nothing).
            return Ok(());
        }
        // SAFETY: cpu is within the set (checked above).
        unsafe { libc::CPU_CLR(cpu, &mut set) };
        // SAFETY: reads the set.
        if unsafe { libc::CPU_COUNT(&set) } == 0 {
            return Err(format!(
                "CPU {cpu} is the only CPU this process may use: the loop and its helpers share it"
            ));
        }
    }
    // SAFETY: sched_setaffinity reads exactly size_of::<cpu_set_t>() bytes of `set`.
    if unsafe { libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) } != 0 {
        return Err(format!("CPU affinity: {}", errno()));
    }
    Ok(())
}

/// The effective user id of this process.
pub fn effective_uid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// Logs each setting of an [`apply`] as granted (info) or not (warning, with the reason).
pub fn log_granted(granted: &[Granted]) {
    for g in granted {
        match &g.refused {
            None => {
                tracing::info!(setting = g.setting, requested = %g.requested, "real-time setting granted")
            }
            Some(why) => {
                tracing::warn!(setting = g.setting, requested = %g.requested, "real-time setting NOT granted: {why}")
            }
        }
    }
}
