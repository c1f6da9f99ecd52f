//! Compiles `coulomb.c` into shared objects with the C compiler the `cc` crate finds: the
//! plugin itself and two defective builds (a NULL `reset`, a name of 2^40 bytes). Their
//! paths reach the crate as environment variables (see `src/lib.rs`).

use std::path::PathBuf;
use std::process::Command;

fn main() {
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    let include = PathBuf::from("../api/include");
    println!("cargo:rerun-if-changed=coulomb.c");
    println!("cargo:rerun-if-changed=../api/include/tribo_plugin.h");
    let compiler = cc::Build::new().opt_level(2).get_compiler();
    for (var, file, define) in [
        ("TRIBO_C_PLUGIN", "libtribo_plugin_c_coulomb.so", None),
        (
            "TRIBO_C_PLUGIN_NULL_RESET",
            "libtribo_plugin_c_null_reset.so",
            Some("TRIBO_DEFECT_NULL_RESET"),
        ),
        (
            "TRIBO_C_PLUGIN_LONG_NAME",
            "libtribo_plugin_c_long_name.so",
            Some("TRIBO_DEFECT_LONG_NAME"),
        ),
    ] {
        let so = out.join(file);
        let mut cc: Command = compiler.to_command();
        cc.args([
            "-std=c11", "-Wall", "-Wextra", "-Werror", "-fPIC", "-shared",
        ])
        .arg("-I")
        .arg(&include);
        if let Some(define) = define {
            cc.arg(format!("-D{define}"));
        }
        cc.arg("-o").arg(&so).arg("coulomb.c").arg("-lm");
        let status = cc
            .status()
            .unwrap_or_else(|e| panic!("cannot run the C compiler: {e}"));
        assert!(
            status.success(),
            "the C compiler failed on coulomb.c ({file})"
        );
        println!("cargo:rustc-env={var}={}", so.display());
    }
}
