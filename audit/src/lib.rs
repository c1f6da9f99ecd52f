//! The allocation audit of a real-time path: a global allocator that forwards to the
//! system's and counts the allocations (and frees) of threads inside a [`Scope`]. One
//! allocator for every claim that a tick allocates nothing: `tribod`'s loop (its summary's
//! `loop_allocations`), the tick tests, and the plugins' own tests of their calls.
//!
//! A binary (or a test binary) opts in with
//!
//! ```
//! #[global_allocator]
//! static ALLOCATOR: tribo_audit::Counting = tribo_audit::Counting;
//!
//! let scope = tribo_audit::Scope::begin();
//! let v = std::hint::black_box(vec![1u8]);
//! drop(v);
//! let counted = scope.end().unwrap();
//! assert_eq!((counted.tribo, counted.ipc, counted.frees), (1, 0, 1));
//! ```
//!
//! and its loop thread opens a [`Scope`] around the loop. Other threads count nothing and
//! pay one thread-local read per allocation.
//!
//! The first allocation of tribo's own in a scope is also caught in the act: its size and
//! the return addresses of its stack are kept (an unwind into a fixed array, no
//! allocation), and [`Scope::end`]'s [`Allocations::first`] names its caller. The
//! addresses are symbolised only when asked ([`First::caller`], [`First::frames`]), off
//! the loop.
//!
//! ```
//! # #[global_allocator]
//! # static ALLOCATOR: tribo_audit::Counting = tribo_audit::Counting;
//! let scope = tribo_audit::Scope::begin();
//! drop(std::hint::black_box(vec![0u8; 24]));
//! let first = scope.end().unwrap().first.unwrap();
//! assert_eq!(first.size, 24);
//! ```
//!
//! Allocations inside iceoryx2's calls (the endpoint's send, receive and notify) are
//! counted apart ([`in_ipc`]): iceoryx2 0.10 allocates one 48-byte `Rc` per loaned sample
//! (`Publisher::loan_uninit`, for the sample's shared state), which no call of its public
//! API avoids, and sets up a connection to a peer's port that appeared inside the next
//! send, receive or notify (a notifier connects a listener that was created after it on
//! its next `notify`). They are reported beside tribo's own, which must be none. A plugin library has its own allocator (its own
//! copy of the standard library), so what a plugin allocates inside its calls is not seen
//! here: that is the plugins' own tests' to show.

#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};

/// How many return addresses of the first allocation's stack are kept.
const FRAMES: usize = 48;

thread_local! {
    // Const-initialised and without destructors: reading them never allocates.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static IN_IPC: Cell<bool> = const { Cell::new(false) };
    static IPC_ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static FREES: Cell<u64> = const { Cell::new(0) };
    /// The scope's first allocation of tribo's own has been caught.
    static CAUGHT: Cell<bool> = const { Cell::new(false) };
    /// Set while the stack is walked: what the walk allocates is not counted.
    static WALKING: Cell<bool> = const { Cell::new(false) };
    static FIRST: Cell<Option<First>> = const { Cell::new(None) };
}

/// Set by the first allocation through [`Counting`]: the binary audits.
static INSTALLED: AtomicBool = AtomicBool::new(false);

/// The counting allocator: the system allocator, with allocations (and reallocations) of
/// threads in a [`Scope`] counted.
pub struct Counting;

fn count(size: usize) {
    if !INSTALLED.load(Ordering::Relaxed) {
        INSTALLED.store(true, Ordering::Relaxed);
    }
    let counting = COUNTING.try_with(Cell::get).unwrap_or(false);
    if !counting || WALKING.try_with(Cell::get).unwrap_or(true) {
        return;
    }
    if IN_IPC.try_with(Cell::get).unwrap_or(false) {
        let _ = IPC_ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        return;
    }
    let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
    if !CAUGHT.try_with(Cell::get).unwrap_or(true) {
        CAUGHT.with(|c| c.set(true));
        catch(size);
    }
}

/// Keeps the return addresses of the current stack as the scope's first allocation.
#[inline(never)]
fn catch(size: usize) {
    WALKING.with(|w| w.set(true));
    let mut first = First {
        size,
        frames: [0; FRAMES],
        len: 0,
    };
    // SAFETY: the walk runs on this thread alone and is not re-entered: the allocator
    // calls it once a scope, with WALKING set against any allocation inside it.
    unsafe {
        backtrace::trace_unsynchronized(|frame| {
            first.frames[first.len] = frame.ip() as usize;
            first.len += 1;
            first.len < FRAMES
        });
    }
    FIRST.with(|f| f.set(Some(first)));
    WALKING.with(|w| w.set(false));
}

fn count_free() {
    let _ = COUNTING.try_with(|on| {
        if on.get() && !IN_IPC.try_with(Cell::get).unwrap_or(false) {
            let _ = FREES.try_with(|n| n.set(n.get() + 1));
        }
    });
}

