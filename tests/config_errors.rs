//! Bad configs through the real binaries: each refused with exit code 2 and a message that
//! names the key and its line.

use tribo_tests::*;

fn refused(binary: &std::path::Path, toml: &str) -> String {
    let dir = TempDir::new().unwrap();
    let cfg = write(dir.path(), "bad.toml", toml);
    let out = run(dir.path(), "bin", binary, &["--check", &cfg]);
    out.ended(ExitCode::Usage);
    out.stderr
}

#[test]
fn unknown_key() {
    let err = refused(&tribod(), "[control]\nkp_n_per_m = 700.0\nkd = 3.0\n");
    assert!(
        err.contains("line 3, control.kd: unknown field `kd`"),
        "{err}"
    );
}

#[test]
fn negative_mass() {
    let err = refused(&tribod(), "[plant]\nmass_kg = -0.6\n");
    assert!(
        err.contains("line 2, plant.mass_kg: must be > 0, got -0.6"),
        "{err}"
    );
}

#[test]
fn nan_gain() {
    let err = refused(&tribod(), "[control]\n\nkd_n_s_per_m = nan\n");
    assert!(
        err.contains("line 3, control.kd_n_s_per_m: must be finite, got NaN"),
        "{err}"
    );
}

#[test]
fn rate_zero() {
    let err = refused(&tribod(), "[loop]\nrate_hz = 0\n");
    assert!(
        err.contains("line 2, loop.rate_hz: must be in [1, 100000], got 0"),
        "{err}"
    );
}

#[test]
fn missing_plugin_file() {
    let err = refused(
        &tribod(),
        "[friction_model]\nplugin = \"plugins/libtribo_plugin_nope.so\"\n",
    );
    assert!(
        err.contains("line 2, friction_model.plugin: plugin file"),
        "{err}"
    );
    assert!(
        err.contains("libtribo_plugin_nope.so does not exist"),
        "{err}"
    );
}

#[test]
fn every_problem_is_reported_at_once() {
    let err = refused(&tribod(), "[plant]\nmass_kg = 0\n[control]\nu_max_n = -1\n");
    assert!(err.contains("2 problems"), "{err}");
    assert!(
        err.contains("plant.mass_kg") && err.contains("control.u_max_n"),
        "{err}"
    );
}

#[test]
fn wrong_type_is_named() {
    let err = refused(&tribod(), "[loop]\nrate_hz = \"fast\"\n");
    assert!(err.contains("line 2, loop.rate_hz"), "{err}");
}

#[test]
fn plant_config_errors_name_their_keys() {
    let err = refused(
        &tribo_plant(),
        "[friction]\nmodel = \"lugre\"\nsigma0_n_per_m = 0\n[belt]\nprofile = \"ramp\"\n",
    );
    assert!(
        err.contains("line 3, friction.sigma0_n_per_m: must be > 0"),
        "{err}"
    );
    assert!(
        err.contains("line 5, belt.profile: unknown profile \"ramp\""),
        "{err}"
    );
}

#[test]
fn a_missing_config_file_is_named() {
    let dir = TempDir::new().unwrap();
    let out = run(dir.path(), "bin", &tribod(), &["no-such.toml"]);
    out.refused(ExitCode::Usage, "no-such.toml: 1 problem");
    assert!(
        out.stderr.contains("cannot read the config file"),
        "{}",
        out.stderr
    );
}

#[test]
fn a_bad_cli_argument_is_refused() {
    let dir = TempDir::new().unwrap();
    let out = run(
        dir.path(),
        "bin",
        &tribod(),
        &["--instance", "a b", "x.toml"],
    );
    out.ended(ExitCode::Usage);
}
