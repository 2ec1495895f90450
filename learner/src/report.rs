//! Text forms of an evaluation: the Table I markdown, CSV and JSON.

use std::fmt::Write as _;

use crate::eval::{EvalReport, EvalSpec};

/// What an evaluation ran on: episodes, map size, stage, scan range, step
/// limit and seed range (the title line of both tables).
fn settings(spec: &EvalSpec) -> String {
    format!(
        "{} episodes per cell, {}x{} maps, stage {}, scan range {}, max steps {}, seeds {}..{}",
        spec.episodes,
        spec.env.height,
        spec.env.width,
        spec.env.stage,
        spec.env.scan_range,
        spec.env.max_steps,
        spec.seed,
        spec.seed.wrapping_add(spec.episodes as u64 - 1),
    )
}

/// Table I (AMD, mean with 95% CI) followed by the detailed metrics.
pub fn markdown(report: &EvalReport) -> String {
    let spec = &report.spec;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Table I: AMD (mean ± 95% CI), policy `{}`, {}",
        spec.policy,
        settings(spec)
    );
    s.push('\n');
    s.push_str("| agents |");
    for k in &spec.maps {
        let _ = write!(s, " {k} |");
    }
    s.push_str("\n|---:|");
    for _ in &spec.maps {
        s.push_str("---:|");
    }
    s.push('\n');
    for &a in &spec.agents {
        let _ = write!(s, "| {a} |");
        for &k in &spec.maps {
            if let Some(c) = report.cell(k, a) {
                let _ = write!(
                    s,
                    " {:.1} ± {:.1} |",
                    c.summary.amd.mean, c.summary.amd.ci95
                );
            }
        }
        s.push('\n');
    }
    s.push('\n');
    s.push_str("| agents | map | AMD | AMD lower bound | steps to 100% | steps to 90% | steps lower bound | success | overlap |\n");
    s.push_str("|---:|:---|---:|---:|---:|---:|---:|---:|---:|\n");
    for &a in &spec.agents {
        for &k in &spec.maps {
            if let Some(c) = report.cell(k, a) {
                let m = &c.summary;
                let _ = writeln!(
                    s,
                    "| {a} | {k} | {:.1} ± {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.0}% | {:.3} |",
                    m.amd.mean,
                    m.amd.ci95,
                    m.lower_bound_amd,
                    m.steps_to_100,
                    m.steps_to_90,
                    m.lower_bound_steps,
                    100.0 * m.success_rate,
                    m.overlap
                );
            }
        }
    }
    s
}

/// The paper's Table I (AMD, rounded): (CMAPPO, frontier) for maze and
/// office, one to four agents, 20 x 20 maps.
pub const PAPER_TABLE1: [[(f64, f64); 2]; 4] = [
    [(501.0, 758.0), (501.0, 933.0)],
    [(387.0, 676.0), (386.0, 605.0)],
    [(348.0, 440.0), (311.0, 410.0)],
    [(226.0, 334.0), (254.0, 371.0)],
];

/// The paper's (CMAPPO, frontier) AMD for a cell, where it has one.
pub fn paper_cell(
    kind: cmappo_common::MapKind,
    agents: usize,
    height: usize,
    width: usize,
) -> Option<(f64, f64)> {
    let k = match kind {
        cmappo_common::MapKind::Maze => 0,
        cmappo_common::MapKind::Office => 1,
    };
    if (height, width) != (20, 20) {
        return None;
    }
    PAPER_TABLE1.get(agents.checked_sub(1)?).map(|row| row[k])
}

/// Several policies evaluated on the same cells and seeds: one row per
/// team size; per map kind the AMD (mean ± 95% CI) of each policy, then the
/// paper's CMAPPO and frontier numbers where the paper has the cell (20 x 20,
/// one to four agents). A second table gives success rate and steps to 90%
/// coverage per policy.
pub fn comparison_markdown(reports: &[EvalReport], names: &[String]) -> String {
    let mut s = String::new();
    let Some(first) = reports.first() else {
        return s;
    };
    let spec = &first.spec;
    let _ = writeln!(
        s,
        "Table I: AMD (mean ± 95% CI), {}; paper: Table I of the CMAPPO paper",
        settings(spec)
    );
    for (r, n) in reports.iter().zip(names) {
        let _ = writeln!(s, "- `{n}`: {}", r.spec.policy);
    }
    s.push('\n');
    s.push_str("| agents |");
    for k in &spec.maps {
        for n in names {
            let _ = write!(s, " {k}: {n} |");
        }
        let _ = write!(s, " {k}: paper CMAPPO | {k}: paper frontier |");
    }
    s.push_str("\n|---:|");
    for _ in &spec.maps {
        for _ in 0..names.len() + 2 {
            s.push_str("---:|");
        }
    }
    s.push('\n');
    for &a in &spec.agents {
        let _ = write!(s, "| {a} |");
        for &k in &spec.maps {
            for r in reports {
                match r.cell(k, a) {
                    Some(c) => {
                        let _ = write!(
                            s,
                            " {:.1} ± {:.1} |",
                            c.summary.amd.mean, c.summary.amd.ci95
                        );
                    }
                    None => s.push_str(" – |"),
                }
            }
            match paper_cell(k, a, spec.env.height, spec.env.width) {
                Some((c, f)) => {
                    let _ = write!(s, " {c:.0} | {f:.0} |");
                }
                None => s.push_str(" – | – |"),
            }
        }
        s.push('\n');
    }
    s.push('\n');
    s.push_str("| agents | map |");
    for n in names {
        let _ = write!(s, " {n}: success | {n}: steps to 90% |");
    }
    s.push_str("\n|---:|:---|");
    for _ in names {
        s.push_str("---:|---:|");
    }
    s.push('\n');
    for &a in &spec.agents {
        for &k in &spec.maps {
            let _ = write!(s, "| {a} | {k} |");
            for r in reports {
                match r.cell(k, a) {
                    Some(c) => {
                        let _ = write!(
                            s,
                            " {:.0}% | {:.1} |",
                            100.0 * c.summary.success_rate,
                            c.summary.steps_to_90
                        );
                    }
                    None => s.push_str(" – | – |"),
                }
            }
            s.push('\n');
        }
    }
    s
}

