//! `tribo-mine`: mines a neuro-fuzzy rulebase from recorded (v_r, F) samples.
//!
//! Reads a CSV trace (the plant's or the daemon's format), writes a rulebase TOML (method
//! section 5), and prints the rule table and the fit.

#![forbid(unsafe_code)]

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;
use sha2::{Digest, Sha256};
use tribo_plugin_neuro_fuzzy::mining::{Centres, Options, Sample, mine};
use tribo_plugin_neuro_fuzzy::rulebase::Provenance;

/// Mine friction rules from a recorded trace.
///
/// The slip velocity is the column `slip_velocity_m_per_s`, or `belt_speed_m_per_s -
/// velocity_m_per_s`; the force is `--force-column` (default `measured_friction_n`). When
/// the trace has `true_friction_n` (the plant simulator's), the fit against the true curve
/// is reported too. Exit codes: 0 written, 2 bad arguments or input, 3 cannot write.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The recorded trace (CSV with a header line).
    input: PathBuf,
    /// Where to write the rulebase (TOML).
    #[arg(long, short)]
    output: PathBuf,
    /// Number of rules.
    #[arg(long, default_value_t = 13)]
    rules: usize,
    /// Lower end of the input range, m/s (default: the data's).
    #[arg(long, allow_hyphen_values = true)]
    v_min: Option<f64>,
    /// Upper end of the input range, m/s (default: the data's).
    #[arg(long, allow_hyphen_values = true)]
    v_max: Option<f64>,
    /// Samples with |v_r| below this are stick samples and dropped, m/s.
    #[arg(long, default_value_t = 1e-3)]
    stick_threshold: f64,
    /// Moving-average window over F, samples (1: none).
    #[arg(long, default_value_t = 1)]
    smooth: usize,
    /// Place centres at quantiles of the data instead of uniformly.
    #[arg(long)]
    quantile_centres: bool,
    /// Rules with less support than this are completed from their neighbours.
    #[arg(long, default_value_t = 1.0)]
    min_support: f64,
    /// Refine the consequents by ridge least squares with this parameter.
    #[arg(long)]
    ridge: Option<f64>,
    /// The force column.
    #[arg(long, default_value = "measured_friction_n")]
    force_column: String,
}

struct Table {
    samples: Vec<Sample>,
    rows: u64,
}

fn read(path: &Path, force_column: &str) -> Result<(Table, String), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    let sha = format!("{:x}", Sha256::digest(&bytes));
    let text =
        String::from_utf8(bytes).map_err(|_| format!("{}: not UTF-8 text", path.display()))?;
    let mut lines = text.lines().enumerate();
    let header: Vec<&str> = match lines.next() {
        Some((_, h)) if !h.trim().is_empty() => h.split(',').map(str::trim).collect(),
        _ => return Err(format!("{}: empty file (no header line)", path.display())),
    };
    let col = |name: &str| header.iter().position(|h| *h == name);
    let missing = |what: &str| {
        format!(
            "{}: missing column {what}; the header has: {}",
            path.display(),
            header.join(", ")
        )
    };
    let velocity = match (
        col("slip_velocity_m_per_s"),
        col("belt_speed_m_per_s"),
        col("velocity_m_per_s"),
    ) {
        (Some(v), _, _) => (v, None),
        (None, Some(b), Some(x)) => (b, Some(x)),
        _ => {
            return Err(missing(
                "slip_velocity_m_per_s (or belt_speed_m_per_s and velocity_m_per_s)",
            ));
        }
    };
    let force = col(force_column).ok_or_else(|| missing(force_column))?;
    let truth = col("true_friction_n");
    let mut samples = Vec::new();
    let mut rows = 0;
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        rows += 1;
        let cells: Vec<&str> = line.split(',').collect();
        let cell = |c: usize, name: &str| -> Result<f64, String> {
            let raw = cells.get(c).ok_or_else(|| {
                format!("{}:{}: too few cells (no {name})", path.display(), i + 1)
            })?;
            raw.trim().parse::<f64>().map_err(|_| {
                format!(
                    "{}:{}: column {name}: {raw:?} is not a number",
                    path.display(),
                    i + 1
                )
            })
        };
        let v = match velocity {
            (v, None) => cell(v, "slip_velocity_m_per_s")?,
            (b, Some(x)) => cell(b, "belt_speed_m_per_s")? - cell(x, "velocity_m_per_s")?,
        };
        samples.push(Sample {
            v,
            f: cell(force, force_column)?,
            truth: match truth {
                Some(t) => cell(t, "true_friction_n")?,
                None => f64::NAN,
            },
        });
    }
    if samples.is_empty() {
        return Err(format!("{}: no data rows after the header", path.display()));
    }
    Ok((Table { samples, rows }, sha))
}

fn main() -> ExitCode {
    let args: Args = tribo_cli_docs::parse(tribo_cli_docs::Section::Command);
    let (table, sha256) = match read(&args.input, &args.force_column) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("tribo-mine: {e}");
            return ExitCode::from(2);
        }
    };
    let range = match (args.v_min, args.v_max) {
        (Some(lo), Some(hi)) => Some((lo, hi)),
        (None, None) => None,
        _ => {
            eprintln!("tribo-mine: give both --v-min and --v-max, or neither");
            return ExitCode::from(2);
        }
    };
    let options = Options {
        rules: args.rules,
        range,
        stick_threshold_m_per_s: args.stick_threshold,
        smooth: args.smooth,
        centres: if args.quantile_centres {
            Centres::Quantile
        } else {
            Centres::Uniform
        },
        min_support: args.min_support,
        ridge: args.ridge,
        ..Options::default()
    };
    let provenance = Provenance {
        file: args
            .input
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default(),
        rows: table.rows,
        used_rows: 0,
        sha256,
    };
    let mined = match mine(&table.samples, &options, provenance) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("tribo-mine: {}: {e}", args.input.display());
            return ExitCode::from(2);
        }
    };
    let rb = &mined.rulebase;
    println!(
        "{} rows, {} used ({} non-finite, {} stick samples dropped); range [{}, {}] m/s",
        table.rows,
        mined.used,
        mined.dropped_non_finite,
        mined.dropped_stick,
        rb.input.v_min_m_per_s,
        rb.input.v_max_m_per_s
    );
    println!(
        "{:>4} {:>12} {:>10} {:>11} {:>10} {:>10}",
        "rule", "centre m/s", "sigma m/s", "theta N", "support", "spread N"
    );
    for (l, r) in rb.rules.iter().enumerate() {
        println!(
            "{:>4} {:>12.4} {:>10.4} {:>11.5} {:>10.1} {:>10.4}{}",
            l,
            r.centre_m_per_s,
            r.sigma_m_per_s,
            r.theta_n,
            r.support,
            r.spread_n,
            if r.completed { "  (completed)" } else { "" }
        );
    }
    if let Some(wm) = rb.fit.rmse_weighted_mean_n {
        println!(
            "RMSE against the data: weighted means {wm:.5} N, after ridge refinement {:.5} N",
            rb.fit.rmse_data_n
        );
    } else {
        println!("RMSE against the data: {:.5} N", rb.fit.rmse_data_n);
    }
    if let Some(t) = rb.fit.rmse_true_n {
        println!("RMSE against the true friction: {t:.5} N");
    }
    if let Err(e) = std::fs::write(&args.output, rb.to_toml()) {
        eprintln!("tribo-mine: cannot write {}: {e}", args.output.display());
        return ExitCode::from(3);
    }
    println!("rulebase written to {}", args.output.display());
    ExitCode::SUCCESS
}
