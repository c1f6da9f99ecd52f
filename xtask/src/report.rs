//! Metrics from the ground-truth traces, SVG plots with a PNG of each, and `report.md`.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use plotters::prelude::*;
use tribo_plant::config::PlantConfig;
use tribo_plugin_neuro_fuzzy::dnfis::Partition;
use tribo_plugin_neuro_fuzzy::lyapunov::Lyapunov;
use tribo_plugin_neuro_fuzzy::rulebase::Rulebase;

use crate::experiments::{CaseFiles, Experiment};

/// A CSV file as named columns.
pub struct Csv {
    header: Vec<String>,
    rows: Vec<Vec<f64>>,
}

impl Csv {
    /// Reads `path`; an empty file gives no columns.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut lines = text.lines();
        let header = lines
            .next()
            .unwrap_or("")
            .split(',')
            .map(str::to_owned)
            .collect();
        let rows = lines
            .map(|l| {
                l.split(',')
                    .map(|v| v.parse().unwrap_or(f64::NAN))
                    .collect()
            })
            .collect();
        Ok(Self { header, rows })
    }

    /// Column `name` (empty when absent).
    pub fn col(&self, name: &str) -> Vec<f64> {
        match self.header.iter().position(|h| h == name) {
            Some(i) => self.rows.iter().map(|r| r[i]).collect(),
            None => Vec::new(),
        }
    }

    /// Columns whose name starts with `prefix`.
    pub fn cols_with_prefix(&self, prefix: &str) -> Vec<Vec<f64>> {
        self.header
            .iter()
            .enumerate()
            .filter(|(_, h)| h.starts_with(prefix))
            .map(|(i, _)| self.rows.iter().map(|r| r[i]).collect())
            .collect()
    }
}

/// The figures of one case.
#[derive(Debug, Clone)]
pub struct Metrics {
    /// Peak-to-peak x over the last 5 s, m.
    pub cycle_p2p_m: f64,
    /// Mean e over the last 5 s, m.
    pub mean_error_m: f64,
    /// RMS e over the whole run, m.
    pub rms_error_m: f64,
    /// RMS e over the last 5 s, m.
    pub rms_tail_m: f64,
    /// Time after which |e| stays below 10 um, s.
    pub time_to_10um_s: Option<f64>,
    /// |theta| at the end, N.
    pub final_weights_norm: Option<f64>,
    /// The belt steps, when the belt stepped: worst peak |e| after one, m; worst time back
    /// under 10 um, s (`None`: one never got back); worst steady |mean e|, m.
    pub steps: Option<(f64, Option<f64>, f64)>,
    /// The learnt F_hat against the true curve on [0.05, 1] m/s at the end: the worst
    /// relative error (neuro-fuzzy cases).
    pub curve_error: Option<f64>,
}

/// What the report needs of one case.
pub struct Case<'a> {
    /// The experiment.
    pub exp: &'a Experiment,
    /// Its files.
    pub files: CaseFiles,
    /// Its figures.
    pub metrics: Metrics,
}

fn tail_from(t: &[f64], seconds: f64) -> usize {
    let end = t.last().copied().unwrap_or(0.0);
    t.iter().position(|&x| x >= end - seconds).unwrap_or(0)
}

/// The figures of a case from its plant trace and weights.
pub fn metrics(files: &CaseFiles, x_ref: f64) -> Result<Metrics> {
    let plant = Csv::read(&files.plant_csv)?;
    let t = plant.col("time_s");
    let x = plant.col("position_m");
    let e: Vec<f64> = x.iter().map(|x| x - x_ref).collect();
    let i5 = tail_from(&t, 5.0);
    let tail = &x[i5..];
    let p2p = tail.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
        - tail.iter().cloned().fold(f64::INFINITY, f64::min);
    let mean_tail = e[i5..].iter().sum::<f64>() / e[i5..].len().max(1) as f64;
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let time_to_10um = tribo_plant::figures::settled(&t, &e);
    let steps = tribo_plant::figures::steps(&t, &e, &plant.col("belt_speed_m_per_s"));
    let weights = if files.weights_csv.exists() {
        Csv::read(&files.weights_csv)?.cols_with_prefix("theta_")
    } else {
        Vec::new()
    };
    let final_norm = (!weights.is_empty() && !weights[0].is_empty()).then(|| {
        weights
            .iter()
            .map(|w| w.last().unwrap().powi(2))
            .sum::<f64>()
            .sqrt()
    });
    Ok(Metrics {
        cycle_p2p_m: p2p,
        mean_error_m: mean_tail,
        rms_error_m: rms(&e),
        rms_tail_m: rms(&e[i5..]),
        time_to_10um_s: time_to_10um,
        final_weights_norm: final_norm,
        steps: tribo_plant::figures::worst(&steps),
        curve_error: None,
    })
}

