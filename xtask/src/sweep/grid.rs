//! The grid file: its case, the keys set in every cell, the swept keys and their values, and
//! how a cell's keys reach the plant's and the daemon's configs.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::experiments::Experiment;

/// A grid file.
#[derive(Debug, Clone)]
pub struct Grid {
    /// The case's file.
    pub case: PathBuf,
    /// Set in every cell.
    pub set: Vec<(String, toml::Value)>,
    /// The swept keys, each with its values.
    pub keys: Vec<(String, Vec<Point>)>,
    /// The grid file's SHA-256 with its case's: shards of one sweep share it.
    pub hash: String,
}

/// One value of a swept key: what a cell sets, and what the table calls it.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Set at the key; a table is merged into the case's table there.
    pub value: toml::Value,
    /// The table's text for it: the number or string itself, or a variant's name.
    pub name: String,
}

impl Point {
    fn of(value: toml::Value) -> Self {
        let name = match &value {
            toml::Value::String(s) => s.clone(),
            toml::Value::Float(f) => format!("{f}"),
            other => other.to_string(),
        };
        Self { value, name }
    }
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
            hash: format!("{:x}", hash.finalize()),
        })
    }

    /// The keys a cell sets, with their values: `[set]`'s, then the cell's own.
    pub(super) fn keys_of<'a>(
        &'a self,
        values: &'a [Point],
    ) -> impl Iterator<Item = (&'a str, &'a toml::Value)> {
        self.set.iter().map(|(k, v)| (k.as_str(), v)).chain(
            self.keys
                .iter()
                .map(|(k, _)| k.as_str())
                .zip(values.iter().map(|p| &p.value)),
        )
    }

    /// Every cell, numbered from 0, the last key fastest.
    pub fn cells(&self) -> Vec<Vec<Point>> {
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

/// A key's values: a list, `{ from, to, steps }`, `{ log_from, log_to, steps }`, or named
/// variants, a table of tables (`paper = { law = "lyapunov" }`), each merged into the
/// case's table at the key and named in the table by its name.
fn values_of(value: &toml::Value) -> Result<Vec<Point>> {
    match value {
        toml::Value::Array(list) if !list.is_empty() => {
            Ok(list.iter().cloned().map(Point::of).collect())
        }
        toml::Value::Array(_) => bail!("an empty list"),
        toml::Value::Table(t) if !t.is_empty() && t.values().all(toml::Value::is_table) => Ok(t
            .iter()
            .map(|(name, value)| Point {
                value: value.clone(),
                name: name.clone(),
            })
            .collect()),
        toml::Value::Table(t) => {
            let r: RawRange = toml::Value::Table(t.clone()).try_into().context(
                "a range is { from, to, steps } or { log_from, log_to, steps }, \
                 and variants a table of tables",
            )?;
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
            Ok(values
                .into_iter()
                .map(|v| Point::of(toml::Value::Float(v)))
                .collect())
        }
        _ => bail!("give a list, a range, a log range or named variants"),
    }
}

/// Sets `key` (without its `plant.`/`daemon.` prefix) to `value` in `table`; a table
/// merges into the table there, key by key.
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
    merge_table(at, toml::Table::from_iter([(last.to_owned(), value)]));
    Ok(())
}

/// `from`'s keys set in `into`, a table merged into the table there, key by key.
fn merge_table(into: &mut toml::Table, from: toml::Table) {
    for (key, value) in from {
        match (into.get_mut(&key), value) {
            (Some(toml::Value::Table(old)), toml::Value::Table(new)) => merge_table(old, new),
            (_, value) => {
                into.insert(key, value);
            }
        }
    }
}

/// `exp` with each `(key, value)` set; a derived value (`{ sliding_equilibrium_plus_m }`)
/// once all the others are.
pub(super) fn with_keys<'a>(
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
pub(super) fn identifies(key: &str) -> bool {
    key.starts_with("plant.") && !key.starts_with("plant.belt.") && !key.starts_with("plant.run.")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn floats(values: &[Point]) -> Vec<f64> {
        values.iter().map(|p| p.value.as_float().unwrap()).collect()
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

    #[test]
    fn named_variants_merge_into_the_cases_table_and_are_named_in_the_table() {
        let grid: toml::Table = toml::from_str(
            "[v]\npaper = { law = \"lyapunov\" }\nfrozen = { adapt = false, q = [1.0, 2.0] }\n",
        )
        .unwrap();
        let points = values_of(&grid["v"]).unwrap();
        let names: Vec<&str> = points.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["frozen", "paper"]);
        let mut daemon: toml::Table =
            toml::from_str("[friction_model.params]\ngamma = 3.0\nlaw = \"composite\"\n").unwrap();
        set_key(
            &mut daemon,
            "friction_model.params",
            points[1].value.clone(),
        )
        .unwrap();
        let params = &daemon["friction_model"]["params"];
        assert_eq!(params["law"].as_str(), Some("lyapunov"));
        assert_eq!(params["gamma"].as_float(), Some(3.0), "kept: {daemon}");
        // A list's values are named by their text, a string by itself.
        let list: toml::Table = toml::from_str("l = [\"a\", 0.5, 2]").unwrap();
        let names: Vec<String> = values_of(&list["l"])
            .unwrap()
            .into_iter()
            .map(|p| p.name)
            .collect();
        assert_eq!(names, ["a", "0.5", "2"]);
        // A table mixing a variant and a number is neither variants nor a range.
        let mixed: toml::Table = toml::from_str("m = { a = { x = 1 }, steps = 3 }").unwrap();
        assert!(values_of(&mixed["m"]).is_err());
    }
}
