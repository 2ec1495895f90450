//! The training log of a run directory: `metrics.csv` (one row per update,
//! fixed columns) and TensorBoard event files under `tb/`, with the same
//! names (`losses/kl`, `charts/amd`, ...).

use std::fs;

use std::path::{Path, PathBuf};

use crate::tb::EventWriter;

#[derive(Debug)]
pub struct RunLog {
    columns: Vec<String>,
    csv: csv::Writer<fs::File>,
    tb: EventWriter,
    csv_path: PathBuf,
}

impl RunLog {
    /// Opens (appending) `metrics.csv` and a new event file in `tb/`. A
    /// resumed run keeps the columns its file was started with, so that
    /// every row lines up with the header (a scalar that file has no column
    /// for still goes to TensorBoard).
    pub fn open(run_dir: &Path, agents_max: usize) -> std::io::Result<Self> {
        fs::create_dir_all(run_dir)?;
        let csv_path = run_dir.join("metrics.csv");
        let fresh = !csv_path.exists() || fs::metadata(&csv_path)?.len() == 0;
        let columns = if fresh {
            crate::metrics::columns(agents_max)
        } else {
            let header: Vec<String> = csv::Reader::from_path(&csv_path)
                .and_then(|mut r| r.headers().cloned())
                .map_err(|e| csv_error(&csv_path, e))?
                .iter()
                .map(str::to_string)
                .collect();
            if header.first().map(String::as_str) != Some("samples") {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!(
                        "{}: the first line is not a metrics header (it should start with \"samples\"); move the file away to start a new log",
                        csv_path.display()
                    ),
                ));
            }
            header
        };
        let file = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&csv_path)?;
        let mut csv = csv::Writer::from_writer(file);
        if fresh {
            csv.write_record(&columns)
                .map_err(|e| csv_error(&csv_path, e))?;
            csv.flush()?;
        }
        Ok(Self {
            columns,
            csv,
            tb: EventWriter::create(&run_dir.join("tb"))?,
            csv_path,
        })
    }

    pub fn csv_path(&self) -> &Path {
        &self.csv_path
    }
    pub fn tb_path(&self) -> &Path {
        self.tb.path()
    }

    /// Writes one row: the named values, blanks for the rest. The step of
    /// the TensorBoard scalars is the `samples` value.
    pub fn row(&mut self, values: &[(&str, f64)]) -> std::io::Result<()> {
        let get = |name: &str| values.iter().find(|(n, _)| *n == name).map(|(_, v)| *v);
        let line: Vec<String> = self
            .columns
            .iter()
            .map(|c| match get(c) {
                Some(v) if v.is_finite() => format!("{v}"),
                _ => String::new(),
            })
            .collect();
        self.csv
            .write_record(&line)
            .map_err(|e| csv_error(&self.csv_path, e))?;
        self.csv.flush()?;
        let step = get("samples").unwrap_or(0.0) as i64;
        let scalars: Vec<(&str, f32)> = values
            .iter()
            .filter(|(n, _)| *n != "samples")
            .map(|(n, v)| (*n, *v as f32))
            .collect();
        self.tb.scalars(step, &scalars)
    }
}

/// A CSV error as an IO error naming the file.
fn csv_error(path: &Path, e: csv::Error) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::InvalidData,
        format!("{}: {e}", path.display()),
    )
}

/// Reads `metrics.csv` into (columns, rows) with `NaN` for blanks (and for
/// anything that is not a number).
pub fn read_csv(path: &Path) -> std::io::Result<(Vec<String>, Vec<Vec<f64>>)> {
    let mut r = csv::ReaderBuilder::new()
        .flexible(true)
        .from_path(path)
        .map_err(|e| csv_error(path, e))?;
    let header = r
        .headers()
        .map_err(|e| csv_error(path, e))?
        .iter()
        .map(str::to_string)
        .collect();
    let mut rows = Vec::new();
    for rec in r.records() {
        let rec = rec.map_err(|e| csv_error(path, e))?;
        if rec.iter().all(|f| f.trim().is_empty()) {
            continue;
        }
        rows.push(
            rec.iter()
                .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
                .collect(),
        );
    }
    Ok((header, rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_log_keeps_the_columns_of_its_file() {
        let dir = std::env::temp_dir().join(format!("cmappo-runlog-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        // A file written before `charts/learning_rate` had a column.
        fs::write(dir.join("metrics.csv"), "samples,charts/amd\n10,5\n").unwrap();
        let mut log = RunLog::open(&dir, 4).unwrap();
        log.row(&[
            ("samples", 20.0),
            ("charts/learning_rate", 0.001),
            ("charts/amd", 4.0),
        ])
        .unwrap();
        let (header, rows) = read_csv(&dir.join("metrics.csv")).unwrap();
        assert_eq!(header, ["samples", "charts/amd"]);
        assert_eq!(rows, vec![vec![10.0, 5.0], vec![20.0, 4.0]]);
        // A file whose first line is no header is refused, not overwritten.
        fs::write(dir.join("metrics.csv"), "\n1,2\n").unwrap();
        let e = RunLog::open(&dir, 4).unwrap_err().to_string();
        assert!(e.contains("metrics.csv") && e.contains("samples"), "{e}");
        // A fresh file gets every column of this build.
        fs::remove_dir_all(&dir).unwrap();
        let mut log = RunLog::open(&dir, 2).unwrap();
        log.row(&[("samples", 1.0), ("charts/learning_rate", 0.5)])
            .unwrap();
        let (header, rows) = read_csv(&dir.join("metrics.csv")).unwrap();
        assert_eq!(header, crate::metrics::columns(2));
        let lr = header
            .iter()
            .position(|c| c == "charts/learning_rate")
            .unwrap();
        assert_eq!(rows[0][lr], 0.5);
        fs::remove_dir_all(&dir).unwrap();
    }
}
