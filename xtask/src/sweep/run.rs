//! Running a sweep: the identification per truth, the cells as lockstep pairs, their
//! figures, failures and provenance.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::grid::{Grid, Point, identifies, with_keys};
use super::table::write_table;
use crate::experiments::{self, Experiment};
use crate::report;

/// How a sweep runs.
#[derive(Debug, Clone)]
pub struct Options {
    /// The binaries and plugins.
    pub bin: PathBuf,
    /// Where the table, the cells and the caches go.
    pub out: PathBuf,
    /// Pairs at once.
    pub jobs: usize,
    /// `(k, n)`: the cells whose number is k modulo n (k from 0).
    pub shard: (usize, usize),
    /// Keep each cell's traces.
    pub traces: bool,
    /// How both sides of each pair wait; `None`: spin where each pair has two cores.
    pub wait: Option<tribo_plant::config::Wait>,
}

/// What a sweep ran on: a row's provenance.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    /// `git describe --always --dirty` of the tree, or "unknown".
    pub commit: String,
    /// SHA-256 of `tribod`.
    pub tribod: String,
    /// SHA-256 of `tribo-plant`.
    pub plant: String,
    /// SHA-256 of the case's plugin ("" for none).
    pub plugin: String,
    /// The grid's hash.
    pub grid: String,
}

fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(format!("{:x}", Sha256::digest(&bytes)))
}

impl Provenance {
    fn of(grid: &Grid, exp: &Experiment, bin: &Path) -> Result<Self> {
        let commit = std::process::Command::new("git")
            .args(["describe", "--always", "--dirty", "--abbrev=12"])
            .current_dir(crate::root())
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map_or("unknown".to_owned(), |o| {
                String::from_utf8_lossy(&o.stdout).trim().to_owned()
            });
        let plugin = match exp.plugin() {
            Some(name) => sha256_file(&bin.join(name))?,
            None => String::new(),
        };
        Ok(Self {
            commit,
            tribod: sha256_file(&bin.join("tribod"))?,
            plant: sha256_file(&bin.join("tribo-plant"))?,
            plugin,
            grid: grid.hash.clone(),
        })
    }
}

/// One cell's row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// The cell's number.
    pub cell: usize,
    /// Its values, as the table writes them, in the grid's key order.
    pub values: Vec<String>,
    /// `None` when it ran, else why not.
    pub failure: Option<String>,
    /// Its figures (the demo's), by column name, as the table writes them.
    pub figures: BTreeMap<String, String>,
}

/// The figures' columns, in the table's order: the demo's table, and the steps'.
pub const FIGURES: [&str; 10] = [
    "p2p_mm",
    "mean_mm",
    "rms_mm",
    "rms_tail_mm",
    "time_to_10um_s",
    "steps_peak_um",
    "steps_back_s",
    "steps_steady_um",
    "weights_norm_n",
    "curve_error_pct",
];

fn figures_of(m: &report::Metrics) -> BTreeMap<String, String> {
    let never = |t: Option<f64>| t.map_or("never".to_owned(), |t| format!("{t}"));
    let none = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
    let (peak, back, steady) = match m.steps {
        Some((peak, back, steady)) => (
            format!("{}", peak * 1e6),
            never(back),
            format!("{}", steady * 1e6),
        ),
        None => Default::default(),
    };
    let values = [
        format!("{}", m.cycle_p2p_m * 1e3),
        format!("{}", m.mean_error_m * 1e3),
        format!("{}", m.rms_error_m * 1e3),
        format!("{}", m.rms_tail_m * 1e3),
        never(m.time_to_10um_s),
        peak,
        back,
        steady,
        none(m.final_weights_norm),
        none(m.curve_error.map(|e| e * 100.0)),
    ];
    FIGURES.iter().map(|k| k.to_string()).zip(values).collect()
}

/// The reason a cell failed, in the process's own words: its error lines, with the cell's
/// directory and instance taken out, so the same refusal reads the same in every run.
fn reason(dir: &Path, instance: &str, error: &anyhow::Error) -> String {
    let mut lines = Vec::new();
    for log in ["daemon.stderr", "plant.stderr"] {
        let text = std::fs::read_to_string(dir.join(log)).unwrap_or_default();
        lines.extend(
            text.lines()
                .filter(|l| {
                    l.starts_with("tribod:") || l.starts_with("tribo-plant:") || l.starts_with("  ")
                })
                .map(str::trim)
                .map(str::to_owned),
        );
        if !lines.is_empty() {
            break;
        }
    }
    if lines.is_empty() {
        lines.push(format!("{error:#}"));
    }
    let mut text = lines.join("; ");
    for (from, to) in [
        (format!("{}/", dir.display()), String::new()),
        (dir.display().to_string(), ".".to_owned()),
        (instance.to_owned(), "<instance>".to_owned()),
    ] {
        text = text.replace(&from, &to);
    }
    normalise_pids(&text)
}

