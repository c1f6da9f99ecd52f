//! The pre-flight, through the real `tribod`: every library that would kill the daemon
//! the moment it is mapped or first called is refused with a reason that names what
//! happened, by `--check` (exit 3) and by a live swap while the loop keeps ticking, and
//! nothing is left in the stage directory or in shared memory.

use std::path::{Path, PathBuf};

use tribo_rt::ipc::existing_services;
use tribo_tests::*;

/// A step limit short enough to keep the hanging case quick, long enough for any step of
/// a sound library on a loaded host.
const STEP_MS: u64 = 700;

/// A library that dies or hangs in the pre-flight, with the parameters that make it do
/// so and what the refusal must say.
struct Defect {
    what: &'static str,
    library: PathBuf,
    params: &'static str,
    reason: String,
}

impl Defect {
    /// `out` ended with `code` and said why, as this defect must be named.
    fn assert_refused(&self, out: &Finished, code: ExitCode) {
        eprintln!("defect: {}", self.what);
        out.refused(code, &self.reason);
    }
}

/// Every defect of this kind, in files under `dir`.
fn defects(dir: &Path) -> Vec<Defect> {
    // An interrupted copy: a real plugin cut to its first 4 KiB.
    let truncated = dir.join("libtribo_plugin_cut.so");
    let whole = std::fs::read(plugin("coulomb")).unwrap();
    std::fs::write(&truncated, &whole[..4096]).unwrap();
    // The C plugin's defective builds, beside the others (a plugin directory).
    let copied = |from: &str, name: &str| {
        let to = dir.join(name);
        std::fs::copy(from, &to).unwrap();
        to
    };
    let null_reset = copied(
        tribo_plugin_c_coulomb::NULL_RESET,
        "libtribo_plugin_c_null_reset.so",
    );
    let long_name = copied(
        tribo_plugin_c_coulomb::LONG_NAME,
        "libtribo_plugin_c_long_name.so",
    );
    let misbehave = plugin("test_misbehave");
    vec![
        Defect {
            what: "null-function",
            library: null_reset,
            params: "",
            reason: "the descriptor's reset function is null".into(),
        },
        Defect {
            what: "long-name",
            library: long_name,
            params: "",
            reason: "the descriptor's name claims 1099511627776 bytes".into(),
        },
        Defect {
            what: "truncated",
            library: truncated,
            params: "",
            reason: "the file is truncated".into(),
        },
        Defect {
            what: "data-entry",
            library: plugin("test_data_entry"),
            params: "",
            reason: "the entry symbol `tribo_plugin_entry` is a data object, not a function".into(),
        },
        Defect {
            what: "constructor-exits",
            library: plugin("test_exit_in_init"),
            params: "",
            reason: "the library's constructor exited with status 7".into(),
        },
        Defect {
            what: "estimate-segfaults",
            library: misbehave.clone(),
            params: "segfault_after_calls = 10",
            reason: "refused by the pre-flight: SIGSEGV in estimate".into(),
        },
        Defect {
            what: "estimate-exits-0",
            library: misbehave.clone(),
            params: "exit_after_calls = 10\nexit_status = 0",
            reason: "the library ended the process with status 0 in estimate".into(),
        },
        Defect {
            what: "estimate-hangs",
            library: misbehave,
            params: "sleep_after_calls = 10\nsleep_us = 60000000",
            reason: format!("estimate did not return within {STEP_MS} ms"),
        },
    ]
}

fn stage_dir(dir: &Path) -> PathBuf {
    let stage = dir.join("stage");
    std::fs::create_dir_all(&stage).unwrap();
    stage
}

fn assert_empty(dir: &Path) {
    let left: Vec<_> = std::fs::read_dir(dir).unwrap().collect();
    assert!(left.is_empty(), "left in {}: {left:?}", dir.display());
}

#[test]
fn check_refuses_each_load_time_defect_naming_what_happened() {
    let dir = TempDir::new().unwrap();
    let stage = stage_dir(dir.path());
    for defect in defects(dir.path()) {
        let instance = unique_instance(defect.what);
        let cfg = write(
            dir.path(),
            &format!("{}.toml", defect.what),
            &daemon_config(
                &instance,
                Toml::new()
                    .set("swap.stage_dir", &stage)
                    .set("swap.trial_step_ms", STEP_MS)
                    .set("friction_model.plugin", &defect.library)
                    .set(
                        "friction_model.params",
                        toml::from_str::<toml::Table>(defect.params).unwrap(),
                    ),
            ),
        );
        let out = run(dir.path(), defect.what, &tribod(), &["--check", &cfg]);
        defect.assert_refused(&out, ExitCode::Plugin);
        assert!(existing_services(&instance).unwrap().is_empty());
    }
    assert_empty(&stage);
}

#[test]
fn a_live_swap_refuses_each_load_time_defect_while_the_loop_ticks() {
    let dir = TempDir::new().unwrap();
    let instance = unique_instance("preflight-swap");
    let stage = stage_dir(dir.path());
    let (plant, daemon) = lockstep_pair(
        dir.path(),
        &instance,
        Toml::new()
            .set("swap.stage_dir", &stage)
            .set("swap.trial_step_ms", STEP_MS)
            .set("friction_model.plugin", plugin("stribeck"))
            .set("security.plugin_dirs", [bin_dir(), dir.path().to_owned()])
            .traced("daemon.csv"),
        500,
    );
    let before = status(&instance);
    for defect in defects(dir.path()) {
        let ticks_before = ticks(&instance);
        let params = write(dir.path(), "params.toml", defect.params);
        let library = defect.library.display().to_string();
        let out = ctl(
            dir.path(),
            &instance,
            &["swap", &library, "--params", &params],
        );
        defect.assert_refused(&out, ExitCode::Refused);
        // The loop went on through the refusal.
        wait_for_ticks(dir.path(), &instance, ticks_before + 200);
    }
    let after = status(&instance);
    assert_eq!(before.generation, after.generation);
    assert_eq!(before.model, after.model);
    assert_eq!(after.swaps.refused, 8);
    daemon.signal("TERM");
    let out = daemon.wait(std::time::Duration::from_secs(30));
    assert!(out.status.success(), "{}", out.stderr);
    drop(plant);
    // The actuator only ever saw the start-up model.
    let trace = Trace::read(&dir.path().join("daemon.csv"));
    assert!(trace.column("model_generation").iter().all(|&g| g == 1.0));
    assert_empty(&stage);
}
