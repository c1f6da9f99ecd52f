//! What the host knows, at any moment, of where model code runs: how many calls into a
//! model are in progress (process-wide, and on the calling thread), and where each mapped
//! library's code lies. The crash memory reads them to blame a model only on evidence: a
//! stall while a call is in progress, an `exit` from inside one, a fault whose program
//! counter lies in a library's code.
//!
//! Entering and leaving a call is two relaxed atomic adds and a thread-local counter: no
//! allocation, no lock, fit for the tick.

use std::cell::Cell;
use std::path::PathBuf;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

static IN_PROGRESS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    static ON_THIS_THREAD: Cell<u32> = const { Cell::new(0) };
}

/// A call into a model's code, from `enter` until dropped.
pub(crate) struct ModelCall(());

impl ModelCall {
    #[inline]
    pub(crate) fn enter() -> Self {
        IN_PROGRESS.fetch_add(1, Ordering::Relaxed);
        ON_THIS_THREAD.with(|n| n.set(n.get() + 1));
        Self(())
    }
}

impl Drop for ModelCall {
    #[inline]
    fn drop(&mut self) {
        ON_THIS_THREAD.with(|n| n.set(n.get().saturating_sub(1)));
        IN_PROGRESS.fetch_sub(1, Ordering::Relaxed);
    }
}

/// How many calls into model code are in progress now, on any thread.
pub fn in_progress() -> usize {
    IN_PROGRESS.load(Ordering::Relaxed)
}

/// True while the calling thread is inside a call into model code (an `exit` handler asks:
/// it runs on the thread that called `exit`). Reads a thread-local counter only, so it may
/// be called from an exit or signal handler.
pub fn on_this_thread() -> bool {
    ON_THIS_THREAD.with(|n| n.get() > 0)
}

/// A mapped library and the address ranges of its code.
#[derive(Debug, Clone, PartialEq)]
pub struct MappedCode {
    /// The model's name.
    pub name: String,
    /// The file it was loaded from (for a staged library: the original).
    pub path: PathBuf,
    /// SHA-256 of its bytes, hex.
    pub sha256: String,
    /// Its executable segments, `[start, end)`.
    pub ranges: Vec<(u64, u64)>,
}

static MAPPED: Mutex<Vec<MappedCode>> = Mutex::new(Vec::new());

pub(crate) fn record(code: MappedCode) {
    MAPPED.lock().unwrap_or_else(|p| p.into_inner()).push(code);
}

/// Every plugin library this process has mapped (none is ever unmapped), with its code.
pub fn mapped() -> Vec<MappedCode> {
    MAPPED.lock().unwrap_or_else(|p| p.into_inner()).clone()
}

/// The executable segments of the object that holds `address` (a symbol of a library just
/// mapped), from the dynamic loader's own list; empty when it is not found.
pub(crate) fn code_ranges_around(address: *const core::ffi::c_void) -> Vec<(u64, u64)> {
    // SAFETY: a zeroed Dl_info is valid; dladdr fills it when it returns non-zero.
    let mut info: libc::Dl_info = unsafe { core::mem::zeroed() };
    // SAFETY: dladdr reads the address only as a number.
    if unsafe { libc::dladdr(address, &mut info) } == 0 || info.dli_fbase.is_null() {
        return Vec::new();
    }
    struct Search {
        base: u64,
        ranges: Vec<(u64, u64)>,
    }
    extern "C" fn each(
        info: *mut libc::dl_phdr_info,
        _size: libc::size_t,
        data: *mut core::ffi::c_void,
    ) -> libc::c_int {
        // SAFETY: the loader passes a valid dl_phdr_info, and `data` is our Search.
        let (info, search) = unsafe { (&*info, &mut *data.cast::<Search>()) };
        if info.dlpi_addr != search.base {
            return 0;
        }
        for i in 0..usize::from(info.dlpi_phnum) {
            // SAFETY: dlpi_phdr points at dlpi_phnum program headers.
            let header = unsafe { &*info.dlpi_phdr.add(i) };
            if header.p_type == libc::PT_LOAD && header.p_flags & libc::PF_X != 0 {
                let start = info.dlpi_addr + header.p_vaddr;
                search.ranges.push((start, start + header.p_memsz));
            }
        }
        1
    }
    let mut search = Search {
        base: info.dli_fbase as u64,
        ranges: Vec::new(),
    };
    // SAFETY: `each` only reads what the loader passes and writes `search`.
    unsafe { libc::dl_iterate_phdr(Some(each), (&raw mut search).cast()) };
    search.ranges
}
