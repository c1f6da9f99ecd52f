//! One estimate plus one update allocates nothing, for 13, 50 and 200 rules, under every
//! law, with a force-sensor reading and without, held and not.

use tribo_plugin_api::FrictionModel;
use tribo_plugin_api::conformance::{default_context, input_sequence};
use tribo_plugin_neuro_fuzzy::NeuroFuzzy;

// The one counting allocator of the workspace: this thread counts only inside a scope.
#[global_allocator]
static GLOBAL: tribo_audit::Counting = tribo_audit::Counting;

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
        let scope = tribo_audit::Scope::begin();
        let mut sum = 0.0;
        for input in &inputs {
            sum += model.estimate(input);
        }
        let counted = scope.end().expect("the counting allocator is installed");
        assert!(sum.is_finite());
        assert_eq!(
            (counted.tribo, counted.frees),
            (0, 0),
            "{rules} rules, {law}: allocations or frees in estimate"
        );
    }
    // The counter works: an allocation on this thread is seen.
    let scope = tribo_audit::Scope::begin();
    let boxed = std::hint::black_box(Box::new(1u64));
    let counted = scope.end().expect("the counting allocator is installed");
    drop(boxed);
    assert_eq!(counted.tribo, 1);
}
