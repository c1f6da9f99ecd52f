//! A plugin call through the C ABI against the same model called directly as a Rust
//! function, in one run.
//!
//! `cargo build --release --workspace && cargo bench -p tribo-plugin-stribeck --bench abi`

use std::hint::black_box;

use criterion::{Criterion, criterion_main};
use tribo_plugin_api::FrictionModel;
use tribo_plugin_api::conformance::{default_context, input_sequence};
use tribo_plugin_api::host::Library;
use tribo_plugin_stribeck::Stribeck;

fn abi_vs_direct(c: &mut Criterion) {
    let so = std::env::current_exe()
        .unwrap()
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("libtribo_plugin_stribeck.so");
    assert!(
        so.is_file(),
        "{} is missing: cargo build --release --workspace first",
        so.display()
    );
    let library = Library::load(&so).unwrap();
    let mut through_abi = library.instantiate("", &default_context()).unwrap();
    let mut direct = Stribeck::create("", &default_context()).unwrap();
    let inputs = input_sequence(1024);
    let mut group = c.benchmark_group("stribeck_estimate");
    let mut i = 0;
    group.bench_function("direct", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            black_box(direct.estimate(black_box(&inputs[i])))
        })
    });
    group.bench_function("c_abi", |b| {
        b.iter(|| {
            i = (i + 1) & 1023;
            black_box(through_abi.estimate(black_box(&inputs[i])).unwrap())
        })
    });
    group.finish();
}

#[allow(missing_docs)]
mod group {
    criterion::criterion_group!(benches, super::abi_vs_direct);
}
use group::benches;
criterion_main!(benches);
