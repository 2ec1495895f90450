//! The training log of a run directory: `metrics.csv` (one row per update,
//! fixed columns) and TensorBoard event files under `tb/`, with the same
//! names (`losses/kl`, `charts/amd`, ...).

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::tb::EventWriter;

/// Every scalar, in CSV column order; names follow CleanRL's
/// `losses/*` and `charts/*` convention. Episode numbers are means over the
/// episodes that finished since the previous row; `_agents_k` columns split
/// them by team size.
pub fn columns(agents_max: usize) -> Vec<String> {
    let mut c: Vec<String> = [
        "samples",
        "updates",
        "version",
        "wall_s",
        "losses/policy_loss",
        "losses/value_loss",
        "losses/kl",
        "losses/beta",
        "losses/entropy",
        "losses/explained_variance",
        "losses/icm_inverse",
        "losses/icm_forward",
        "charts/intrinsic_reward",
        "charts/extrinsic_reward",
        "charts/samples_per_s",
        "charts/policy_lag_mean",
        "charts/policy_lag_max",
        "charts/skipped_steps",
        "charts/early_stopped",
        "charts/stage",
        "charts/episodes",
        "charts/amd",
        "charts/success_rate",
        "charts/episode_length",
        "charts/policy_lag_min",
        "service/actors",
        "service/queue_depth",
        "service/segments_accepted",
        "service/segments_stale",
        "service/segments_rejected",
        "service/segments_duplicate",
        "service/agent_steps_received",
        "service/bytes_per_agent_step",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for k in 1..=agents_max {
        c.push(format!("charts/amd_agents_{k}"));
        c.push(format!("charts/success_agents_{k}"));
        c.push(format!("charts/length_agents_{k}"));
    }
    c
}

#[derive(Debug)]
pub struct RunLog {
    columns: Vec<String>,
    csv: BufWriter<fs::File>,
    tb: EventWriter,
    csv_path: PathBuf,
}

impl RunLog {
    /// Opens (appending) `metrics.csv` and a new event file in `tb/`.
    pub fn open(run_dir: &Path, agents_max: usize) -> std::io::Result<Self> {
        fs::create_dir_all(run_dir)?;
        let csv_path = run_dir.join("metrics.csv");
        let fresh = !csv_path.exists() || fs::metadata(&csv_path)?.len() == 0;
        let mut csv = BufWriter::new(
            fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&csv_path)?,
        );
        let columns = columns(agents_max);
        if fresh {
            writeln!(csv, "{}", columns.join(","))?;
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
        writeln!(self.csv, "{}", line.join(","))?;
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

/// Reads `metrics.csv` into (columns, rows) with `NaN` for blanks.
pub fn read_csv(path: &Path) -> std::io::Result<(Vec<String>, Vec<Vec<f64>>)> {
    let text = fs::read_to_string(path)?;
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap_or("")
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            l.split(',')
                .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    Ok((header, rows))
}
