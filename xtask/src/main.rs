//! Project tasks, run as `cargo xtask <task>`:
//!
//! - `demo [--out DIR]`: builds everything (release) and runs the experiment set of
//!   `configs/experiments/`, each case as a real `tribo-plant` and a real `tribod` process
//!   over iceoryx2 in lockstep (the identification run first, then `tribo-mine` on its
//!   trace), and writes `report.md` with plots; prints the summary table.
//! - `setup`: the first step of `test` alone (CI runs it before its lints, which build
//!   the C plugin too).
//! - `test [ARGS..]`: installs the system packages the suite needs when they are missing
//!   (as root, with apt-get; otherwise it stops first, naming the command), builds every
//!   binary and plugin, then runs the whole test suite
//!   (`cargo test --workspace --no-fail-fast ARGS..`): every test binary runs even after
//!   one fails, and the run ends with a list of every failed test.
//! - `deb [--version V] [--bin-dir DIR] [--out DIR]`: the Debian package and its debug
//!   symbols (`deb.rs`), from a release build unless given a directory of binaries.
//! - `sweep GRID [--out DIR] [--jobs N] [--shard K/N] [--traces] [--bin-dir DIR]`: one
//!   experiment case over a grid of config values, a lockstep pair a cell, several at once;
//!   `sweep-merge GRID --out DIR SHARD..` joins shards, `sweep-map DIR --x KEY --y KEY
//!   --figure NAME [--log]` draws a heat map of one figure (see `sweep.rs`).
//! - `bench [REV]`: the hot path's criterion benchmarks on REV (default `HEAD~1`) and on
//!   the working tree, in one run, compared (see `bench.rs`); never part of CI.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::Instant;

use anyhow::{Context, Result, bail};

mod bench;
mod deb;
mod experiments;
mod report;
mod sweep;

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

fn x_ref(exp: &experiments::Experiment) -> f64 {
    exp.daemon
        .get("control")
        .and_then(|c| c.get("x_ref_m"))
        .and_then(|v| v.as_float())
        .unwrap_or(0.0)
}

fn demo(out: &Path) -> Result<()> {
    println!("building the workspace (release)...");
    let mut build = cargo();
    build.args(["build", "--release", "--workspace", "--quiet"]);
    status(build)?;
    let bin = root().join("target/release");
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let out = out.canonicalize()?;
    let all = experiments::load_all(&root().join("configs/experiments"))?;

    let bar = indicatif::ProgressBar::new(all.len() as u64 + 1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} [{elapsed}] {msg}")
            .expect("a valid template"),
    );
    // Spin lockstep where each side has a core of its own, else the wake-up events.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let wait = tribo_plant::config::Wait::for_cores(cores);
    println!("lockstep: {wait:?} ({cores} cores available)");
    let started = Instant::now();
    let mut rulebase = None;
    let mut mining_report = String::new();
    let mut cases = Vec::new();
    for exp in &all {
        bar.set_message(exp.title.clone());
        let files = experiments::run(exp, &bin, &out, rulebase.as_deref(), wait)?;
        if exp.identification {
            bar.set_message("mining rules from the identification trace");
            let (rules, text) = experiments::mine(&bin, &files, &out)?;
            rulebase = Some(rules);
            mining_report = text;
        } else {
            let metrics = report::metrics(&files, x_ref(exp))?;
            cases.push(report::Case {
                exp,
                files,
                metrics,
            });
        }
        bar.inc(1);
    }
    bar.set_message("plots and report");
    let learning = plot_cases(&mut cases, &out, rulebase.as_deref())?;
    let (pngs, fonts) = report::png_beside_every_svg(&out)?;
    if !fonts {
        eprintln!(
            "no fonts found: the {pngs} PNGs have no text (install fonts-dejavu-core); the SVGs have it"
        );
    }
    report::write(&out, &cases, &mining_report, &learning)?;
    bar.inc(1);
    bar.finish_with_message(format!("done in {:.1} s", started.elapsed().as_secs_f64()));

    print_table(&cases);
    println!("report: {}", out.join("report.md").display());
    Ok(())
}

