//! The clock every tribo timestamp is defined on: `CLOCK_MONOTONIC`, in nanoseconds.
//!
//! One call each for reading it and for sleeping until an absolute time on it; both are
//! plain syscalls with no allocation, so the real-time loops of both processes use them.

#![allow(unsafe_code)]

/// Nanoseconds of `CLOCK_MONOTONIC`.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec and CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0);
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (absolute), resuming after signals.
/// Returns at once when the deadline has passed.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Blocks until the descriptor `fd` is readable, `CLOCK_MONOTONIC` reaches `deadline_ns`
/// (absolute), or a signal arrives; true when it is readable. The timeout is a
/// high-resolution timer's (`ppoll`), where a socket's receive timeout is as coarse as the
/// kernel's tick. No allocation.
pub fn readable_before(fd: i32, deadline_ns: u64) -> std::io::Result<bool> {
    let left = deadline_ns.saturating_sub(now_ns());
    let timeout = libc::timespec {
        tv_sec: (left / 1_000_000_000) as libc::time_t,
        tv_nsec: (left % 1_000_000_000) as libc::c_long,
    };
    let mut pollfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd and a valid timespec; a null signal mask keeps the thread's.
    let rc = unsafe { libc::ppoll(&mut pollfd, 1, &timeout, std::ptr::null()) };
    if rc < 0 {
        let e = std::io::Error::last_os_error();
        return if e.kind() == std::io::ErrorKind::Interrupted {
            Ok(false)
        } else {
            Err(e)
        };
    }
    Ok(rc > 0)
}

/// What to do with ticks whose release time has passed before the previous tick finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Overrun {
    /// Run the late tick, drop the releases that have passed meanwhile and count each
    /// dropped release as a miss: ticks run + misses = releases elapsed.
    Skip,
    /// Run every release, late if need be; count each tick released after the next
    /// release time as a miss.
    Late,
}

/// One release of a periodic loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Release {
    /// When the tick was due, ns.
    pub scheduled_ns: u64,
    /// When the thread actually woke, ns.
    pub wake_ns: u64,
    /// `wake - scheduled`, ns.
    pub latency_ns: u64,
    /// Time since the previous wake-up, ns (None on the first release).
    pub interval_ns: Option<u64>,
    /// Misses this release accounts for (see [`Overrun`]).
    pub missed: u64,
}

/// An absolute-deadline periodic release on `CLOCK_MONOTONIC`, with an explicit overrun
/// policy. No allocation, one `clock_nanosleep` and one `clock_gettime` per release.
#[derive(Debug, Clone)]
pub struct Pacer {
    period_ns: u64,
    next_ns: u64,
    policy: Overrun,
    previous_wake: Option<u64>,
    /// Misses so far.
    pub missed: u64,
}

impl Pacer {
    /// A pacer whose first release is one period after `start_ns`.
    pub fn new(period_ns: u64, policy: Overrun, start_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: start_ns + period_ns,
            policy,
            previous_wake: None,
            missed: 0,
        }
    }

    /// The period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// When the next release is due, ns.
    pub fn next_release_ns(&self) -> u64 {
        self.next_ns
    }

    /// Sleeps until the next release and returns it.
    pub fn wait(&mut self) -> Release {
        sleep_until_ns(self.next_ns);
        self.release(now_ns())
    }

    /// The next release, woken at `wake` ns: the overrun policy's accounting, apart from
    /// the clock so that it can be driven with any wake-up times.
    pub fn release(&mut self, wake: u64) -> Release {
        let scheduled = self.next_ns;
        let mut missed = 0;
        if wake >= scheduled + self.period_ns {
            match self.policy {
                Overrun::Skip => {
                    missed = (wake - scheduled) / self.period_ns;
                    self.next_ns += missed * self.period_ns;
                }
                Overrun::Late => missed = 1,
            }
        }
        self.next_ns += self.period_ns;
        self.missed += missed;
        let interval = self.previous_wake.map(|p| wake - p);
        self.previous_wake = Some(wake);
        Release {
            scheduled_ns: scheduled,
            wake_ns: wake,
            latency_ns: wake.saturating_sub(scheduled),
            interval_ns: interval,
            missed,
        }
    }

    /// Moves every later release by `delta_ns` (phase locking).
    pub fn shift(&mut self, delta_ns: i64) {
        self.next_ns = self.next_ns.saturating_add_signed(delta_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skip_accounts_for_every_elapsed_release() {
        let period = 1_000_000;
        let start = now_ns();
        let mut pacer = Pacer::new(period, Overrun::Skip, start);
        let mut ticks = 0;
        for i in 0..20 {
            pacer.wait();
            ticks += 1;
            if i % 5 == 0 {
                std::thread::sleep(std::time::Duration::from_micros(3_500));
            }
        }
        let elapsed = (pacer.next_ns - start) / period - 1;
        assert_eq!(ticks + pacer.missed, elapsed);
        assert!(pacer.missed >= 8, "{} misses", pacer.missed);
    }

    /// Wake-ups of a loop whose ticks take `work(n)` ns, woken `jitter(n)` ns late.
    fn drive(
        policy: Overrun,
        releases: u64,
        work: impl Fn(u64) -> u64,
        jitter: impl Fn(u64) -> u64,
    ) -> (u64, Pacer) {
        let period = 1_000_000;
        let mut pacer = Pacer::new(period, policy, 0);
        let mut now = 0;
        let mut ticks = 0;
        while pacer.next_ns <= releases * period {
            let wake = now.max(pacer.next_ns) + jitter(ticks);
            pacer.release(wake);
            now = wake + work(ticks);
            ticks += 1;
        }
        (ticks, pacer)
    }

    #[test]
    fn skip_runs_or_counts_every_release_whatever_the_wake_ups() {
        // Ticks of 2.5 periods from tick 200 on, and a stall of 190 periods at tick 50.
        let work = |n: u64| if n >= 200 { 2_500_000 } else { 10_000 };
        let stall = |n: u64| if n == 50 { 190_000_000 } else { 0 };
        let (ticks, pacer) = drive(Overrun::Skip, 2000, work, stall);
        let released = pacer.next_ns / 1_000_000 - 1;
        assert_eq!(ticks + pacer.missed, released);
        assert!(ticks < 1000, "{ticks} ticks");
    }

    #[test]
    fn late_runs_every_release_and_counts_each_late_one_once() {
        let work = |n: u64| if n >= 200 { 2_500_000 } else { 10_000 };
        let (ticks, pacer) = drive(Overrun::Late, 2000, work, |_| 0);
        // Every release ran.
        assert_eq!(ticks, pacer.next_ns / 1_000_000 - 1);
        // From the first long tick on, every tick started a period or more late.
        assert_eq!(pacer.missed, ticks - 201);
    }

    #[test]
    fn monotonic_and_sleep_reaches_deadline() {
        let start = now_ns();
        let deadline = start + 2_000_000;
        sleep_until_ns(deadline);
        assert!(now_ns() >= deadline);
        sleep_until_ns(start); // in the past: returns at once
    }
}
