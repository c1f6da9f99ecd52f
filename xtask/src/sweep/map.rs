//! `sweep-map`: a heat map of one figure over two swept keys.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use crate::report;

/// `cargo xtask sweep-map DIR --x KEY --y KEY --figure NAME [--where KEY=VALUE]... [--log]`:
/// a heat map of one figure of a sweep's table over two of its swept keys, as
/// `DIR/map-<figure>[-<value>...].svg` and a PNG beside it. Every other swept key that
/// varies must be fixed with `--where`. `--log` colours by the decimal logarithm (for a p-p
/// spanning decades). A failed cell is grey, a `never` black, a cell without the figure
/// (a belt that did not step) white; a grid of at most 12 by 12 shows each value.
pub fn map(args: &[String]) -> Result<()> {
    let mut dir = None;
    let (mut x, mut y, mut figure, mut log) = (None, None, None, false);
    let mut filters: Vec<(String, String)> = Vec::new();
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
            "--where" => {
                let pair = value()?;
                let (key, value) = pair
                    .split_once('=')
                    .with_context(|| format!("--where {pair:?}: give KEY=VALUE"))?;
                filters.push((key.to_owned(), value.to_owned()));
            }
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
    let (header, rows) = super::table::read_table(&dir.join("sweep.csv"))?;
    let column = |name: &str| {
        header.iter().position(|h| h == name).with_context(|| {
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
    // The swept keys are the columns between the cell's number and its status.
    let swept = 1..si;
    let mut fixed = Vec::new();
    for (key, value) in &filters {
        let i = column(key)?;
        if !swept.contains(&i) || i == xi || i == yi {
            bail!("--where {key}: not one of the other swept keys");
        }
        fixed.push((i, value.as_str()));
    }
    let rows: Vec<&Vec<String>> = rows
        .iter()
        .filter(|r| fixed.iter().all(|(i, v)| r[*i] == *v))
        .collect();
    if rows.is_empty() {
        bail!("no cell of the table has {filters:?}");
    }
    for i in swept.filter(|i| ![xi, yi].contains(i) && !fixed.iter().any(|f| f.0 == *i)) {
        let seen: BTreeSet<&str> = rows.iter().map(|r| r[i].as_str()).collect();
        if seen.len() > 1 {
            bail!(
                "{} varies too ({}): choose one with --where {}=VALUE",
                header[i],
                seen.into_iter().collect::<Vec<_>>().join(", "),
                header[i]
            );
        }
    }
    let xs = axis(rows.iter().map(|r| r[xi].as_str()));
    let ys = axis(rows.iter().map(|r| r[yi].as_str()));
    let cells: Vec<(usize, usize, Cell)> = rows
        .iter()
        .map(|r| {
            let value = match (r[si].as_str(), r[fi].as_str()) {
                ("ok", "never") => Cell::Never,
                ("ok", "") => Cell::Empty,
                ("ok", v) => v.parse::<f64>().map_or(Cell::Failed, Cell::Value),
                _ => Cell::Failed,
            };
            let at = |axis: &[String], v: &str| axis.iter().position(|a| a == v).unwrap_or(0);
            (at(&xs, &r[xi]), at(&ys, &r[yi]), value)
        })
        .collect();
    let suffix: String = filters.iter().map(|(_, v)| format!("-{v}")).collect();
    let file = dir.join(format!("map-{figure}{suffix}.svg"));
    let title = filters
        .iter()
        .map(|(k, v)| format!("{k} = {v}"))
        .collect::<Vec<_>>()
        .join(", ");
    let axes = Axes {
        x: (&x, &xs),
        y: (&y, &ys),
    };
    draw_map(&file, &axes, &figure, &title, log, &cells)?;
    report::png_beside_every_svg(&dir)?;
    super::page::write(&dir)?;
    println!("{}", file.display());
    Ok(())
}

/// An axis's values, once each: in numeric order when all are numbers, else in the
/// table's (the grid's) order.
fn axis<'a>(values: impl Iterator<Item = &'a str>) -> Vec<String> {
    let mut seen: Vec<String> = Vec::new();
    for v in values {
        if !seen.iter().any(|s| s == v) {
            seen.push(v.to_owned());
        }
    }
    let numbers: Option<Vec<f64>> = seen.iter().map(|v| v.parse::<f64>().ok()).collect();
    if let Some(numbers) = numbers {
        let mut pairs: Vec<(f64, String)> = numbers.into_iter().zip(seen).collect();
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        seen = pairs.into_iter().map(|(_, s)| s).collect();
    }
    seen
}

/// The map's two axes: each key with its values in order.
struct Axes<'a> {
    x: (&'a str, &'a [String]),
    y: (&'a str, &'a [String]),
}

#[derive(Debug, Clone, Copy)]
enum Cell {
    Value(f64),
    Never,
    Empty,
    Failed,
}

/// A swept value as the grid wrote it, or to four significant digits where it is long (a
/// log range's points).
fn tick_label(value: &str) -> String {
    if value.len() <= 7 {
        value.to_owned()
    } else {
        super::page::short(value)
    }
}

fn draw_map(
    file: &Path,
    axes: &Axes,
    figure: &str,
    title: &str,
    log: bool,
    cells: &[(usize, usize, Cell)],
) -> Result<()> {
    use plotters::prelude::*;
    use plotters::style::text_anchor::{HPos, Pos, VPos};
    let ((x, xs), (y, ys)) = (axes.x, axes.y);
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
    let root = SVGBackend::new(file, (900, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let (map, legend) = root.split_horizontally(780);
    let mut chart = ChartBuilder::on(&map)
        .caption(
            // The scale's ends in the caption: a free-standing text would need a font
            // registered with the build's text backend.
            format!(
                "{title}{}{figure}{}: {lo:.3} (dark) to {hi:.3} (bright)",
                if title.is_empty() { "" } else { ": " },
                if log { ", log10" } else { "" }
            ),
            ("sans-serif", 13),
        )
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0..xs.len(), 0..ys.len())?;
    // The axes name each cell's value at its centre, below and left of the cells, drawn
    // as the values are: the mesh's own labels fall on the cells' edges.
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(x)
        .y_desc(y)
        .x_labels(2)
        .y_labels(2)
        .x_label_formatter(&|_| String::new())
        .y_label_formatter(&|_| String::new())
        .set_all_tick_mark_size(0)
        .draw()?;
    let (left, bottom) = chart.backend_coord(&(0, 0));
    let tick = ("sans-serif", 11).into_font().color(&BLACK);
    for (i, value) in xs.iter().enumerate().filter(|_| xs.len() <= 24) {
        let (x0, _) = chart.backend_coord(&(i, 0));
        let (x1, _) = chart.backend_coord(&(i + 1, 0));
        let at = Pos::new(HPos::Center, VPos::Top);
        root.draw(&Text::new(
            tick_label(value),
            ((x0 + x1) / 2, bottom + 4),
            tick.pos(at),
        ))?;
    }
    for (j, value) in ys.iter().enumerate().filter(|_| ys.len() <= 24) {
        let (_, y0) = chart.backend_coord(&(0, j));
        let (_, y1) = chart.backend_coord(&(0, j + 1));
        let at = Pos::new(HPos::Right, VPos::Center);
        root.draw(&Text::new(
            tick_label(value),
            (left - 4, (y0 + y1) / 2),
            tick.pos(at),
        ))?;
    }
    chart.draw_series(cells.iter().map(|&(i, j, value)| {
        let fill = match value {
            Cell::Value(v) => colour(shade(v)).filled(),
            Cell::Never => BLACK.filled(),
            Cell::Empty => WHITE.filled(),
            Cell::Failed => RGBColor(170, 170, 170).filled(),
        };
        Rectangle::new([(i, j), (i + 1, j + 1)], fill)
    }))?;
    // Each value at its cell's centre, where there is room for it: white on the dark half.
    if xs.len() <= 12 && ys.len() <= 12 {
        for &(i, j, value) in cells {
            let Cell::Value(v) = value else { continue };
            let t = if hi > lo {
                (shade(v) - lo) / (hi - lo)
            } else {
                0.5
            };
            let ink = if t < 0.5 { WHITE } else { BLACK };
            let text = super::page::short(&v.to_string());
            let (x0, y0) = chart.backend_coord(&(i, j));
            let (x1, y1) = chart.backend_coord(&(i + 1, j + 1));
            let centre = Pos::new(HPos::Center, VPos::Center);
            root.draw(&Text::new(
                text,
                ((x0 + x1) / 2, (y0 + y1) / 2),
                ("sans-serif", 11).into_font().color(&ink).pos(centre),
            ))?;
        }
    }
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
    // Its ends, in the figure's own unit (a log map's too).
    let unshade = |v: f64| if log { 10f64.powf(v) } else { v };
    for (end, at, vpos) in [(hi, 0, VPos::Top), (lo, h, VPos::Bottom)] {
        bar.draw(&Text::new(
            super::page::short(&unshade(end).to_string()),
            (w / 3 + 6, at),
            ("sans-serif", 11)
                .into_font()
                .color(&BLACK)
                .pos(Pos::new(HPos::Left, vpos)),
        ))?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_keep_their_order() {
        assert_eq!(
            axis(["0.9", "0.08", "0.9", "0.3"].into_iter()),
            ["0.08", "0.3", "0.9"]
        );
        assert_eq!(
            axis(["stribeck", "lugre", "stribeck"].into_iter()),
            ["stribeck", "lugre"]
        );
    }
}