/// `pid 1234` and `(pid 1234)` read `pid N`.
fn normalise_pids(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(i) = rest.find("pid ") {
        out.push_str(&rest[..i + 4]);
        rest = &rest[i + 4..];
        let digits = rest.bytes().take_while(u8::is_ascii_digit).count();
        if digits > 0 {
            out.push('N');
            rest = &rest[digits..];
        }
    }
    out.push_str(rest);
    out
}

/// The identification of each distinct plant the cells need, run and mined once each
/// (cached across runs); returns each cell's rulebase.
fn identify(
    grid: &Grid,
    exp: &Experiment,
    cells: &[(usize, Vec<Point>)],
    opts: &Options,
    wait: tribo_plant::config::Wait,
) -> Result<BTreeMap<usize, PathBuf>> {
    let mut rules = BTreeMap::new();
    if !exp.mined_rules {
        return Ok(rules);
    }
    let dir = grid.case.parent().unwrap_or(Path::new("."));
    let ident = experiments::load_all(dir)?
        .into_iter()
        .find(|e| e.identification)
        .with_context(|| {
            format!(
                "{} uses mined rules, and {} has no identification case",
                exp.name,
                dir.display()
            )
        })?;
    let mut done: BTreeMap<String, PathBuf> = BTreeMap::new();
    for (id, values) in cells {
        let keys = grid.keys_of(values).filter(|(k, _)| identifies(k));
        let plant = with_keys(&ident, keys)?;
        let hash = format!("{:x}", Sha256::digest(plant.plant_toml.as_bytes()))[..16].to_owned();
        if let Some(found) = done.get(&hash) {
            rules.insert(*id, found.clone());
            continue;
        }
        let out = opts.out.join("identification").join(&hash);
        let mined = out.join("rules.toml");
        if !mined.exists() {
            println!("identifying plant {hash} (the rules of cell {id} on)");
            let _ = std::fs::remove_dir_all(&out);
            std::fs::create_dir_all(&out)?;
            let plant = Experiment {
                name: "identification".into(),
                ..plant
            };
            let files = experiments::run(&plant, &opts.bin, &out, None, wait)?;
            let (written, _) = experiments::mine(&opts.bin, &files, &out)?;
            assert_eq!(written, mined);
            std::fs::remove_dir_all(out.join("identification"))?;
        }
        done.insert(hash, mined.clone());
        rules.insert(*id, mined);
    }
    Ok(rules)
}

