//! Project tasks, run as `cargo xtask <task>`:
//!
//! - `demo [--out DIR]`: builds everything (release) and runs the demo cases, each as a real
//!   `tribo-plant` and a real `tribod` process over iceoryx2 in lockstep, then prints the
//!   results table and where the traces are.
//! - `test [ARGS..]`: builds every binary and plugin, then runs the whole test suite
//!   (`cargo test --workspace ARGS..`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

/// One demo case: a plant config and a daemon config from `configs/`.
struct Case {
    name: &'static str,
    title: &'static str,
    plant: &'static str,
    daemon: &'static str,
}

const CASES: &[Case] = &[
    Case {
        name: "open-loop",
        title: "open loop, Stribeck truth",
        plant: "configs/plant/stribeck.toml",
        daemon: "configs/demo/open-loop.toml",
    },
    Case {
        name: "pd-kd2",
        title: "PD only, Kd = 2 N s/m",
        plant: "configs/plant/stribeck.toml",
        daemon: "configs/demo/pd-kd2.toml",
    },
    Case {
        name: "pd",
        title: "PD only, Kd = 10.7 N s/m",
        plant: "configs/plant/stribeck.toml",
        daemon: "configs/demo/pd.toml",
    },
    Case {
        name: "pd-coulomb",
        title: "PD + Coulomb plugin",
        plant: "configs/plant/stribeck.toml",
        daemon: "configs/demo/pd-coulomb.toml",
    },
    Case {
        name: "pd-stribeck",
        title: "PD + Stribeck plugin (true constants)",
        plant: "configs/plant/stribeck.toml",
        daemon: "configs/demo/pd-stribeck.toml",
    },
];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lives in the workspace root")
        .to_owned()
}

fn cargo() -> Command {
    let mut cmd = Command::new(std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into()));
    cmd.current_dir(root());
    cmd
}

fn status(mut cmd: Command) -> Result<()> {
    let status = cmd
        .status()
        .with_context(|| format!("cannot run {cmd:?}"))?;
    if !status.success() {
        bail!("{cmd:?} failed: {status}");
    }
    Ok(())
}

/// Waits for `child`, killing it after `watchdog`.
fn wait(mut child: Child, what: &str, watchdog: Duration) -> Result<()> {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait()? {
            if !status.success() {
                bail!("{what} failed: {status} (see its log)");
            }
            return Ok(());
        }
        if start.elapsed() > watchdog {
            let _ = child.kill();
            let _ = child.wait();
            bail!("{what} did not finish within {watchdog:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn demo(out: &Path) -> Result<()> {
    println!("building the workspace (release)...");
    let mut build = cargo();
    build.args(["build", "--release", "--workspace", "--quiet"]);
    status(build)?;
    let bin = root().join("target/release");
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;

    let mut results = Vec::new();
    for (i, case) in CASES.iter().enumerate() {
        let dir = out.join(case.name);
        std::fs::create_dir_all(&dir)?;
        let instance = format!("demo-{}-{}", std::process::id(), case.name);
        let log =
            |name: &str| -> Result<Stdio> { Ok(std::fs::File::create(dir.join(name))?.into()) };
        let started = Instant::now();
        print!("[{}/{}] {:<40}", i + 1, CASES.len(), case.title);
        let plant = Command::new(bin.join("tribo-plant"))
            .arg(root().join(case.plant))
            .args(["--instance", &instance, "--trace"])
            .arg(dir.join("plant.csv"))
            .stdout(log("plant.log")?)
            .stderr(log("plant.stderr")?)
            .spawn()
            .context("cannot start tribo-plant")?;
        let daemon = Command::new(bin.join("tribod"))
            .arg(root().join(case.daemon))
            .args(["--instance", &instance, "--trace"])
            .arg(dir.join("daemon.csv"))
            .arg("--summary-json")
            .arg(dir.join("summary.json"))
            .stdout(log("daemon.log")?)
            .stderr(log("daemon.stderr")?)
            .spawn()
            .context("cannot start tribod")?;
        let daemon_done = wait(daemon, "tribod", Duration::from_secs(120));
        let plant_done = wait(plant, "tribo-plant", Duration::from_secs(30));
        daemon_done
            .and(plant_done)
            .with_context(|| format!("case {} (logs in {})", case.name, dir.display()))?;
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json"))?)?;
        println!(" done in {:.1} s", started.elapsed().as_secs_f64());
        results.push((case, summary));
    }

    let mm = |v: &serde_json::Value, key: &str| v[key].as_f64().unwrap_or(f64::NAN) * 1e3;
    println!();
    println!(
        "{:<40} {:>16} {:>16} {:>14}",
        "case", "cycle p-p [mm]", "mean e_ss [mm]", "RMS e [mm]"
    );
    println!("{}", "-".repeat(89));
    for (case, s) in &results {
        println!(
            "{:<40} {:>16.6} {:>16.6} {:>14.6}",
            case.title,
            mm(s, "limit_cycle_p2p_m"),
            mm(s, "steady_state_error_m"),
            mm(s, "rms_error_m")
        );
    }
    let f_v0 = 3.75 + 2.25 * (-3.0f64).exp();
    println!("{}", "-".repeat(89));
    println!("cycle and e_ss over the last 5 s of a 20 s run; RMS over the whole run.");
    println!(
        "PD-only prediction: e_ss = F(v0) / (k + Kp) = {:.4} N / 1526 N/m = {:.6} mm",
        f_v0,
        f_v0 / 1526.0 * 1e3
    );
    println!(
        "traces (plant ground truth and daemon view): {}/<case>/{{plant,daemon}}.csv",
        out.display()
    );
    Ok(())
}

fn test(extra: &[String]) -> Result<()> {
    // The end-to-end tests start the binaries and load the plugin libraries: build them.
    let mut build = cargo();
    build.args(["build", "--workspace"]);
    status(build)?;
    let mut tests = cargo();
    tests.args(["test", "--workspace"]).args(extra);
    status(tests)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("demo") => {
            let out = match args.get(1).map(String::as_str) {
                Some("--out") => match args.get(2) {
                    Some(dir) => PathBuf::from(dir),
                    None => {
                        eprintln!("xtask demo: --out needs a directory");
                        return ExitCode::from(2);
                    }
                },
                Some(other) => {
                    eprintln!("xtask demo: unknown argument {other:?}");
                    return ExitCode::from(2);
                }
                None => root().join("out/demo"),
            };
            demo(&out)
        }
        Some("test") => test(&args[1..]),
        _ => {
            eprintln!("usage: cargo xtask demo [--out DIR] | cargo xtask test [CARGO TEST ARGS..]");
            return ExitCode::from(2);
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("xtask: {e:#}");
            ExitCode::FAILURE
        }
    }
}
