//! End to end through real processes: `tribo-plant` and `tribod` over iceoryx2, with real
//! plugin libraries, checked against the method's analytic results (method section 7).

use tribo_tests::*;

const M: f64 = 0.6;
const K: f64 = 763.0;
const KP: f64 = 763.0;
const V0: f64 = 0.3;
const F_C: f64 = 3.75;
const F_S: f64 = 6.0;

fn stribeck_at_v0() -> f64 {
    F_C + (F_S - F_C) * (-V0 / 0.1f64).exp()
}

fn max_abs(values: &[f64]) -> f64 {
    values.iter().fold(0.0, |m: f64, v| m.max(v.abs()))
}

#[test]
fn coulomb_open_loop_ends_on_the_analytic_circle() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("coulomb-circle");
    let run = run_pair(
        dir.path(),
        &plant_config(
            &instance,
            20.0,
            Toml::new().set("friction.model", "coulomb"),
        ),
        &daemon_config(&instance, Toml::new().set("control.law", "open-loop")),
    );
    // In the (x, x'/w0) plane the attracting cycle is the circle about (F_c/k, 0) of
    // radius v0/w0.
    let w0 = (K / M).sqrt();
    let tail = run.plant_trace.since(15.0);
    let x = tail.column("position_m");
    let v = tail.column("velocity_m_per_s");
    assert!(x.len() >= 4_999);
    let worst = x
        .iter()
        .zip(&v)
        .map(|(x, v)| ((x - F_C / K).hypot(v / w0) - V0 / w0).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-4, "off the analytic circle by {worst:e} m");
    // And it really cycles: the whole circle is swept (peak-to-peak 2 v0/w0).
    let p2p = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
        - x.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!((p2p - 2.0 * V0 / w0).abs() < 2e-4, "peak-to-peak {p2p}");
}

#[test]
fn pd_only_leaves_the_predicted_steady_state_error() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("pd-only");
    let run = run_pair(
        dir.path(),
        &plant_config(&instance, 20.0, Toml::new()),
        &daemon_config(
            &instance,
            Toml::new()
                .set("control.law", "pd")
                .set("control.kd_n_s_per_m", 10.7),
        ),
    );
    let expected = stribeck_at_v0() / (K + KP);
    let x = run.plant_trace.since(15.0).column("position_m");
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    assert!(
        ((mean - expected) / expected).abs() < 1e-3,
        "e_ss = {mean}, predicted {expected}"
    );
    let reported = run.summary["steady_state_error_m"].as_f64().unwrap();
    assert!(
        ((reported - expected) / expected).abs() < 1e-3,
        "summary says {reported}"
    );
    assert!(
        run.summary["limit_cycle_p2p_m"].as_f64().unwrap() < 1e-6,
        "no cycle left"
    );
}

#[test]
fn pd_with_too_little_damping_keeps_the_stick_slip_cycle() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("pd-kd2");
    let run = run_pair(
        dir.path(),
        &plant_config(&instance, 20.0, Toml::new()),
        &daemon_config(
            &instance,
            Toml::new()
                .set("control.law", "pd")
                .set("control.kd_n_s_per_m", 2.0),
        ),
    );
    let stuck = run.plant_trace.since(15.0).column("stuck");
    assert!(
        stuck.contains(&1.0),
        "the block still sticks in every cycle"
    );
    assert!(run.summary["limit_cycle_p2p_m"].as_f64().unwrap() > 1e-3);
}

#[test]
fn exact_stribeck_plugin_removes_the_steady_state_error() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("pd-stribeck");
    let plugin = plugin("stribeck");
    let run = run_pair(
        dir.path(),
        &plant_config(&instance, 20.0, Toml::new()),
        &daemon_config(
            &instance,
            Toml::new()
                .set("friction_model.plugin", &plugin)
                .set("friction_model.params.mu_static", 0.4)
                .set("friction_model.params.mu_coulomb", 0.25)
                .set("friction_model.params.stribeck_velocity_m_per_s", 0.1),
        ),
    );
    let x = run.plant_trace.since(15.0).column("position_m");
    assert!(max_abs(&x) < 1e-6, "|e| up to {:e} m", max_abs(&x));
    // The daemon applied its estimate: the trace shows F_hat(v0) once settled.
    let estimate = run.daemon_trace.since(15.0).column("friction_estimate_n");
    assert!((estimate.last().unwrap() - stribeck_at_v0()).abs() < 1e-6);
}

