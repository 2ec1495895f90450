//! Evaluation metrics (DESIGN.md section 8): AMD, coverage milestones,
//! success, overlap, the per-episode lower bounds, and their aggregation.

use serde::{Deserialize, Serialize};

use crate::bfs::{Bfs, UNREACHED};
use crate::env::Env;

/// The numbers of one finished episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub team_steps: u32,
    pub success: bool,
    /// Mean over agents of the cells each actually moved; `max_steps` for an
    /// episode that did not finish.
    pub amd: f64,
    /// Team steps until 90% of the targets were known (`max_steps` if never).
    pub steps_to_90: u32,
    /// Team steps until every target was known (`max_steps` if never).
    pub steps_to_100: u32,
    pub overlap: f64,
    /// No team can have a lower AMD on this episode (see [`lower_bound_amd`]).
    pub lower_bound_amd: f64,
    /// No team can finish in fewer team steps (see [`lower_bound_steps`]).
    pub lower_bound_steps: u32,
    /// Moves that left their agent in place, summed over the team (0 in
    /// records written before this field).
    #[serde(default)]
    pub blocked_moves: u32,
    /// The longest run of team steps in which one agent did not move.
    #[serde(default)]
    pub longest_still: u32,
}

impl EpisodeMetrics {
    /// Reads the metrics off a finished (or abandoned) episode.
    pub fn of(env: &Env) -> Self {
        let max = env.config().max_steps;
        let success = env.is_terminated();
        let k = env.agents();
        let amd = if success {
            env.moves().iter().map(|&m| m as f64).sum::<f64>() / k as f64
        } else {
            max as f64
        };
        Self {
            team_steps: env.steps(),
            success,
            amd,
            steps_to_90: env.steps_to_90().unwrap_or(max),
            steps_to_100: if success { env.steps() } else { max },
            overlap: env.overlap(),
            lower_bound_amd: lower_bound_amd(
                env.initial_unknown_targets(),
                k,
                env.config().scan_range,
            ),
            lower_bound_steps: lower_bound_steps(env),
            blocked_moves: env.blocked_moves(),
            longest_still: env.longest_still(),
        }
    }
}

/// Each successful move reveals at most 2r + 1 new cells, so the team's total
/// moves are at least ceil(U / (2r + 1)) and the mean over k agents at least
/// that divided by k. (DESIGN.md writes ceil(U / (k (2r + 1))); that can
/// exceed the mean of integer move counts, e.g. U = 3, r = 1, k = 2 gives 1
/// while one move by one agent, AMD 0.5, can suffice. The ceiling is taken on
/// the team total instead.)
pub fn lower_bound_amd(unknown_targets: u32, agents: usize, scan_range: usize) -> f64 {
    let per_move = 2 * scan_range as u32 + 1;
    unknown_targets.div_ceil(per_move) as f64 / agents as f64
}

/// The largest, over target cells c, of the smallest BFS distance (on the
/// true map) from any agent's start to any free cell within Chebyshev
/// distance r of c: some agent must stand there before c is seen.
pub fn lower_bound_steps(env: &Env) -> u32 {
    let (h, w) = (env.height(), env.width());
    let grid = env.grid();
    let starts: Vec<usize> = env.starts().iter().map(|&p| grid.index(p)).collect();
    let mut bfs = Bfs::new(h * w);
    bfs.run(h, w, &starts, |c| !grid.is_wall_at(c), |_, _| false);
    let r = env.config().scan_range;
    let mut bound = 0;
    for c in 0..h * w {
        if !env.is_target(c) {
            continue;
        }
        let (row, col) = (c / w, c % w);
        let mut best = UNREACHED;
        for rr in row.saturating_sub(r)..=(row + r).min(h - 1) {
            for cc in col.saturating_sub(r)..=(col + r).min(w - 1) {
                best = best.min(bfs.dist[rr * w + cc]);
            }
        }
        if best != UNREACHED {
            bound = bound.max(best);
        }
    }
    bound
}