/// The final weights of a neuro-fuzzy case.
fn final_theta(files: &CaseFiles) -> Result<nalgebra::DVector<f64>> {
    let theta = Csv::read(&files.weights_csv)?.cols_with_prefix("theta_");
    Ok(nalgebra::DVector::from_iterator(
        theta.len(),
        theta.iter().map(|c| *c.last().unwrap_or(&0.0)),
    ))
}

/// The worst relative error of the learnt curve against the truth on [0.05, 1] m/s.
pub fn curve_error(
    files: &CaseFiles,
    plant_cfg: &PlantConfig,
    partition: &Partition,
) -> Result<f64> {
    let theta = final_theta(files)?;
    Ok(partition.worst_relative_error(
        &theta,
        |v| plant_cfg.friction.steady_state(v),
        0.05,
        1.0,
        400,
    ))
}

/// e(t) in micrometres across the belt steps, clipped to +-150 um, with the belt speed.
pub fn plot_steps(case: &Case, path: &Path) -> Result<()> {
    let plant = Csv::read(&case.files.plant_csv)?;
    let t = plant.col("time_s");
    let e_um: Vec<f64> = plant
        .col("position_m")
        .iter()
        .map(|x| (x * 1e6).clamp(-150.0, 150.0))
        .collect();
    let belt = plant.col("belt_speed_m_per_s");
    let root = SVGBackend::new(path, (1500, 380)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    line_plot(
        &panels[0],
        "true error e(t), clipped to +-150 um",
        "t [s]",
        "e [um]",
        &[(&t, &e_um, BLUE, "")],
    )?;
    line_plot(
        &panels[1],
        "belt speed",
        "t [s]",
        "v0 [m/s]",
        &[(&t, &belt, BLACK, "")],
    )?;
    root.present()?;
    Ok(())
}

type Area<'a> = DrawingArea<SVGBackend<'a>, plotters::coord::Shift>;

fn range(values: &[f64]) -> (f64, f64) {
    let lo = values
        .iter()
        .cloned()
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min);
    let hi = values
        .iter()
        .cloned()
        .filter(|v| v.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    if !(lo.is_finite() && hi.is_finite()) {
        return (-1.0, 1.0);
    }
    // A constant signal still gets a readable axis.
    let pad = if hi - lo > 1e-9 * (1.0 + lo.abs()) {
        (hi - lo) * 0.05
    } else {
        0.1 * lo.abs().max(1.0)
    };
    (lo - pad, hi + pad)
}

fn line_plot(
    area: &Area,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[(&[f64], &[f64], RGBColor, &str)],
) -> Result<()> {
    let all_x: Vec<f64> = series.iter().flat_map(|s| s.0.iter().copied()).collect();
    let all_y: Vec<f64> = series.iter().flat_map(|s| s.1.iter().copied()).collect();
    let (x0, x1) = range(&all_x);
    let (y0, y1) = range(&all_y);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc(xlabel)
        .y_desc(ylabel)
        .light_line_style(WHITE.mix(0.0))
        .draw()?;
    for (xs, ys, color, label) in series {
        // Thin the series to at most 4000 points: the plots stay small and legible.
        let step = (xs.len() / 4000).max(1);
        let points: Vec<(f64, f64)> = xs
            .iter()
            .zip(ys.iter())
            .step_by(step)
            .map(|(x, y)| (*x, *y))
            .collect();
        let style = color.stroke_width(1);
        let drawn = chart.draw_series(LineSeries::new(points, style))?;
        if !label.is_empty() {
            drawn
                .label(*label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
        }
    }
    if series.iter().any(|s| !s.3.is_empty()) {
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()?;
    }
    Ok(())
}

/// x(t), the phase portrait and u(t) of one case, as one SVG.
pub fn plot_case(case: &Case, path: &Path) -> Result<()> {
    let plant = Csv::read(&case.files.plant_csv)?;
    let (t, x, v, u) = (
        plant.col("time_s"),
        plant.col("position_m"),
        plant.col("velocity_m_per_s"),
        plant.col("force_n"),
    );
    let x_mm: Vec<f64> = x.iter().map(|x| x * 1e3).collect();
    let root = SVGBackend::new(path, (1500, 380)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 3));
    line_plot(
        &panels[0],
        "position x(t)",
        "t [s]",
        "x [mm]",
        &[(&t, &x_mm, BLUE, "")],
    )?;
    line_plot(
        &panels[1],
        "phase portrait",
        "x [mm]",
        "x' [m/s]",
        &[(&x_mm, &v, RED, "")],
    )?;
    line_plot(
        &panels[2],
        "actuator force u(t)",
        "t [s]",
        "u [N]",
        &[(&t, &u, BLACK, "")],
    )?;
    root.present()?;
    Ok(())
}

/// The model's rules: mined ones or the uniform default of the case's parameters.
pub fn partition(exp: &Experiment, rulebase: Option<&Path>) -> Result<Partition> {
    if exp.mined_rules {
        let rb =
            Rulebase::load(rulebase.context("no mined rulebase")?).map_err(anyhow::Error::msg)?;
        return Ok(rb.to_model().0);
    }
    let p = exp.model_params();
    let get = |k: &str, d: f64| {
        p.and_then(|p| p.get(k))
            .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)))
            .unwrap_or(d)
    };
    Ok(Partition::uniform(
        get("rules", 13.0) as usize,
        get("v_min_m_per_s", -0.2),
        get("v_max_m_per_s", 1.0),
    ))
}

