//! On-line tuning across operating points, through real processes in lockstep: rules mined
//! from an identification run by the real `tribo-mine` kept through belt steps (with and
//! without sensor noise), the paper's law beside the composite one, convergence from zero
//! weights, a slow sweep learning the whole curve with the force sensor and without, and
//! adaptation held, resumed and saved on a running daemon.

use std::path::Path;

use tribo_plant::figures::{self, StepFigures};
use tribo_plugin_neuro_fuzzy::rulebase::Rulebase;
use tribo_tests::*;

/// 0.3 -> 0.6 -> 0.15 -> 1.0 -> 0.3 m/s, 10 s each.
fn steps() -> Toml {
    let step = |at_s: f64, speed: f64| {
        let mut step = toml::Table::new();
        step.insert("at_s".into(), at_s.into());
        step.insert("speed_m_per_s".into(), speed.into());
        step
    };
    Toml::new().set("belt.profile", "steps").set(
        "belt.steps",
        vec![
            step(0.0, 0.3),
            step(10.0, 0.6),
            step(20.0, 0.15),
            step(30.0, 1.0),
            step(40.0, 0.3),
        ],
    )
}

/// The noise case's sensors.
fn noise() -> Toml {
    Toml::new()
        .set("sensor.position_noise_m", 1e-5)
        .set("sensor.velocity_noise_m_per_s", 1e-4)
        .set("sensor.seed", 3)
}

/// The true Stribeck curve of the plant's defaults.
fn stribeck(v: f64) -> f64 {
    v.signum() * (3.75 + 2.25 * (-v.abs() / 0.1).exp())
}

/// A daemon with the neuro-fuzzy model; `extra` set too.
fn nf_daemon(instance: &str, extra: Toml) -> String {
    daemon_config(instance, Toml::new().model("neuro_fuzzy").with(extra))
}

/// The neuro-fuzzy model's parameter `key`.
fn nf(key: &str, value: impl Into<TomlValue>) -> Toml {
    Toml::new().set(&format!("friction_model.params.{key}"), value)
}

/// The figures of every belt step of a lockstep run with `params`.
fn step_figures(dir: &Path, tag: &str, plant_extra: Toml, params: Toml) -> Vec<StepFigures> {
    let case = dir.join(tag);
    std::fs::create_dir(&case).unwrap();
    let instance = unique_instance(tag);
    let run = run_pair(
        &case,
        &plant_config(&instance, 50.0, plant_extra),
        &nf_daemon(&instance, params.with(paths_in(dir))),
    );
    let t = run.plant_trace.column("time_s");
    let steps = figures::steps(
        &t,
        &run.plant_trace.column("position_m"),
        &run.plant_trace.column("belt_speed_m_per_s"),
    );
    assert_eq!(steps.len(), 4, "{tag}: {steps:?}");
    steps
}

fn assert_targets(what: &str, steps: &[StepFigures]) {
    for s in steps {
        let step = format!(
            "{what}, step {} -> {} m/s at {} s",
            s.speeds_m_per_s.0, s.speeds_m_per_s.1, s.at_s
        );
        assert!(s.peak_m <= 100e-6, "{step}: peak |e| {} um", s.peak_m * 1e6);
        let back = s.back_under_s.unwrap_or(f64::INFINITY);
        assert!(back < 1.0, "{step}: back under 10 um after {back} s");
        assert!(
            s.steady_m < 1e-6,
            "{step}: steady error {} um",
            s.steady_m * 1e6
        );
    }
}

#[test]
fn mined_rules_survive_belt_steps_under_the_composite_law_and_not_under_the_papers() {
    let dir = TempDir::new().unwrap();
    let (rules, _) = mine_identification_rules(dir.path());
    let rulebase = nf("rulebase", &rules);
    // The default law is the composite one.
    assert_targets(
        "composite",
        &step_figures(dir.path(), "steps-composite", steps(), rulebase.clone()),
    );
    assert_targets(
        "composite with sensor noise",
        &step_figures(
            dir.path(),
            "steps-noise",
            steps().with(noise()),
            rulebase.clone(),
        ),
    );
    // The paper's law, the same rules: the start-up transient pushes the low-speed rules
    // far from their mined values, and the step to 0.15 m/s pays for it.
    let paper = step_figures(
        dir.path(),
        "steps-paper",
        steps(),
        rulebase.with(nf("law", "lyapunov")),
    );
    let to_slow = paper.iter().find(|s| s.speeds_m_per_s.1 == 0.15).unwrap();
    assert!(
        to_slow.peak_m > 1e-3,
        "the paper's law: peak {} um after the step to 0.15 m/s",
        to_slow.peak_m * 1e6
    );
}

#[test]
fn from_zero_weights_the_composite_law_settles_within_two_seconds() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("tuning-zero");
    let run = run_pair(
        dir.path(),
        &plant_config(&instance, 10.0, Toml::new()),
        &nf_daemon(&instance, Toml::new()),
    );
    let settled = figures::settled(
        &run.plant_trace.column("time_s"),
        &run.plant_trace.column("position_m"),
    )
    .expect("|e| ends below 10 um");
    assert!(settled < 2.0, "|e| below 10 um only after {settled} s");
}

