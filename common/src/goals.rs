//! Candidate goals for a goal-level policy (DESIGN.md section 10, kind
//! `goal-level`): instead of a move, an agent chooses where to go among the
//! frontier clusters of the team map (the `assignment` planner's clusters),
//! and a path planner walks there. Everything here is a pure function of the
//! compact team step and the goals the team-mates hold, so the actor and
//! the learner compute the same candidates and features and only the chosen
//! index has to travel.
//!
//! This module is the first part of the goal-level policy: the candidates
//! and their features. The network that scores them and the training that
//! uses them are built on it.

use crate::bfs::UNREACHED;
use crate::obs::CompactObs;
use crate::planners::frontier_clusters;
use crate::planning::{Plans, chebyshev, scan_gain};

/// Features per candidate, each in [0, 1], in this order:
/// 0. the deciding agent's path length to the candidate's anchor cell, over
///    `2 (H + W)` (clamped at 1);
/// 1. the nearest team-mate's path length to it, the same scale (1 when
///    the agent is alone or no team-mate can reach it);
/// 2. the share of team-mates nearer to it than the agent (MinPos's count,
///    over `agents - 1`; 0 when alone);
/// 3. the cluster's size over the largest cluster allowed;
/// 4. what a scan from the anchor reveals, over the scan window's
///    `(2r + 1)^2` cells;
/// 5. the Chebyshev distance from the anchor to the nearest goal a
///    team-mate holds, over `max(H, W)` (1 when none holds one);
/// 6. and 7. the anchor's row over `H - 1` and column over `W - 1`.
pub const GOAL_FEATURES: usize = 8;

/// How candidates are built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GoalConfig {
    /// At most this many candidates per decision (the nearest ones).
    pub max_candidates: usize,
    /// Largest cluster, in frontier cells (the `assignment` planner's S).
    pub cluster: usize,
}

impl Default for GoalConfig {
    fn default() -> Self {
        Self {
            max_candidates: 16,
            cluster: 8,
        }
    }
}

/// One candidate goal: a frontier cluster and the cell of it the agent
/// would walk to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Candidate {
    /// The cluster's cells (frontier cells of the team map).
    pub cells: Vec<usize>,
    /// Its cell nearest to the deciding agent (the lowest index on ties).
    pub anchor: usize,
}

/// The candidates of one decision, nearest first, with their features
/// (`GOAL_FEATURES` per candidate, row after row).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Candidates {
    pub list: Vec<Candidate>,
    pub features: Vec<f32>,
}

impl Candidates {
    pub fn len(&self) -> usize {
        self.list.len()
    }
    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }
    /// The features of candidate `c`.
    pub fn features_of(&self, c: usize) -> &[f32] {
        &self.features[c * GOAL_FEATURES..(c + 1) * GOAL_FEATURES]
    }
}

