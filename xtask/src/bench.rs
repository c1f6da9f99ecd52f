//! `cargo xtask bench [REV]`: the hot path's criterion benchmarks (one control tick, the
//! C ABI call, the IPC round trip), run on REV (default `HEAD~1`, checked out in a
//! worktree) and then on the working tree, one after the other in the same run, and
//! compared: the median of each, the ratio, and criterion's own change estimate. Timing
//! verdicts belong to such a run, never to the test suite; CI does not run it.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};

use crate::{cargo, root, status};

/// The benchmarks that guard the hot path: (package, bench target, its criterion groups).
const BENCHES: [(&str, &str, &[&str]); 3] = [
    ("tribod", "tick", &["control_tick", "handover"]),
    ("tribo-plugin-stribeck", "abi", &["stribeck_estimate"]),
    ("tribo-rt", "ipc", &["ipc_round_trip"]),
];

/// Criterion's baseline name for REV's figures.
const BASELINE: &str = "previous";

pub fn run(args: &[String]) -> Result<()> {
    let rev = args.first().map_or("HEAD~1", String::as_str);
    let root = root();
    let target = root.join("target");
    // Both runs' figures in one place, whichever tree wrote them.
    let criterion = target.join("criterion-compare");
    let sha = git(&root, &["rev-parse", "--short", rev])?;
    let worktree = target.join("bench-baseline").join(&sha);
    if !worktree.join("Cargo.toml").is_file() {
        let path = worktree
            .to_str()
            .context("a target path that is not UTF-8")?;
        git(
            &root,
            &["worktree", "add", "--detach", "--force", path, rev],
        )?;
    }
    println!("== {rev} ({sha}): saving the baseline {BASELINE:?}");
    benches(
        &worktree,
        &target,
        &criterion,
        &["--save-baseline", BASELINE],
    )?;
    println!("== the working tree, against {rev}");
    benches(&root, &target, &criterion, &["--baseline", BASELINE])?;
    println!();
    println!("{}", table(&criterion, &sha)?);
    Ok(())
}

/// Builds `tree` (release) and runs every bench of [`BENCHES`] in it, sharing the
/// workspace's target directory (the dependencies are built once) and `criterion` for the
/// figures.
fn benches(tree: &Path, target: &Path, criterion: &Path, extra: &[&str]) -> Result<()> {
    // The benches load the tree's own plugin libraries from the release directory.
    let mut build = cargo();
    build
        .current_dir(tree)
        .env("CARGO_TARGET_DIR", target)
        .args(["build", "--release", "--workspace"]);
    status(build)?;
    for (package, bench, _) in BENCHES {
        let mut cmd = cargo();
        cmd.current_dir(tree)
            .env("CARGO_TARGET_DIR", target)
            .env("CRITERION_HOME", criterion)
            .args(["bench", "-p", package, "--bench", bench, "--"])
            .args(extra);
        status(cmd)?;
    }
    Ok(())
}

/// Median of every benchmark that has both figures, REV's and the working tree's.
fn table(criterion: &Path, sha: &str) -> Result<String> {
    let mut out = format!(
        "{:<46} {:>14} {:>14} {:>8}\n",
        "benchmark",
        format!("{sha} median"),
        "now median",
        "ratio"
    );
    let mut rows = 0;
    for group in BENCHES.iter().flat_map(|(_, _, groups)| groups.iter()) {
        let dir = criterion.join(group);
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        let mut names: Vec<PathBuf> = entries.flatten().map(|e| e.path()).collect();
        names.sort();
        for bench in names {
            let (Some(before), Some(now)) = (
                median_ns(&bench.join(BASELINE)),
                median_ns(&bench.join("new")),
            ) else {
                continue;
            };
            let name = format!(
                "{group}/{}",
                bench.file_name().unwrap_or_default().to_string_lossy()
            );
            out.push_str(&format!(
                "{name:<46} {:>11.1} ns {:>11.1} ns {:>7.3}x\n",
                before,
                now,
                now / before
            ));
            rows += 1;
        }
    }
    if rows == 0 {
        bail!("no benchmark has both figures in {}", criterion.display());
    }
    out.push_str(
        "ratio: now over the baseline; these VMs are noisy, so read a ratio within a few per cent of 1 as no change",
    );
    Ok(out)
}

/// The median point estimate of criterion's `estimates.json` in `dir`, ns.
fn median_ns(dir: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(dir.join("estimates.json")).ok()?;
    let value: serde_json::Value = serde_json::from_str(&text).ok()?;
    value["median"]["point_estimate"].as_f64()
}

fn git(dir: &Path, args: &[&str]) -> Result<String> {
    let out = Command::new("git")
        .current_dir(dir)
        .args(args)
        .output()
        .context("cannot run git")?;
    if !out.status.success() {
        bail!(
            "git {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_owned())
}
