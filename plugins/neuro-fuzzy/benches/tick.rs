//! Per-tick cost of the neuro-fuzzy model (one estimate plus one update) for 13, 50 and
//! 200 rules, called directly, under the composite law (the default) and the paper's.
//!
//! `cargo bench -p tribo-plugin-neuro-fuzzy --bench tick`

use criterion::{BenchmarkId, Criterion, criterion_main};
use tribo_plugin_api::FrictionModel;
use tribo_plugin_api::conformance::{default_context, input_sequence};
use tribo_plugin_neuro_fuzzy::NeuroFuzzy;

fn tick(c: &mut Criterion) {
    let inputs = input_sequence(1024);
    for law in ["composite", "lyapunov"] {
        let mut group = c.benchmark_group(format!("neuro_fuzzy_tick/{law}"));
        for rules in [13usize, 50, 200] {
            let params = format!("rules = {rules}\nlaw = {law:?}");
            let mut model = NeuroFuzzy::create(&params, &default_context()).unwrap();
            let mut i = 0;
            group.bench_with_input(BenchmarkId::from_parameter(rules), &rules, |b, _| {
                b.iter(|| {
                    i = (i + 1) % inputs.len();
                    std::hint::black_box(model.estimate(std::hint::black_box(&inputs[i])))
                })
            });
        }
        group.finish();
    }
}

// The macro generates an undocumented public function.
#[allow(missing_docs)]
mod group {
    criterion::criterion_group!(benches, super::tick);
}
use group::benches;
criterion_main!(benches);
