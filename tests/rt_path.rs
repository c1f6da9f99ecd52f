//! The real-time path allocates nothing: one control tick (plugin call through the C ABI,
//! PD law, trace push, statistics, latency histograms, the live figures, and the pacer's
//! release) runs under a counting global allocator. So do ticks that take a swap, a shadow
//! trial, a rollback and a `set` from the command queue: they neither allocate nor free.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use tribo_protocol::SensorSample;
use tribo_tests::plugin;

struct Counting;

thread_local! {
    // Only the thread under test counts, into its own counters: the writer thread's
    // start-up is not the tick, and the other test runs in parallel.
    static COUNTING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    static ALLOCATIONS: AtomicU64 = const { AtomicU64::new(0) };
    static FREES: AtomicU64 = const { AtomicU64::new(0) };
}

fn count() {
    if COUNTING.with(|c| c.get()) {
        ALLOCATIONS.with(|a| a.fetch_add(1, Ordering::Relaxed));
    }
}

// SAFETY: forwards to the system allocator unchanged, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if COUNTING.with(|c| c.get()) {
            FREES.with(|f| f.fetch_add(1, Ordering::Relaxed));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_control_tick_does_not_allocate() {
    let cfg = tribod::config::DaemonConfig::from_str(
        "daemon.toml".as_ref(),
        &format!(
            "[friction_model]\nplugin = {:?}",
            plugin("stribeck").display().to_string()
        ),
    )
    .unwrap();
    let model = tribod::run::load_model(&cfg).unwrap();
    let mut controller = tribod::control::Controller::new(cfg.control, model);
    let (mut recorder, writer) = tribod::recorder::start(None, None, None, 1024, None).unwrap();
    let mut stats = tribod::metrics::Stats::new(5000);
    let live = tribod::metrics::Live::default();
    // A fast pacer so the releases themselves are part of the measured path.
    let mut pacer = tribo_rt::clock::Pacer::new(
        10_000,
        tribo_rt::clock::Overrun::Skip,
        tribo_rt::clock::now_ns(),
    );
    let mut sample = SensorSample {
        sequence: 0,
        timestamp_ns: 0,
        plant_time_s: 0.0,
        position_m: 0.001,
        velocity_m_per_s: 0.01,
        belt_speed_m_per_s: 0.3,
        measured_friction_n: f64::NAN,
        flags: 0,
        reserved: 0,
    };

    let before = ALLOCATIONS.with(|a| a.load(Ordering::Relaxed));
    COUNTING.with(|c| c.set(true));
    let mut sum = 0.0;
    for n in 0..100_000u64 {
        sample.sequence = n;
        sample.plant_time_s = n as f64 * 1e-3;
        sample.velocity_m_per_s = (n as f64 * 1e-3).sin() * 0.5;
        let out = controller.tick(&sample, sample.plant_time_s, 1e-3);
        stats.on_tick(sample.position_m, out.error_m);
        if n % 100 == 0 {
            let release = pacer.wait();
            stats.count_miss_cause(&release, release.wake_ns);
            stats.latency.wake_up.record(release.latency_ns);
        }
        stats.latency.compute.record(n % 977 + 50);
        stats.latency.sensor_age.record(n % 1013 + 1000);
        live.wake_up.record(n % 5000);
        live.compute.record(n % 977 + 50);
        live.publish(&stats);
        recorder.row(tribod::recorder::TraceRecord {
            time_s: sample.plant_time_s,
            position_m: sample.position_m,
            velocity_m_per_s: sample.velocity_m_per_s,
            error_m: out.error_m,
            force_n: out.force_n,
            estimate_n: out.estimate_n,
            belt_speed_m_per_s: sample.belt_speed_m_per_s,
            measured_friction_n: sample.measured_friction_n,
            sensor_sequence: n,
            flags: out.flags,
            model_generation: controller.model_id(),
        });
        sum += out.force_n;
    }
    COUNTING.with(|c| c.set(false));
    let after = ALLOCATIONS.with(|a| a.load(Ordering::Relaxed));
    assert!(sum.is_finite());
    assert_eq!(after - before, 0, "allocations on the real-time path");
    // The counter works: an allocation on this thread is seen.
    COUNTING.with(|c| c.set(true));
    let boxed = std::hint::black_box(Box::new(1u64));
    COUNTING.with(|c| c.set(false));
    drop(boxed);
    assert_eq!(ALLOCATIONS.with(|a| a.load(Ordering::Relaxed)), after + 1);
    assert_eq!(writer.finish(std::time::Duration::from_secs(5)).error, None);
}

