//! Text forms of an evaluation: the Table I markdown, CSV and JSON.

use std::fmt::Write as _;

use cmappo_common::MapKind;
use cmappo_common::episode::EpisodeRecord;
use cmappo_common::metrics::{CellSummary, Paired};
use cmappo_common::policy::PolicyKind;
use serde::Serialize;

use crate::eval::{EvalReport, EvalSpec};

/// What an evaluation ran on: episodes, map size, stage, scan range, step
/// limit and seed range with its split (the title line of every table).
fn settings(spec: &EvalSpec) -> String {
    let seeds = match spec.split {
        Some(sp) => format!("{} split ({})", sp.name(), sp.meaning()),
        None => "seeds chosen by --seed, not a named split".to_string(),
    };
    format!(
        "{} episodes per cell, {}x{} maps, stage {}, scan range {}, max steps {}, seeds {}..{}: {seeds}",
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
        "Table I: AMD (mean ± 95% CI), policy `{}` ({}), {}",
        spec.policy,
        spec.kind,
        settings(spec),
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
    s.push_str("| agents | map | AMD | AMD lower bound | steps to 100% | steps to 90% | steps lower bound | success | failures | overlap | blocked moves | longest still |\n");
    s.push_str("|---:|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for &a in &spec.agents {
        for &k in &spec.maps {
            if let Some(c) = report.cell(k, a) {
                let m = &c.summary;
                let _ = writeln!(
                    s,
                    "| {a} | {k} | {:.1} ± {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.0}% | {} | {:.3} | {:.1} | {} |",
                    m.amd.mean,
                    m.amd.ci95,
                    m.lower_bound_amd,
                    m.steps_to_100,
                    m.steps_to_90,
                    m.lower_bound_steps,
                    100.0 * m.success_rate,
                    m.failures,
                    m.overlap,
                    m.blocked_moves,
                    m.longest_still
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
pub fn paper_cell(kind: MapKind, agents: usize, height: usize, width: usize) -> Option<(f64, f64)> {
    let k = match kind {
        MapKind::Maze => 0,
        MapKind::Office => 1,
    };
    if (height, width) != (20, 20) {
        return None;
    }
    PAPER_TABLE1.get(agents.checked_sub(1)?).map(|row| row[k])
}

/// One policy's row of a cell in the comparison: its summary, its paired
/// differences against the reference, and the share of the gap between
/// `coordinated` and the oracle it closes.
#[derive(Debug, Clone, Serialize)]
pub struct CompareRow {
    pub policy: String,
    pub label: String,
    pub kind: PolicyKind,
    pub map_kind: MapKind,
    pub agents: usize,
    pub summary: CellSummary,
    /// AMD of this policy minus the reference's, paired by seed (`None`
    /// for the reference itself).
    pub amd_vs_reference: Option<Paired>,
    /// Team steps to 100% coverage, paired the same way.
    pub steps_vs_reference: Option<Paired>,
    /// (coordinated - this) / (coordinated - oracle) in AMD, where both
    /// were evaluated and the gap is not zero.
    pub gap_closed: Option<f64>,
    /// The lowest mean AMD among the online policies of the cell.
    pub best_online: bool,
}

/// Several policies on the same cells and seeds, against a reference.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub reference: String,
    pub settings: String,
    pub policies: Vec<ComparedPolicy>,
    pub rows: Vec<CompareRow>,
}

/// The legend entry of one compared policy.
#[derive(Debug, Clone, Serialize)]
pub struct ComparedPolicy {
    pub label: String,
    pub policy: String,
    pub kind: PolicyKind,
    /// The legend's line (the policy's rule; in the tables, not the JSON).
    #[serde(skip)]
    pub description: String,
    pub seconds_per_episode: f64,
}

/// Pairs every policy's episodes with the reference's (`reports[reference]`,
/// the last report if out of range) by seed, cell by cell.
pub fn compare(reports: &[EvalReport], labels: &[String], reference: usize) -> Comparison {
    let mut rows = Vec::new();
    let Some(first) = reports.first() else {
        return Comparison {
            reference: String::new(),
            settings: String::new(),
            policies: Vec::new(),
            rows,
        };
    };
    let spec = &first.spec;
    let by_label = |name: &str| labels.iter().position(|l| l == name);
    let coordinated = by_label("coordinated");
    let oracle = reports
        .iter()
        .position(|r| r.spec.kind == PolicyKind::Oracle);
    let reference = reference.min(reports.len() - 1);
    // Episodes are paired by seed: a seed missing on either side is left
    // out (within one `learner eval` every policy has every seed).
    let paired = |r: &EvalReport, k: MapKind, a: usize, f: fn(&EpisodeRecord) -> f64| -> Paired {
        let base: std::collections::HashMap<u64, f64> = reports[reference]
            .cell_episodes(k, a)
            .into_iter()
            .map(|e| (e.seed, f(e)))
            .collect();
        let (mine, theirs): (Vec<f64>, Vec<f64>) = r
            .cell_episodes(k, a)
            .into_iter()
            .filter_map(|e| base.get(&e.seed).map(|&b| (f(e), b)))
            .unzip();
        Paired::of(&mine, &theirs)
    };
    let amd = |e: &EpisodeRecord| e.metrics.amd;
    let steps = |e: &EpisodeRecord| e.metrics.steps_to_100 as f64;
    for &a in &spec.agents {
        for &k in &spec.maps {
            let best = reports
                .iter()
                .enumerate()
                .filter(|(_, r)| r.spec.kind.online())
                .filter_map(|(i, r)| r.cell(k, a).map(|c| (i, c.summary.amd.mean)))
                .min_by(|x, y| x.1.total_cmp(&y.1))
                .map(|(i, _)| i);
            let mean_of = |i: Option<usize>| {
                i.and_then(|i| reports[i].cell(k, a))
                    .map(|c| c.summary.amd.mean)
            };
            let (c_amd, o_amd) = (mean_of(coordinated), mean_of(oracle));
            for (i, (r, label)) in reports.iter().zip(labels).enumerate() {
                let Some(c) = r.cell(k, a) else { continue };
                let (amd_p, steps_p) = if i == reference {
                    (None, None)
                } else {
                    (Some(paired(r, k, a, amd)), Some(paired(r, k, a, steps)))
                };
                let gap_closed = match (c_amd, o_amd) {
                    (Some(cm), Some(om)) if (cm - om).abs() > 1e-9 => {
                        Some((cm - c.summary.amd.mean) / (cm - om))
                    }
                    _ => None,
                };
                rows.push(CompareRow {
                    policy: r.spec.policy.clone(),
                    label: label.clone(),
                    kind: r.spec.kind,
                    map_kind: k,
                    agents: a,
                    summary: c.summary,
                    amd_vs_reference: amd_p,
                    steps_vs_reference: steps_p,
                    gap_closed,
                    best_online: best == Some(i),
                });
            }
        }
    }
    Comparison {
        reference: labels[reference].clone(),
        settings: settings(spec),
        policies: reports
            .iter()
            .zip(labels)
            .map(|(r, l)| ComparedPolicy {
                label: l.clone(),
                policy: r.spec.policy.clone(),
                kind: r.spec.kind,
                description: r.spec.description.clone(),
                seconds_per_episode: r.seconds_per_episode,
            })
            .collect(),
        rows,
    }
}

fn paired_text(p: &Option<Paired>) -> String {
    match p {
        Some(p) => format!("{:+.1} ± {:.1}", p.mean, p.ci95),
        None => "reference".to_string(),
    }
}

/// Several policies evaluated on the same cells and seeds: Table I with a
/// column per policy (the best online policy of each cell in bold) and the
/// paper's CMAPPO and frontier numbers where the paper has the cell (20 x
/// 20, one to four agents); then per cell every policy against the
/// reference, paired by seed.
pub fn comparison_markdown(reports: &[EvalReport], names: &[String], reference: usize) -> String {
    let mut s = String::new();
    let Some(first) = reports.first() else {
        return s;
    };
    let cmp = compare(reports, names, reference);
    let spec = &first.spec;
    let _ = writeln!(
        s,
        "Table I: AMD (mean ± 95% CI), {}; **bold**: the best online policy of the cell; paper: Table I of the CMAPPO paper",
        settings(spec)
    );
    for p in &cmp.policies {
        let _ = writeln!(s, "- `{}` ({}): {}", p.label, p.kind, p.description);
    }
    s.push('\n');
    s.push_str("| agents |");
    for k in &spec.maps {
        for n in names {
            let _ = write!(s, " {k}: {n} |");
        }
        let _ = write!(
            s,
            " {k}: lower bound | {k}: paper CMAPPO | {k}: paper frontier |"
        );
    }
    s.push_str("\n|---:|");
    for _ in &spec.maps {
        for _ in 0..names.len() + 3 {
            s.push_str("---:|");
        }
    }
    s.push('\n');
    for &a in &spec.agents {
        let _ = write!(s, "| {a} |");
        for &k in &spec.maps {
            for (r, n) in reports.iter().zip(names) {
                let best = cmp
                    .rows
                    .iter()
                    .any(|x| x.map_kind == k && x.agents == a && &x.label == n && x.best_online);
                match r.cell(k, a) {
                    Some(c) if best => {
                        let _ = write!(
                            s,
                            " **{:.1} ± {:.1}** |",
                            c.summary.amd.mean, c.summary.amd.ci95
                        );
                    }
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
            match first.cell(k, a) {
                Some(c) => {
                    let _ = write!(s, " {:.1} |", c.summary.lower_bound_amd);
                }
                None => s.push_str(" – |"),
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
    let _ = writeln!(
        s,
        "Paired against `{}` (same seeds; difference = policy - reference, mean ± 95% t-interval; W/T/L: episodes with lower / equal / higher AMD); gap closed: (coordinated - policy) / (coordinated - oracle) in AMD",
        cmp.reference
    );
    s.push('\n');
    s.push_str("| agents | map | policy | kind | AMD | Δ AMD | Δ steps to 100% | W/T/L | gap closed | success | failures | blocked moves | longest still |\n");
    s.push_str("|---:|:---|:---|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for r in &cmp.rows {
        let m = &r.summary;
        let wtl = r
            .amd_vs_reference
            .map(|p| format!("{}/{}/{}", p.wins, p.ties, p.losses))
            .unwrap_or_else(|| "–".to_string());
        let gap = r
            .gap_closed
            .map(|g| format!("{:.0}%", 100.0 * g))
            .unwrap_or_else(|| "–".to_string());
        let name = if r.best_online {
            format!("**{}**", r.label)
        } else {
            r.label.clone()
        };
        let _ = writeln!(
            s,
            "| {} | {} | {name} | {} | {:.1} ± {:.1} | {} | {} | {wtl} | {gap} | {:.0}% | {} | {:.1} | {} |",
            r.agents,
            r.map_kind,
            r.kind,
            m.amd.mean,
            m.amd.ci95,
            paired_text(&r.amd_vs_reference),
            paired_text(&r.steps_vs_reference),
            100.0 * m.success_rate,
            m.failures,
            m.blocked_moves,
            m.longest_still
        );
    }
    s
}

pub const CSV_HEADER: &str = "policy,kind,map_kind,agents,episodes,amd_mean,amd_ci95,amd_lower_bound,steps_to_100,steps_to_90,steps_lower_bound,success_rate,failures,overlap,blocked_moves,longest_still";

/// `header` and `rows` as CSV text (RFC 4180 through the `csv` crate: a
/// field is quoted, with quotes doubled, when it holds a comma, a quote or
/// a line break, as a checkpoint's label "models/table1 (v3873, sampled)"
/// does).
fn to_csv(header: &str, rows: impl IntoIterator<Item = Vec<String>>) -> String {
    let mut w = csv::Writer::from_writer(Vec::new());
    // Writing into memory fails only on a record of another length, which
    // the callers cannot produce; an error leaves the text written so far.
    let _ = w.write_record(header.split(','));
    for r in rows {
        let _ = w.write_record(&r);
    }
    let bytes = w.into_inner().unwrap_or_default();
    String::from_utf8(bytes).unwrap_or_default()
}

pub fn csv(report: &EvalReport) -> String {
    let f = |v: f64| format!("{v:.4}");
    let rows = report.cells.iter().map(|c| {
        let m = &c.summary;
        vec![
            report.spec.policy.clone(),
            report.spec.kind.to_string(),
            c.map_kind.to_string(),
            c.agents.to_string(),
            m.episodes.to_string(),
            f(m.amd.mean),
            f(m.amd.ci95),
            f(m.lower_bound_amd),
            f(m.steps_to_100),
            f(m.steps_to_90),
            f(m.lower_bound_steps),
            f(m.success_rate),
            m.failures.to_string(),
            f(m.overlap),
            f(m.blocked_moves),
            m.longest_still.to_string(),
        ]
    });
    to_csv(CSV_HEADER, rows)
}

pub const COMPARE_CSV_HEADER: &str = "policy,kind,reference,map_kind,agents,episodes,amd_mean,amd_ci95,amd_diff,amd_diff_ci95,steps_diff,steps_diff_ci95,wins,ties,losses,gap_closed,best_online,success_rate,failures,blocked_moves,longest_still";

/// The comparison's long table as CSV (empty fields for the reference's
/// own differences and a gap that is not defined).
pub fn comparison_csv(cmp: &Comparison) -> String {
    let f = |v: f64| format!("{v:.4}");
    let opt = |x: Option<f64>| x.map(f).unwrap_or_default();
    let count = |x: Option<usize>| x.map(|n| n.to_string()).unwrap_or_default();
    let rows = cmp.rows.iter().map(|r| {
        let m = &r.summary;
        let p = r.amd_vs_reference;
        let q = r.steps_vs_reference;
        vec![
            r.label.clone(),
            r.kind.to_string(),
            cmp.reference.clone(),
            r.map_kind.to_string(),
            r.agents.to_string(),
            m.episodes.to_string(),
            f(m.amd.mean),
            f(m.amd.ci95),
            opt(p.map(|p| p.mean)),
            opt(p.map(|p| p.ci95)),
            opt(q.map(|p| p.mean)),
            opt(q.map(|p| p.ci95)),
            count(p.map(|p| p.wins)),
            count(p.map(|p| p.ties)),
            count(p.map(|p| p.losses)),
            opt(r.gap_closed),
            r.best_online.to_string(),
            f(m.success_rate),
            m.failures.to_string(),
            f(m.blocked_moves),
            m.longest_still.to_string(),
        ]
    });
    to_csv(COMPARE_CSV_HEADER, rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::{EvalSpec, evaluate};
    use cmappo_common::frontier::Baseline;
    use cmappo_common::policy::TeamPolicy;
    use cmappo_common::{EnvConfig, MapKind};

    #[test]
    fn csv_fields_with_commas_or_quotes_are_quoted() {
        let csv_field = |t: &str| {
            to_csv("x", [vec![t.to_string()]])[2..]
                .trim_end()
                .to_string()
        };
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

    fn spec(b: Baseline, h: usize) -> EvalSpec {
        EvalSpec {
            policy: b.name().into(),
            kind: b.kind(),
            description: b.describe().into(),
            split: None,
            maps: vec![MapKind::Maze, MapKind::Office],
            agents: vec![1, 5],
            episodes: 3,
            seed: 7,
            env: EnvConfig {
                height: h,
                width: h,
                ..EnvConfig::default()
            },
        }
    }

    fn run(b: Baseline, h: usize) -> EvalReport {
        let f = |seed: u64| -> Box<dyn TeamPolicy> { b.build(seed) };
        evaluate(&spec(b, h), &f, 2, &|| {}).unwrap()
    }

    #[test]
    fn the_comparison_has_a_column_per_policy_and_the_papers() {
        let names = vec!["coordinated".to_string(), "nearest".to_string()];
        let reports = vec![run(Baseline::Coordinated, 20), run(Baseline::Nearest, 20)];
        let md = comparison_markdown(&reports, &names, 0);
        assert!(md.contains("| agents | maze: coordinated | maze: nearest | maze: lower bound | maze: paper CMAPPO | maze: paper frontier | office: coordinated |"), "{md}");
        assert!(
            md.contains("- `nearest` (planner): nearest frontier"),
            "{md}"
        );
        let c = reports[0].cell(MapKind::Maze, 1).unwrap();
        let row1 = md.lines().find(|l| l.starts_with("| 1 |")).unwrap();
        assert!(
            row1.contains(&format!(
                "{:.1} ± {:.1}",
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
        assert!(
            md.contains("| 5 | office | **") || md.contains("| 5 | office | coordinated |"),
            "{md}"
        );
    }

    #[test]
    fn paired_rows_match_the_episodes_and_mark_the_best_online_policy() {
        let names: Vec<String> = ["coordinated", "random", "oracle"]
            .map(String::from)
            .to_vec();
        let reports = vec![
            run(Baseline::Coordinated, 20),
            run(Baseline::Random, 20),
            run(Baseline::Oracle, 20),
        ];
        let cmp = compare(&reports, &names, 0);
        assert_eq!(cmp.rows.len(), 3 * 4);
        for r in &cmp.rows {
            let mine = reports[names.iter().position(|n| n == &r.label).unwrap()]
                .cell_episodes(r.map_kind, r.agents);
            let refs = reports[0].cell_episodes(r.map_kind, r.agents);
            match r.label.as_str() {
                "coordinated" => {
                    assert!(r.amd_vs_reference.is_none());
                    // The oracle is not online: coordinated beats random.
                    assert!(r.best_online, "{r:?}");
                    assert_eq!(r.gap_closed, Some(0.0));
                }
                other => {
                    let d: Vec<f64> = mine
                        .iter()
                        .zip(&refs)
                        .map(|(a, b)| {
                            assert_eq!(a.seed, b.seed);
                            a.metrics.amd - b.metrics.amd
                        })
                        .collect();
                    let p = r.amd_vs_reference.unwrap();
                    assert!((p.mean - d.iter().sum::<f64>() / 3.0).abs() < 1e-9);
                    assert_eq!(p.wins + p.ties + p.losses, 3);
                    assert!(!r.best_online, "{other}");
                    if other == "oracle" {
                        assert_eq!(r.gap_closed, Some(1.0));
                    }
                }
            }
        }
        let csv = comparison_csv(&cmp);
        assert_eq!(csv.lines().count(), 1 + cmp.rows.len());
        assert!(
            csv.lines()
                .nth(1)
                .unwrap()
                .starts_with("coordinated,planner,coordinated,maze,1,3,"),
            "{csv}"
        );
        let md = comparison_markdown(&reports, &names, 0);
        assert!(
            md.contains("| 1 | maze | **coordinated** | planner |"),
            "{md}"
        );
        assert!(md.contains("| oracle | oracle |"), "{md}");
    }
}
