//! One exchange per call between two processes, with no syscall beyond the wake-ups: a
//! memfd both map, with two futex words in it. `tribod` calls its model hosts through it
//! (the operations and statuses are the daemon's: here a call is an `op` word, ten input
//! words, a `len` word and a data area; an answer a `status`, a `value` and a `len`).
//!
//! Why a memfd and futexes: the memory exists before the host confines itself (it only
//! maps the descriptor it inherits, then closes it), it has no name anyone else can open,
//! and a call costs the loop two syscalls, a `FUTEX_WAKE` and the `FUTEX_WAIT` it sleeps
//! in: it never spins on the CPU it may share with the host. A pipe or a socket would
//! need a read and a write per call, and iceoryx2 would need files the host may not create.
//!
//! The protocol, for call number `n` (a `u32` that wraps):
//! 1. The caller marks `request` as being written (`n | WRITING`), writes the call's
//!    operation, input and data, stores `request = n` (release) and wakes the host.
//! 2. The host reads the call, checks `request` is still `n` (a seqlock: a call the
//!    caller gave up on and overwrote is skipped, never answered with a torn input),
//!    answers into `status`, `value`, `len` and the data, stores `answer = n` (release)
//!    and wakes the caller.
//! 3. The caller sleeps on `answer` until it reads `n`, the host's end is flagged
//!    (`ended`, set by the host's owner from its pidfd), or the budget runs out. A late
//!    answer to an earlier call is never taken for this one: its number differs.

#![allow(unsafe_code)]

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering, fence};
use std::time::Duration;

/// Bytes of the data area: a state hand-over, a rendered document or diagnostics.
pub const DATA_BYTES: usize = 4 << 20;
/// The header's page.
const HEADER_BYTES: usize = 4096;
/// The whole mapping.
pub const SIZE: usize = HEADER_BYTES + DATA_BYTES;
/// `request` while the caller writes a call.
const WRITING: u32 = 1 << 31;

/// An answer's status word, for the protocol on top to give meanings: [`OK`] is 0.
pub const OK: u32 = 0;

/// Words of a call's input: what a model's tick input packs into.
pub const INPUT_WORDS: usize = 10;

/// The header both sides see.
#[repr(C)]
struct Header {
    request: AtomicU32,
    answer: AtomicU32,
    ended: AtomicU32,
    op: AtomicU32,
    status: AtomicU32,
    input: [AtomicU64; INPUT_WORDS],
    value: AtomicU64,
    len: AtomicU64,
}

const _: () = assert!(size_of::<Header>() <= HEADER_BYTES);

/// One mapping of the exchange.
#[derive(Debug)]
pub struct Mapping {
    base: *mut u8,
    fd: Option<OwnedFd>,
}

// SAFETY: the mapping is shared memory accessed through atomics (the header) and raw
// copies ordered by them (the data); the pointer stays valid until drop.
unsafe impl Send for Mapping {}
// SAFETY: as above; every access through &self is atomic or ordered by the protocol.
unsafe impl Sync for Mapping {}

impl Mapping {
    /// A new exchange, zeroed, and its memfd (close-on-exec; the spawner hands it over).
    pub fn create() -> std::io::Result<Self> {
        // SAFETY: a NUL-terminated name and flags; returns a new descriptor or -1.
        let fd = unsafe { libc::memfd_create(c"tribo-model-host".as_ptr(), libc::MFD_CLOEXEC) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: fd was just returned to us and is owned from here on.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        // SAFETY: ftruncate on our descriptor.
        if unsafe { libc::ftruncate(fd.as_raw_fd(), SIZE as libc::off_t) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        let mut mapping = Self::map(fd.as_raw_fd())?;
        mapping.fd = Some(fd);
        Ok(mapping)
    }

    /// Maps the exchange behind `fd` (the host's side; the descriptor may be closed after).
    pub fn map(fd: RawFd) -> std::io::Result<Self> {
        // SAFETY: a fresh shared mapping of SIZE bytes of `fd`; checked below.
        let base = unsafe {
            libc::mmap(
                core::ptr::null_mut(),
                SIZE,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd,
                0,
            )
        };
        if base == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(Self {
            base: base.cast(),
            fd: None,
        })
    }

    /// The memfd, on the creating side.
    pub fn fd(&self) -> Option<RawFd> {
        self.fd.as_ref().map(AsRawFd::as_raw_fd)
    }

    fn header(&self) -> &Header {
        // SAFETY: the mapping starts with a Header (all atomics, valid when zeroed).
        unsafe { &*self.base.cast::<Header>() }
    }

    fn data(&self) -> *mut u8 {
        // SAFETY: within the mapping.
        unsafe { self.base.add(HEADER_BYTES) }
    }

    /// Flags the host's end and wakes a caller sleeping on its answer (the host's owner
    /// calls this when the kernel reports the end).
    pub fn mark_ended(&self) {
        self.header().ended.store(1, Ordering::Release);
        futex_wake(&self.header().answer);
    }

    /// True once [`Mapping::mark_ended`] ran.
    pub fn has_ended(&self) -> bool {
        self.header().ended.load(Ordering::Acquire) != 0
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: our mapping, unmapped once.
        unsafe { libc::munmap(self.base.cast(), SIZE) };
    }
}

/// Why a call has no answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Missing {
    /// Not within the budget.
    Late,
    /// The host has ended.
    Ended,
}

/// An answer: its status, `value` and `len`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Answer {
    /// The status word ([`OK`], or the meaning the protocol on top gives it).
    pub status: u32,
    /// The value word (an estimate's bits, a count).
    pub value: u64,
    /// The length word.
    pub len: u64,
}