/// The case's adaptation law as its model ran it: the Lyapunov solution for its gains
/// and Q, and its gain gamma (the law's default when the case gives none).
fn adaptation_law(case: &Case) -> Result<(Lyapunov, f64)> {
    let p = case.exp.model_params();
    let num = |k: &str, d: f64| {
        p.and_then(|p| p.get(k))
            .and_then(|v| v.as_float())
            .unwrap_or(d)
    };
    let q: Vec<f64> = p
        .and_then(|p| p.get("q"))
        .and_then(|q| q.as_array())
        .map(|a| a.iter().filter_map(|v| v.as_float()).collect())
        .unwrap_or_else(|| vec![1e4, 1.0]);
    let control = case.exp.daemon.get("control");
    let gain = |k: &str, d: f64| {
        control
            .and_then(|c| c.get(k))
            .and_then(|v| v.as_float())
            .unwrap_or(d)
    };
    let lyap = Lyapunov::solve(
        0.6,
        763.0,
        gain("kp_n_per_m", 763.0),
        gain("kd_n_s_per_m", 10.7),
        q[0],
        q[1],
    )
    .map_err(anyhow::Error::msg)?;
    // The law's own default gain: the composite law (the default) tracks at 10.
    let composite = p
        .and_then(|p| p.get("law"))
        .and_then(|l| l.as_str())
        .is_none_or(|l| l == "composite");
    let gamma = num(
        "gamma",
        if composite {
            tribo_plugin_neuro_fuzzy::COMPOSITE_GAMMA
        } else {
            1e4
        },
    );
    Ok((lyap, gamma))
}