/// Mean and the half-width of its 95% confidence interval (Student t).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanCi {
    pub mean: f64,
    pub ci95: f64,
}

impl MeanCi {
    pub fn of(xs: &[f64]) -> Self {
        let n = xs.len();
        if n == 0 {
            return Self {
                mean: f64::NAN,
                ci95: f64::NAN,
            };
        }
        let mean = xs.iter().sum::<f64>() / n as f64;
        if n == 1 {
            return Self { mean, ci95: 0.0 };
        }
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        Self {
            mean,
            ci95: t_975(n - 1) * (var / n as f64).sqrt(),
        }
    }
}

/// A paired comparison of policy A against a reference B on the same
/// seeds: the mean of the per-seed differences A - B with the half-width of
/// its 95% t-interval, and how often A is lower (a win: fewer moves or
/// steps), equal, or higher.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    /// Pairs (seeds).
    pub n: usize,
    pub mean: f64,
    pub ci95: f64,
    pub wins: usize,
    pub ties: usize,
    pub losses: usize,
}

impl Paired {
    /// `a[j]` and `b[j]` are the same episode seed (the caller pairs them;
    /// `learner eval` matches them by seed), `a.len() == b.len()`.
    pub fn of(a: &[f64], b: &[f64]) -> Self {
        debug_assert_eq!(a.len(), b.len(), "Paired::of: unequal lengths");
        let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
        let m = MeanCi::of(&d);
        Self {
            n: d.len(),
            mean: m.mean,
            ci95: m.ci95,
            wins: d.iter().filter(|&&x| x < 0.0).count(),
            ties: d.iter().filter(|&&x| x == 0.0).count(),
            losses: d.iter().filter(|&&x| x > 0.0).count(),
        }
    }
    /// The interval lies wholly below 0: A is lower at 95% (never from a
    /// single pair, which has no interval).
    pub fn lower(&self) -> bool {
        self.n >= 2 && self.mean + self.ci95 < 0.0
    }
    /// The interval lies wholly above 0 (never from a single pair).
    pub fn higher(&self) -> bool {
        self.n >= 2 && self.mean - self.ci95 > 0.0
    }
}

/// The 97.5% quantile of Student's t with `df` degrees of freedom: up to
/// 30 from scipy.stats.t.ppf(0.975, df) (3 decimals), above that the
/// Cornish-Fisher expansion around the normal quantile z (Abramowitz and
/// Stegun 26.7.5, three terms), within 1e-4 of scipy from df = 31 on
/// (2.0395 at 31, 1.9842 at 99).
fn t_975(df: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => TABLE[df - 1],
        _ => {
            let z = 1.959_963_984_540_054_f64;
            let n = df as f64;
            let (z3, z5, z7) = (z.powi(3), z.powi(5), z.powi(7));
            z + (z3 + z) / (4.0 * n)
                + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * n * n)
                + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * n.powi(3))
        }
    }
}

/// Aggregate of one (policy, map kind, team size) cell of Table I.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CellSummary {
    pub episodes: usize,
    pub amd: MeanCi,
    pub steps_to_100: f64,
    pub steps_to_90: f64,
    pub success_rate: f64,
    pub overlap: f64,
    pub lower_bound_amd: f64,
    pub lower_bound_steps: f64,
    /// Episodes that did not finish.
    pub failures: usize,
    /// Mean blocked moves per episode (team total).
    pub blocked_moves: f64,
    /// The longest run of steps without a move, over every agent of every
    /// episode of the cell.
    pub longest_still: u32,
}

