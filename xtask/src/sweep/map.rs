//! `sweep-map`: a heat map of one figure over two swept keys.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use crate::report;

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