pub const CSV_HEADER: &str = "policy,map_kind,agents,episodes,amd_mean,amd_ci95,amd_lower_bound,steps_to_100,steps_to_90,steps_lower_bound,success_rate,overlap";

/// A CSV field (RFC 4180): quoted, with quotes doubled, when it holds a
/// comma, a quote or a line break (a checkpoint's label, "models/table1
/// (v3873, sampled)", does); as it is otherwise.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

pub fn csv(report: &EvalReport) -> String {
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    let policy = csv_field(&report.spec.policy);
    for c in &report.cells {
        let m = &c.summary;
        let _ = writeln!(
            s,
            "{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}",
            policy,
            c.map_kind,
            c.agents,
            m.episodes,
            m.amd.mean,
            m.amd.ci95,
            m.lower_bound_amd,
            m.steps_to_100,
            m.steps_to_90,
            m.lower_bound_steps,
            m.success_rate,
            m.overlap
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{EvalSpec, evaluate};
    use cmappo_common::frontier::{Baseline, TeamPolicy};
    use cmappo_common::{EnvConfig, MapKind};

    #[test]
    fn csv_fields_with_commas_or_quotes_are_quoted() {
        assert_eq!(csv_field("coordinated"), "coordinated");
        assert_eq!(
            csv_field("models/table1 (v3873, sampled)"),
            "\"models/table1 (v3873, sampled)\""
        );
        assert_eq!(csv_field("a \"b\""), "\"a \"\"b\"\"\"");
    }

    #[test]
    fn paper_cells_are_the_papers_table() {
        // Table I of the paper: one agent 501 / 501 / 758 / 933, four 226 / 254 / 334 / 371.
        assert_eq!(paper_cell(MapKind::Maze, 1, 20, 20), Some((501.0, 758.0)));
        assert_eq!(paper_cell(MapKind::Office, 4, 20, 20), Some((254.0, 371.0)));
        assert_eq!(paper_cell(MapKind::Office, 6, 20, 20), None);
        assert_eq!(paper_cell(MapKind::Maze, 2, 32, 32), None);
    }

    #[test]
    fn the_comparison_has_a_column_per_policy_and_the_papers() {
        let spec = |p: &str, h: usize| EvalSpec {
            policy: p.into(),
            maps: vec![MapKind::Maze, MapKind::Office],
            agents: vec![1, 5],
            episodes: 3,
            seed: 7,
            env: EnvConfig {
                height: h,
                width: h,
                ..EnvConfig::default()
            },
        };
        let run = |b: Baseline, h: usize| {
            let f = |seed: u64| -> Box<dyn TeamPolicy> { b.build(seed) };
            evaluate(&spec(b.name(), h), &f, 2, &|| {}).unwrap()
        };
        let names = vec!["coordinated".to_string(), "nearest".to_string()];
        let reports = vec![run(Baseline::Coordinated, 20), run(Baseline::Nearest, 20)];
        let md = comparison_markdown(&reports, &names);
        assert!(md.contains("| agents | maze: coordinated | maze: nearest | maze: paper CMAPPO | maze: paper frontier | office: coordinated |"), "{md}");
        let c = reports[0].cell(MapKind::Maze, 1).unwrap();
        let row1 = md.lines().find(|l| l.starts_with("| 1 |")).unwrap();
        assert!(
            row1.contains(&format!(
                "{:.1} ± {:.1} |",
                c.summary.amd.mean, c.summary.amd.ci95
            )),
            "{row1}"
        );
        assert!(
            row1.contains("| 501 | 758 |") && row1.contains("| 501 | 933 |"),
            "{row1}"
        );
        // Five agents: no paper numbers.
        let row5 = md.lines().find(|l| l.starts_with("| 5 |")).unwrap();
        assert!(row5.contains("| – | – |"), "{row5}");
        assert!(md.contains("| 5 | office |"), "{md}");
    }
}
