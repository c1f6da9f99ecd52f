//! The plugin conformance suite on every shipped model, through the C ABI of its `.so`.

use tribo_plugin_api::conformance::check_library;
use tribo_tests::plugin;

#[test]
fn coulomb_library_conforms() {
    let report = check_library(&plugin("coulomb"), "").unwrap();
    assert_eq!(report.max_abs_estimate_n, 3.75);
    check_library(&plugin("coulomb"), "smoothing_velocity_m_per_s = 0.01").unwrap();
}

#[test]
fn stribeck_library_conforms() {
    let report = check_library(&plugin("stribeck"), "exponent = 2.0").unwrap();
    assert!((report.max_abs_estimate_n - 6.0).abs() < 1e-3);
}

#[test]
fn neuro_fuzzy_library_conforms() {
    check_library(&plugin("neuro_fuzzy"), "").unwrap();
    check_library(
        &plugin("neuro_fuzzy"),
        "law = \"velocity-error\"\nrules = 50",
    )
    .unwrap();
}

#[test]
fn the_suite_catches_a_model_that_breaks_its_contract() {
    // The misbehaving plugin returns NaN from its 101st call: the suite must say so.
    let failures = check_library(&plugin("test_misbehave"), "nan_after_calls = 100").unwrap_err();
    assert!(
        failures.iter().any(|f| f.contains("non-finite")),
        "{failures:?}"
    );
}
