//! The real-time path allocates nothing: the daemon's own tick ([`tribod::cycle::tick::Tick`], the
//! function both loop modes call) runs under a counting global allocator, through the
//! sample gate (refused samples), the sensor-fault path (stale samples, a latched fault, a
//! reset from the command queue), the plugin call through the C ABI, the PD law, the
//! actuator sample, the trace row, the weights snapshot, the statistics and the live
//! figures, and the pacer's release accounting. So do ticks that take a swap, a shadow
//! trial, a rollback and a `set` from the command queue: they neither allocate nor free.
//! The writer thread publishes the telemetry and events feeds throughout, off the loop;
//! their publisher never waits for a subscriber that does not read.

use tempfile::TempDir;
use tribo_protocol::{SensorSample, actuator_flags};
use tribo_tests::{Toml, plugin};
use tribod::cycle::models::{Command, Models, Report, Slot};
use tribod::cycle::tick::{Arrival, LoopCommand, Tick};

// The one counting allocator of the workspace: this thread counts only inside a scope.
#[global_allocator]
static GLOBAL: tribo_audit::Counting = tribo_audit::Counting;

/// `f`'s result, and the allocations and frees of this thread while it ran.
fn counted<T>(f: impl FnOnce() -> T) -> (T, u64, u64) {
    let scope = tribo_audit::Scope::begin();
    let out = f();
    let c = scope.end().expect("the counting allocator is installed");
    (out, c.tribo + c.ipc, c.frees)
}

fn sample(n: u64) -> SensorSample {
    SensorSample {
        sequence: n,
        timestamp_ns: 1_000_000 * (n + 1),
        plant_time_s: n as f64 * 1e-3,
        position_m: 0.001,
        velocity_m_per_s: (n as f64 * 1e-3).sin() * 0.5,
        belt_speed_m_per_s: 0.3,
        measured_friction_n: f64::NAN,
        flags: 0,
        reserved: 0,
    }
}

/// The daemon's tick for `extra` config lines, with a command queue and a report queue,
/// recording its trace and weights into `dir`.
fn tick_for(
    dir: &std::path::Path,
    extra: Toml,
    model: Option<Slot>,
) -> (
    Tick,
    rtrb::Producer<LoopCommand>,
    rtrb::Consumer<Report>,
    tribod::writer::Writer,
    tribod::config::DaemonConfig,
) {
    let cfg =
        tribod::config::DaemonConfig::from_str("daemon.toml".as_ref(), &extra.text()).unwrap();
    let (commands, command_queue) = rtrb::RingBuffer::new(16);
    let (report_queue, reports) = rtrb::RingBuffer::new(256);
    let controller = tribod::cycle::law::Controller::with_models(
        cfg.control,
        Models::new(model, Some(report_queue), 50, 200, u64::MAX),
    );
    // The writer publishes the observers' feeds meanwhile, every row as telemetry: what
    // it does is off the loop, and the audit shows the loop pays nothing for it.
    let (recorder, writer) = tribod::writer::start(tribod::writer::Setup {
        path: Some(dir.join("trace.csv")),
        weights_path: Some(dir.join("weights.csv")),
        feeds: Some(tribo_tests::unique_instance("rt-feeds")),
        telemetry_rate_hz: 1e6,
        ..tribod::writer::Setup::quiet(1 << 17)
    })
    .unwrap();
    let tick = Tick::new(
        &cfg,
        controller,
        Some(command_queue),
        recorder,
        tribod::cycle::figures::Stats::new(5000),
        std::sync::Arc::new(tribod::cycle::figures::Figures::default()),
    );
    (tick, commands, reports, writer, cfg)
}

