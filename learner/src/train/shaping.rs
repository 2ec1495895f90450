//! What the learner adds from a planner's distance fields when a hybrid
//! recipe asks for it: the frontier-distance fields of every state
//! (computed once per update), the potential-based frontier shaping and the
//! progress loss's masks. A `learned` configuration uses none of it.

use cmappo_common::bfs::{Bfs, UNREACHED};
use cmappo_common::env::Action;
use cmappo_common::preset::FrontierField;
use cmappo_common::trajectory::Segment;

/// Every state's frontier-distance fields of one [`FrontierField`] (every
/// step of every segment, the final state included): computed once per
/// team step per update, read by every pass and epoch of the progress
/// plane's encoding and by the shaping.
pub(super) struct FrontierDists {
    field: FrontierField,
    /// Index into `dist` (in fields) of each segment's state 0.
    first: Vec<usize>,
    /// Fields per state of each segment (1, or its team size).
    per_step: Vec<usize>,
    cells: usize,
    dist: Vec<u32>,
}

impl FrontierDists {
    pub(super) fn new(segs: &[Segment], field: FrontierField) -> Self {
        let cells = segs.first().map_or(0, |s| s.height * s.width);
        let mut first = Vec::with_capacity(segs.len());
        let mut per_step = Vec::with_capacity(segs.len());
        let mut dist = Vec::new();
        let mut bfs = Bfs::default();
        let mut fields = Vec::new();
        for s in segs {
            first.push(dist.len() / cells.max(1));
            per_step.push(field.per_step(s.agents));
            for t in 0..=s.steps() {
                field.compute(&s.obs(t), &mut bfs, &mut fields);
                dist.extend_from_slice(&fields);
            }
        }
        Self {
            field,
            first,
            per_step,
            cells,
            dist,
        }
    }

    /// Agent `agent`'s field in segment `seg`'s state `t`.
    pub(super) fn of(&self, seg: usize, t: usize, agent: usize) -> &[u32] {
        let i = self.first[seg] + t * self.per_step[seg];
        let state = &self.dist[i * self.cells..(i + self.per_step[seg]) * self.cells];
        self.field.of(state, agent, self.cells)
    }
}

/// Phi(s) = -k d of every row (every state of every segment, agent after
/// agent, the final state included), d the agent's path length through
/// known free cells to the nearest frontier cell of its field (the team
/// map's, or the frontier it owns), 0 when none is reachable.
pub(super) fn frontier_potentials(segs: &[Segment], frontier: &FrontierDists, k: f32) -> Vec<f32> {
    let mut out = Vec::new();
    for (si, s) in segs.iter().enumerate() {
        for t in 0..=s.steps() {
            for (a, p) in s.obs(t).positions.iter().enumerate() {
                let dist = frontier.of(si, t, a);
                let d = dist[p.row() * s.width + p.col()];
                out.push(if d == UNREACHED { 0.0 } else { -k * d as f32 });
            }
        }
    }
    out
}

/// Per sample (segment, step, agent, in the order of the batch), a 0/1 mask
/// of the moves (Up, Down, Left, Right) onto a cell whose distance in the
/// agent's field is below that of its own cell, and a weight: 1 where some
/// move is marked, 0 where none is (no frontier reachable).
pub(super) fn progress_moves(segs: &[Segment], frontier: &FrontierDists) -> (Vec<f32>, Vec<f32>) {
    let mut mask = Vec::new();
    let mut weight = Vec::new();
    for (si, s) in segs.iter().enumerate() {
        let (h, w) = (s.height as isize, s.width as isize);
        for t in 0..s.steps() {
            for (a, p) in s.obs(t).positions.iter().enumerate() {
                let dist = frontier.of(si, t, a);
                let (r, c) = (p.row() as isize, p.col() as isize);
                let d = dist[(r * w + c) as usize];
                let mut any = false;
                for (dr, dc) in Action::ALL.map(Action::delta) {
                    let (nr, nc) = (r + dr, c + dc);
                    let closer = d != UNREACHED
                        && (0..h).contains(&nr)
                        && (0..w).contains(&nc)
                        && dist[(nr * w + nc) as usize] < d;
                    any |= closer;
                    mask.push(closer as u8 as f32);
                }
                weight.push(any as u8 as f32);
            }
        }
    }
    (mask, weight)
}
