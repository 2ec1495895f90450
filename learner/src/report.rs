//! Text forms of an evaluation: the Table I markdown, CSV and JSON.

use std::fmt::Write as _;

use crate::eval::EvalReport;

/// Table I (AMD, mean with 95% CI) followed by the detailed metrics.
pub fn markdown(report: &EvalReport) -> String {
    let spec = &report.spec;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Table I: AMD (mean ± 95% CI), policy `{}`, {} episodes per cell, {}x{} maps, stage {}, scan range {}, max steps {}, seeds {}..{}",
        spec.policy,
        spec.episodes,
        spec.env.height,
        spec.env.width,
        spec.env.stage,
        spec.env.scan_range,
        spec.env.max_steps,
        spec.seed,
        spec.seed.wrapping_add(spec.episodes as u64 - 1),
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

pub const CSV_HEADER: &str = "policy,map_kind,agents,episodes,amd_mean,amd_ci95,amd_lower_bound,steps_to_100,steps_to_90,steps_lower_bound,success_rate,overlap";

pub fn csv(report: &EvalReport) -> String {
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    for c in &report.cells {
        let m = &c.summary;
        let _ = writeln!(
            s,
            "{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}",
            report.spec.policy,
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
