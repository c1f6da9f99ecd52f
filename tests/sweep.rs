//! `cargo xtask sweep`, through the real `xtask` binary over real lockstep pairs: the same
//! grid gives the same table however many pairs run at once, however it is sharded, and
//! after it was killed mid-run; a cell the daemon refuses keeps its row with the reason.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use tribo_tests::*;

/// A 2 x 3 grid over the PD + Stribeck case, 1 s of plant time a cell, `kd` values given.
fn grid(dir: &Path, kd: &str) -> PathBuf {
    let case =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/experiments/06-pd-stribeck.toml");
    let text = format!(
        "case = {case:?}\n[set]\n\"plant.run.duration_s\" = 1.0\n[grid]\n\
         \"daemon.control.kd_n_s_per_m\" = {kd}\n\
         \"plant.belt.speed_m_per_s\" = {{ from = 0.1, to = 0.5, steps = 3 }}\n"
    );
    let file = dir.join("grid.toml");
    std::fs::write(&file, text).unwrap();
    file
}

fn xtask(dir: &Path, args: &[&str]) -> Command {
    let mut cmd = Command::new(bin_dir().join("xtask"));
    cmd.args(args).current_dir(dir);
    cmd
}

/// `xtask sweep GRID --out OUT ARGS..` with this build's binaries, its pairs waiting on
/// events (spinning pairs would starve the tests running beside; the table is the same
/// either way).
fn sweep_command(dir: &Path, grid: &Path, out: &str, args: &[&str]) -> Command {
    let mut cmd = xtask(dir, &["sweep", grid.to_str().unwrap(), "--out", out]);
    cmd.arg("--bin-dir")
        .arg(bin_dir())
        .args(["--wait", "event"])
        .args(args);
    cmd
}

/// [`sweep_command`] run to its end; its output.
fn sweep(dir: &Path, grid: &Path, out: &str, args: &[&str]) -> String {
    let done = sweep_command(dir, grid, out, args).output().unwrap();
    let all = (grid, out, args);
    let text =
        String::from_utf8_lossy(&done.stdout).into_owned() + &String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "xtask {all:?}: {text}");
    text
}

fn table(dir: &Path, out: &str) -> String {
    std::fs::read_to_string(dir.join(out).join("sweep.csv")).unwrap()
}

/// The rows' fields by column name.
fn rows(table: &str) -> Vec<std::collections::BTreeMap<String, String>> {
    let mut lines = table.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| {
            header
                .iter()
                .map(|h| h.to_string())
                .zip(split_csv(l))
                .collect()
        })
        .collect()
}

fn split_csv(line: &str) -> Vec<String> {
    let mut fields = vec![String::new()];
    let mut quoted = false;
    for c in line.chars() {
        match c {
            '"' => quoted = !quoted,
            ',' if !quoted => fields.push(String::new()),
            c => fields.last_mut().unwrap().push(c),
        }
    }
    fields
}