/// Each case's plots in `out`; a neuro-fuzzy case's learnt curve error too. Returns the
/// learning plots, by case title.
fn plot_cases(
    cases: &mut [report::Case],
    out: &Path,
    rulebase: Option<&Path>,
) -> Result<Vec<(String, String)>> {
    let mut learning = Vec::new();
    for case in cases.iter_mut() {
        report::plot_case(case, &out.join(format!("{}.svg", case.exp.name)))?;
        if case.metrics.steps.is_some() {
            report::plot_steps(case, &out.join(format!("{}-steps.svg", case.exp.name)))?;
        }
        if case.exp.is_neuro_fuzzy() {
            let plant_cfg = tribo_plant::config::PlantConfig::load(&case.files.plant_toml)
                .map_err(anyhow::Error::msg)?;
            let partition = report::partition(case.exp, rulebase)?;
            case.metrics.curve_error =
                Some(report::curve_error(&case.files, &plant_cfg, &partition)?);
            let svg = format!("{}-learning.svg", case.exp.name);
            report::plot_learning(case, &plant_cfg, &partition, &out.join(&svg))?;
            learning.push((case.exp.title.clone(), svg));
        }
    }
    Ok(learning)
}

/// The demo's table of cases, as the README shows it.
fn print_table(cases: &[report::Case]) {
    println!();
    println!(
        "{:<56} {:>10} {:>10} {:>10} {:>9} {:>10} {:>9} {:>8}",
        "case", "p-p [mm]", "mean [mm]", "RMS [mm]", "10um [s]", "peak [um]", "back [s]", "F [%]"
    );
    println!("{}", "-".repeat(130));
    for c in cases {
        let m = &c.metrics;
        let (peak, back) = match m.steps {
            Some((peak, back, _)) => (
                format!("{:.1}", peak * 1e6),
                back.map_or("never".to_owned(), |b| format!("{b:.3}")),
            ),
            None => ("-".to_owned(), "-".to_owned()),
        };
        println!(
            "{:<56} {:>10.4} {:>10.4} {:>10.4} {:>9} {:>10} {:>9} {:>8}",
            c.exp.title,
            m.cycle_p2p_m * 1e3,
            m.mean_error_m * 1e3,
            m.rms_error_m * 1e3,
            m.time_to_10um_s
                .map_or("never".to_owned(), |t| format!("{t:.3}")),
            peak,
            back,
            m.curve_error
                .map_or("-".to_owned(), |e| format!("{:.2}", e * 100.0)),
        );
    }
    println!("{}", "-".repeat(130));
    println!(
        "p-p and mean e over the last 5 s, RMS over the whole run, 10um: time after which |e| < 10 um;\n\
         peak, back: the worst peak |e| after a belt step and the worst time back under 10 um;\n\
         F: the learnt curve's worst relative error on [0.05, 1] m/s (plant ground truth)."
    );
}

/// What one `cargo test` run showed, read from its output as it streams past.
#[derive(Debug, Default)]
struct TestTally {
    passed: u64,
    failed: u64,
    ignored: u64,
    /// The test binary being run (`Running tests/hot_swap.rs (...)`).
    current: String,
    /// Each failed test, with the binary it is in.
    failures: Vec<String>,
    /// Test binaries that ended without a result line (a crash, a build error).
    broken: Vec<String>,
    /// The current binary printed its result line.
    saw_result: bool,
}

impl TestTally {
    fn line(&mut self, line: &str) {
        let trimmed = line.trim();
        if let Some(rest) = trimmed
            .strip_prefix("Running ")
            .or_else(|| trimmed.strip_prefix("Doc-tests "))
        {
            self.end_binary();
            self.current = rest.split(" (").next().unwrap_or(rest).to_owned();
            self.saw_result = false;
        } else if let Some(name) = trimmed
            .strip_prefix("test ")
            .and_then(|t| t.strip_suffix(" ... FAILED"))
        {
            self.failures.push(format!("{}: {name}", self.current));
        } else if let Some(result) = trimmed.strip_prefix("test result: ") {
            self.saw_result = true;
            let count = |word: &str| {
                result
                    .split(';')
                    .find_map(|part| {
                        part.trim()
                            .strip_suffix(word)?
                            .trim()
                            .rsplit(' ')
                            .next()?
                            .parse::<u64>()
                            .ok()
                    })
                    .unwrap_or(0)
            };
            self.passed += count("passed");
            self.failed += count("failed");
            self.ignored += count("ignored");
        }
    }

