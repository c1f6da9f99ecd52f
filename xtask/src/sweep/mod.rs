//! `cargo xtask sweep`: one experiment case over a grid of config values, each cell a real
//! `tribo-plant` and a real `tribod` process in lockstep, as the demo runs them, several
//! pairs at once; one table with a row a cell.
//!
//! ```toml
//! # a grid file
//! case = "../experiments/06-pd-stribeck.toml"     # relative to this file
//! [set]                                          # the same in every cell
//! "plant.run.duration_s" = 10.0
//! [grid]                                         # every combination, the last key fastest
//! "plant.belt.speed_m_per_s" = [0.1, 0.3, 0.5]  # a list
//! "daemon.control.kd_n_s_per_m" = { from = 2.0, to = 10.7, steps = 4 }         # a range
//! "daemon.friction_model.params.gamma" = { log_from = 0.1, log_to = 100.0, steps = 4 }
//! ```
//!
//! A key is a config key of the plant or of the daemon with its `plant.`/`daemon.` prefix;
//! `name[i]` reaches into an array of tables (`plant.belt.steps[1].speed_m_per_s`).
//!
//! - **Identification per truth.** A case with `rules = "mined"` needs rules mined on its
//!   own plant. Each distinct plant of the grid (the cell's `plant.` keys but the belt's and
//!   the run's, applied to the identification case beside the case) is identified and
//!   mined once, before the cells, and cached in `identification/<hash>/`.
//! - **Deterministic.** Lockstep gives the same samples whatever the pace, so the table is
//!   the same, bit for bit, however many pairs run at once. Wall times go to `times.csv`;
//!   a failure's reason is the daemon's or the plant's own words, without paths or
//!   instance names.
//! - **Resumable.** Each finished cell is `cells/<n>.json`, written whole; a sweep run again
//!   into the same directory runs only the cells not yet there.
//! - **Shards.** `--shard K/N` runs the cells whose number is K-1 modulo N; `sweep-merge`
//!   joins shards of one grid and one build into one table.
//! - **Provenance.** Every row names the commit and the SHA-256 of `tribod`, `tribo-plant`
//!   and the case's plugin.
//!
//! - **The page.** `report.md` beside the table lists the maps drawn so far and the cells,
//!   with their figures, reasons and, with `--traces`, links to their traces.
//!
//! Traces are deleted once a cell's figures are taken, unless `--traces`.

mod grid;
mod map;
mod page;
mod run;
mod table;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};

pub use grid::Grid;
pub use map::map;
pub use run::{Options, run};
pub use table::merge;

/// `cargo xtask sweep GRID [--out DIR] [--jobs N] [--shard K/N] [--traces] [--wait spin|event] [--bin-dir DIR]`
/// and `cargo xtask sweep-merge GRID --out DIR SHARD...`.
pub fn main(args: &[String], merging: bool) -> Result<()> {
    let mut grid = None;
    let mut out = None;
    let mut bin = None;
    let mut jobs = None;
    let mut shard = (0, 1);
    let mut traces = false;
    let mut wait = None;
    let mut shards = Vec::new();
    let mut it = args.iter();
    while let Some(arg) = it.next() {
        let mut value = |what: &str| {
            it.next()
                .cloned()
                .with_context(|| format!("{arg} needs {what}"))
        };
        match arg.as_str() {
            "--out" => out = Some(PathBuf::from(value("a directory")?)),
            "--bin-dir" if !merging => bin = Some(PathBuf::from(value("a directory")?)),
            "--jobs" if !merging => {
                let n = value("a number")?;
                jobs = Some(
                    n.parse::<usize>()
                        .ok()
                        .filter(|&n| n > 0)
                        .with_context(|| format!("--jobs {n:?}: give a number above 0"))?,
                );
            }
            "--shard" if !merging => {
                let s = value("K/N")?;
                shard = s
                    .split_once('/')
                    .and_then(|(k, n)| Some((k.parse::<usize>().ok()?, n.parse::<usize>().ok()?)))
                    .filter(|&(k, n)| n > 0 && (1..=n).contains(&k))
                    .map(|(k, n)| (k - 1, n))
                    .with_context(|| format!("--shard {s:?}: give K/N with 1 <= K <= N"))?;
            }
            "--traces" if !merging => traces = true,
            "--wait" if !merging => {
                let w = value("spin or event")?;
                wait = Some(match w.as_str() {
                    "spin" => tribo_plant::config::Wait::Spin,
                    "event" => tribo_plant::config::Wait::Event,
                    _ => bail!("--wait {w:?}: give spin or event"),
                });
            }
            flag if flag.starts_with("--") => bail!("unknown argument {flag:?}"),
            path if grid.is_none() => grid = Some(PathBuf::from(path)),
            path if merging => shards.push(PathBuf::from(path)),
            other => bail!("unexpected argument {other:?}"),
        }
    }
    let grid_file = grid.context("name the grid file")?;
    let grid = Grid::load(&grid_file)?;
    let out = out.unwrap_or_else(|| {
        crate::root().join("out/sweeps").join(
            grid_file
                .file_stem()
                .map_or("sweep".into(), |s| s.to_string_lossy().into_owned()),
        )
    });
    if merging {
        let rows = merge(&grid, &shards, &out)?;
        println!(
            "merged {} shards: {} cells in {}",
            shards.len(),
            rows.len(),
            out.join("sweep.csv").display()
        );
        return Ok(());
    }
    let bin = match bin {
        Some(dir) => dir,
        None => {
            println!("building the workspace (release)...");
            let mut build = crate::cargo();
            build.args(["build", "--release", "--workspace", "--quiet"]);
            crate::status(build)?;
            crate::root().join("target/release")
        }
    };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let opts = Options {
        bin: bin.canonicalize()?,
        out: {
            std::fs::create_dir_all(&out)?;
            out.canonicalize()?
        },
        jobs: jobs.unwrap_or((cores / 2).max(1)),
        shard,
        traces,
        wait,
    };
    let started = Instant::now();
    let rows = run(&grid, &opts)?;
    let failed = rows.iter().filter(|r| r.failure.is_some()).count();
    println!(
        "{} cells ({failed} failed) in {:.1} s: {}",
        rows.len(),
        started.elapsed().as_secs_f64(),
        opts.out.join("sweep.csv").display()
    );
    Ok(())
}