// SAFETY: every call forwards to the system allocator with the caller's arguments
// unchanged; the counting touches only const-initialised thread-locals, never memory the
// allocator hands out.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which is System's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        count_free();
        // SAFETY: `ptr` came from this allocator, that is from System, with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size);
        // SAFETY: as for `dealloc`, and the caller upholds `realloc`'s size contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Runs `f` (a call into iceoryx2) with its allocations counted apart from tribo's.
pub fn in_ipc<T>(f: impl FnOnce() -> T) -> T {
    IN_IPC.with(|on| on.set(true));
    let out = f();
    IN_IPC.with(|on| on.set(false));
    out
}

/// The first allocation of tribo's own in a scope: its size and the return addresses of
/// the stack that made it, unresolved until asked.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct First {
    /// The bytes asked for.
    pub size: usize,
    frames: [usize; FRAMES],
    len: usize,
}

/// Where the allocator, the audit and the standard library live: the frames skipped to
/// find the caller, by source file (which inlined frames have too) ...
const PLUMBING: [&str; 3] = ["/rustc/", "/backtrace-", "audit/src/lib.rs"];

/// ... and by name, for frames without debug information.
const PLUMBING_NAMES: [&str; 9] = [
    "alloc::",
    "<alloc::",
    "core::",
    "<core::",
    "std::",
    "<std::",
    "__rust",
    "backtrace::",
    "tribo_audit::",
];

impl First {
    /// Each frame as `symbol (file:line)`, from the allocator down, inlined calls as
    /// frames of their own: symbolised now, from the binary's symbols and debug
    /// information (`0x...` where it has none).
    pub fn frames(&self) -> Vec<String> {
        let mut frames = Vec::new();
        for &ip in &self.frames[..self.len] {
            let before = frames.len();
            backtrace::resolve(ip as *mut std::ffi::c_void, |symbol| {
                let name = symbol
                    .name()
                    .map_or_else(|| format!("{ip:#x}"), |n| format!("{n:#}"));
                frames.push(match (symbol.filename(), symbol.lineno()) {
                    (Some(file), Some(line)) => format!("{name} ({}:{line})", file.display()),
                    _ => name,
                });
            });
            if frames.len() == before {
                frames.push(format!("{ip:#x}"));
            }
        }
        frames
    }

    /// The first frame that is neither the allocator, the audit nor the standard library:
    /// the code that allocated.
    pub fn caller(&self) -> Option<String> {
        self.frames().into_iter().find(|f| {
            !f.starts_with("0x")
                && !PLUMBING_NAMES.iter().any(|p| f.starts_with(p))
                && !PLUMBING.iter().any(|p| f.contains(p))
        })
    }
}

impl std::fmt::Debug for First {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("First")
            .field("size", &self.size)
            .field("frames", &self.len)
            .finish()
    }
}

impl std::fmt::Display for First {
    /// `N bytes, by CALLER`, the caller symbolised.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let caller = self
            .caller()
            .unwrap_or_else(|| "an unnamed caller".to_owned());
        write!(f, "{} bytes, by {caller}", self.size)
    }
}

/// What a [`Scope`] counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Allocations {
    /// Allocations of tribo's own code on the thread (the real-time path: none).
    pub tribo: u64,
    /// Allocations inside iceoryx2's calls ([`in_ipc`]).
    pub ipc: u64,
    /// Frees by tribo's own code on the thread (a free on the real-time path is as bad as
    /// an allocation: it takes the allocator's lock).
    pub frees: u64,
    /// The first of `tribo`, caught in the act.
    pub first: Option<First>,
}

/// Counting on the current thread, from [`Scope::begin`] to [`Scope::end`].
#[derive(Debug)]
pub struct Scope {
    start: Allocations,
}

fn now() -> Allocations {
    Allocations {
        tribo: ALLOCATIONS.with(Cell::get),
        ipc: IPC_ALLOCATIONS.with(Cell::get),
        frees: FREES.with(Cell::get),
        first: None,
    }
}

impl Scope {
    /// Starts counting this thread's allocations.
    pub fn begin() -> Self {
        let start = now();
        CAUGHT.with(|c| c.set(false));
        FIRST.with(|f| f.set(None));
        COUNTING.with(|on| on.set(true));
        Self { start }
    }

    /// Stops counting: the allocations since [`Scope::begin`], or `None` when the binary
    /// does not use [`Counting`].
    pub fn end(self) -> Option<Allocations> {
        COUNTING.with(|on| on.set(false));
        let end = now();
        INSTALLED.load(Ordering::Relaxed).then_some(Allocations {
            tribo: end.tribo - self.start.tribo,
            ipc: end.ipc - self.start.ipc,
            frees: end.frees - self.start.frees,
            first: FIRST.with(Cell::take),
        })
    }
}
