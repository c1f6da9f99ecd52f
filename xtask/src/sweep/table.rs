//! The sweep's table: `sweep.csv` written from the rows and read back, and shards merged
//! into one.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::grid::Grid;
use super::run::{FIGURES, Provenance, Row};
use anyhow::{Context, Result, bail};

/// A field as the table writes it: quoted where it holds a comma, a quote or a newline.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

/// A table's header and rows, each field unquoted (`"a,b"` and `""` as CSV quotes them).
pub(super) fn read_table(file: &Path) -> Result<(Vec<String>, Vec<Vec<String>>)> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
    let mut lines = text.lines().map(fields);
    let header = lines.next().context("an empty table")?;
    let rows: Vec<Vec<String>> = lines.collect();
    if let Some(n) = rows.iter().position(|r| r.len() != header.len()) {
        bail!(
            "{}: row {} has {} fields, the header {}",
            file.display(),
            n + 1,
            rows[n].len(),
            header.len()
        );
    }
    Ok((header, rows))
}

/// One CSV line's fields.
fn fields(line: &str) -> Vec<String> {
    let (mut out, mut field, mut quoted) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '"' if quoted && chars.peek() == Some(&'"') => {
                field.push('"');
                chars.next();
            }
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut field)),
            c => field.push(c),
        }
    }
    out.push(field);
    out
}

/// The table: a row a cell in the cells' order: its number, its values, whether it ran,
/// its figures, the reason it failed, and the provenance; and the report page from it.
pub(super) fn write_table(file: &Path, grid: &Grid, p: &Provenance, rows: &[Row]) -> Result<()> {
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
    super::page::write(file.parent().context("a table in a directory")?)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_unquote_as_the_table_quotes() {
        assert_eq!(fields(r#"3,"a, ""b""",,x"#), ["3", r#"a, "b""#, "", "x"]);
        let written = ["3", "a, \"b\"", "", "x"].map(csv_field).join(",");
        assert_eq!(fields(&written), ["3", "a, \"b\"", "", "x"]);
    }
}