/// Runs the sweep of `grid` as `opts` says; returns the rows, failed cells included.
pub fn run(grid: &Grid, opts: &Options) -> Result<Vec<Row>> {
    let exp = experiments::load(&grid.case)?;
    if exp.identification {
        bail!(
            "{}: the identification case is not swept",
            grid.case.display()
        );
    }
    std::fs::create_dir_all(opts.out.join("cells"))?;
    let provenance = Provenance::of(grid, &exp, &opts.bin)?;
    let kept = opts.out.join("provenance.json");
    if let Ok(text) = std::fs::read_to_string(&kept) {
        let before: Provenance = serde_json::from_str(&text)?;
        if before != provenance {
            bail!(
                "{} holds cells of another grid or build ({} against this {}): resume with that build, or use a new --out",
                opts.out.display(),
                before.commit,
                provenance.commit
            );
        }
    }
    std::fs::write(&kept, serde_json::to_string_pretty(&provenance)?)?;

    let (k, n) = opts.shard;
    let all = grid.cells();
    let mine: Vec<(usize, Vec<Point>)> = all
        .into_iter()
        .enumerate()
        .filter(|(id, _)| id % n == k)
        .collect();
    let pending: Vec<(usize, Vec<Point>)> = mine
        .iter()
        .filter(|(id, _)| !cell_file(&opts.out, *id).exists())
        .cloned()
        .collect();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let jobs = opts.jobs.clamp(1, pending.len().max(1));
    // Spin where each pair has two cores, else the wake-up events.
    let wait = opts
        .wait
        .unwrap_or(tribo_plant::config::Wait::for_cores(cores / jobs));
    println!(
        "sweep {}: {} cells here, {} to run, {jobs} at once, lockstep {wait:?}",
        exp.name,
        mine.len(),
        pending.len()
    );
    let rules = identify(grid, &exp, &pending, opts, wait)?;

    let bar = indicatif::ProgressBar::new(mine.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} cells [{elapsed} < {eta}] {msg}",
        )
        .expect("a valid template"),
    );
    bar.set_position((mine.len() - pending.len()) as u64);
    let failed = AtomicUsize::new(0);
    let next = AtomicUsize::new(0);
    let times = Mutex::new(
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(opts.out.join("times.csv"))?,
    );
    let first_error = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some((id, values)) = pending.get(i) else {
                        return;
                    };
                    let started = Instant::now();
                    match run_cell(grid, &exp, *id, values, rules.get(id), opts, wait) {
                        Ok(row) => {
                            if row.failure.is_some() {
                                failed.fetch_add(1, Ordering::Relaxed);
                            }
                            let _ = writeln!(
                                times.lock().unwrap(),
                                "{id},{:.3}",
                                started.elapsed().as_secs_f64()
                            );
                        }
                        Err(e) => {
                            first_error.lock().unwrap().get_or_insert(e);
                            next.store(pending.len(), Ordering::Relaxed);
                        }
                    }
                    bar.set_message(format!("{} failed", failed.load(Ordering::Relaxed)));
                    bar.inc(1);
                }
            });
        }
    });
    bar.finish();
    if let Some(e) = first_error.into_inner().unwrap() {
        return Err(e);
    }
    let rows = mine
        .iter()
        .map(|(id, _)| read_cell(&opts.out, *id))
        .collect::<Result<Vec<_>>>()?;
    write_table(&opts.out.join("sweep.csv"), grid, &provenance, &rows)?;
    Ok(rows)
}

fn cell_file(out: &Path, id: usize) -> PathBuf {
    out.join("cells").join(format!("{id}.json"))
}

fn read_cell(out: &Path, id: usize) -> Result<Row> {
    let file = cell_file(out, id);
    let text = std::fs::read_to_string(&file)
        .with_context(|| format!("cannot read {}", file.display()))?;
    Ok(serde_json::from_str(&text)?)
}

/// Runs one cell and writes its row whole (a temporary file renamed): an interrupted cell
/// leaves no row and runs again on resume. A cell that cannot run keeps its row, with
/// the reason; `Err` is for the sweep's own failures (a disk full).
fn run_cell(
    grid: &Grid,
    exp: &Experiment,
    id: usize,
    values: &[Point],
    rulebase: Option<&PathBuf>,
    opts: &Options,
    wait: tribo_plant::config::Wait,
) -> Result<Row> {
    let name = format!("cell-{id}");
    let dir = opts.out.join("cells").join(&name);
    let _ = std::fs::remove_dir_all(&dir);
    let mut row = Row {
        cell: id,
        values: values.iter().map(|p| p.name.clone()).collect(),
        failure: None,
        figures: BTreeMap::new(),
    };
    match with_keys(exp, grid.keys_of(values)) {
        Err(e) => row.failure = Some(format!("{e:#}")),
        Ok(cell) => {
            let cell = Experiment { name, ..cell };
            let instance = experiments::instance(&cell);
            match experiments::run(
                &cell,
                &opts.bin,
                &opts.out.join("cells"),
                rulebase.map(PathBuf::as_path),
                wait,
            )
            .and_then(|files| cell_figures(&cell, &files, rulebase.map(PathBuf::as_path)))
            {
                Ok(figures) => row.figures = figures,
                Err(e) => row.failure = Some(reason(&dir, &instance, &e)),
            }
        }
    }
    if !opts.traces {
        let _ = std::fs::remove_dir_all(&dir);
    }
    let file = cell_file(&opts.out, id);
    let part = file.with_extension("json.part");
    std::fs::write(&part, serde_json::to_string(&row)?)?;
    std::fs::rename(&part, &file)?;
    Ok(row)
}

fn cell_figures(
    exp: &Experiment,
    files: &experiments::CaseFiles,
    rulebase: Option<&Path>,
) -> Result<BTreeMap<String, String>> {
    let mut metrics = report::metrics(files, crate::x_ref(exp))?;
    if exp.is_neuro_fuzzy() {
        let plant = tribo_plant::config::PlantConfig::load(&files.plant_toml)
            .map_err(anyhow::Error::msg)?;
        let partition = report::partition(exp, rulebase)?;
        metrics.curve_error = Some(report::curve_error(files, &plant, &partition)?);
    }
    Ok(figures_of(&metrics))
}