/// The caller's side: posts calls and waits for their answers.
#[derive(Debug)]
pub struct Caller {
    map: Mapping,
    call: core::cell::Cell<u32>,
}

impl Caller {
    /// The caller of `map`.
    pub fn new(map: Mapping) -> Self {
        Self {
            map,
            call: core::cell::Cell::new(0),
        }
    }

    /// The mapping (for its owner's end flag).
    pub fn mapping(&self) -> &Mapping {
        &self.map
    }

    /// Posts a call: `write` fills the data area (given as a slice of it) and says the
    /// `len` word. Returns the call's number. No allocation, one `FUTEX_WAKE`.
    pub fn post(
        &self,
        op: u32,
        input: Option<&[u64; INPUT_WORDS]>,
        len: u64,
        write: impl FnOnce(&mut [u8]),
    ) -> u32 {
        let h = self.map.header();
        let n = self.call.get().wrapping_add(1) & !WRITING;
        self.call.set(n);
        h.request.store(n | WRITING, Ordering::Relaxed);
        fence(Ordering::Release);
        h.op.store(op, Ordering::Relaxed);
        h.len.store(len, Ordering::Relaxed);
        if let Some(input) = input {
            for (word, x) in h.input.iter().zip(input) {
                word.store(*x, Ordering::Relaxed);
            }
        }
        // SAFETY: the data area is DATA_BYTES long; the host reads it only after the
        // release below (and skips a call it finds overwritten).
        write(unsafe { core::slice::from_raw_parts_mut(self.map.data(), DATA_BYTES) });
        h.request.store(n, Ordering::Release);
        futex_wake(&h.request);
        n
    }

    /// Waits for the answer to call `n`, for at most `budget` (`None`: until it comes or
    /// the host ends). Sleeps in `FUTEX_WAIT`; never spins.
    pub fn wait(&self, n: u32, budget: Option<Duration>) -> Result<Answer, Missing> {
        let h = self.map.header();
        let started = budget.map(|_| crate::clock::now_ns());
        loop {
            let seen = h.answer.load(Ordering::Acquire);
            if seen == n {
                return Ok(Answer {
                    status: h.status.load(Ordering::Relaxed),
                    value: h.value.load(Ordering::Relaxed),
                    len: h.len.load(Ordering::Relaxed),
                });
            }
            if h.ended.load(Ordering::Acquire) != 0 {
                return Err(Missing::Ended);
            }
            let left = match (budget, started) {
                (Some(budget), Some(started)) => {
                    let spent = crate::clock::now_ns().saturating_sub(started);
                    let budget = budget.as_nanos() as u64;
                    if spent >= budget {
                        return Err(Missing::Late);
                    }
                    Some(Duration::from_nanos(budget - spent))
                }
                _ => None,
            };
            futex_wait(&h.answer, seen, left);
        }
    }

    /// The data area, to read an answer's bytes (after [`Caller::wait`] returned it).
    pub fn data(&self) -> &[u8] {
        // SAFETY: the host wrote it before its release of the answer we acquired; it
        // writes no more until the next call.
        unsafe { core::slice::from_raw_parts(self.map.data(), DATA_BYTES) }
    }
}

/// The host's side: waits for calls and answers them.
#[derive(Debug)]
pub struct Server {
    map: Mapping,
    last: u32,
}

/// A call as the host reads it.
#[derive(Debug, Clone, Copy)]
pub struct Call {
    /// Its number.
    pub n: u32,
    /// What it asks.
    pub op: u32,
    /// Its input words.
    pub input: [u64; INPUT_WORDS],
    /// The `len` word.
    pub len: u64,
}

impl Server {
    /// The server of `map`.
    pub fn new(map: Mapping) -> Self {
        Self { map, last: 0 }
    }