#[test]
fn lockstep_over_ipc_matches_the_in_process_simulation_bit_for_bit() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("bit-identical");
    let plugin = plugin("stribeck").display().to_string();
    // Noise on, so the seeded generator and sample order are part of what is compared.
    let plant_toml = plant_config(
        &instance,
        3.0,
        Toml::new()
            .set("sensor.position_noise_m", 1e-5)
            .set("sensor.velocity_noise_m_per_s", 1e-3)
            .set("sensor.force_noise_n", 0.01)
            .set("sensor.seed", 7),
    );
    let daemon_toml = daemon_config(
        &instance,
        Toml::new()
            .set("friction_model.plugin", &plugin)
            .set("friction_model.params.mu_static", 0.35),
    );
    let run = run_pair(dir.path(), &plant_toml, &daemon_toml);
    let over_ipc = std::fs::read_to_string(dir.path().join("plant.csv")).unwrap();

    // The same simulation in this process, with the daemon's controller and the same .so.
    let plant_cfg =
        tribo_plant::config::PlantConfig::from_str("plant.toml".as_ref(), &plant_toml).unwrap();
    let daemon_cfg =
        tribod::config::DaemonConfig::from_str("daemon.toml".as_ref(), &daemon_toml).unwrap();
    let dirs = daemon_cfg.dirs().unwrap();
    let model = tribod::run::load_model(&daemon_cfg, &dirs).unwrap();
    let controller =
        tribod::cycle::law::Controller::new(daemon_cfg.control, model.map(|m| m.instance));
    let (recorder, writer) = tribod::writer::start(tribod::writer::Setup::quiet(16)).unwrap();
    // The daemon's own tick, as its lockstep mode runs it.
    let mut tick = tribod::cycle::tick::Tick::new(
        &daemon_cfg,
        controller,
        None,
        recorder,
        tribod::cycle::figures::Stats::new(10),
        std::sync::Arc::new(tribod::cycle::figures::Figures::default()),
    );
    let mut sim = plant_cfg.simulation();
    let mut in_process = format!("{}\n", tribo_plant::sim::TraceRow::CSV_HEADER).into_bytes();
    for n in 0..plant_cfg.steps {
        // Stamped as the plant stamps them: later each time (the gate checks it).
        let sample = sim.measure(1_000_000 * (n + 1));
        assert!(tick.admit(&sample, 0));
        let period_s = tick.plant_period(&sample);
        let out = tick.run(&tribod::cycle::tick::Arrival {
            sample,
            admitted: true,
            age_ns: None,
            period_s,
        });
        tick.finish();
        sim.advance(out.force_n, false)
            .write_csv(&mut in_process)
            .unwrap();
    }
    drop(tick);
    writer.finish(std::time::Duration::from_secs(5));
    let in_process = String::from_utf8(in_process).unwrap();
    assert_eq!(over_ipc.lines().count(), 3001);
    let first_difference = over_ipc
        .lines()
        .zip(in_process.lines())
        .position(|(a, b)| a != b);
    assert_eq!(first_difference, None, "traces differ");
    assert_eq!(over_ipc, in_process);
    assert_eq!(run.summary["ticks"].as_u64(), Some(3000));
}

#[test]
fn the_same_seed_gives_the_same_trace_and_another_seed_does_not() {
    let traces: Vec<String> = [7, 7, 8]
        .iter()
        .map(|seed| {
            let dir = TempDir::new().unwrap();
            let instance = unique_instance("seed");
            run_pair(
                dir.path(),
                &plant_config(
                    &instance,
                    1.0,
                    Toml::new()
                        .set("sensor.position_noise_m", 1e-5)
                        .set("sensor.seed", *seed),
                ),
                &daemon_config(&instance, Toml::new()),
            );
            std::fs::read_to_string(dir.path().join("plant.csv")).unwrap()
        })
        .collect();
    assert_eq!(traces[0], traces[1]);
    assert_ne!(traces[0], traces[2]);
}