/// The learnt curve against the truth, the weights over time and V(t).
pub fn plot_learning(
    case: &Case,
    plant_cfg: &PlantConfig,
    partition: &Partition,
    path: &Path,
) -> Result<()> {
    let weights = Csv::read(&case.files.weights_csv)?;
    let wt = weights.col("time_s");
    let theta = weights.cols_with_prefix("theta_");
    let truth = |v: f64| plant_cfg.friction.steady_state(v);
    let (lo, hi) = (partition.centres.min(), partition.centres.max());
    let vs: Vec<f64> = (0..=400)
        .map(|i| lo + (hi - lo) * i as f64 / 400.0)
        .collect();
    let final_theta = final_theta(&case.files)?;
    let learnt: Vec<f64> = vs
        .iter()
        .map(|&v| partition.basis(v).dot(&final_theta))
        .collect();
    let true_curve: Vec<f64> = vs.iter().map(|&v| truth(v)).collect();

    // V(t) = 1/2 z^T P z + |theta* - theta|^2 / (2 gamma) on the plant's true error.
    let (lyap, gamma) = adaptation_law(case)?;
    let theta_star = partition.best_weights(truth, lo, hi, 2000);
    let plant = Csv::read(&case.files.plant_csv)?;
    let (x, xd) = (plant.col("position_m"), plant.col("velocity_m_per_s"));
    let v_of_t: Vec<f64> = (0..wt.len())
        .filter_map(|k| {
            let i = (wt[k] * 1000.0).round() as usize;
            let th: Vec<f64> = theta.iter().map(|c| c[k]).collect();
            (i < x.len()).then(|| {
                lyap.v(x[i], xd[i], &th, theta_star.as_slice(), gamma)
                    .max(1e-30)
                    .log10()
            })
        })
        .collect();

    let root = SVGBackend::new(path, (1500, 380)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 3));
    line_plot(
        &panels[0],
        "learnt F_hat(v) and the true curve",
        "v_r [m/s]",
        "F [N]",
        &[
            (&vs, &true_curve, BLACK, "true"),
            (&vs, &learnt, RED, "learnt"),
        ],
    )?;
    let colors = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    let series: Vec<(&[f64], &[f64], RGBColor, &str)> = theta
        .iter()
        .enumerate()
        .map(|(l, c)| (wt.as_slice(), c.as_slice(), colors[l % colors.len()], ""))
        .collect();
    line_plot(
        &panels[1],
        "weights theta_l(t)",
        "t [s]",
        "theta [N]",
        &series,
    )?;
    line_plot(
        &panels[2],
        "Lyapunov function",
        "t [s]",
        "log10 V",
        &[(&wt[..v_of_t.len()], &v_of_t, BLUE, "")],
    )?;
    root.present()?;
    Ok(())
}

fn fmt_mm(v: f64) -> String {
    format!("{:.4}", v * 1e3)
}

/// Writes a PNG beside every SVG in `dir`, the SVG rasterised (the same picture, for
/// viewers that show no SVG); the system's fonts draw the text. Returns how many, and
/// whether a font was found (without one the PNGs have no text).
pub fn png_beside_every_svg(dir: &Path) -> Result<(usize, bool)> {
    use resvg::{tiny_skia, usvg};
    let mut db = usvg::fontdb::Database::new();
    db.load_system_fonts();
    let fonts = !db.is_empty();
    // The plots ask for sans-serif: DejaVu Sans where it is installed, else any face.
    let family = db
        .faces()
        .flat_map(|f| f.families.iter().map(|(name, _)| name.clone()))
        .find(|name| name == "DejaVu Sans")
        .or_else(|| {
            db.faces()
                .next()
                .and_then(|f| f.families.first())
                .map(|(n, _)| n.clone())
        });
    if let Some(family) = family {
        db.set_sans_serif_family(family.clone());
        db.set_serif_family(family);
    }
    let resolver = usvg::FontdbResolver::new(move || db);
    let resolvers = usvg::Resolvers {
        font: &resolver,
        ..usvg::Resolvers::default()
    };
    let options = usvg::Options::default();
    let mut written = 0;
    let mut svgs: Vec<_> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "svg"))
        .collect();
    svgs.sort();
    for svg in svgs {
        let text = std::fs::read_to_string(&svg)
            .with_context(|| format!("cannot read {}", svg.display()))?;
        let tree = usvg::Tree::from_str(&text, &options, &resolvers)
            .with_context(|| format!("{} is not an SVG resvg reads", svg.display()))?;
        let size = tree.size().to_int_size();
        let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height())
            .with_context(|| format!("{}: an empty picture", svg.display()))?;
        pixmap.fill(tiny_skia::Color::WHITE);
        resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
        let png = svg.with_extension("png");
        pixmap
            .save_png(&png)
            .with_context(|| format!("cannot write {}", png.display()))?;
        written += 1;
    }
    Ok((written, fonts))
}