fn stribeck(params: &str) -> tribo_plugin_api::host::Instance {
    let lib = tribo_plugin_api::host::Library::load(&plugin("stribeck")).unwrap();
    let ctx = tribod::config::DaemonConfig::from_str("d.toml".as_ref(), "")
        .unwrap()
        .context;
    lib.instantiate(params, &ctx).unwrap()
}

#[test]
fn ticks_that_swap_roll_back_and_set_neither_allocate_nor_free() {
    use tribod::models::{Command, Models, Report, Slot};
    let cfg = tribod::config::DaemonConfig::from_str("d.toml".as_ref(), "").unwrap();
    let (mut commands, command_queue) = rtrb::RingBuffer::new(16);
    let (report_queue, mut reports) = rtrb::RingBuffer::new(256);
    let models = Models::new(
        Some(Slot::new(stribeck(""), 1)),
        Some(report_queue),
        50,
        200,
        u64::MAX,
    );
    let mut controller =
        tribod::control::Controller::with_models(cfg.control, models, Some(command_queue));
    let mut sample = SensorSample {
        sequence: 0,
        timestamp_ns: 0,
        plant_time_s: 0.0,
        position_m: 0.001,
        velocity_m_per_s: 0.01,
        belt_speed_m_per_s: 0.3,
        measured_friction_n: f64::NAN,
        flags: 0,
        reserved: 0,
    };
    let mut generation = 1;
    let (mut allocations, mut frees) = (0, 0);
    let mut retired = 0;
    for n in 0..20_000u64 {
        // The control thread's part, not counted: prepare a command, collect reports.
        if n % 1000 == 500 {
            generation += 1;
            let command = match (n / 1000) % 5 {
                0 => Command::Swap {
                    model: Slot::new(stribeck("mu_coulomb = 0.2"), generation),
                    handover: false,
                    shadow_ticks: 0,
                    expect_active: 0,
                    state_buffer: Vec::new(),
                },
                1 => Command::Swap {
                    model: Slot::new(stribeck(""), generation),
                    handover: false,
                    shadow_ticks: 100,
                    expect_active: 0,
                    state_buffer: Vec::new(),
                },
                2 => Command::Rollback,
                // A hand-over between stateless models: the host side of export and import
                // uses the buffer prepared here.
                3 => Command::Swap {
                    model: Slot::new(stribeck(""), generation),
                    handover: true,
                    shadow_ticks: 0,
                    expect_active: 0,
                    state_buffer: vec![0; 4096],
                },
                _ => Command::Set {
                    params: tribod::config::ControlParams {
                        kp_n_per_m: 700.0 + n as f64 * 1e-3,
                        ..cfg.control
                    },
                    replacement: None,
                    expect_active: 0,
                    state_buffer: Vec::new(),
                },
            };
            commands.push(command).unwrap();
        }
        while let Ok(report) = reports.pop() {
            retired += u64::from(matches!(report, Report::Retired(_)));
            drop(report);
        }
        sample.sequence = n;
        sample.plant_time_s = n as f64 * 1e-3;
        sample.velocity_m_per_s = (n as f64 * 1e-3).sin() * 0.5;
        let (a0, f0) = (
            ALLOCATIONS.with(|a| a.load(Ordering::Relaxed)),
            FREES.with(|f| f.load(Ordering::Relaxed)),
        );
        COUNTING.with(|c| c.set(true));
        let out = controller.tick(&sample, sample.plant_time_s, 1e-3);
        controller.after_tick();
        COUNTING.with(|c| c.set(false));
        allocations += ALLOCATIONS.with(|a| a.load(Ordering::Relaxed)) - a0;
        frees += FREES.with(|f| f.load(Ordering::Relaxed)) - f0;
        assert!(out.force_n.is_finite());
    }
    assert_eq!(
        (allocations, frees),
        (0, 0),
        "(allocations, frees) on the loop"
    );
    // The commands did take effect: instances were retired (to be freed off the loop).
    assert!(retired >= 5, "only {retired} instances retired");
    assert!(controller.model_id() > 1);
}
