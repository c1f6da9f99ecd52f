//! The neuro-fuzzy model through real processes (method section 7): rules mined from an
//! identification run by the real `tribo-mine`, the Lyapunov law removing the error from
//! mined and from zero weights, bounded weights, a non-increasing V, the ablation's offset,
//! and the adaptive model beating fixed models that do not match the truth.

use std::path::Path;

use tribo_plugin_neuro_fuzzy::dnfis::Partition;
use tribo_plugin_neuro_fuzzy::lyapunov::Lyapunov;
use tribo_plugin_neuro_fuzzy::rulebase::Rulebase;
use tribo_tests::*;

const F_N: f64 = 15.0;

fn stribeck_at_v0() -> f64 {
    3.75 + 2.25 * (-3.0f64).exp()
}

/// A daemon with the neuro-fuzzy model, writing its weights every tick; `extra` set too.
fn nf_daemon(instance: &str, extra: Toml) -> String {
    daemon_config(
        instance,
        Toml::new()
            .model("neuro_fuzzy")
            .set("trace.weights_every_ticks", 1)
            .with(extra),
    )
}

/// Runs a pair writing the weights too; returns the run and the weights trace.
fn run_with_weights(dir: &Path, plant_toml: &str, daemon_toml: &str) -> (PairRun, Trace) {
    let daemon_toml = format!("{daemon_toml}\nweights_path = \"weights.csv\"\n");
    let run = run_pair(dir, plant_toml, &daemon_toml);
    let weights = Trace::read(&dir.join("weights.csv"));
    (run, weights)
}

/// The time after which |e| stays below 10 um.
fn settling_time(trace: &Trace) -> Option<f64> {
    tribo_plant::figures::settled(&trace.column("time_s"), &trace.column("position_m"))
}

fn mean_abs_tail(trace: &Trace, from_s: f64) -> f64 {
    let x = trace.since(from_s).column("position_m");
    x.iter().map(|x| x.abs()).sum::<f64>() / x.len() as f64
}

fn theta_columns(weights: &Trace) -> Vec<Vec<f64>> {
    weights
        .header
        .iter()
        .enumerate()
        .filter(|(_, h)| h.starts_with("theta_"))
        .map(|(i, _)| weights.rows.iter().map(|r| r[i]).collect())
        .collect()
}

#[test]
fn from_zero_weights_the_error_vanishes_theta_stays_bounded_and_v_never_grows() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("nf-zero");
    let (run, weights) = run_with_weights(
        dir.path(),
        &plant_config(&instance, 10.0, Toml::new()),
        // The paper's law: V below is its Lyapunov function (gamma = 1e4).
        &nf_daemon(
            &instance,
            Toml::new()
                .set("friction_model.params.law", "lyapunov")
                .set("friction_model.params.save_to", "learnt.toml")
                .with(paths_in(dir.path())),
        ),
    );
    let settle = settling_time(&run.plant_trace).expect("|e| ends below 10 um");
    assert!(settle < 2.0, "|e| below 10 um only after {settle} s");
    // The learnt rulebase was saved at shutdown, with the final weights.
    let learnt = Rulebase::load(&dir.path().join("learnt.toml")).unwrap();
    let last_row = weights.rows.last().unwrap();
    let saved: Vec<f64> = learnt.rules.iter().map(|r| r.theta_n).collect();
    assert_eq!(
        saved.as_slice(),
        &last_row[1..],
        "saved weights are the final ones"
    );
    assert!(
        run.summary["limit_cycle_p2p_m"].as_f64().unwrap() < 1e-9,
        "no cycle"
    );

    let theta = theta_columns(&weights);
    assert_eq!(theta.len(), 13);
    assert!(
        theta.iter().flatten().all(|t| t.abs() <= F_N),
        "theta leaves the projection box"
    );

    // V = 1/2 z^T P z + |theta* - theta|^2 / (2 gamma), with theta* the best weights for
    // the true curve, on the plant's true state at every tick.
    let lyap = Lyapunov::solve(0.6, 763.0, 763.0, 10.7, 1e4, 1.0).unwrap();
    let partition = Partition::uniform(13, -0.2, 1.0);
    let truth = |v: f64| v.signum() * (3.75 + 2.25 * (-v.abs() / 0.1).exp());
    let theta_star = partition.best_weights(truth, -0.2, 1.0, 2000);
    let x = run.plant_trace.column("position_m");
    let v = run.plant_trace.column("velocity_m_per_s");
    let w_t = weights.column("time_s");
    let values: Vec<f64> = (0..w_t.len())
        .map(|k| {
            // The snapshot at tick n holds the weights after the update on sample n, which
            // acts from sample n + 1 on.
            let i = (w_t[k] * 1000.0).round() as usize + 1;
            let th: Vec<f64> = theta.iter().map(|c| c[k]).collect();
            lyap.v(
                x[i.min(x.len() - 1)],
                v[i.min(v.len() - 1)],
                &th,
                theta_star.as_slice(),
                1e4,
            )
        })
        .collect();
    // The guarantee assumes F is a function of v_r that the rules can represent (w = 0).
    // Within one rule spacing (0.1 m/s) of v_r = 0 the friction jumps (sgn) beyond what the
    // rules can represent, and while the block sticks it is set-valued:
    // there w != 0 and V may rise. Everywhere else it must not.
    let slip = run.plant_trace.column("belt_speed_m_per_s");
    let near_zero = |k: usize| {
        let i = ((w_t[k] * 1000.0).round() as usize + 1).min(v.len() - 1);
        (slip[i] - v[i]).abs() < 0.1
    };
    let mut checked = 0;
    for k in 0..values.len() - 1 {
        if near_zero(k) || near_zero(k + 1) {
            continue;
        }
        checked += 1;
        let rise = (values[k + 1] - values[k]) / values[k];
        assert!(
            rise < 1e-9,
            "V rose by a fraction {rise:e} at t = {} s",
            w_t[k]
        );
    }
    assert!(checked > 9000, "only {checked} ticks checked");
    assert!(values.last().unwrap() < &values[0], "V fell overall");
}