#[test]
fn a_grid_gives_one_table_one_pair_at_a_time_two_at_once_or_in_merged_shards() {
    let dir = TempDir::new().unwrap();
    let dir = dir.path();
    let grid = grid(dir, "[5.0, 10.7]");
    sweep(dir, &grid, "one", &["--jobs", "1"]);
    sweep(dir, &grid, "two", &["--jobs", "2", "--traces"]);
    let whole = table(dir, "one");
    assert_eq!(
        whole,
        table(dir, "two"),
        "one pair at a time against two, keeping the traces"
    );
    // The report page: a row a cell, each linking its kept traces, which are there.
    let page = std::fs::read_to_string(dir.join("two/report.md")).unwrap();
    for cell in 0..6 {
        let link = format!("cells/cell-{cell}/plant.csv");
        assert!(
            page.contains(&format!("\n| {cell} | ")) && page.contains(&format!("({link})")),
            "cell {cell}: {page}"
        );
        let trace = std::fs::read_to_string(dir.join("two").join(&link)).unwrap();
        assert!(
            trace.lines().count() > 900,
            "1 s of samples at 1 kHz in {link}"
        );
    }
    let page = std::fs::read_to_string(dir.join("one/report.md")).unwrap();
    assert!(
        !page.contains("cells/cell-"),
        "no traces kept, none linked: {page}"
    );
    let rows = rows(&whole);
    assert_eq!(rows.len(), 6, "{whole}");
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row["cell"], i.to_string());
        assert_eq!(row["status"], "ok", "{whole}");
        let p2p: f64 = row["p2p_mm"].parse().unwrap();
        assert!(p2p.is_finite() && p2p > 0.0, "{whole}");
        assert_eq!(row["tribod_sha256"].len(), 64);
    }
    // The grid's values, the last key fastest; the range's middle is 0.3, not 0.30000000000000004.
    let speeds: Vec<&str> = rows
        .iter()
        .map(|r| r["plant.belt.speed_m_per_s"].as_str())
        .collect();
    assert_eq!(speeds, ["0.1", "0.3", "0.5", "0.1", "0.3", "0.5"]);
    // The cells differ: a sweep that ran one cell six times would not.
    assert_ne!(rows[0]["rms_mm"], rows[3]["rms_mm"], "{whole}");
    // Wall times apart from the table, a line a cell.
    let times = std::fs::read_to_string(dir.join("two/times.csv")).unwrap();
    assert_eq!(times.lines().count(), 6, "{times}");

    // Shards: 1/2 and 2/2, merged, are the whole.
    sweep(dir, &grid, "s1", &["--shard", "1/2"]);
    sweep(dir, &grid, "s2", &["--shard", "2/2"]);
    assert_eq!(rows_of(dir, "s1"), [0, 2, 4]);
    let merged = xtask(
        dir,
        &[
            "sweep-merge",
            grid.to_str().unwrap(),
            "--out",
            "merged",
            "s1",
            "s2",
        ],
    )
    .output()
    .unwrap();
    assert!(
        merged.status.success(),
        "{}",
        String::from_utf8_lossy(&merged.stderr)
    );
    assert_eq!(
        table(dir, "merged"),
        whole,
        "merged shards against the whole"
    );
    // One shard alone is not the whole; shards of another build are refused.
    let alone = xtask(
        dir,
        &["sweep-merge", grid.to_str().unwrap(), "--out", "half", "s1"],
    )
    .output()
    .unwrap();
    assert!(!alone.status.success());
    assert!(String::from_utf8_lossy(&alone.stderr).contains("in no shard"));
    let provenance = dir.join("s2/provenance.json");
    let text = std::fs::read_to_string(&provenance).unwrap();
    let tribod: serde_json::Value = serde_json::from_str(&text).unwrap();
    let other = text.replace(tribod["tribod"].as_str().unwrap(), &"0".repeat(64));
    std::fs::write(&provenance, other).unwrap();
    let refused = xtask(
        dir,
        &[
            "sweep-merge",
            grid.to_str().unwrap(),
            "--out",
            "mixed",
            "s1",
            "s2",
        ],
    )
    .output()
    .unwrap();
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && said.contains("different builds"),
        "{said}"
    );
}

fn rows_of(dir: &Path, out: &str) -> Vec<usize> {
    rows(&table(dir, out))
        .iter()
        .map(|r| r["cell"].parse().unwrap())
        .collect()
}