/// The worst relative error of the learnt curve on [0.05, 1] m/s after a 60 s sweep from
/// zero weights.
fn sweep_error(dir: &Path, tag: &str, sensors: Toml, params: Toml) -> f64 {
    let case = dir.join(tag);
    std::fs::create_dir(&case).unwrap();
    let instance = unique_instance(tag);
    run_pair(
        &case,
        &plant_config(
            &instance,
            65.0,
            Toml::new()
                .set("belt.profile", "sweep")
                .set("belt.from_m_per_s", 0.05)
                .set("belt.to_m_per_s", 1.0)
                .set("belt.start_s", 3.0)
                .set("belt.end_s", 63.0)
                .with(sensors),
        ),
        &nf_daemon(
            &instance,
            params
                .with(nf("save_to", "learnt.toml"))
                .with(paths_in(&case)),
        ),
    );
    let (partition, theta) = Rulebase::load(&case.join("learnt.toml"))
        .unwrap()
        .to_model();
    partition.worst_relative_error(&theta, stribeck, 0.05, 1.0, 400)
}

#[test]
fn a_slow_sweep_teaches_the_composite_law_the_whole_curve() {
    let dir = TempDir::new().unwrap();
    let with_sensor = sweep_error(
        dir.path(),
        "sweep-force",
        Toml::new()
            .set("sensor.force_sensor", true)
            .set("sensor.force_noise_n", 0.05)
            .set("sensor.seed", 5),
        Toml::new(),
    );
    assert!(with_sensor < 0.02, "with the force sensor: {with_sensor}");
    let without = sweep_error(dir.path(), "sweep-observer", Toml::new(), Toml::new());
    assert!(without < 0.02, "from the equation of motion: {without}");
    // The paper's law learns only where the loop is: the rules it passed keep what made
    // the error vanish there, with their neighbours still at zero.
    let paper = sweep_error(
        dir.path(),
        "sweep-paper",
        Toml::new(),
        nf("law", "lyapunov"),
    );
    assert!(paper > 0.2, "the paper's law: {paper}");
}

#[test]
fn adaptation_is_held_resumed_and_saved_on_a_running_daemon() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("tuning-knob");
    let (_plant, daemon) = lockstep_pair(
        dir.path(),
        &instance,
        // A calm budget: the swap below must not roll back on a host's stall.
        Toml::new()
            .model("neuro_fuzzy")
            .calm()
            .set("trace.weights_path", "weights.csv")
            .set("trace.weights_every_ticks", 1)
            .set("summary.json_path", "summary.json")
            .with(paths_in(dir.path())),
        100,
    );
    let answer = |args: &[&str]| {
        let out = ctl(dir.path(), &instance, args);
        assert!(out.status.success(), "{args:?}: {}", out.stderr);
        json(&out)
    };
    // Held early in the start-up transient, while the weights move fast.
    let held = answer(&["model", "adapt", "off"]);
    assert_eq!(held["adapting"], false, "{held}");
    let held_at = held["tick"].as_u64().unwrap();
    assert!(status(&instance).adaptation_held);
    wait_for_ticks(dir.path(), &instance, held_at + 3000);
    let saved_path = dir.path().join("saved.toml");
    let saved = answer(&["model", "save", &saved_path.display().to_string()]);
    assert_eq!(saved["model"], "neuro-fuzzy", "{saved}");
    let resumed = answer(&["model", "adapt", "on"]);
    let resumed_at = resumed["tick"].as_u64().unwrap();
    assert!(!status(&instance).adaptation_held);
    wait_for_ticks(dir.path(), &instance, resumed_at + 3000);

    // Bad requests are refused by name, and change nothing.
    let nowhere = ctl(
        dir.path(),
        &instance,
        &["model", "save", "/no/such/dir/x.toml"],
    );
    assert!(!nowhere.status.success());
    assert!(
        nowhere.stderr.contains("outside the directory"),
        "{}",
        nowhere.stderr
    );
    let bad = ctl(dir.path(), &instance, &["model", "adapt", "maybe"]);
    bad.ended(ExitCode::Usage);
    assert!(json(&ctl(dir.path(), &instance, &["swap", &so("stribeck")]))["generation"] == 2);
    let stateless = ctl(
        dir.path(),
        &instance,
        &["model", "save", &saved_path.display().to_string()],
    );
    assert!(!stateless.status.success());
    assert!(
        stateless.stderr.contains("has no document"),
        "{}",
        stateless.stderr
    );
    let out = stop(daemon);
    let summary = read_json(&dir.path().join("summary.json"));
    assert_eq!(summary["loop_allocations"], 0, "{summary}\n{}", out.stderr);

    // The weights: moving before the hold, constant through it, moving after it.
    let weights = Trace::read(&dir.path().join("weights.csv"));
    let theta: Vec<Vec<f64>> = weights.rows.iter().map(|r| r[1..].to_vec()).collect();
    // A row holds the weights after the tick its time names (the writer may drop rows it
    // cannot keep up with, counted, so rows are found by their time, not their index);
    // allow a tick either side of each answer.
    let times = weights.column("time_s");
    let row = |tick: u64| {
        times
            .iter()
            .position(|t| (t * 1000.0).round() as u64 >= tick)
            .unwrap_or(times.len())
    };
    let during = &theta[row(held_at + 1)..row(resumed_at - 1)];
    assert!(during.len() > 1000, "{} rows held", during.len());
    assert!(
        during.iter().all(|t| t == &during[0]),
        "the weights moved while held"
    );
    assert_ne!(
        theta[row(held_at) - 50],
        during[0],
        "moving before the hold"
    );
    assert_ne!(*theta.last().unwrap(), during[0], "moving after the hold");
    // The saved rulebase holds the weights of the hold (the tick it was saved at).
    let (_, saved_theta) = Rulebase::load(&saved_path).unwrap().to_model();
    assert_eq!(saved_theta.as_slice(), during[0].as_slice());
    // Nothing half-written was left beside it.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}
