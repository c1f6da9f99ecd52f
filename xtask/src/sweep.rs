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
//! Traces are deleted once a cell's figures are taken, unless `--traces`.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::experiments::{self, Experiment};
use crate::report;

/// A grid file.
#[derive(Debug, Clone)]
pub struct Grid {
    /// The case's file.
    pub case: PathBuf,
    /// Set in every cell.
    pub set: Vec<(String, toml::Value)>,
    /// The swept keys, each with its values.
    pub keys: Vec<(String, Vec<toml::Value>)>,
    /// The grid file's SHA-256 with its case's: shards of one sweep share it.
    pub hash: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGrid {
    case: PathBuf,
    #[serde(default)]
    set: toml::Table,
    grid: toml::Table,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRange {
    from: Option<f64>,
    to: Option<f64>,
    log_from: Option<f64>,
    log_to: Option<f64>,
    steps: usize,
}

impl Grid {
    /// Reads and checks `file`: every key plant's or daemon's, every range well formed.
    pub fn load(file: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(file)
            .with_context(|| format!("cannot read {}", file.display()))?;
        let raw: RawGrid =
            toml::from_str(&text).with_context(|| format!("{}: not a grid", file.display()))?;
        let case = file.parent().unwrap_or(Path::new(".")).join(&raw.case);
        let case_text = std::fs::read(&case)
            .with_context(|| format!("{}: case {}", file.display(), case.display()))?;
        let mut keys = Vec::new();
        for (key, value) in raw.grid {
            check_key(file, &key)?;
            let values = values_of(&value).with_context(|| format!("{}: {key}", file.display()))?;
            keys.push((key, values));
        }
        if keys.is_empty() {
            bail!("{}: [grid] names no key", file.display());
        }
        let mut set = Vec::new();
        for (key, value) in raw.set {
            check_key(file, &key)?;
            set.push((key, value));
        }
        let mut hash = Sha256::new();
        hash.update(text.as_bytes());
        hash.update(&case_text);
        Ok(Self {
            case,
            set,
            keys,
            hash: hex(&hash.finalize()),
        })
    }

    /// The keys a cell sets, with their values: `[set]`'s, then the cell's own.
    fn keys_of<'a>(
        &'a self,
        values: &'a [toml::Value],
    ) -> impl Iterator<Item = (&'a str, &'a toml::Value)> {
        self.set
            .iter()
            .map(|(k, v)| (k.as_str(), v))
            .chain(self.keys.iter().map(|(k, _)| k.as_str()).zip(values))
    }

    /// Every cell, numbered from 0, the last key fastest.
    pub fn cells(&self) -> Vec<Vec<toml::Value>> {
        let mut cells = vec![Vec::new()];
        for (_, values) in &self.keys {
            cells = cells
                .into_iter()
                .flat_map(|cell| {
                    values.iter().map(move |v| {
                        let mut next = cell.clone();
                        next.push(v.clone());
                        next
                    })
                })
                .collect();
        }
        cells
    }
}

fn check_key(file: &Path, key: &str) -> Result<()> {
    if !(key.starts_with("plant.") || key.starts_with("daemon.")) || key.ends_with('.') {
        bail!(
            "{}: {key:?} is not a config key with its plant. or daemon. prefix",
            file.display()
        );
    }
    Ok(())
}

/// A key's values: a list, `{ from, to, steps }` or `{ log_from, log_to, steps }`.
fn values_of(value: &toml::Value) -> Result<Vec<toml::Value>> {
    match value {
        toml::Value::Array(list) if !list.is_empty() => Ok(list.clone()),
        toml::Value::Array(_) => bail!("an empty list"),
        toml::Value::Table(t) => {
            let r: RawRange = toml::Value::Table(t.clone())
                .try_into()
                .context("a range is { from, to, steps } or { log_from, log_to, steps }")?;
            if r.steps < 2 {
                bail!("a range needs at least 2 steps, got {}", r.steps);
            }
            // Each point weighs both ends (exact at the ends and, as far as the floats
            // allow, in between: 0.1 to 0.5 in 3 steps gives 0.3, not 0.30000000000000004).
            let last = (r.steps - 1) as f64;
            let between = |a: f64, b: f64, i: usize| (a * (last - i as f64) + b * i as f64) / last;
            let values: Vec<f64> = match (r.from, r.to, r.log_from, r.log_to) {
                (Some(a), Some(b), None, None) => (0..r.steps).map(|i| between(a, b, i)).collect(),
                (None, None, Some(a), Some(b)) if a > 0.0 && b > 0.0 => (0..r.steps)
                    .map(|i| match i {
                        0 => a,
                        i if i == r.steps - 1 => b,
                        i => between(a.ln(), b.ln(), i).exp(),
                    })
                    .collect(),
                (None, None, Some(_), Some(_)) => bail!("a log range needs bounds above 0"),
                _ => bail!("a range is {{ from, to, steps }} or {{ log_from, log_to, steps }}"),
            };
            Ok(values.into_iter().map(toml::Value::Float).collect())
        }
        _ => bail!("give a list, a range or a log range"),
    }
}

/// Sets `key` (without its `plant.`/`daemon.` prefix) to `value` in `table`.
fn set_key(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().context("an empty key")?;
    let mut at = table;
    for part in parts {
        at = match part.split_once('[') {
            Some((name, index)) => {
                let i: usize = index
                    .strip_suffix(']')
                    .and_then(|i| i.parse().ok())
                    .with_context(|| format!("{part:?} is not name[index]"))?;
                at.get_mut(name)
                    .and_then(|v| v.as_array_mut())
                    .and_then(|a| a.get_mut(i))
                    .and_then(|v| v.as_table_mut())
                    .with_context(|| format!("the case has no table {name}[{i}]"))?
            }
            None => at
                .entry(part)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .with_context(|| format!("{part} is a value, not a table"))?,
        };
    }
    at.insert(last.to_owned(), value);
    Ok(())
}

/// `exp` with each `(key, value)` set; a derived value (`{ sliding_equilibrium_plus_m }`)
/// once all the others are.
fn with_keys<'a>(
    exp: &Experiment,
    keys: impl IntoIterator<Item = (&'a str, &'a toml::Value)>,
) -> Result<Experiment> {
    let mut plant: toml::Table = toml::from_str(&exp.plant_toml)?;
    let mut daemon = exp.daemon.clone();
    let mut derived = Vec::new();
    for (key, value) in keys {
        if let Some(offset) = value.get(SLIDING) {
            derived.push((
                key,
                offset
                    .as_float()
                    .with_context(|| format!("{key}: {SLIDING} is a number of metres"))?,
            ));
            continue;
        }
        set(&mut plant, &mut daemon, key, value.clone())?;
    }
    for (key, offset) in derived {
        if key != "plant.plant.initial_position_m" {
            bail!("{key}: {SLIDING} gives plant.plant.initial_position_m alone");
        }
        let x =
            sliding_equilibrium(&plant, &daemon).with_context(|| format!("{key}: {SLIDING}"))?;
        set(&mut plant, &mut daemon, key, toml::Value::Float(x + offset))?;
    }
    Ok(Experiment {
        plant_toml: toml::to_string(&plant)?,
        daemon,
        ..exp.clone()
    })
}