/// Writes `report.md` with the summary table and every plot (the PNGs, each linking to
/// its SVG).
pub fn write(
    out: &Path,
    cases: &[Case],
    mining_report: &str,
    learning_plots: &[(String, String)],
) -> Result<()> {
    let mut md = String::new();
    writeln!(md, "# tribo experiments\n")?;
    writeln!(
        md,
        "Each case ran as a real `tribo-plant` and a real `tribod` process over iceoryx2 in lockstep at 1 kHz; every figure comes from the plant's ground-truth trace. Configs: `configs/experiments/`.\n"
    )?;
    writeln!(
        md,
        "| case | cycle p-p [mm] | mean e, last 5 s [mm] | RMS e [mm] | RMS e, last 5 s [mm] | time to 10 um [s] | final norm of theta [N] | worst peak after a step [um] | worst time back under 10 um [s] | worst steady error [um] | learnt curve on [0.05, 1] m/s, worst [%] |"
    )?;
    writeln!(
        md,
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )?;
    for c in cases {
        let m = &c.metrics;
        let (peak, back, steady) = match m.steps {
            Some((peak, back, steady)) => (
                format!("{:.1}", peak * 1e6),
                back.map_or("never".to_owned(), |b| format!("{b:.3}")),
                format!("{:.3}", steady * 1e6),
            ),
            None => ("-".to_owned(), "-".to_owned(), "-".to_owned()),
        };
        writeln!(
            md,
            "| {} | {} | {} | {} | {:.3e} | {} | {} | {peak} | {back} | {steady} | {} |",
            c.exp.title,
            fmt_mm(m.cycle_p2p_m),
            fmt_mm(m.mean_error_m),
            fmt_mm(m.rms_error_m),
            m.rms_tail_m * 1e3,
            m.time_to_10um_s
                .map_or("never".to_owned(), |t| format!("{t:.3}")),
            m.final_weights_norm
                .map_or("-".to_owned(), |n| format!("{n:.3}")),
            m.curve_error
                .map_or("-".to_owned(), |e| format!("{:.2}", e * 100.0)),
        )?;
    }
    let f_v0 = 3.75 + 2.25 * (-3.0f64).exp();
    writeln!(
        md,
        "\nPD-only prediction: e_ss = F(v0)/(k + Kp) = {:.4} N / 1526 N/m = {:.4} mm.\n",
        f_v0,
        f_v0 / 1526.0 * 1e3
    )?;
    writeln!(
        md,
        "## Rules mined from the identification run\n\n```text\n{}```\n",
        mining_report
    )?;
    writeln!(md, "## The error across the belt steps\n")?;
    for c in cases.iter().filter(|c| c.metrics.steps.is_some()) {
        writeln!(
            md,
            "### {}\n\n{}\n",
            c.exp.title,
            figure(&c.exp.title, &format!("{}-steps", c.exp.name))
        )?;
    }
    writeln!(md, "## Learning (neuro-fuzzy cases)\n")?;
    for (title, svg) in learning_plots {
        let stem = svg.strip_suffix(".svg").unwrap_or(svg);
        writeln!(md, "### {title}\n\n{}\n", figure(title, stem))?;
    }
    writeln!(md, "## Every case: x(t), phase portrait, u(t)\n")?;
    for c in cases {
        writeln!(
            md,
            "### {}\n\n{}\n",
            c.exp.title,
            figure(&c.exp.title, &c.exp.name)
        )?;
    }
    std::fs::write(out.join("report.md"), md)?;
    Ok(())
}

/// A figure of `report.md`: the PNG of `stem`, linking to its SVG.
fn figure(title: &str, stem: &str) -> String {
    format!("[![{title}]({stem}.png)]({stem}.svg)")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_svg_gets_a_png_of_the_same_picture() {
        let dir = std::env::temp_dir().join(format!("tribo-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let svg = dir.join("line.svg");
        {
            let root = SVGBackend::new(&svg, (320, 200)).into_drawing_area();
            root.fill(&WHITE).unwrap();
            let mut chart = ChartBuilder::on(&root)
                .build_cartesian_2d(0.0..1.0, 0.0..1.0)
                .unwrap();
            chart
                .draw_series(LineSeries::new(
                    [(0.0, 0.0), (1.0, 1.0)],
                    RED.stroke_width(4),
                ))
                .unwrap();
            root.present().unwrap();
        }
        std::fs::write(dir.join("notes.txt"), "not a picture").unwrap();
        let (written, _) = png_beside_every_svg(&dir).unwrap();
        assert_eq!(written, 1);
        let png = resvg::tiny_skia::Pixmap::load_png(dir.join("line.png")).unwrap();
        assert_eq!((png.width(), png.height()), (320, 200));
        // The red diagonal is there, corner to corner; the rest is white.
        let red = |x: u32, y: u32| {
            let p = png.pixel(x, y).unwrap();
            p.red() > 200 && p.green() < 80 && p.blue() < 80
        };
        assert!(red(160, 100), "the line crosses the middle");
        assert!(!red(40, 20), "and not the upper left");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
