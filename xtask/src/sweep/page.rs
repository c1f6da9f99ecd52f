//! The sweep's report page, `report.md`: its maps, and a row a cell with its values, its
//! figures, the reason it failed and links to its traces where they were kept.
//!
//! Written from what the directory holds (`sweep.csv`, the `map-*.svg` drawn so far,
//! `cells/cell-<n>/`), so the sweep, a merge and each new map write the same page.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;

use super::table::read_table;

/// The trace files a kept cell may hold, in the order the page links them.
const TRACES: [&str; 6] = [
    "plant.csv",
    "daemon.csv",
    "weights.csv",
    "summary.json",
    "daemon.stderr",
    "plant.stderr",
];

/// Writes `dir/report.md` from `dir/sweep.csv` and the files beside it.
pub fn write(dir: &Path) -> Result<()> {
    let (header, rows) = read_table(&dir.join("sweep.csv"))?;
    let status = header.iter().position(|h| h == "status").unwrap_or(1);
    let reason = header.iter().position(|h| h == "reason");
    // The swept keys sit between the cell's number and its status; a figure column comes
    // after the status, and is shown where some cell has it.
    let figures: Vec<usize> = (status + 1..reason.unwrap_or(header.len()))
        .filter(|&i| rows.iter().any(|r| !r[i].is_empty()))
        .collect();
    let failed = rows.iter().filter(|r| r[status] != "ok").count();
    let name = dir
        .file_name()
        .map_or("sweep".into(), |n| n.to_string_lossy().into_owned());
    let mut md = String::new();
    writeln!(md, "# Sweep {name}\n")?;
    let commit = header
        .iter()
        .position(|h| h == "commit")
        .and_then(|i| rows.first().map(|r| r[i].clone()))
        .unwrap_or_default();
    writeln!(
        md,
        "{} cells, {failed} failed, from commit `{commit}`. The table: [sweep.csv](sweep.csv); \
         each cell's wall time: [times.csv](times.csv).\n",
        rows.len()
    )?;
    writeln!(md, "## Maps\n")?;
    let mut maps: Vec<String> = std::fs::read_dir(dir)?
        .flatten()
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|f| f.starts_with("map-") && f.ends_with(".svg"))
        .collect();
    maps.sort();
    if maps.is_empty() {
        writeln!(
            md,
            "None drawn yet: `cargo xtask sweep-map DIR --x KEY --y KEY --figure NAME`.\n"
        )?;
    }
    for svg in &maps {
        let stem = svg.trim_end_matches(".svg");
        writeln!(md, "[![{stem}]({stem}.png)]({svg})\n")?;
    }
    writeln!(md, "## Cells\n")?;
    let mut columns: Vec<usize> = (0..=status).collect();
    columns.extend(&figures);
    columns.extend(reason);
    let titles: Vec<&str> = columns.iter().map(|&i| header[i].as_str()).collect();
    writeln!(md, "| {} | traces |", titles.join(" | "))?;
    writeln!(md, "|{}---|", "---|".repeat(columns.len()))?;
    for row in &rows {
        let cells: Vec<String> = columns
            .iter()
            .map(|&i| {
                if figures.contains(&i) {
                    short(&row[i])
                } else {
                    escaped(&row[i])
                }
            })
            .collect();
        let kept = format!("cells/cell-{}", row[0]);
        let links: Vec<String> = TRACES
            .iter()
            .filter(|f| dir.join(&kept).join(f).is_file())
            .map(|f| format!("[{f}]({kept}/{f})"))
            .collect();
        let links = if links.is_empty() {
            "-".to_owned()
        } else {
            links.join(" ")
        };
        writeln!(md, "| {} | {links} |", cells.join(" | "))?;
    }
    if rows
        .iter()
        .all(|r| !dir.join(format!("cells/cell-{}", r[0])).is_dir())
    {
        writeln!(
            md,
            "\nNo cell's traces were kept: run the sweep with `--traces` into a new directory to keep them."
        )?;
    }
    let part = dir.join("report.md.part");
    std::fs::write(&part, md)?;
    std::fs::rename(&part, dir.join("report.md"))?;
    Ok(())
}

/// A figure to four significant digits, in exponent form below 1e-3 and from 1e6 (the
/// table keeps every digit).
pub(super) fn short(value: &str) -> String {
    match value.parse::<f64>() {
        Ok(v) if v.is_finite() && (v.abs() < 1e-3 || v.abs() >= 1e6) && v != 0.0 => {
            format!("{v:.3e}")
        }
        Ok(v) if v != 0.0 && v.is_finite() => {
            let digits = (3 - v.abs().log10().floor() as i32).max(0) as usize;
            format!("{v:.digits$}")
        }
        _ => escaped(value),
    }
}

/// A field as a Markdown table cell: a `|` would end the cell.
fn escaped(value: &str) -> String {
    value.replace('|', "\\|").replace('\n', " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_lists_every_cell_links_its_kept_traces_and_the_maps() {
        let dir = std::env::temp_dir().join(format!("tribo-page-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("cells/cell-1")).unwrap();
        std::fs::write(
            dir.join("sweep.csv"),
            "cell,kd,status,p2p_mm,steps_peak_um,reason,commit\n\
             0,-1,failed,,,\"tribod: a | b, refused\",abc\n\
             1,5,ok,0.123456789,,,abc\n",
        )
        .unwrap();
        std::fs::write(dir.join("cells/cell-1/plant.csv"), "t\n").unwrap();
        std::fs::write(dir.join("map-p2p_mm.svg"), "<svg/>").unwrap();
        write(&dir).unwrap();
        let page = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert!(
            page.contains("2 cells, 1 failed, from commit `abc`"),
            "{page}"
        );
        assert!(
            page.contains("[![map-p2p_mm](map-p2p_mm.png)](map-p2p_mm.svg)"),
            "{page}"
        );
        // A column no cell has (steps_peak_um) is left out; the reason's `|` is escaped.
        assert!(
            page.contains("| cell | kd | status | p2p_mm | reason | traces |"),
            "{page}"
        );
        assert!(
            page.contains("| 0 | -1 | failed |  | tribod: a \\| b, refused | - |"),
            "{page}"
        );
        assert!(
            page.contains("| 1 | 5 | ok | 0.1235 |  | [plant.csv](cells/cell-1/plant.csv) |"),
            "{page}"
        );
        assert!(!page.contains("No cell's traces"), "{page}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn figures_keep_four_significant_digits() {
        assert_eq!(short("38.6123"), "38.61");
        assert_eq!(short("340.86"), "340.9");
        assert_eq!(short("12345.6"), "12346");
        assert_eq!(short("0.000123456"), "1.235e-4");
        assert_eq!(short("0.001"), "0.001000");
        assert_eq!(short("1e-12"), "1.000e-12");
        assert_eq!(short("never"), "never");
        assert_eq!(short("0"), "0");
    }
}