fn set(
    plant: &mut toml::Table,
    daemon: &mut toml::Table,
    key: &str,
    value: toml::Value,
) -> Result<()> {
    match key.split_once('.') {
        Some(("plant", rest)) => set_key(plant, rest, value),
        Some(("daemon", rest)) => set_key(daemon, rest, value),
        _ => bail!("not a plant. or daemon. key"),
    }
    .with_context(|| key.to_string())
}

/// A derived start: `"plant.plant.initial_position_m" = { sliding_equilibrium_plus_m = 2e-5 }`
/// is the cell's own sliding equilibrium plus that much.
const SLIDING: &str = "sliding_equilibrium_plus_m";

/// Where the block slides steadily on the cell's belt, under the cell's law: PD alone,
/// `x_ref + F(v0) / (k + Kp)`, or open loop, `F(v0) / k`.
fn sliding_equilibrium(plant: &toml::Table, daemon: &toml::Table) -> Result<f64> {
    let cfg = tribo_plant::config::PlantConfig::from_str(
        Path::new("plant.toml"),
        &toml::to_string(plant)?,
    )
    .map_err(anyhow::Error::msg)?;
    let tribo_plant::sim::BeltProfile::Constant(v0) = cfg.belt else {
        bail!("the belt must run at one speed");
    };
    if daemon.contains_key("friction_model") {
        bail!(
            "the equilibrium is known for PD alone or open loop, and the case has a friction model"
        );
    }
    let control = daemon.get("control").and_then(|c| c.as_table());
    let number = |key: &str, default: f64| {
        control
            .and_then(|c| c.get(key))
            .and_then(|v| v.as_float().or_else(|| v.as_integer().map(|i| i as f64)))
            .unwrap_or(default)
    };
    let friction = cfg.friction.steady_state(v0);
    let k = cfg.plant.stiffness_n_per_m;
    match control
        .and_then(|c| c.get("law"))
        .and_then(|l| l.as_str())
        .unwrap_or("pd")
    {
        "open-loop" => Ok(friction / k),
        _ => Ok(number("x_ref_m", 0.0) + friction / (k + number("kp_n_per_m", 763.0))),
    }
}

