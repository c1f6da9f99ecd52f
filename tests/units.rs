//! The systemd units as shipped (tribod, the plant simulator, the bridge): every line is
//! one systemd understands, and each is contained (`systemd-analyze security` rates each
//! at 2.5 or below). Neither check needs a running systemd; both need `systemd-analyze`,
//! which `.ci/run` installs.

use std::path::Path;
use std::process::Command;

use tribo_tests::*;

/// `systemd-analyze ARGS`, its status and stderr; a missing tool is a failure that says
/// what to install.
fn analyze(args: &[&str], manpath: &Path) -> (bool, String, String) {
    let out = Command::new("systemd-analyze")
        .args(args)
        .env("MANPATH", manpath)
        .output()
        .unwrap_or_else(|e| panic!("systemd-analyze: {e} (install the systemd package)"));
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The unit `name` as shipped, its binary path pointed at this build's (verify checks that
/// the program exists), written into `dir`.
fn unit(dir: &Path, name: &str, binary: &str) -> String {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs/systemd")
        .join(name);
    let text = std::fs::read_to_string(&shipped).unwrap();
    let installed = format!("/usr/bin/{binary}");
    assert!(text.contains(&installed), "{name} runs {installed}");
    let built = bin_dir().join(binary).display().to_string();
    write(dir, name, &text.replace(&installed, &built))
}

#[test]
fn every_unit_verifies_and_is_rated_safe() {
    let dir = TempDir::new().unwrap();
    let manpath = dir.path().join("man");
    for (name, binary, section) in [
        ("tribod.service", "tribod", "8"),
        ("tribo-plant.service", "tribo-plant", "1"),
        ("tribo-bridge.service", "tribo-bridge", "8"),
    ] {
        let file = unit(dir.path(), name, binary);
        // The unit's Documentation= names the binary's man page, which verify looks up:
        // the page the package installs, generated from this build.
        let page = Command::new(bin_dir().join(binary))
            .env(tribo_cli_docs::GENERATE, "man")
            .output()
            .unwrap();
        assert!(page.status.success(), "{binary}: no man page");
        let pages = manpath.join(format!("man{section}"));
        std::fs::create_dir_all(&pages).unwrap();
        std::fs::write(pages.join(format!("{binary}.{section}")), page.stdout).unwrap();
        // verify exits 0 on an unknown or malformed line, but says so on stderr.
        let (ok, _, stderr) = analyze(&["verify", &file], &manpath);
        assert!(ok && stderr.trim().is_empty(), "{name}: {stderr}");
        let (_, stdout, stderr) = analyze(&["security", "--offline=true", &file], &manpath);
        let rating: f64 = stdout
            .lines()
            .find_map(|l| l.split("Overall exposure level for ").nth(1))
            .and_then(|l| l.split(": ").nth(1))
            .and_then(|l| l.split_whitespace().next())
            .and_then(|x| x.parse().ok())
            .unwrap_or_else(|| panic!("{name}: no rating in\n{stdout}\n{stderr}"));
        assert!(rating <= 2.5, "{name}: exposure {rating}\n{stdout}");
    }
}

#[test]
fn the_daemon_unit_keeps_what_the_loop_needs() {
    // Containment must not take away what the daemon runs on: a line each, by name.
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/systemd/tribod.service"),
    )
    .unwrap();
    let has = |line: &str| text.lines().any(|l| l.trim() == line);
    for line in [
        "LimitRTPRIO=99",
        "LimitMEMLOCK=infinity",
        "ReadWritePaths=/dev/shm /tmp/iceoryx2",
        "PrivateTmp=no",
        "RemoveIPC=no",
        "Restart=always",
        "RestartPreventExitStatus=2 3 6",
        "StateDirectory=tribod tribod/stage",
        "SystemCallFilter=@system-service",
    ] {
        assert!(has(line), "tribod.service lacks {line:?}");
    }
    // SCHED_FIFO: realtime scheduling must not be restricted.
    assert!(!has("RestrictRealtime=yes"));
}
