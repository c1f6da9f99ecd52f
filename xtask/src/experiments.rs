//! The experiment set of `configs/experiments/`: each file holds a plant config (`[plant]`)
//! and a daemon config (`[daemon]`); each case runs as a real `tribo-plant` and a real
//! `tribod` process over iceoryx2 in lockstep.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use tribo_plant::config::Wait;

/// One experiment file.
#[derive(Debug, Clone)]
pub struct Experiment {
    /// File stem, for example `08-nf-mined`.
    pub name: String,
    /// Human title.
    pub title: String,
    /// True for the identification run that produces the mining data.
    pub identification: bool,
    /// The case uses the mined rulebase.
    pub mined_rules: bool,
    /// Plant config text.
    pub plant_toml: String,
    /// Daemon config table.
    pub daemon: toml::Table,
}

impl Experiment {
    /// The daemon's `[friction_model.params]`, if any.
    pub fn model_params(&self) -> Option<&toml::Table> {
        self.daemon.get("friction_model")?.get("params")?.as_table()
    }

    /// The daemon's plugin file name, if any.
    pub fn plugin(&self) -> Option<&str> {
        self.daemon.get("friction_model")?.get("plugin")?.as_str()
    }

    /// True when the case runs the neuro-fuzzy model.
    pub fn is_neuro_fuzzy(&self) -> bool {
        self.plugin().is_some_and(|p| p.contains("neuro_fuzzy"))
    }
}

/// Loads every experiment under `dir`, in file-name order.
pub fn load_all(dir: &Path) -> Result<Vec<Experiment>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    files.iter().map(|f| load(f)).collect()
}

/// Loads one experiment file.
pub fn load(file: &Path) -> Result<Experiment> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
    let mut table: toml::Table =
        toml::from_str(&text).with_context(|| format!("{} is not valid TOML", file.display()))?;
    let name = file
        .file_stem()
        .expect("a file name")
        .to_string_lossy()
        .into_owned();
    let take_str =
        |t: &mut toml::Table, key: &str| t.remove(key).and_then(|v| v.as_str().map(str::to_owned));
    let title =
        take_str(&mut table, "title").with_context(|| format!("{}: no title", file.display()))?;
    let identification = take_str(&mut table, "kind").as_deref() == Some("identification");
    let mined_rules = match take_str(&mut table, "rules").as_deref() {
        None => false,
        Some("mined") => true,
        Some(other) => bail!(
            "{}: rules = {other:?}; only \"mined\" is known",
            file.display()
        ),
    };
    let plant = match table.remove("plant") {
        Some(toml::Value::Table(t)) => t,
        None => toml::Table::new(),
        Some(_) => bail!("{}: plant must be a table", file.display()),
    };
    let daemon = match table.remove("daemon") {
        Some(toml::Value::Table(t)) => t,
        None => toml::Table::new(),
        Some(_) => bail!("{}: daemon must be a table", file.display()),
    };
    if let Some(key) = table.keys().next() {
        bail!(
            "{}: unknown key {key:?} (expected title, kind, rules, plant, daemon)",
            file.display()
        );
    }
    Ok(Experiment {
        name,
        title,
        identification,
        mined_rules,
        plant_toml: toml::to_string(&plant)?,
        daemon,
    })
}

/// Where one case's files are.
#[derive(Debug, Clone)]
pub struct CaseFiles {
    /// Plant ground truth.
    pub plant_csv: PathBuf,
    /// The daemon's trace.
    pub daemon_csv: PathBuf,
    /// The model's weights over time (empty file when the model has none).
    pub weights_csv: PathBuf,
    /// The daemon's summary.
    pub summary_json: PathBuf,
    /// The plant config as run.
    pub plant_toml: PathBuf,
}

