//! C is a first-class plugin language: the shipped header has the Rust ABI's layout, field
//! for field, and a plugin written in C against it alone passes the conformance suite
//! through its `.so` and runs in `tribod`.

use std::path::Path;
use std::process::Command;

use tribo_plugin_api::abi::{
    ABI_VERSION, MAX_DESCRIPTOR_STRING, ModelContext, PluginDescriptor, StrRef, TickInput,
    TickOutput, model_flags, status,
};
use tribo_plugin_api::conformance::check_library;
use tribo_plugin_api::host::Library;
use tribo_plugin_c_coulomb::LIBRARY;
use tribo_tests::*;

/// Every (name, value) the C compiler sees through the header: struct sizes, field
/// offsets, and the constants.
fn c_layout(dir: &Path) -> Vec<(String, u64)> {
    let mut probe = String::from(
        "#include <stdio.h>\n#include <stddef.h>\n#include \"tribo_plugin.h\"\n#define S(t) printf(\"sizeof %s %zu\\n\", #t, sizeof(t));\n#define O(t, f) printf(\"offsetof %s.%s %zu\\n\", #t, #f, offsetof(t, f));\n#define C(c) printf(\"const %s %llu\\n\", #c, (unsigned long long)(c));\nint main(void) {\n",
    );
    for (ty, fields) in C_FIELDS {
        probe.push_str(&format!("S({ty})\n"));
        for f in *fields {
            probe.push_str(&format!("O({ty}, {f})\n"));
        }
    }
    for c in [
        "TRIBO_ABI_VERSION",
        "TRIBO_MAX_DESCRIPTOR_STRING",
        "TRIBO_STATUS_OK",
        "TRIBO_STATUS_ERROR",
        "TRIBO_STATUS_PANICKED",
        "TRIBO_STATUS_BUFFER_TOO_SMALL",
        "TRIBO_STATUS_INVALID_ARGUMENT",
        "TRIBO_MODEL_PASSIVE",
        "TRIBO_MODEL_ADAPTIVE",
        "TRIBO_MODEL_USES_GAINS",
    ] {
        probe.push_str(&format!("C({c})\n"));
    }
    probe.push_str("return 0;\n}\n");
    let source = write(dir, "layout.c", &probe);
    let include = Path::new(env!("CARGO_MANIFEST_DIR")).join("../plugins/api/include");
    let exe = dir.join("layout");
    let built = Command::new("cc")
        .args(["-std=c11", "-Wall", "-Werror", "-I"])
        .arg(&include)
        .arg("-o")
        .arg(&exe)
        .arg(&source)
        .output()
        .expect("a C compiler (cc)");
    assert!(
        built.status.success(),
        "{}",
        String::from_utf8_lossy(&built.stderr)
    );
    let out = Command::new(&exe).output().unwrap();
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let mut words = l.split_whitespace();
            let (_, name, value) = (words.next(), words.next().unwrap(), words.next().unwrap());
            (name.to_owned(), value.parse().unwrap())
        })
        .collect()
}

const C_FIELDS: &[(&str, &[&str])] = &[
    ("tribo_str_ref", &["ptr", "len"]),
    (
        "tribo_model_context",
        &[
            "mass_kg",
            "stiffness_n_per_m",
            "normal_force_n",
            "belt_speed_m_per_s",
            "kp_n_per_m",
            "kd_n_s_per_m",
            "x_ref_m",
            "u_max_n",
            "period_s",
        ],
    ),
    (
        "tribo_tick_input",
        &[
            "time_s",
            "period_s",
            "slip_velocity_m_per_s",
            "position_m",
            "velocity_m_per_s",
            "error_m",
            "error_rate_m_per_s",
            "measured_friction_n",
        ],
    ),
    ("tribo_tick_output", &["friction_n", "flags", "reserved"]),
    (
        "tribo_plugin_descriptor",
        &[
            "abi_version",
            "descriptor_size",
            "context_size",
            "input_size",
            "output_size",
            "flags",
            "name",
            "version",
            "state_format",
            "create",
            "destroy",
            "estimate",
            "reset",
            "export_state",
            "import_state",
            "last_error",
            "diagnostics",
        ],
    ),
];