    fn end_binary(&mut self) {
        if !self.current.is_empty() && !self.saw_result {
            self.broken.push(self.current.clone());
        }
        self.current.clear();
    }
}

/// What the test suite needs from the system beyond a Rust toolchain: how to tell it is
/// there, and the Debian package that provides it.
const SYSTEM_NEEDS: [(Need, &str, &str); 11] = [
    (
        Need::File("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf"),
        "fonts-dejavu-core",
        "the measurement run's PNG plot",
    ),
    (
        Need::Command("systemd-analyze"),
        "systemd",
        "the units' verify and security rating",
    ),
    (Need::Command("cc"), "gcc", "the plugin written in C"),
    (
        Need::Command("systemd-nspawn"),
        "systemd-container",
        "the deployment test's systemd container",
    ),
    (
        Need::Command("curl"),
        "curl",
        "the deployment test's look at the live view inside the container",
    ),
    (
        Need::Command("promtool"),
        "prometheus",
        "the metrics test's Prometheus server and promtool",
    ),
    (
        Need::Command("dpkg-shlibdeps"),
        "dpkg-dev",
        "the package's shared-library dependencies",
    ),
    (Need::Command("lintian"), "lintian", "the package's check"),
    (
        Need::Command("man"),
        "man-db",
        "the deployment test's look at the installed man pages",
    ),
    (
        Need::Command("zsh"),
        "zsh",
        "the deployment test's load of the zsh completions",
    ),
    (
        Need::Command("fish"),
        "fish",
        "the deployment test's load of the fish completions",
    ),
];