fn wait(mut child: Child, what: &str, watchdog: Duration) -> Result<()> {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait()? {
            if !status.success() {
                bail!("{what} failed: {status}");
            }
            return Ok(());
        }
        if start.elapsed() > watchdog {
            let _ = child.kill();
            let _ = child.wait();
            bail!("{what} did not finish within {watchdog:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Runs `exp` with the binaries in `bin` into `out/<name>/`, both sides of the lockstep
/// waiting as `lockstep` says; `rulebase` is the mined rulebase for cases that use it.
pub fn run(
    exp: &Experiment,
    bin: &Path,
    out: &Path,
    rulebase: Option<&Path>,
    lockstep: Wait,
) -> Result<CaseFiles> {
    let dir = out.join(&exp.name);
    std::fs::create_dir_all(&dir)?;
    let files = CaseFiles {
        plant_csv: dir.join("plant.csv"),
        daemon_csv: dir.join("daemon.csv"),
        weights_csv: dir.join("weights.csv"),
        summary_json: dir.join("summary.json"),
        plant_toml: dir.join("plant.toml"),
    };
    let mut daemon = exp.daemon.clone();
    if exp.mined_rules {
        let rulebase =
            rulebase.context("this case needs the mined rulebase; run the identification first")?;
        let params = daemon
            .get_mut("friction_model")
            .and_then(|m| m.get_mut("params"))
            .and_then(|p| p.as_table_mut())
            .context("rules = \"mined\" needs [daemon.friction_model.params]")?;
        // As on a rig: the rulebase is a file in the daemon's `[paths] models` (the
        // default, `models` in its state directory), named by its file name.
        let models = dir.join("models");
        std::fs::create_dir_all(&models)?;
        let name = rulebase
            .file_name()
            .context("the mined rulebase has no file name")?;
        std::fs::copy(rulebase, models.join(name)).with_context(|| {
            format!(
                "cannot copy {} into {}",
                rulebase.display(),
                models.display()
            )
        })?;
        params.insert(
            "rulebase".into(),
            toml::Value::String(name.to_string_lossy().into_owned()),
        );
    }
    // Lockstep is deterministic whichever way the sides wait: the wait changes the
    // speed, never a sample.
    let wait_name = toml::Value::try_from(lockstep)?;
    let mut plant: toml::Table = toml::from_str(&exp.plant_toml)?;
    table(&mut plant, "run")?.insert("wait".into(), wait_name.clone());
    table(&mut daemon, "loop")?.insert("wait".into(), wait_name);
    std::fs::write(&files.plant_toml, toml::to_string(&plant)?)?;
    let daemon_toml = dir.join("daemon.toml");
    std::fs::write(&daemon_toml, toml::to_string(&daemon)?)?;

    let instance = instance(exp);
    let log = |name: &str| -> Result<Stdio> { Ok(std::fs::File::create(dir.join(name))?.into()) };
    let plant = Command::new(bin.join("tribo-plant"))
        .arg(&files.plant_toml)
        .args(["--instance", &instance, "--trace"])
        .arg(&files.plant_csv)
        .stdout(log("plant.log")?)
        .stderr(log("plant.stderr")?)
        .spawn()
        .context("cannot start tribo-plant")?;
    let daemon = Command::new(bin.join("tribod"))
        .arg(&daemon_toml)
        .args(["--instance", &instance, "--trace"])
        .arg(&files.daemon_csv)
        .arg("--weights")
        .arg(&files.weights_csv)
        .arg("--summary-json")
        .arg(&files.summary_json)
        // The crash memory beside the case's other files, as systemd's StateDirectory=.
        .env("STATE_DIRECTORY", &dir)
        .stdout(log("daemon.log")?)
        .stderr(log("daemon.stderr")?)
        .spawn()
        .context("cannot start tribod")?;
    let daemon_done = wait(daemon, "tribod", Duration::from_secs(300));
    let mut plant = plant;
    if daemon_done.is_err() {
        // A daemon that refused its config or died: its plant would wait for it in vain.
        let _ = plant.kill();
    }
    let plant_done = wait(plant, "tribo-plant", Duration::from_secs(60));
    daemon_done
        .and(plant_done)
        .with_context(|| format!("experiment {} (logs in {})", exp.name, dir.display()))?;
    Ok(files)
}

/// The iceoryx2 instance a case runs on: this process's and the case's own.
pub fn instance(exp: &Experiment) -> String {
    format!("exp-{}-{}", std::process::id(), exp.name)
}

/// The table `key` of `t`, created when missing.
fn table<'a>(t: &'a mut toml::Table, key: &str) -> Result<&'a mut toml::Table> {
    t.entry(key)
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .with_context(|| format!("{key} must be a table"))
}

/// Runs `tribo-mine` on the identification trace; returns the rulebase path and its report.
pub fn mine(bin: &Path, ident: &CaseFiles, out: &Path) -> Result<(PathBuf, String)> {
    let rules = out.join("rules.toml");
    let output = Command::new(bin.join("tribo-mine"))
        .arg(&ident.plant_csv)
        .arg("--output")
        .arg(&rules)
        .args([
            "--rules", "13", "--v-min", "0.05", "--v-max", "1.0", "--ridge", "1e-3",
        ])
        .output()
        .context("cannot run tribo-mine")?;
    if !output.status.success() {
        bail!(
            "tribo-mine failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    Ok((rules, String::from_utf8_lossy(&output.stdout).into_owned()))
}
