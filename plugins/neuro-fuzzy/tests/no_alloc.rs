//! One estimate plus one update allocates nothing, for 13, 50 and 200 rules, under every
//! law, with a force-sensor reading and without, held and not.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use tribo_plugin_api::FrictionModel;
use tribo_plugin_api::conformance::{default_context, input_sequence};
use tribo_plugin_neuro_fuzzy::NeuroFuzzy;

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // Only the thread under test counts: the test harness's own threads allocate too.
    static COUNTING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

// SAFETY: forwards to the system allocator unchanged, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(|c| c.get()) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_tick_does_not_allocate() {
    let mut inputs = input_sequence(5000);
    for (n, input) in inputs.iter_mut().enumerate() {
        // A force sensor on half of the run, a hold on a tenth of it.
        if n >= 2500 {
            input.measured_friction_n = 4.0 + 1e-4 * n as f64;
        }
        if n % 10 == 3 {
            input.flags = tribo_plugin_api::abi::tick_flags::HOLD_ADAPTATION;
        }
    }
    for (rules, law) in [13, 50, 200]
        .into_iter()
        .flat_map(|r| ["composite", "lyapunov", "velocity-error"].map(|l| (r, l)))
    {
        let params = format!("rules = {rules}\nlaw = {law:?}");
        let mut model = NeuroFuzzy::create(&params, &default_context()).unwrap();
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        COUNTING.with(|c| c.set(true));
        let mut sum = 0.0;
        for input in &inputs {
            sum += model.estimate(input);
        }
        COUNTING.with(|c| c.set(false));
        let after = ALLOCATIONS.load(Ordering::Relaxed);
        assert!(sum.is_finite());
        assert_eq!(
            after - before,
            0,
            "{rules} rules, {law}: allocations in estimate"
        );
    }
    // The counter works: an allocation on this thread is seen.
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTING.with(|c| c.set(true));
    let boxed = std::hint::black_box(Box::new(1u64));
    COUNTING.with(|c| c.set(false));
    drop(boxed);
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed), before + 1);
}