#[test]
fn a_control_tick_does_not_allocate() {
    let dir = TempDir::new().unwrap();
    let lib = tribo_plugin_api::host::Library::load(&plugin("neuro_fuzzy")).unwrap();
    let cfg = tribod::config::DaemonConfig::from_str("d.toml".as_ref(), "").unwrap();
    let model = lib.instantiate("", &cfg.plant).unwrap();
    let (mut tick, mut commands, mut reports, writer, cfg) = tick_for(
        dir.path(),
        Toml::new()
            .set("loop.max_sensor_age_ms", 5)
            .set("faults.sensor_recovery", "manual")
            .set("trace.weights_every_ticks", 10),
        Some(Slot::new(model, 1)),
    );
    // A fast pacer so the releases themselves are part of the measured path.
    let mut pacer = tribo_rt::clock::Pacer::new(
        10_000,
        tribo_rt::clock::Overrun::Skip,
        tribo_rt::clock::now_ns(),
    );
    let max_age = cfg.loop_.max_sensor_age_ns;
    let (mut allocations, mut sum, mut stale, mut controlled) = (0, 0.0, 0, 0);
    let mut reset_answers = Vec::new();
    for n in 0..50_000u64 {
        let mut s = sample(n);
        // Every 1000th sample is not finite: the gate refuses it.
        if n % 1000 == 999 {
            s.position_m = f64::NAN;
        }
        // Samples 20000..21000 are too old: the sensor fault latches; it is reset from
        // the queue once they are fresh again (and refused while they are not).
        let age = if (20_000..21_000).contains(&n) {
            max_age + 1
        } else {
            1000
        };
        if n == 20_500 || n == 21_500 {
            commands.push(LoopCommand::SensorReset).unwrap();
        }
        let (out, a, _) = counted(|| {
            let admitted = tick.admit(&s, 0);
            if n % 100 == 0 {
                let release = pacer.wait();
                tick.release(&release, pacer.missed, release.wake_ns);
                tick.measure_release(&release, 10_000);
            }
            let period_s = if admitted {
                tick.plant_period(&s)
            } else {
                1e-3
            };
            let out = tick.run(&Arrival {
                sample: s,
                admitted,
                age_ns: Some(age),
                period_s,
            });
            tick.finish();
            out
        });
        allocations += a;
        sum += out.force_n;
        if out.flags & actuator_flags::SENSOR_STALE != 0 {
            stale += 1;
        } else {
            controlled += 1;
        }
        while let Ok(report) = reports.pop() {
            reset_answers.push(matches!(report, Report::SensorCleared { .. }));
        }
    }
    assert!(sum.is_finite());
    assert_eq!(allocations, 0, "allocations on the real-time path");
    // Every path ran: refusals, 1000 stale samples and the manual latch until the reset,
    // the reset refused while stale and taken once fresh, and the weights snapshots.
    assert_eq!(reset_answers, [false, true]);
    let stats = tick.stats().counters;
    assert_eq!(stats.invalid_samples, 50);
    assert_eq!(stats.sensor_faults, 1);
    assert_eq!(stats.ticks, 50_000);
    // Stale: the 1500 ticks from the first old sample to the reset, and the 49 refused
    // samples outside them.
    assert_eq!((stale, stats.stale_ticks), (1549, 1549));
    assert_eq!(controlled, 50_000 - 1549);
    drop(tick);
    assert_eq!(writer.finish(std::time::Duration::from_secs(5)).error, None);
    let weights = std::fs::read_to_string(dir.path().join("weights.csv")).unwrap();
    assert!(
        weights.lines().count() > 1000,
        "{} weight rows",
        weights.lines().count()
    );
    let trace = std::fs::read_to_string(dir.path().join("trace.csv")).unwrap();
    assert_eq!(trace.lines().count(), 50_001);
    // The counter works: an allocation on this thread is seen.
    let (boxed, a, _) = counted(|| std::hint::black_box(Box::new(1u64)));
    drop(boxed);
    assert_eq!(a, 1);
}