#[test]
fn a_sweep_killed_mid_run_resumes_where_it_stopped_and_gives_the_same_table() {
    let dir = TempDir::new().unwrap();
    let dir = dir.path();
    let grid = grid(dir, "[5.0, 10.7]");
    sweep(dir, &grid, "whole", &["--jobs", "1"]);

    // Killed, with its pairs, as an interrupt kills the whole process group, once the
    // first cell is done.
    let mut child = {
        use std::os::unix::process::CommandExt;
        let mut cmd = sweep_command(dir, &grid, "cut", &["--jobs", "1"]);
        cmd.process_group(0)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        cmd.spawn().unwrap()
    };
    let done = |dir: &Path| {
        std::fs::read_dir(dir.join("cut/cells"))
            .map(|d| {
                d.flatten()
                    .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
                    .count()
            })
            .unwrap_or(0)
    };
    let since = Instant::now();
    while done(dir) == 0 {
        assert!(since.elapsed() < WATCHDOG, "no cell finished");
        assert!(
            child.try_wait().unwrap().is_none(),
            "the sweep ended before the kill"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let group = child.id() as i32;
    Command::new("kill")
        .args(["-KILL", "--", &format!("-{group}")])
        .status()
        .unwrap();
    child.wait().unwrap();
    let finished = done(dir);
    assert!(
        (1..6).contains(&finished),
        "{finished} cells were done at the kill"
    );
    assert!(
        !dir.join("cut/sweep.csv").exists(),
        "a table before the sweep ended"
    );

    let said = sweep(dir, &grid, "cut", &["--jobs", "1"]);
    assert!(
        said.contains(&format!("{} to run", 6 - finished)),
        "the resumed sweep runs only what was not done: {said}"
    );
    assert_eq!(table(dir, "cut"), table(dir, "whole"));
    // Each cell ran to its end once: a finished cell was not run again.
    let times = std::fs::read_to_string(dir.join("cut/times.csv")).unwrap();
    let mut cells: Vec<&str> = times
        .lines()
        .map(|l| l.split(',').next().unwrap())
        .collect();
    cells.sort();
    assert_eq!(cells, ["0", "1", "2", "3", "4", "5"], "{times}");
}

#[test]
fn a_cell_whose_config_is_refused_keeps_its_row_with_the_daemons_reason() {
    let dir = TempDir::new().unwrap();
    let dir = dir.path();
    let grid = grid(dir, "[-1.0, 10.7]");
    let said = sweep(dir, &grid, "out", &[]);
    assert!(said.contains("6 cells (3 failed)"), "{said}");
    let whole = table(dir, "out");
    let rows = rows(&whole);
    for row in &rows[..3] {
        assert_eq!(row["status"], "failed", "{whole}");
        assert_eq!(
            row["reason"],
            "tribod: invalid config: daemon.toml: 1 problem; line 2, control.kd_n_s_per_m: must be >= 0, got -1",
            "the daemon's words, with no path, PID or instance"
        );
        assert!(row["p2p_mm"].is_empty());
    }
    for row in &rows[3..] {
        assert_eq!(row["status"], "ok", "{whole}");
        assert!(row["reason"].is_empty());
    }
    let page = std::fs::read_to_string(dir.join("out/report.md")).unwrap();
    assert!(page.contains("6 cells, 3 failed"), "{page}");
    assert!(
        page.contains("| failed | ") && page.contains("must be >= 0, got -1 |"),
        "the page gives each failed cell's reason: {page}"
    );
}

/// The stick-slip boundary of the map against the linearised condition: started at the
/// sliding equilibrium plus 20 um, under PD alone on the Stribeck plant, a cell whose
/// `Kd` is below the sampled loop's critical damping (`tribo_plant::stability`) grows
/// into the limit cycle, and one above it decays. Eight `Kd` points across the predicted
/// boundary, from 0.6 to 1.4 times it, at two belt speeds; 40 s of plant time each, long
/// enough for the slowest growth or decay here (e^5 at 0.9 and 1.1 times).
#[test]
fn the_stick_slip_boundary_is_the_linearised_condition_of_the_sampled_law() {
    use tribo_plant::config::PlantConfig;
    use tribo_plant::stability::{Sliding, slope};
    let dir = TempDir::new().unwrap();
    let dir = dir.path();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let plant = PlantConfig::load(&root.join("configs/plant/stribeck.toml")).unwrap();
    let (kp, perturbation) = (763.0, 20e-6);
    let factors = [0.6, 0.7, 0.8, 0.9, 1.1, 1.2, 1.3, 1.4];
    for v0 in [0.2, 0.3] {
        let sliding = Sliding {
            mass_kg: plant.plant.mass_kg,
            stiffness_n_per_m: plant.plant.stiffness_n_per_m,
            slope_n_s_per_m: slope(&plant.friction, v0),
            kp_n_per_m: kp,
            period_s: 1e-3,
        };
        let critical = sliding
            .critical_kd()
            .expect("a boundary on the falling branch");
        // The equilibrium of m x'' + (k + Kp) x = F(v0).
        let x_eq = plant.friction.steady_state(v0) / (plant.plant.stiffness_n_per_m + kp);
        let kd: Vec<String> = factors
            .iter()
            .map(|f| format!("{}", f * critical))
            .collect();
        let case = root.join("configs/experiments/04-pd.toml");
        let text = format!(
            "case = {case:?}\n[set]\n\"plant.run.duration_s\" = 40.0\n\
             \"plant.belt.speed_m_per_s\" = {v0:?}\n\
             \"plant.plant.initial_position_m\" = {:?}\n\
             \"plant.plant.initial_velocity_m_per_s\" = 0.0\n\
             \"daemon.control.kp_n_per_m\" = {kp:?}\n\
             [grid]\n\"daemon.control.kd_n_s_per_m\" = [{}]\n",
            x_eq + perturbation,
            kd.join(", ")
        );
        let grid = dir.join(format!("boundary-{v0}.toml"));
        std::fs::write(&grid, text).unwrap();
        let out = format!("boundary-{v0}");
        sweep(dir, &grid, &out, &["--jobs", "2"]);
        let table = table(dir, &out);
        for (row, factor) in rows(&table).iter().zip(factors) {
            assert_eq!(row["status"], "ok", "{table}");
            let p2p_m: f64 = row["p2p_mm"].parse::<f64>().unwrap() * 1e-3;
            let start = 2.0 * perturbation;
            if factor < 1.0 {
                assert!(
                    p2p_m > 10.0 * start,
                    "v0 {v0}, Kd {factor} x {critical:.3}: p2p {p2p_m:e} m should grow from {start:e}\n{table}"
                );
            } else {
                assert!(
                    p2p_m < start / 10.0,
                    "v0 {v0}, Kd {factor} x {critical:.3}: p2p {p2p_m:e} m should decay from {start:e}\n{table}"
                );
            }
        }
    }
}