impl CellSummary {
    pub fn of(episodes: &[EpisodeMetrics]) -> Self {
        let mean = |f: &dyn Fn(&EpisodeMetrics) -> f64| {
            episodes.iter().map(f).sum::<f64>() / episodes.len().max(1) as f64
        };
        let amds: Vec<f64> = episodes.iter().map(|e| e.amd).collect();
        Self {
            episodes: episodes.len(),
            amd: MeanCi::of(&amds),
            steps_to_100: mean(&|e| e.steps_to_100 as f64),
            steps_to_90: mean(&|e| e.steps_to_90 as f64),
            success_rate: mean(&|e| e.success as u8 as f64),
            overlap: mean(&|e| e.overlap),
            lower_bound_amd: mean(&|e| e.lower_bound_amd),
            lower_bound_steps: mean(&|e| e.lower_bound_steps as f64),
            failures: episodes.iter().filter(|e| !e.success).count(),
            blocked_moves: mean(&|e| e.blocked_moves as f64),
            longest_still: episodes.iter().map(|e| e.longest_still).max().unwrap_or(0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn amd_bound_takes_the_ceiling_on_the_team_total() {
        // U = 3 unknown targets, r = 1 (3 new cells a move at most), k = 2:
        // at least ceil(3 / 3) = 1 move in total, so AMD >= 0.5.
        assert_eq!(lower_bound_amd(3, 2, 1), 0.5);
        // U = 10, r = 1, k = 1: ceil(10 / 3) = 4.
        assert_eq!(lower_bound_amd(10, 1, 1), 4.0);
        // U = 10, r = 2 (5 cells a move), k = 4: ceil(10 / 5) / 4 = 0.5.
        assert_eq!(lower_bound_amd(10, 4, 2), 0.5);
        assert_eq!(lower_bound_amd(0, 3, 1), 0.0);
    }

    #[test]
    fn t_quantiles_match_scipy() {
        // scipy.stats.t.ppf(0.975, df) for df = 31, 40, 60, 99, 120, 1000.
        for (df, want) in [
            (31, 2.039513),
            (40, 2.021075),
            (60, 2.000298),
            (99, 1.984217),
            (120, 1.979930),
            (1000, 1.962339),
        ] {
            assert!(
                (t_975(df) - want).abs() < 1e-4,
                "df {df}: {} vs {want}",
                t_975(df)
            );
        }
    }

    #[test]
    fn paired_interval_matches_a_hand_computation() {
        // d = a - b = [-1, 1, 0, -3]: mean -0.75; squared deviations
        // 0.0625 + 3.0625 + 0.5625 + 5.0625 = 8.75, sample variance
        // 8.75 / 3 = 2.91667, se = sqrt(2.91667 / 4) = 0.85391,
        // t(0.975, 3) = 3.182 -> half-width 2.71715.
        let p = Paired::of(&[10.0, 12.0, 9.0, 15.0], &[11.0, 11.0, 9.0, 18.0]);
        assert_eq!(p.mean, -0.75);
        assert!((p.ci95 - 2.71715).abs() < 1e-4, "{}", p.ci95);
        assert_eq!((p.wins, p.ties, p.losses), (2, 1, 1));
        assert!(!p.lower() && !p.higher());
        // Every seed 2 lower: the interval is the point -2.
        let p = Paired::of(&[1.0, 2.0, 3.0], &[3.0, 4.0, 5.0]);
        assert_eq!((p.mean, p.ci95), (-2.0, 0.0));
        assert!(p.lower());
        // One pair: no interval, no claim.
        assert!(!Paired::of(&[1.0], &[5.0]).lower());
    }

    #[test]
    fn confidence_interval_matches_a_hand_computation() {
        // xs = 1..=5: mean 3, sample sd sqrt(2.5) = 1.5811, se = 0.7071,
        // t(0.975, 4) = 2.776 -> half-width 1.9630.
        let m = MeanCi::of(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(m.mean, 3.0);
        assert!((m.ci95 - 1.96299).abs() < 1e-4, "{}", m.ci95);
        assert_eq!(MeanCi::of(&[7.0]).ci95, 0.0);
    }
}