#[derive(Debug, Clone, Copy)]
enum Need {
    File(&'static str),
    Command(&'static str),
}

impl Need {
    fn is_met(self) -> bool {
        match self {
            Need::File(path) => Path::new(path).exists(),
            Need::Command(name) => std::env::var_os("PATH").is_some_and(|paths| {
                std::env::split_paths(&paths).any(|dir| dir.join(name).is_file())
            }),
        }
    }
}

/// Installs the system packages the suite needs when they are missing and this process
/// may (root, with apt-get); otherwise stops before anything is built, naming the one
/// command that installs them. A missing package is never a failing test.
fn system_packages() -> Result<()> {
    let missing: Vec<_> = SYSTEM_NEEDS
        .iter()
        .filter(|(need, _, _)| !need.is_met())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let packages: Vec<&str> = missing.iter().map(|(_, package, _)| *package).collect();
    for (_, package, why) in &missing {
        println!("missing system package {package} (for {why})");
    }
    let root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|out| String::from_utf8_lossy(&out.stdout).trim() == "0");
    let apt = Need::Command("apt-get").is_met();
    if !(root && apt) {
        bail!(
            "the tests need system packages that are missing; install them with:\n    sudo apt-get install -y {}\nthen run `cargo xtask test` again",
            packages.join(" ")
        );
    }
    println!("installing {}", packages.join(" "));
    let mut update = Command::new("apt-get");
    update.args(["update", "-qq"]);
    status(update)?;
    let mut install = Command::new("apt-get");
    install
        .env("DEBIAN_FRONTEND", "noninteractive")
        .args(["install", "-y", "-qq", "--no-install-recommends"])
        .args(&packages);
    // Installed for the tests to start themselves: no package's service is started here
    // (a policy-rc.d that refuses every start, for the length of the install).
    let policy = Path::new("/usr/sbin/policy-rc.d");
    let ours = !policy.exists()
        && std::fs::write(
            policy,
            "#!/bin/sh
exit 101
",
        )
        .is_ok();
    if ours {
        let _ = Command::new("chmod").args(["0755"]).arg(policy).status();
    }
    let installed = status(install);
    if ours {
        let _ = std::fs::remove_file(policy);
    }
    installed?;
    if let Some((_, package, _)) = SYSTEM_NEEDS.iter().find(|(need, _, _)| !need.is_met()) {
        bail!("{package} was installed, but what the tests need of it is still missing");
    }
    Ok(())
}

fn test(extra: &[String]) -> Result<()> {
    system_packages()?;
    // The end-to-end tests start the binaries and load the plugin libraries: build them.
    let mut build = cargo();
    build.args(["build", "--workspace"]);
    status(build)?;
    // The deployment test installs the package, then upgrades it to the same code under
    // a newer version: both, from this build.
    let debs = root().join("target/debian-test");
    let _ = std::fs::remove_dir_all(&debs);
    let version = env!("CARGO_PKG_VERSION");
    for version in [version.to_owned(), format!("{version}+1")] {
        deb::build(&root().join("target/debug"), &version, &debs)?;
    }
    // Every test binary runs even after one fails, so one run shows every failure; the
    // output streams through (stderr folded into stdout, in order) and is tallied.
    let (reader, writer) = std::io::pipe().context("cannot make a pipe")?;
    let mut tests = cargo();
    tests
        .args(["test", "--workspace", "--no-fail-fast"])
        .args(extra)
        .stdout(writer.try_clone().context("cannot duplicate a pipe")?)
        .stderr(writer);
    let mut child = tests.spawn().context("cannot run cargo test")?;
    // The parent's copies of the writing end must go, or the reader never sees the end.
    drop(tests);
    let mut tally = TestTally::default();
    for line in std::io::BufRead::lines(std::io::BufReader::new(reader)) {
        let line = line.context("cannot read cargo test's output")?;
        println!("{line}");
        tally.line(&line);
    }
    tally.end_binary();
    let exit = child.wait().context("cannot wait for cargo test")?;
    println!();
    println!("== summary of every test binary that ran");
    for failure in &tally.failures {
        println!("FAILED  {failure}");
    }
    for binary in &tally.broken {
        println!("BROKEN  {binary} (ended without a result line)");
    }
    println!(
        "tests: {} passed, {} failed, {} skipped",
        tally.passed, tally.failed, tally.ignored
    );
    if !exit.success() {
        bail!(
            "cargo test failed ({exit}): {} failed tests, {} broken test binaries",
            tally.failures.len(),
            tally.broken.len()
        );
    }
    Ok(())
}

/// Where `docs/remote.md`'s metrics table begins and ends.
const TABLE_MARKS: (&str, &str) = (
    "<!-- the metrics table: written by `cargo xtask figures` from tribo_protocol::figures -->\n",
    "<!-- end of the metrics table -->",
);

/// Writes `docs/remote.md`'s metrics table from the one declaration of the figures (the
/// protocol crate's test checks that it is current).
fn figures() -> Result<()> {
    let path = root().join("docs/remote.md");
    let docs = std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?;
    let (begin, end) = TABLE_MARKS;
    let (Some(a), Some(b)) = (docs.find(begin), docs.find(end)) else {
        bail!(
            "{} has no metrics table marks ({begin:?} ... {end:?})",
            path.display()
        );
    };
    let a = a + begin.len();
    let table = tribo_protocol::figures::markdown_table();
    let updated = format!("{}{table}{}", &docs[..a], &docs[b..]);
    std::fs::write(&path, updated).with_context(|| format!("{}", path.display()))?;
    println!("wrote {}'s metrics table", path.display());
    Ok(())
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
                None => root().join("out/report"),
            };
            demo(&out)
        }
        Some("test") => test(&args[1..]),
        Some("setup") => system_packages(),
        Some("bench") => bench::run(&args[1..]),
        Some("deb") => deb::run(&args[1..]),
        Some("figures") => figures(),
        Some("sweep") => sweep::main(&args[1..], false),
        Some("sweep-merge") => sweep::main(&args[1..], true),
        Some("sweep-map") => sweep::map(&args[1..]),
        _ => {
            eprintln!(
                "usage: cargo xtask demo [--out DIR] | cargo xtask test [CARGO TEST ARGS..] | cargo xtask setup | cargo xtask deb [--version V] [--bin-dir DIR] [--out DIR] | cargo xtask bench [REV] | cargo xtask figures | cargo xtask sweep GRID [--out DIR] [--jobs N] [--shard K/N] [--traces] [--bin-dir DIR] | cargo xtask sweep-merge GRID --out DIR SHARD.. | cargo xtask sweep-map DIR --x KEY --y KEY --figure NAME [--log]"
            );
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