/// The same figures from the Rust definitions, under the C names.
fn rust_layout() -> Vec<(String, u64)> {
    use std::mem::{offset_of, size_of};
    let mut all = Vec::new();
    let mut put = |name: String, value: usize| all.push((name, value as u64));
    macro_rules! layout {
        ($c:literal, $rust:ty, [$($field:ident),*]) => {
            put(format!("{}", $c), size_of::<$rust>());
            $(put(format!("{}.{}", $c, stringify!($field)), offset_of!($rust, $field));)*
        };
    }
    layout!("tribo_str_ref", StrRef, [ptr, len]);
    layout!(
        "tribo_model_context",
        ModelContext,
        [
            mass_kg,
            stiffness_n_per_m,
            normal_force_n,
            belt_speed_m_per_s,
            kp_n_per_m,
            kd_n_s_per_m,
            x_ref_m,
            u_max_n,
            period_s
        ]
    );
    layout!(
        "tribo_tick_input",
        TickInput,
        [
            time_s,
            period_s,
            slip_velocity_m_per_s,
            position_m,
            velocity_m_per_s,
            error_m,
            error_rate_m_per_s,
            measured_friction_n
        ]
    );
    layout!(
        "tribo_tick_output",
        TickOutput,
        [friction_n, flags, reserved]
    );
    layout!(
        "tribo_plugin_descriptor",
        PluginDescriptor,
        [
            abi_version,
            descriptor_size,
            context_size,
            input_size,
            output_size,
            flags,
            name,
            version,
            state_format,
            create,
            destroy,
            estimate,
            reset,
            export_state,
            import_state,
            last_error,
            diagnostics
        ]
    );
    for (name, value) in [
        ("TRIBO_ABI_VERSION", ABI_VERSION as usize),
        ("TRIBO_MAX_DESCRIPTOR_STRING", MAX_DESCRIPTOR_STRING),
        ("TRIBO_STATUS_OK", status::OK as usize),
        ("TRIBO_STATUS_ERROR", status::ERROR as usize),
        ("TRIBO_STATUS_PANICKED", status::PANICKED as usize),
        (
            "TRIBO_STATUS_BUFFER_TOO_SMALL",
            status::BUFFER_TOO_SMALL as usize,
        ),
        (
            "TRIBO_STATUS_INVALID_ARGUMENT",
            status::INVALID_ARGUMENT as usize,
        ),
        ("TRIBO_MODEL_PASSIVE", model_flags::PASSIVE as usize),
        ("TRIBO_MODEL_ADAPTIVE", model_flags::ADAPTIVE as usize),
        ("TRIBO_MODEL_USES_GAINS", model_flags::USES_GAINS as usize),
    ] {
        put(name.to_owned(), value);
    }
    all
}

#[test]
fn the_c_header_has_the_layout_of_the_rust_abi() {
    let dir = TempDir::new().unwrap();
    let c = c_layout(dir.path());
    let rust = rust_layout();
    assert_eq!(
        c.len(),
        rust.len(),
        "the header and the ABI list other fields"
    );
    for ((c_name, c_value), (r_name, r_value)) in c.iter().zip(&rust) {
        assert_eq!(c_name, r_name);
        assert_eq!(c_value, r_value, "{c_name}: C {c_value}, Rust {r_value}");
    }
}

#[test]
fn the_c_plugin_conforms_through_its_library() {
    let library = Path::new(LIBRARY);
    let report = check_library(library, "").unwrap();
    assert_eq!(report.max_abs_estimate_n, 3.75);
    let report = check_library(library, "# half again\nmu_coulomb = 0.5\n").unwrap();
    assert_eq!(report.max_abs_estimate_n, 7.5);
    // Its parameters are checked, and the message reaches the host.
    let lib = Library::load(library).unwrap();
    assert_eq!(lib.name(), "c-coulomb");
    let err = lib
        .instantiate(
            "mu_coulomb = 0.25\nsmoothing = 1",
            &tribo_plugin_api::conformance::default_context(),
        )
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("unknown or malformed parameter: smoothing = 1"),
        "{err}"
    );
}

#[test]
fn tribod_runs_the_c_plugin() {
    // (Its defective builds are refused by name in tests/preflight.rs, with the other
    // libraries that must never be mapped.)
    let dir = TempDir::new().unwrap();
    let cfg = write(
        dir.path(),
        "daemon.toml",
        &daemon_config(
            &unique_instance("c-plugin"),
            Toml::new().set("friction_model.plugin", LIBRARY),
        ),
    );
    let good = run(dir.path(), "check", &tribod(), &["--check", &cfg]);
    assert!(good.status.success(), "{}", good.stderr);
    assert!(
        good.stdout.contains("plugin c-coulomb 0.1.0") && good.stdout.contains("3.750000 N"),
        "{}",
        good.stdout
    );
}
