//! Property-based fuzzing (proptest) of what comes from outside: config files and sensor
//! samples. Nothing panics, every refusal says what and where, and nothing a sample gate
//! accepts is unusable.

use std::path::Path;

use proptest::prelude::*;
use tribo_protocol::SensorSample;
use tribod::cycle::samples::{SampleGate, Verdict};

const FILE: &str = "/fuzz/tribod.toml";

/// Sections and keys of both config files, so that generated text reaches validation and
/// not only the TOML parser.
const KEYS: &[(&str, &[&str])] = &[
    (
        "loop",
        &[
            "mode",
            "rate_hz",
            "max_sensor_age_ms",
            "startup_timeout_ms",
            "sensor_timeout_ms",
            "overrun",
            "duration_s",
            "phase_lock_offset_us",
            "wait",
        ],
    ),
    (
        "control",
        &["law", "x_ref_m", "kp_n_per_m", "kd_n_s_per_m", "u_max_n"],
    ),
    (
        "plant",
        &[
            "mass_kg",
            "stiffness_n_per_m",
            "normal_force_n",
            "belt_speed_m_per_s",
        ],
    ),
    (
        "swap",
        &[
            "slew_ticks",
            "probation_ms",
            "budget_us",
            "activation_timeout_ms",
            "state_buffer_kib",
            "stage_dir",
        ],
    ),
    (
        "limits",
        &["x_ref_m", "kp_n_per_m", "kd_n_s_per_m", "u_max_n"],
    ),
    ("faults", &["max_belt_speed_m_per_s", "sensor_recovery"]),
    (
        "realtime",
        &[
            "policy",
            "priority",
            "cpu",
            "lock_memory",
            "timer_slack_ns",
            "require_rt",
        ],
    ),
    ("trace", &["queue_rows", "weights_every_ticks"]),
    ("summary", &["window_s"]),
    (
        "run",
        &[
            "mode",
            "duration_s",
            "period_s",
            "stale_after_periods",
            "startup_timeout_ms",
            "answer_timeout_ms",
        ],
    ),
    ("friction", &["model", "mu_static", "mu_coulomb"]),
    ("sensor", &["position_noise_m", "seed", "force_sensor"]),
    ("ipc", &["instance"]),
];

fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<f64>().prop_map(|v| format!("{v:?}").replace("NaN", "nan")),
        any::<i64>().prop_map(|v| v.to_string()),
        Just("nan".to_owned()),
        Just("-inf".to_owned()),
        Just("0".to_owned()),
        Just("-1.0".to_owned()),
        "[a-z-]{0,12}".prop_map(|s| format!("{s:?}")),
        any::<bool>().prop_map(|b| b.to_string()),
        (any::<f64>(), any::<f64>()).prop_map(|(a, b)| format!("[{a:?}, {b:?}]")),
    ]
}

fn config_text() -> impl Strategy<Value = String> {
    prop::collection::vec(
        (
            0..KEYS.len(),
            any::<prop::sample::Index>(),
            value(),
            0..20u8,
        ),
        0..12,
    )
    .prop_map(|entries| {
        let mut text = String::new();
        for (section, key, value, noise) in entries {
            let (name, keys) = KEYS[section];
            let key = key.get(keys);
            text.push_str(&format!("[{name}]\n{key} = {value}\n"));
            // Now and then a duplicate section, an unknown key or a broken line.
            match noise {
                0 => text.push_str(&format!("[{name}]\n")),
                1 => text.push_str("bogus_key = 1\n"),
                2 => text.push_str("= broken\n"),
                _ => {}
            }
        }
        text
    })
}

fn check_refusal(err: &tribo_rt::config::ConfigError) {
    let shown = err.to_string();
    assert!(shown.contains(FILE), "the file is not named: {shown}");
    assert!(!err.problems.is_empty());
    for p in &err.problems {
        assert!(!p.message.is_empty(), "an empty message in {shown}");
    }
}

/// 400 cases from a fixed seed, so that CI is reproducible; `PROPTEST_RNG_SEED` and
/// `PROPTEST_CASES` explore further (`PROPTEST_RNG_SEED=$RANDOM PROPTEST_CASES=20000`).
fn config() -> ProptestConfig {
    let mut config = ProptestConfig::default();
    if std::env::var_os("PROPTEST_CASES").is_none() {
        config.cases = 400;
    }
    if config.rng_seed == proptest::test_runner::RngSeed::Random {
        config.rng_seed = proptest::test_runner::RngSeed::Fixed(0x7121_0001);
    }
    config
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn any_text_is_a_config_or_a_clear_refusal(text in "\\PC{0,300}") {
        if let Err(e) = tribod::config::DaemonConfig::from_str(Path::new(FILE), &text) {
            check_refusal(&e);
        }
        if let Err(e) = tribo_plant::config::PlantConfig::from_str(Path::new(FILE), &text) {
            check_refusal(&e);
        }
    }

    #[test]
    fn generated_configs_are_valid_or_refused_by_key(text in config_text()) {
        match tribod::config::DaemonConfig::from_str(Path::new(FILE), &text) {
            Ok(cfg) => {
                // What validation let through is usable.
                prop_assert!(cfg.loop_.rate_hz >= 1.0 && cfg.loop_.rate_hz.is_finite());
                prop_assert!(cfg.control.u_max_n > 0.0);
                prop_assert!(cfg.limits.violations(&cfg.control).is_empty());
                prop_assert!(cfg.plant.mass_kg > 0.0);
            }
            Err(e) => check_refusal(&e),
        }
        if let Err(e) = tribo_plant::config::PlantConfig::from_str(Path::new(FILE), &text) {
            check_refusal(&e);
        }
    }

    #[test]
    fn the_sample_gate_accepts_only_usable_samples(
        samples in prop::collection::vec(
            (any::<u64>(), any::<u64>(), any::<f64>(), any::<f64>(), any::<f64>(), -3.0..3.0f64),
            1..200,
        )
    ) {
        let mut gate = SampleGate::new(2.0);
        let mut last_time = None;
        for (sequence, timestamp_ns, x, v, belt_noise, belt) in samples {
            let s = SensorSample {
                sequence: sequence % 1000,
                timestamp_ns: timestamp_ns % 1_000_000,
                plant_time_s: 0.0,
                position_m: x,
                velocity_m_per_s: v,
                belt_speed_m_per_s: if belt_noise.is_nan() { f64::NAN } else { belt },
                measured_friction_n: f64::NAN,
                flags: 0,
                reserved: 0,
            };
            if let Verdict::Accepted { .. } = gate.check(&s, 0) {
                prop_assert!(s.is_finite());
                prop_assert!(s.belt_speed_m_per_s.abs() <= 2.0);
                prop_assert!(last_time.is_none_or(|t| s.timestamp_ns > t));
                last_time = Some(s.timestamp_ns);
            }
        }
    }
}