#[test]
fn from_mined_rules_the_error_vanishes_within_two_seconds() {
    let dir = TempDir::new().unwrap();
    // Identification: PD holds the block, the belt sweeps, the force sensor is noisy.
    let (_, mine) = mine_identification_rules(dir.path());
    assert!(
        mine.stdout.contains("RMSE against the true friction"),
        "{}",
        mine.stdout
    );
    let rules = Rulebase::load(&dir.path().join("rules.toml")).unwrap();
    assert_eq!(rules.rules.len(), 13);
    let (partition, theta0) = rules.to_model();
    let at_v0 = partition.basis(0.3).dot(&theta0);
    assert!(
        (at_v0 - stribeck_at_v0()).abs() < 0.02 * 6.0,
        "mined F(v0) = {at_v0}"
    );

    let instance = unique_instance("nf-mined");
    let rulebase = dir.path().join("rules.toml").display().to_string();
    let run = run_pair(
        dir.path(),
        &plant_config(&instance, 10.0, Toml::new()),
        &nf_daemon(
            &instance,
            Toml::new()
                .set("friction_model.params.rulebase", &rulebase)
                .with(paths_in(dir.path())),
        ),
    );
    let settle = settling_time(&run.plant_trace).expect("|e| ends below 10 um");
    assert!(settle < 2.0, "|e| below 10 um only after {settle} s");
}

#[test]
fn the_velocity_error_ablation_stalls_with_an_offset() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("nf-ablation");
    let run = run_pair(
        dir.path(),
        &plant_config(&instance, 10.0, Toml::new()),
        &nf_daemon(
            &instance,
            Toml::new().set("friction_model.params.law", "velocity-error"),
        ),
    );
    let offset = mean_abs_tail(&run.plant_trace, 5.0);
    assert!(
        offset > 1e-4,
        "the ablation law should leave an offset, got {offset} m"
    );
    let x = run.plant_trace.since(5.0).column("position_m");
    let v = run.plant_trace.since(5.0).column("velocity_m_per_s");
    assert!(v.iter().all(|v| v.abs() < 1e-6), "e' -> 0 all the same");
    assert!(
        x.iter().all(|xi| (xi - x[0]).abs() < 1e-6),
        "a constant offset"
    );
}

fn tail_error(plant_extra: Toml, daemon: impl Fn(&str) -> String, tag: &str) -> f64 {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance(tag);
    let run = run_pair(
        dir.path(),
        &plant_config(&instance, 10.0, plant_extra),
        &daemon(&instance),
    );
    mean_abs_tail(&run.plant_trace, 5.0)
}

fn stribeck_daemon(params: Toml) -> impl Fn(&str) -> String {
    move |instance| daemon_config(instance, Toml::new().model("stribeck").with(params.clone()))
}