/// One lockstep tick on sample `n`, as the loop runs it, with the allocations and frees it
/// made.
fn counted_tick(tick: &mut Tick, n: u64) -> (tribo_protocol::ActuatorSample, u64, u64) {
    let s = sample(n);
    counted(|| {
        let admitted = tick.admit(&s, 0);
        let period_s = tick.plant_period(&s);
        let out = tick.run(&Arrival {
            sample: s,
            admitted,
            age_ns: None,
            period_s,
        });
        tick.finish();
        out
    })
}

fn stribeck(params: &str) -> tribo_plugin_api::host::Instance {
    let lib = tribo_plugin_api::host::Library::load(&plugin("stribeck")).unwrap();
    let ctx = tribod::config::DaemonConfig::from_str("d.toml".as_ref(), "")
        .unwrap()
        .plant;
    lib.instantiate(params, &ctx).unwrap()
}

#[test]
fn ticks_that_swap_roll_back_and_set_neither_allocate_nor_free() {
    let dir = TempDir::new().unwrap();
    let (mut tick, mut commands, mut reports, writer, cfg) =
        tick_for(dir.path(), Toml::new(), Some(Slot::new(stribeck(""), 1)));
    let mut generation = 1;
    let (mut allocations, mut frees) = (0, 0);
    let mut retired = 0;
    let mut last_generation = 0;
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
            commands.push(LoopCommand::Model(command)).unwrap();
        }
        while let Ok(report) = reports.pop() {
            retired += u64::from(matches!(report, Report::Retired(_)));
            drop(report);
        }
        let (out, a, f) = counted_tick(&mut tick, n);
        allocations += a;
        frees += f;
        assert!(out.force_n.is_finite());
        last_generation = out.model_instance;
    }
    assert_eq!(
        (allocations, frees),
        (0, 0),
        "(allocations, frees) on the loop"
    );
    // The commands did take effect: instances were retired (to be freed off the loop).
    assert!(retired >= 5, "only {retired} instances retired");
    assert!(last_generation > 1);
    drop(tick);
    assert_eq!(writer.finish(std::time::Duration::from_secs(5)).error, None);
}

fn neuro_fuzzy() -> tribo_plugin_api::host::Instance {
    let lib = tribo_plugin_api::host::Library::load(&plugin("neuro_fuzzy")).unwrap();
    let ctx = tribod::config::DaemonConfig::from_str("d.toml".as_ref(), "")
        .unwrap()
        .plant;
    lib.instantiate("", &ctx).unwrap()
}

#[test]
fn a_neuro_fuzzy_handover_hold_and_save_neither_allocate_nor_free() {
    // The learnt weights move from one instance of the real .so to the next on the
    // switching tick, through the buffer the control thread prepared: export straight into
    // it, import in place. Between swaps adaptation is held and resumed, and the state is
    // exported for `model save` into a buffer prepared off the loop.
    let dir = TempDir::new().unwrap();
    let (mut tick, mut commands, mut reports, writer, _) =
        tick_for(dir.path(), Toml::new(), Some(Slot::new(neuro_fuzzy(), 1)));
    let (mut allocations, mut frees) = (0, 0);
    let (mut handovers, mut holds, mut exports) = (0, 0, 0);
    let mut generation = 1;
    let mut estimates = Vec::new();
    for n in 0..6_000u64 {
        if n % 1000 == 999 {
            generation += 1;
            let command = Command::Swap {
                model: Slot::new(neuro_fuzzy(), generation),
                handover: true,
                shadow_ticks: 0,
                expect_active: 0,
                state_buffer: vec![0; 4096],
            };
            commands.push(LoopCommand::Model(command)).unwrap();
        }
        let knob = match n % 1000 {
            300 => Some(Command::Adaptation { hold: true }),
            500 => Some(Command::Export {
                buffer: vec![0; 4096],
            }),
            700 => Some(Command::Adaptation { hold: false }),
            _ => None,
        };
        if let Some(command) = knob {
            commands.push(LoopCommand::Model(command)).unwrap();
        }
        while let Ok(report) = reports.pop() {
            handovers += u64::from(matches!(report, Report::Activated { handover: true, .. }));
            holds += u64::from(matches!(report, Report::AdaptationSet { .. }));
            exports += u64::from(matches!(report, Report::Exported { len, .. } if len > 32));
            drop(report);
        }
        let (out, a, f) = counted_tick(&mut tick, n);
        allocations += a;
        frees += f;
        estimates.push((out.model_instance, out.friction_estimate_n));
    }
    while let Ok(report) = reports.pop() {
        handovers += u64::from(matches!(report, Report::Activated { handover: true, .. }));
    }
    assert_eq!(
        (allocations, frees),
        (0, 0),
        "(allocations, frees) on the loop"
    );
    assert_eq!(handovers, 6, "every swap handed the weights over");
    assert_eq!((holds, exports), (12, 6), "holds and resumes, exports");
    // A learnt model carried on: at each switch the estimate changes no more than it
    // does from one tick to the next away from the switches (a fresh instance would
    // start from its prior, theta = 0, far from the learnt estimate).
    let natural = estimates
        .windows(2)
        .filter(|w| w[0].0 == w[1].0)
        .map(|w| (w[1].1 - w[0].1).abs())
        .fold(0.0, f64::max);
    for w in estimates.windows(2) {
        let ((g0, f0), (g1, f1)) = (w[0], w[1]);
        if g1 != g0 {
            assert!(
                (f1 - f0).abs() <= natural,
                "jump {f0} -> {f1} at generation {g1}; natural changes up to {natural}"
            );
        }
    }
    drop(tick);
    assert_eq!(writer.finish(std::time::Duration::from_secs(5)).error, None);
}

