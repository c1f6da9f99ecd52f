//! The measurement's latency plot, read as OSADL's latency plots are: the histogram of each
//! run drawn as steps on a logarithmic count axis, one colour per run, each run's maximum
//! marked and written in the legend; below it the worst latency over time, so that a burst
//! of misses is seen where it happened (and each hot swap, where there were swaps).

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::run::Run;

/// A time to mark on the time axis: `CLOCK_MONOTONIC` ns, and its label.
pub struct Mark {
    /// When.
    pub at_ns: u64,
    /// What (drawn once in the legend).
    pub label: &'static str,
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 23, 23),
];

fn err(e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("plot: {e:?}")
}

fn find_font() -> Option<&'static [u8]> {
    let candidates = [
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/TTF/DejaVuSans.ttf",
        "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    ];
    let bytes = candidates.iter().find_map(|p| std::fs::read(p).ok())?;
    Some(Box::leak(bytes.into_boxed_slice()))
}

/// Writes the plot of `runs` (and `marks`) to `path` as PNG; `Ok(false)` when no TrueType
/// font is installed (Debian: fonts-dejavu-core), since text needs one.
pub fn latency_png(path: &Path, title: &str, runs: &[Run], marks: &[Mark]) -> anyhow::Result<bool> {
    let Some(font) = find_font() else {
        return Ok(false);
    };
    // Registering twice (a second plot in one process) is harmless.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, font);
    let root = BitMapBackend::new(path, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 24)).map_err(err)?;
    let (top, bottom) = root.split_vertically(560);
    histogram(&top, runs)?;
    over_time(&bottom, runs, marks)?;
    root.present().map_err(err)?;
    Ok(true)
}

/// Counts per 1 us bucket.
fn buckets(run: &Run) -> std::collections::BTreeMap<u64, u64> {
    let mut buckets = std::collections::BTreeMap::new();
    for &(ns, c) in &run.wake_up_recorded {
        *buckets.entry(ns / 1000).or_default() += c;
    }
    buckets
}

/// Below one count, where a step rises from on the log axis.
const FLOOR: f64 = 0.7;

/// Where the logarithmic latency axis starts, us: the bucket [0, 1) us is drawn from it.
const LEFT: f64 = 0.5;

/// The left edge of bucket `us`.
fn edge(us: u64) -> f64 {
    (us as f64).max(LEFT)
}

fn histogram<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, runs: &[Run]) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let max_us = runs
        .iter()
        .map(|r| r.wake_up_ns.max as f64 / 1e3)
        .fold(10.0, f64::max)
        * 1.08;
    let max_count = runs
        .iter()
        .flat_map(|r| buckets(r).into_values())
        .max()
        .unwrap_or(10) as f64
        * 3.0;
    let mut chart = ChartBuilder::on(area)
        .caption(
            "wake-up latency histogram (1 us buckets)",
            ("sans-serif", 20),
        )
        .margin(14)
        .x_label_area_size(44)
        .y_label_area_size(70)
        .build_cartesian_2d((LEFT..max_us).log_scale(), (FLOOR..max_count).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("latency [us], logarithmic")
        .y_desc("samples")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(err)?;
    for (i, run) in runs.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let buckets = buckets(run);
        if buckets.is_empty() {
            continue;
        }
        let stretches = stretches(&buckets);
        let max_us = (run.wake_up_ns.max as f64 / 1e3).max(LEFT);
        for stretch in stretches.iter().skip(1) {
            chart
                .draw_series(LineSeries::new(stretch.clone(), colour.stroke_width(2)))
                .map_err(err)?;
        }
        chart
            .draw_series(LineSeries::new(
                stretches.first().cloned().unwrap_or_default(),
                colour.stroke_width(2),
            ))
            .map_err(err)?
            .label(format!(
                "{}: max {:.1} us (p99 {:.1} us, {} samples)",
                run.name,
                run.wake_up_ns.max as f64 / 1e3,
                run.wake_up_ns.p99 as f64 / 1e3,
                run.wake_up_ns.count
            ))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3))
            });
        // The maximum: a line up from the axis and a marker on it.
        chart
            .draw_series([PathElement::new(
                vec![(max_us, FLOOR), (max_us, max_count / 3.0)],
                colour.mix(0.6).stroke_width(1),
            )])
            .map_err(err)?;
        chart
            .draw_series([TriangleMarker::new((max_us, 1.0), 7, colour.filled())])
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font(("sans-serif", 15))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.9))
        .draw()
        .map_err(err)?;
    Ok(())
}