/// A plant key that changes the plant identified: not the belt's, not the run's.
fn identifies(key: &str) -> bool {
    key.starts_with("plant.") && !key.starts_with("plant.belt.") && !key.starts_with("plant.run.")
}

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
    Ok(hex(&Sha256::digest(&bytes)))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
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

fn value_text(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Float(f) => format!("{f}"),
        other => other.to_string(),
    }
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
    cells: &[(usize, Vec<toml::Value>)],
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
        let hash = hex(&Sha256::digest(plant.plant_toml.as_bytes()))[..16].to_owned();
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
    let mine: Vec<(usize, Vec<toml::Value>)> = all
        .into_iter()
        .enumerate()
        .filter(|(id, _)| id % n == k)
        .collect();
    let pending: Vec<(usize, Vec<toml::Value>)> = mine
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
    values: &[toml::Value],
    rulebase: Option<&PathBuf>,
    opts: &Options,
    wait: tribo_plant::config::Wait,
) -> Result<Row> {
    let name = format!("cell-{id}");
    let dir = opts.out.join("cells").join(&name);
    let _ = std::fs::remove_dir_all(&dir);
    let mut row = Row {
        cell: id,
        values: values.iter().map(value_text).collect(),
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

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

/// The table: a row a cell in the cells' order: its number, its values, whether it ran,
/// its figures, the reason it failed, and the provenance.
fn write_table(file: &Path, grid: &Grid, p: &Provenance, rows: &[Row]) -> Result<()> {
    let mut text = String::new();
    let mut header = vec!["cell".to_owned()];
    header.extend(grid.keys.iter().map(|(k, _)| k.clone()));
    header.push("status".into());
    header.extend(FIGURES.iter().map(|f| f.to_string()));
    header.extend(
        [
            "reason",
            "commit",
            "tribod_sha256",
            "plant_sha256",
            "plugin_sha256",
        ]
        .map(String::from),
    );
    text.push_str(&header.join(","));
    text.push('\n');
    for row in rows {
        let mut fields = vec![row.cell.to_string()];
        fields.extend(row.values.iter().map(|v| csv_field(v)));
        fields.push(
            if row.failure.is_some() {
                "failed"
            } else {
                "ok"
            }
            .into(),
        );
        fields.extend(
            FIGURES
                .iter()
                .map(|f| row.figures.get(*f).cloned().unwrap_or_default()),
        );
        fields.push(csv_field(row.failure.as_deref().unwrap_or("")));
        fields.extend([&p.commit, &p.tribod, &p.plant, &p.plugin].map(|s| s.clone()));
        text.push_str(&fields.join(","));
        text.push('\n');
    }
    let part = file.with_extension("csv.part");
    std::fs::write(&part, text)?;
    std::fs::rename(&part, file)?;
    Ok(())
}

/// Joins the shards in `shards` (each a sweep's `--out` of one grid and one build) into
/// `out`: every cell once, the table over all of them. Refuses shards of different
/// builds or grids, and a grid with cells no shard ran.
pub fn merge(grid: &Grid, shards: &[PathBuf], out: &Path) -> Result<Vec<Row>> {
    let mut provenance: Option<(Provenance, &Path)> = None;
    let mut rows: BTreeMap<usize, Row> = BTreeMap::new();
    for shard in shards {
        let file = shard.join("provenance.json");
        let text = std::fs::read_to_string(&file)
            .with_context(|| format!("{} is not a sweep's output", shard.display()))?;
        let p: Provenance = serde_json::from_str(&text)?;
        if p.grid != grid.hash {
            bail!("{} is a shard of another grid", shard.display());
        }
        match &provenance {
            Some((first, at)) if *first != p => bail!(
                "{} and {} come from different builds ({} against {}; the SHA-256 of tribod {} against {}): merge shards of one build",
                at.display(),
                shard.display(),
                first.commit,
                p.commit,
                &first.tribod[..12],
                &p.tribod[..12]
            ),
            Some(_) => {}
            None => provenance = Some((p, shard)),
        }
        for entry in std::fs::read_dir(shard.join("cells"))? {
            let path = entry?.path();
            if path.extension().is_some_and(|e| e == "json") {
                let row: Row = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
                rows.insert(row.cell, row);
            }
        }
    }
    let (provenance, _) = provenance.context("no shards given")?;
    let total = grid.cells().len();
    let missing: BTreeSet<usize> = (0..total).filter(|i| !rows.contains_key(i)).collect();
    if !missing.is_empty() {
        bail!(
            "{} of {total} cells are in no shard (the first: {})",
            missing.len(),
            missing.first().unwrap()
        );
    }
    std::fs::create_dir_all(out)?;
    std::fs::write(
        out.join("provenance.json"),
        serde_json::to_string_pretty(&provenance)?,
    )?;
    let rows: Vec<Row> = rows.into_values().collect();
    write_table(&out.join("sweep.csv"), grid, &provenance, &rows)?;
    Ok(rows)
}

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

/// `cargo xtask sweep-map DIR --x KEY --y KEY --figure NAME [--log]`: a heat map of one
/// figure of a sweep's table over two of its swept keys, as `DIR/map-<figure>.svg` and a
/// PNG beside it; `--log` colours by the decimal logarithm (for a p-p spanning decades).
/// A failed cell is grey, a `never` black.
pub fn map(args: &[String]) -> Result<()> {
    let mut dir = None;
    let (mut x, mut y, mut figure, mut log) = (None, None, None, false);
    let mut it = args.iter();
    while let Some(arg) = it.next() {
        let mut value = || {
            it.next()
                .cloned()
                .with_context(|| format!("{arg} needs a value"))
        };
        match arg.as_str() {
            "--x" => x = Some(value()?),
            "--y" => y = Some(value()?),
            "--figure" => figure = Some(value()?),
            "--log" => log = true,
            flag if flag.starts_with("--") => bail!("unknown argument {flag:?}"),
            path if dir.is_none() => dir = Some(PathBuf::from(path)),
            other => bail!("unexpected argument {other:?}"),
        }
    }
    let dir = dir.context("name the sweep's directory")?;
    let (x, y, figure) = (
        x.context("--x KEY")?,
        y.context("--y KEY")?,
        figure.context("--figure NAME")?,
    );
    let text = std::fs::read_to_string(dir.join("sweep.csv"))
        .with_context(|| format!("{} holds no sweep.csv", dir.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().context("an empty table")?.split(',').collect();
    let column = |name: &str| {
        header.iter().position(|h| *h == name).with_context(|| {
            format!(
                "the table has no column {name:?}; it has {}",
                header.join(", ")
            )
        })
    };
    let (xi, yi, fi, si) = (
        column(&x)?,
        column(&y)?,
        column(&figure)?,
        column("status")?,
    );
    let mut cells = Vec::new();
    for line in lines {
        let fields: Vec<&str> = line.split(',').collect();
        let number = |i: usize| fields.get(i).and_then(|f| f.parse::<f64>().ok());
        let (Some(cx), Some(cy)) = (number(xi), number(yi)) else {
            bail!("{x} and {y} must be numbers: {line}");
        };
        let value = match (fields.get(si), fields.get(fi)) {
            (Some(&"ok"), Some(&"never")) => Cell::Never,
            (Some(&"ok"), Some(v)) => v.parse::<f64>().map_or(Cell::Failed, Cell::Value),
            _ => Cell::Failed,
        };
        cells.push((cx, cy, value));
    }
    let file = dir.join(format!("map-{figure}.svg"));
    draw_map(&file, &x, &y, &figure, log, &cells)?;
    report::png_beside_every_svg(&dir)?;
    println!("{}", file.display());
    Ok(())
}

#[derive(Debug, Clone, Copy)]
enum Cell {
    Value(f64),
    Never,
    Failed,
}

fn draw_map(
    file: &Path,
    x: &str,
    y: &str,
    figure: &str,
    log: bool,
    cells: &[(f64, f64, Cell)],
) -> Result<()> {
    use plotters::prelude::*;
    let xs: BTreeSet<u64> = cells.iter().map(|c| c.0.to_bits()).collect();
    let ys: BTreeSet<u64> = cells.iter().map(|c| c.1.to_bits()).collect();
    let mut xs: Vec<f64> = xs.into_iter().map(f64::from_bits).collect();
    let mut ys: Vec<f64> = ys.into_iter().map(f64::from_bits).collect();
    xs.sort_by(f64::total_cmp);
    ys.sort_by(f64::total_cmp);
    let shade = |v: f64| if log { v.max(1e-12).log10() } else { v };
    let values: Vec<f64> = cells
        .iter()
        .filter_map(|c| match c.2 {
            Cell::Value(v) => Some(shade(v)),
            _ => None,
        })
        .collect();
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let colour = |v: f64| {
        let t = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
        ViridisRGB::get_color(t)
    };
    let root = SVGBackend::new(file, (760, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let (map, legend) = root.split_horizontally(640);
    let mut chart = ChartBuilder::on(&map)
        .caption(
            // The scale's ends in the caption: a free-standing text would need a font
            // registered with the build's text backend.
            format!(
                "{figure}{}: {lo:.3} (dark) to {hi:.3} (bright)",
                if log { ", log10" } else { "" }
            ),
            ("sans-serif", 15),
        )
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0..xs.len(), 0..ys.len())?;
    let label =
        |values: &[f64], i: &usize| values.get(*i).map_or(String::new(), |v| format!("{v:.3}"));
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(x)
        .y_desc(y)
        .x_labels(xs.len().min(12))
        .y_labels(ys.len().min(12))
        .x_label_formatter(&|i| label(&xs, i))
        .y_label_formatter(&|i| label(&ys, i))
        .draw()?;
    chart.draw_series(cells.iter().map(|(cx, cy, value)| {
        let i = xs.iter().position(|v| v == cx).unwrap_or(0);
        let j = ys.iter().position(|v| v == cy).unwrap_or(0);
        let fill = match value {
            Cell::Value(v) => colour(shade(*v)).filled(),
            Cell::Never => BLACK.filled(),
            Cell::Failed => RGBColor(170, 170, 170).filled(),
        };
        Rectangle::new([(i, j), (i + 1, j + 1)], fill)
    }))?;
    // The colour scale.
    let steps: i32 = 50;
    let bar = legend.margin(40, 60, 10, 30);
    let (w, h) = bar.dim_in_pixel();
    let (w, h) = (w as i32, h as i32);
    for k in 0..steps {
        let t = f64::from(k) / f64::from(steps - 1);
        let top = h - ((k + 1) * h) / steps;
        let bottom = h - (k * h) / steps;
        bar.draw(&Rectangle::new(
            [(0, top), (w / 3, bottom)],
            ViridisRGB::get_color(t).filled(),
        ))?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn floats(values: &[toml::Value]) -> Vec<f64> {
        values.iter().map(|v| v.as_float().unwrap()).collect()
    }

    #[test]
    fn ranges_are_exact_at_their_ends_and_weigh_both() {
        let range: toml::Value =
            toml::from_str::<toml::Table>("r = { from = 0.1, to = 0.5, steps = 3 }").unwrap()["r"]
                .clone();
        assert_eq!(floats(&values_of(&range).unwrap()), [0.1, 0.3, 0.5]);
        let log: toml::Value =
            toml::from_str::<toml::Table>("r = { log_from = 0.1, log_to = 100.0, steps = 4 }")
                .unwrap()["r"]
                .clone();
        let v = floats(&values_of(&log).unwrap());
        assert_eq!((v[0], v[3]), (0.1, 100.0));
        assert!(
            (v[1] - 1.0).abs() < 1e-12 && (v[2] - 10.0).abs() < 1e-12,
            "{v:?}"
        );
        for bad in [
            "r = { from = 1.0, to = 2.0, steps = 1 }",
            "r = { log_from = 0.0, log_to = 1.0, steps = 3 }",
            "r = []",
            "r = 3",
        ] {
            let value = toml::from_str::<toml::Table>(bad).unwrap()["r"].clone();
            assert!(values_of(&value).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_sliding_equilibrium_is_the_laws() {
        let plant: toml::Table = toml::from_str("[belt]\nspeed_m_per_s = 0.3\n").unwrap();
        let pd: toml::Table = toml::from_str("[control]\nkd_n_s_per_m = 10.7\n").unwrap();
        // F(0.3) / (k + Kp) at the defaults: the README's 2.5308 mm.
        let x = sliding_equilibrium(&plant, &pd).unwrap();
        assert!((x - 2.5308e-3).abs() < 1e-7, "{x}");
        let open: toml::Table = toml::from_str("[control]\nlaw = \"open-loop\"\n").unwrap();
        let x = sliding_equilibrium(&plant, &open).unwrap();
        assert!((x - 2.0 * 2.5308e-3).abs() < 2e-7, "{x}");
        let modelled: toml::Table =
            toml::from_str("[friction_model]\nplugin = \"x.so\"\n").unwrap();
        assert!(sliding_equilibrium(&plant, &modelled).is_err());
    }
}