#[test]
fn the_telemetry_feed_never_waits_for_a_subscriber_that_does_not_read() {
    use tribo_protocol::TelemetrySample;
    use tribo_rt::feed::{FEED_BUFFER, Feed, FeedPublisher, FeedSubscriber};
    let instance = tribo_tests::unique_instance("feed-full");
    let publisher = FeedPublisher::<TelemetrySample>::telemetry(&instance).unwrap();
    let reader =
        FeedSubscriber::<TelemetrySample>::open(&instance, Feed::Telemetry, "reader").unwrap();
    let sample = |n: u64| TelemetrySample {
        sequence: n,
        loop_timestamp_ns: 0,
        publish_timestamp_ns: 0,
        plant_time_s: n as f64 * 0.01,
        position_m: 0.0,
        velocity_m_per_s: 0.0,
        error_m: 0.0,
        force_n: 0.0,
        estimate_n: 0.0,
        measured_friction_n: f64::NAN,
        belt_speed_m_per_s: 0.0,
        sensor_sequence: n,
        model_generation: 1,
        tick: n,
        dropped: 0,
        flags: 0,
        reserved: 0,
    };
    // The reader reads nothing: its queue fills, then every sample is counted as dropped,
    // and every publish returns.
    // The first publish connects to the reader's port (iceoryx2 sets that up inside it).
    let mut dropped = publisher.publish(sample(0)).unwrap().dropped;
    let ((), allocations, frees) = counted(|| {
        for n in 1..(3 * FEED_BUFFER as u64) {
            let delivery = publisher.publish(sample(n)).unwrap();
            assert_eq!(delivery.delivered + delivery.dropped, 1);
            dropped += delivery.dropped;
        }
    });
    assert_eq!(dropped, 2 * FEED_BUFFER, "what did not fit was counted");
    // What iceoryx2 allocates per loan it frees again: nothing is left growing.
    assert_eq!(
        allocations, frees,
        "{allocations} allocations, {frees} frees"
    );
    // The oldest are kept, in order: a reader that comes back sees a gap, not a mix.
    let first = reader.receive().unwrap().unwrap();
    assert_eq!(first.sequence, 0);
    let mut last = first.sequence;
    while let Some(s) = reader.receive().unwrap() {
        assert_eq!(s.sequence, last + 1);
        last = s.sequence;
    }
    assert_eq!(last, FEED_BUFFER as u64 - 1);
}
