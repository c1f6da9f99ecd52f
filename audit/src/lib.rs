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
//! Allocations inside iceoryx2's calls (the endpoint's send and receive) are counted
//! apart ([`in_ipc`]): iceoryx2 0.10 allocates one 48-byte `Rc` per loaned sample
//! (`Publisher::loan_uninit`, for the sample's shared state), which no call of its public
//! API avoids, and sets up a connection to a peer's port that appeared inside the next
//! send or receive. They are reported beside tribo's own, which must be none. A plugin library has its own allocator (its own
//! copy of the standard library), so what a plugin allocates inside its calls is not seen
//! here: that is the plugins' own tests' to show.

#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};

thread_local! {
    // Const-initialised and without destructors: reading them never allocates.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static IN_IPC: Cell<bool> = const { Cell::new(false) };
    static IPC_ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static FREES: Cell<u64> = const { Cell::new(0) };
}

/// Set by the first allocation through [`Counting`]: the binary audits.
static INSTALLED: AtomicBool = AtomicBool::new(false);

/// The counting allocator: the system allocator, with allocations (and reallocations) of
/// threads in a [`Scope`] counted.
pub struct Counting;

fn count() {
    if !INSTALLED.load(Ordering::Relaxed) {
        INSTALLED.store(true, Ordering::Relaxed);
    }
    let _ = COUNTING.try_with(|on| {
        if on.get() {
            let counter = if IN_IPC.try_with(Cell::get).unwrap_or(false) {
                &IPC_ALLOCATIONS
            } else {
                &ALLOCATIONS
            };
            let _ = counter.try_with(|n| n.set(n.get() + 1));
        }
    });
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
        count();
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which is System's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        count_free();
        // SAFETY: `ptr` came from this allocator, that is from System, with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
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
    }
}

impl Scope {
    /// Starts counting this thread's allocations.
    pub fn begin() -> Self {
        let start = now();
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
        })
    }
}