    /// Sleeps until a new call is posted, and reads it whole. A call overwritten while it
    /// was read (its caller gave up on it) is skipped for the newer one.
    pub fn wait_call(&mut self) -> Call {
        let h = self.map.header();
        loop {
            let n = h.request.load(Ordering::Acquire);
            if n == self.last || n & WRITING != 0 {
                futex_wait(&h.request, n, None);
                continue;
            }
            let op = h.op.load(Ordering::Relaxed);
            let len = h.len.load(Ordering::Relaxed);
            let mut input = [0u64; INPUT_WORDS];
            for (x, word) in input.iter_mut().zip(&h.input) {
                *x = word.load(Ordering::Relaxed);
            }
            fence(Ordering::Acquire);
            if h.request.load(Ordering::Relaxed) != n {
                continue;
            }
            self.last = n;
            return Call { n, op, input, len };
        }
    }

    /// The data area, to read a call's bytes and write the answer's, between
    /// [`Server::wait_call`] and [`Server::answer`] of one call (the borrow of `self` keeps it
    /// to that).
    pub fn data(&mut self) -> &mut [u8] {
        // SAFETY: per the protocol the caller does not touch it until the answer.
        unsafe { core::slice::from_raw_parts_mut(self.map.data(), DATA_BYTES) }
    }

    /// Answers call `n` and wakes its caller.
    pub fn answer(&mut self, n: u32, answer: Answer) {
        let h = self.map.header();
        h.status.store(answer.status, Ordering::Relaxed);
        h.value.store(answer.value, Ordering::Relaxed);
        h.len.store(answer.len, Ordering::Relaxed);
        h.answer.store(n, Ordering::Release);
        futex_wake(&h.answer);
    }
}

/// Wakes every waiter on `word` (shared, not private: the other process maps it).
fn futex_wake(word: &AtomicU32) {
    // SAFETY: FUTEX_WAKE on a valid, aligned u32; no other pointer is read.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAKE,
            i32::MAX,
            core::ptr::null::<libc::timespec>(),
        )
    };
}

/// Sleeps while `word` holds `seen`, for at most `timeout`. Returns on a wake, a change,
/// a signal or the timeout; the caller checks what it waits for.
fn futex_wait(word: &AtomicU32, seen: u32, timeout: Option<Duration>) {
    let ts = timeout.map(|t| libc::timespec {
        tv_sec: t.as_secs() as libc::time_t,
        tv_nsec: libc::c_long::from(t.subsec_nanos() as i32),
    });
    let ts_ptr = ts
        .as_ref()
        .map_or(core::ptr::null(), |t| t as *const libc::timespec);
    // SAFETY: FUTEX_WAIT on a valid, aligned u32, with a relative timeout or none.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAIT,
            seen,
            ts_ptr,
        )
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    const CALL: u32 = 1;
    const EXIT: u32 = 2;

    /// Both sides in one process, the host on a thread: calls are answered in order, a
    /// call given up on is never taken for a later one, and an end is seen at once.
    #[test]
    fn a_late_answer_is_never_taken_for_a_later_call() {
        let caller_map = Mapping::create().unwrap();
        let server_map = Mapping::map(caller_map.fd().unwrap()).unwrap();
        let caller = Caller::new(caller_map);
        let host = std::thread::spawn(move || {
            let mut server = Server::new(server_map);
            loop {
                let call = server.wait_call();
                let answer = |value| Answer {
                    status: OK,
                    value,
                    len: 0,
                };
                match call.op {
                    EXIT => {
                        server.answer(call.n, answer(0));
                        return;
                    }
                    _ => {
                        // The first call is slow: its caller gives up on it.
                        if call.input[0] == 1 {
                            std::thread::sleep(Duration::from_millis(200));
                        }
                        server.answer(call.n, answer(call.input[0] * 10));
                    }
                }
            }
        });
        let at = |x: u64| {
            let mut input = [0; INPUT_WORDS];
            input[0] = x;
            input
        };
        let n = caller.post(CALL, Some(&at(1)), 0, |_| {});
        assert_eq!(
            caller.wait(n, Some(Duration::from_millis(5))),
            Err(Missing::Late)
        );
        let n = caller.post(CALL, Some(&at(2)), 0, |_| {});
        let answer = caller.wait(n, None).unwrap();
        assert_eq!(answer.value, 20, "the answer to call 2, not to call 1");
        let n = caller.post(EXIT, None, 0, |_| {});
        caller.wait(n, None).unwrap();
        host.join().unwrap();
        let n = caller.post(CALL, Some(&at(3)), 0, |_| {});
        caller.mapping().mark_ended();
        assert_eq!(caller.wait(n, None), Err(Missing::Ended));
    }
}