/// Steps over each stretch of filled buckets, rising from the floor and back to it.
fn stretches(buckets: &std::collections::BTreeMap<u64, u64>) -> Vec<Vec<(f64, f64)>> {
    let mut stretches: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut previous = None;
    for (&us, &c) in buckets {
        if previous != Some(us.wrapping_sub(1)) {
            if let Some(s) = stretches.last_mut() {
                let x = s.last().map_or(0.0, |p| p.0);
                s.push((x, FLOOR));
            }
            stretches.push(vec![(edge(us), FLOOR)]);
        }
        let s = stretches.last_mut().expect("pushed above");
        s.push((edge(us), c as f64));
        s.push((edge(us + 1), c as f64));
        previous = Some(us);
    }
    if let Some(s) = stretches.last_mut() {
        let x = s.last().map_or(0.0, |p| p.0);
        s.push((x, FLOOR));
    }
    stretches
}

fn over_time<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    runs: &[Run],
    marks: &[Mark],
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let start = runs
        .iter()
        .filter_map(|r| r.wake_up_over_time.first().map(|p| p.0))
        .chain(marks.iter().map(|m| m.at_ns))
        .min()
        .unwrap_or(0);
    let at = |ns: u64| ns.saturating_sub(start) as f64 / 1e9;
    let end_s = runs
        .iter()
        .filter_map(|r| r.wake_up_over_time.last().map(|p| at(p.0)))
        .chain(marks.iter().map(|m| at(m.at_ns)))
        .fold(1.0, f64::max)
        * 1.02;
    let max_us = runs
        .iter()
        .flat_map(|r| r.wake_up_over_time.iter().map(|p| p.1 as f64 / 1e3))
        .fold(10.0, f64::max)
        * 2.0;
    let mut chart = ChartBuilder::on(area)
        .caption(
            "worst wake-up latency over time (each slice of the run)",
            ("sans-serif", 20),
        )
        .margin(14)
        .x_label_area_size(44)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..end_s, (0.5..max_us).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("time since the measurement began [s]")
        .y_desc("worst latency [us]")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(err)?;
    for (i, run) in runs.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        if run.wake_up_over_time.is_empty() {
            continue;
        }
        // A window's points join; windows apart (interleaved rounds) do not.
        let mut segment: Vec<(f64, f64)> = Vec::new();
        let mut segments = Vec::new();
        let gap = run.over_time_slice_s.max(1e-6) * 4.0;
        for &(ns, max) in &run.wake_up_over_time {
            let point = (at(ns), (max as f64 / 1e3).max(0.5));
            if segment.last().is_some_and(|p| point.0 - p.0 > gap) {
                segments.push(std::mem::take(&mut segment));
            }
            segment.push(point);
        }
        segments.push(segment);
        for (k, points) in segments.into_iter().enumerate() {
            let series = chart
                .draw_series(LineSeries::new(points, colour.stroke_width(1)))
                .map_err(err)?;
            if k == 0 {
                series.label(run.name.clone()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3))
                });
            }
        }
    }
    let mut labelled = Vec::new();
    for mark in marks {
        let x = at(mark.at_ns);
        let series = chart
            .draw_series([PathElement::new(
                vec![(x, 0.5), (x, max_us)],
                BLACK.mix(0.35).stroke_width(1),
            )])
            .map_err(err)?;
        if !labelled.contains(&mark.label) {
            labelled.push(mark.label);
            series.label(mark.label).legend(|(x, y)| {
                PathElement::new(
                    vec![(x + 12, y - 8), (x + 12, y + 8)],
                    BLACK.stroke_width(2),
                )
            });
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font(("sans-serif", 15))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.9))
        .draw()
        .map_err(err)?;
    Ok(())
}