#[test]
fn the_adaptive_model_beats_a_stribeck_model_thirty_percent_off() {
    let wrong = tail_error(
        Toml::new(),
        stribeck_daemon(
            Toml::new()
                .set("friction_model.params.mu_static", 0.28)
                .set("friction_model.params.mu_coulomb", 0.175)
                .set("friction_model.params.stribeck_velocity_m_per_s", 0.07),
        ),
        "wrong",
    );
    let adaptive = tail_error(Toml::new(), |i| nf_daemon(i, Toml::new()), "nf-vs-wrong");
    assert!(wrong > 1e-4, "the wrong model leaves {wrong} m");
    assert!(
        adaptive < 1e-3 * wrong,
        "adaptive {adaptive} m vs wrong Stribeck {wrong} m"
    );
}

#[test]
fn with_a_lugre_truth_the_adaptive_model_beats_fixed_stribeck_compensation() {
    let lugre = Toml::new()
        .set("friction.model", "lugre")
        .set("friction.viscous_n_s_per_m", 0.5);
    let fixed = tail_error(lugre.clone(), stribeck_daemon(Toml::new()), "lugre-fixed");
    let adaptive = tail_error(lugre, |i| nf_daemon(i, Toml::new()), "lugre-nf");
    assert!(
        fixed > 1e-5,
        "fixed Stribeck leaves {fixed} m against LuGre"
    );
    assert!(
        adaptive < 1e-3 * fixed,
        "adaptive {adaptive} m vs fixed {fixed} m"
    );
}

#[test]
fn with_sensor_noise_the_true_error_stays_small_and_the_estimate_finds_f_v0() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("nf-noise");
    let (run, weights) = run_with_weights(
        dir.path(),
        &plant_config(
            &instance,
            60.0,
            Toml::new()
                .set("sensor.position_noise_m", 1e-5)
                .set("sensor.velocity_noise_m_per_s", 1e-4)
                .set("sensor.seed", 3),
        ),
        &nf_daemon(&instance, Toml::new()),
    );
    // The true error (ground truth, not the noisy measurement) over the last 10 s.
    let x = run.plant_trace.since(50.0).column("position_m");
    let rms = (x.iter().map(|x| x * x).sum::<f64>() / x.len() as f64).sqrt();
    assert!(rms < 5e-6, "RMS true error {rms} m");
    // F_hat(v0) from the final weights.
    let theta = theta_columns(&weights);
    let last = nalgebra::DVector::from_iterator(13, theta.iter().map(|c| *c.last().unwrap()));
    let f_hat = Partition::uniform(13, -0.2, 1.0).basis(0.3).dot(&last);
    let f_true = stribeck_at_v0();
    assert!(
        ((f_hat - f_true) / f_true).abs() < 0.02,
        "F_hat(v0) = {f_hat}, F(v0) = {f_true}"
    );
}

#[test]
fn tribo_mine_refuses_bad_input_with_clear_errors() {
    let dir = TempDir::new().unwrap();
    let mine = |name: &str, text: &str, extra: &[&str]| {
        let input = write(dir.path(), name, text);
        let mut args = vec![input.as_str(), "--output", "out.toml"];
        args.extend_from_slice(extra);
        let out = run(dir.path(), "mine", &bin_dir().join("tribo-mine"), &args);
        out.ended(ExitCode::Usage);
        out.stderr
    };
    assert!(mine("empty.csv", "", &[]).contains("empty file"));
    assert!(
        mine(
            "header.csv",
            "slip_velocity_m_per_s,measured_friction_n\n",
            &[]
        )
        .contains("no data rows")
    );
    let missing = mine("missing.csv", "time_s,force_n\n0,1\n", &[]);
    assert!(
        missing.contains("missing column slip_velocity_m_per_s"),
        "{missing}"
    );
    let bad = mine(
        "bad.csv",
        "slip_velocity_m_per_s,measured_friction_n\n0.1,3.9\n0.2,abc\n",
        &[],
    );
    assert!(
        bad.contains("bad.csv:3: column measured_friction_n: \"abc\" is not a number"),
        "{bad}"
    );
    let narrow = mine(
        "narrow.csv",
        "slip_velocity_m_per_s,measured_friction_n\n0.3,3.8\n0.30001,3.8\n",
        &[],
    );
    assert!(narrow.contains("too narrow for 13 rules"), "{narrow}");
    assert!(!dir.path().join("out.toml").exists());
}