/// The candidates of agent `agent` for the team step `obs`: the frontier
/// clusters it can reach, nearest first (ties by the anchor cell), at most
/// `cfg.max_candidates`. `plans` must be updated for `obs`; `held[j]` is the
/// anchor cell of team-mate j's current goal, if it has one (`held[agent]`
/// is ignored); `scan_range` is the episode's. `scratch` is a per-cell
/// buffer kept between calls.
pub fn candidates(
    obs: &CompactObs<'_>,
    plans: &Plans,
    agent: usize,
    held: &[Option<usize>],
    scan_range: usize,
    cfg: GoalConfig,
    scratch: &mut Vec<usize>,
) -> Candidates {
    let (h, w) = (obs.height, obs.width);
    let k = obs.agents();
    let clusters = frontier_clusters(&plans.frontier, h, w, cfg.cluster, scratch);
    let mut reachable: Vec<(u32, Candidate)> = clusters
        .into_iter()
        .filter_map(|cells| {
            let (d, anchor) = cells.iter().map(|&c| (plans.dist(agent, c), c)).min()?;
            (d != UNREACHED).then_some((d, Candidate { cells, anchor }))
        })
        .collect();
    reachable.sort_by_key(|(d, c)| (*d, c.anchor));
    reachable.truncate(cfg.max_candidates);
    let scale = (2 * (h + w)) as f32;
    let path = |d: u32| {
        if d == UNREACHED {
            1.0
        } else {
            (d as f32 / scale).min(1.0)
        }
    };
    let window = ((2 * scan_range + 1) * (2 * scan_range + 1)) as f32;
    let mut out = Candidates::default();
    for (d, cand) in reachable {
        let mates = (0..k).filter(|&j| j != agent);
        let nearest_mate = mates
            .clone()
            .map(|j| plans.dist(j, cand.anchor))
            .min()
            .unwrap_or(UNREACHED);
        let nearer = mates
            .clone()
            .filter(|&j| plans.dist(j, cand.anchor) < d)
            .count();
        let held_by_mates = mates
            .filter_map(|j| held.get(j).copied().flatten())
            .map(|g| chebyshev(w, g, cand.anchor))
            .min();
        out.features.extend_from_slice(&[
            path(d),
            path(nearest_mate),
            if k > 1 {
                nearer as f32 / (k - 1) as f32
            } else {
                0.0
            },
            cand.cells.len() as f32 / cfg.cluster.max(1) as f32,
            scan_gain(obs, cand.anchor, scan_range) as f32 / window,
            held_by_mates.map_or(1.0, |c| c as f32 / h.max(w) as f32),
            (cand.anchor / w) as f32 / (h - 1).max(1) as f32,
            (cand.anchor % w) as f32 / (w - 1).max(1) as f32,
        ]);
        out.list.push(cand);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::test_maps::team_view;

    fn build(text: &str, agent: usize, held: &[Option<usize>], cfg: GoalConfig) -> Candidates {
        let (h, w, cells, positions) = team_view(text);
        let obs = CompactObs {
            height: h,
            width: w,
            cells: &cells,
            positions: &positions,
        };
        let mut plans = Plans::default();
        plans.update(&obs);
        candidates(&obs, &plans, agent, held, 1, cfg, &mut Vec::new())
    }

    // Two frontiers: the free cells (1, 2) and (2, 2) beside the unknown
    // column 1, and (1, 9) and (2, 9) beside the unknown column 10; agent 0
    // at (1, 3), agent 1 at (2, 8).
    const MAP: &str = "
        ############
        #?.0......?#
        #?......1.?#
        ############";

    #[test]
    fn candidates_are_the_reachable_clusters_nearest_first_with_hand_worked_features() {
        let c = build(MAP, 0, &[None, None], GoalConfig::default());
        assert_eq!(c.len(), 2);
        let w = 12;
        // Left cluster: frontier cells (1, 2) and (2, 2) (free, unknown on
        // their left); its anchor for agent 0 is (1, 2), 1 step away.
        assert_eq!(c.list[0].cells, vec![w + 2, 2 * w + 2]);
        assert_eq!(c.list[0].anchor, w + 2);
        // Right cluster: (1, 9) and (2, 9); nearest to agent 0 is (1, 9),
        // 6 steps.
        assert_eq!(c.list[1].anchor, w + 9);
        let scale = 2.0 * (4.0 + 12.0);
        let f0 = c.features_of(0);
        // Agent 1 at (2, 8) to (1, 2): 7 steps (6 left, 1 up); nobody
        // nearer; size 2 of 8; the scan from (1, 2) sees (1, 1) and (2, 1)
        // unknown (the row above is wall): 2 of 9; no held goals; row 1 of
        // 3, column 2 of 11.
        let want0 = [
            1.0 / scale,
            7.0 / scale,
            0.0,
            0.25,
            2.0 / 9.0,
            1.0,
            1.0 / 3.0,
            2.0 / 11.0,
        ];
        for (a, b) in f0.iter().zip(want0) {
            assert!((a - b).abs() < 1e-6, "{f0:?}");
        }
        // The right cluster: agent 1 is 2 steps from (1, 9) (up, right),
        // nearer than agent 0's 6: MinPos counts 1 of 1 team-mate.
        let f1 = c.features_of(1);
        assert!((f1[0] - 6.0 / scale).abs() < 1e-6 && (f1[1] - 2.0 / scale).abs() < 1e-6);
        assert_eq!(f1[2], 1.0);
    }

    #[test]
    fn held_goals_the_candidate_limit_and_an_agent_alone() {
        let w = 12;
        // Agent 1 holds the right cluster's (2, 9): Chebyshev 1 from (1, 9),
        // over max(H, W) = 12; 7 from the left anchor (1, 2).
        let c = build(MAP, 0, &[None, Some(2 * w + 9)], GoalConfig::default());
        assert!((c.features_of(1)[5] - 1.0 / 12.0).abs() < 1e-6);
        assert!((c.features_of(0)[5] - 7.0 / 12.0).abs() < 1e-6);
        // One candidate at most: the nearest.
        let one = build(
            MAP,
            0,
            &[None, None],
            GoalConfig {
                max_candidates: 1,
                cluster: 8,
            },
        );
        assert_eq!(one.len(), 1);
        assert_eq!(one.list[0].anchor, w + 2);
        // Clusters of one cell: four candidates.
        let small = build(
            MAP,
            1,
            &[None, None],
            GoalConfig {
                max_candidates: 16,
                cluster: 1,
            },
        );
        assert_eq!(small.len(), 4);
        // Alone: no team-mate features.
        let alone = build(
            "
            ######
            #?.0.#
            ######",
            0,
            &[None],
            GoalConfig::default(),
        );
        assert_eq!(alone.len(), 1);
        assert_eq!(&alone.features_of(0)[1..3], &[1.0, 0.0]);
        assert_eq!(alone.features_of(0)[5], 1.0);
    }

    #[test]
    fn no_frontier_no_candidates() {
        let c = build(
            "
            #####
            #.0.#
            #####",
            0,
            &[None],
            GoalConfig::default(),
        );
        assert!(c.is_empty() && c.features.is_empty());
    }
}
