//! One control tick (PD + the model's estimate, and its adaptation when it has one) for
//! each shipped model, through the real `.so` files; and the state hand-over a
//! `swap --handover` does on its switching tick (export into the prepared buffer, import).
//!
//! `cargo build --release --workspace && cargo bench -p tribod --bench tick`

use std::hint::black_box;
use std::path::{Path, PathBuf};

use criterion::{Criterion, criterion_main};
use tribo_protocol::SensorSample;
use tribod::config::DaemonConfig;
use tribod::cycle::law::Controller;

fn controller(so: Option<&Path>) -> Controller {
    let src = match so {
        Some(so) => {
            assert!(
                so.is_file(),
                "{} is missing: cargo build --release --workspace first",
                so.display()
            );
            format!("[friction_model]\nplugin = {:?}", so.display().to_string())
        }
        None => String::new(),
    };
    let cfg = DaemonConfig::from_str("bench.toml".as_ref(), &src).unwrap();
    let dirs = cfg.dirs().unwrap();
    let model = tribod::run::load_model(&cfg, &dirs).unwrap();
    Controller::new(cfg.control, model.map(|m| m.instance))
}

/// `target/release`, where the plugins are (the bench runs from `target/release/deps`).
fn target_dir() -> PathBuf {
    std::env::current_exe()
        .unwrap()
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .to_owned()
}

fn tick(c: &mut Criterion) {
    let dir = target_dir();
    let mut group = c.benchmark_group("control_tick");
    let cases = [
        ("pd_only", None),
        ("coulomb", Some(dir.join("libtribo_plugin_coulomb.so"))),
        ("stribeck", Some(dir.join("libtribo_plugin_stribeck.so"))),
        (
            "neuro_fuzzy_13",
            Some(dir.join("libtribo_plugin_neuro_fuzzy.so")),
        ),
    ];
    for (name, so) in cases {
        let mut controller = controller(so.as_deref());
        let mut sample = SensorSample {
            sequence: 0,
            timestamp_ns: 0,
            plant_time_s: 0.0,
            position_m: 1e-4,
            velocity_m_per_s: 0.0,
            belt_speed_m_per_s: 0.3,
            measured_friction_n: f64::NAN,
            flags: 0,
            reserved: 0,
        };
        let mut n = 0u64;
        group.bench_function(name, |b| {
            b.iter(|| {
                n += 1;
                sample.velocity_m_per_s = (n & 63) as f64 * 1e-3;
                black_box(controller.tick(black_box(&sample), n as f64 * 1e-3, 1e-3, None))
            })
        });
    }
    group.finish();
}

/// The switching tick's extra work with `--handover`: export into the buffer the control
/// thread prepared, import into the new instance.
fn handover(c: &mut Criterion) {
    let dir = target_dir();
    let mut group = c.benchmark_group("handover");
    for (name, so, params) in [
        ("stribeck", "libtribo_plugin_stribeck.so", ""),
        // The composite law's state carries its filters and its memory (13 x 13, as a band).
        ("neuro_fuzzy_13", "libtribo_plugin_neuro_fuzzy.so", ""),
        (
            "neuro_fuzzy_13_lyapunov",
            "libtribo_plugin_neuro_fuzzy.so",
            "law = \"lyapunov\"",
        ),
    ] {
        let cfg = DaemonConfig::from_str("bench.toml".as_ref(), "").unwrap();
        let lib = tribo_plugin_api::host::Library::load(&dir.join(so)).unwrap();
        let mut old = lib.instantiate(params, &cfg.plant).unwrap();
        let mut new = lib.instantiate(params, &cfg.plant).unwrap();
        let mut buffer = vec![0u8; 1 << 20];
        group.bench_function(name, |b| {
            b.iter(|| {
                let len = old.export_state_into(&mut buffer).unwrap();
                new.import_state_from(black_box(&buffer[..len])).unwrap();
            })
        });
    }
    group.finish();
}

#[allow(missing_docs)]
mod group {
    criterion::criterion_group!(benches, super::tick, super::handover);
}
use group::benches;
criterion_main!(benches);
