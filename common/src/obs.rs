//! Observation encoding.
//!
//! Compact form (what crosses the network): per team step the team map as one
//! byte per cell ([`CELL_UNKNOWN`], [`CELL_FREE`], [`CELL_WALL`]) plus each
//! agent's (row, col). A 20 x 20, 4-agent step is 400 + 8 bytes.
//!
//! Tensor form: per agent 5 channels over the grid, each 0/1, in the order of
//! [`Channel`]. The `paper` preset upsamples each channel to 84 x 84 by
//! nearest neighbour. The `ego-frontier` preset adds a sixth channel, the
//! frontier-progress plane ([`CompactObs::encode_agent_window_field`]). All
//! are pure functions of the compact form.

use crate::bfs::{Bfs, UNREACHED};
use crate::error::{CommonError, Result};
use crate::grid::Pos;

pub const CELL_UNKNOWN: u8 = 0;
pub const CELL_FREE: u8 = 1;
pub const CELL_WALL: u8 = 2;

/// Channels of the per-agent tensor, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    SelfPosition = 0,
    OtherAgents = 1,
    KnownWall = 2,
    Unknown = 3,
    KnownFree = 4,
}

pub const CHANNELS: usize = 5;
/// Index of the frontier-progress channel of the `ego-frontier` preset,
/// after the five 0/1 channels.
pub const FRONTIER_CHANNEL: usize = CHANNELS;
/// Steps of progress towards the nearest frontier that make 1 in the
/// frontier-progress channel: a neighbour of the agent reads +-1/4, a cell
/// 4 or more steps closer (farther) +1 (-1).
pub const FRONTIER_SCALE: f32 = 4.0;
/// Side of the `paper` preset's upsampled input.
pub const PAPER_SIDE: usize = 84;

/// An element type of the 0/1 planes: `f32` for the networks, `u8` for
/// the compact arrays handed to Python.
pub trait Plane: Copy + Send + Sync + 'static {
    const ZERO: Self;
    const ONE: Self;
    fn from_bool(b: bool) -> Self;
}

impl Plane for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    fn from_bool(b: bool) -> Self {
        b as u8 as f32
    }
}

impl Plane for u8 {
    const ZERO: Self = 0;
    const ONE: Self = 1;
    fn from_bool(b: bool) -> Self {
        b as u8
    }
}

/// A borrowed compact team step.
#[derive(Debug, Clone, Copy)]
pub struct CompactObs<'a> {
    pub height: usize,
    pub width: usize,
    pub cells: &'a [u8],
    pub positions: &'a [Pos],
}

/// An owned compact team step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CompactStep {
    pub height: usize,
    pub width: usize,
    pub cells: Vec<u8>,
    pub positions: Vec<Pos>,
}

impl CompactStep {
    /// Checks a compact step that came from elsewhere: see
    /// [`CompactObs::validate`].
    pub fn validate(&self) -> Result<()> {
        self.view().validate()
    }

    pub fn view(&self) -> CompactObs<'_> {
        CompactObs {
            height: self.height,
            width: self.width,
            cells: &self.cells,
            positions: &self.positions,
        }
    }
}

impl CompactObs<'_> {
    /// Checks a compact step that came from elsewhere: sizes, cell codes and
    /// agent positions (on the grid, distinct, on known free cells).
    pub fn validate(&self) -> Result<()> {
        crate::grid::check_size(self.height, self.width)
            .map_err(|e| CommonError::Compact(e.to_string()))?;
        if self.cells.len() != self.height * self.width {
            return Err(CommonError::Compact(format!(
                "cells has {} bytes, expected {} for {}x{}",
                self.cells.len(),
                self.height * self.width,
                self.height,
                self.width
            )));
        }
        if let Some(i) = self.cells.iter().position(|&c| c > CELL_WALL) {
            return Err(CommonError::Compact(format!(
                "cell {i} has code {}, expected 0 unknown, 1 free or 2 wall",
                self.cells[i]
            )));
        }
        if self.positions.is_empty() || self.positions.len() > crate::grid::MAX_AGENTS {
            return Err(CommonError::Compact(format!(
                "{} agent positions, expected 1 to {}",
                self.positions.len(),
                crate::grid::MAX_AGENTS
            )));
        }
        for (i, p) in self.positions.iter().enumerate() {
            if p.row() >= self.height || p.col() >= self.width {
                return Err(CommonError::Compact(format!(
                    "agent {i} at ({}, {}) is off the {}x{} grid",
                    p.row(),
                    p.col(),
                    self.height,
                    self.width
                )));
            }
            if self.cells[p.row() * self.width + p.col()] != CELL_FREE {
                return Err(CommonError::Compact(format!(
                    "agent {i} at ({}, {}) is not on a known free cell",
                    p.row(),
                    p.col()
                )));
            }
            if self.positions[..i].contains(p) {
                return Err(CommonError::Compact(format!(
                    "agents share the cell ({}, {})",
                    p.row(),
                    p.col()
                )));
            }
        }
        Ok(())
    }

    pub fn to_owned_step(&self) -> CompactStep {
        CompactStep {
            height: self.height,
            width: self.width,
            cells: self.cells.to_vec(),
            positions: self.positions.to_vec(),
        }
    }

    pub fn agents(&self) -> usize {
        self.positions.len()
    }

    /// Floats in one agent's grid-native tensor.
    pub fn agent_len(&self) -> usize {
        CHANNELS * self.height * self.width
    }

    /// Writes the three team-wide channels (known wall, unknown, known free)
    /// into `out[0..3*h*w]`.
    fn write_map_channels<T: Plane>(&self, out: &mut [T]) {
        let n = self.height * self.width;
        let (wall, rest) = out.split_at_mut(n);
        let (unknown, free) = rest.split_at_mut(n);
        for (i, &c) in self.cells.iter().enumerate() {
            wall[i] = T::from_bool(c == CELL_WALL);
            unknown[i] = T::from_bool(c == CELL_UNKNOWN);
            free[i] = T::from_bool(c == CELL_FREE);
        }
    }

    /// Agent `agent`'s 5 x H x W tensor centred on it, on a torus: cell
    /// (r, c) lands at ((r - r_i + H/2) mod H, (c - c_i + W/2) mod W), so
    /// the agent is always at (H/2, W/2), every cell appears exactly once
    /// and offsets to it are kept (modulo the size; the outer wall ring
    /// marks the seam). The input of the `ego` network preset.
    pub fn encode_agent_centered(&self, agent: usize, out: &mut [f32]) {
        self.encode_agent_window(agent, self.height, self.width, out);
    }

    /// The `oh` x `ow` window of the centred torus around agent `agent`
    /// (`oh <= H`, `ow <= W`; `out.len() == 5 * oh * ow`): window cell
    /// (r', c') shows map cell ((r_i + r' - oh/2) mod H, (c_i + c' - ow/2)
    /// mod W), so the agent is at (oh/2, ow/2). With the map's own size
    /// this is [`Self::encode_agent_centered`]; a larger map is seen through
    /// a window of the size the `ego` network was trained on.
    pub fn encode_agent_window(&self, agent: usize, oh: usize, ow: usize, out: &mut [f32]) {
        self.encode_window(agent, oh, ow, None, out);
    }

    /// [`Self::encode_agent_window`] plus a sixth plane, the frontier
    /// progress (`out.len() == 6 * oh * ow`; `dist` from
    /// [`Self::frontier_distances`]): at a known free cell with path length
    /// d to the nearest frontier, `clamp((d_agent - d) / FRONTIER_SCALE, -1,
    /// 1)`, i.e. how many steps closer to a frontier it is than the agent's
    /// own cell (the neighbours on a shortest path to one read +1/4); 0 at
    /// walls, unknown cells, cells without such a path, and everywhere when
    /// the agent has none. It is computed from the team map alone (what the
    /// other planes show): a two-layer CNN cannot work out a shortest path
    /// through the walls of a maze by itself. The input of the
    /// `ego-frontier` network preset.
    pub fn encode_agent_window_field(
        &self,
        agent: usize,
        oh: usize,
        ow: usize,
        dist: &[u32],
        out: &mut [f32],
    ) {
        self.encode_window(agent, oh, ow, Some(dist), out);
    }

    fn encode_window(
        &self,
        agent: usize,
        oh: usize,
        ow: usize,
        dist: Option<&[u32]>,
        out: &mut [f32],
    ) {
        let (h, w) = (self.height, self.width);
        let n = oh * ow;
        debug_assert!(oh <= h && ow <= w);
        debug_assert_eq!(out.len(), (CHANNELS + dist.is_some() as usize) * n);
        out.fill(0.0);
        let Some(me) = self.positions.get(agent) else {
            return;
        };
        // Window coordinate of map row r: (r - r_i + oh/2) mod H, kept when < oh.
        let wr = |r: usize| (r + h + oh / 2 - me.row() % h) % h;
        let wc = |c: usize| (c + w + ow / 2 - me.col() % w) % w;
        // The agent's own path length to a frontier, when it has one.
        let mine = dist
            .map(|d| d[me.row() * w + me.col()])
            .filter(|&d| d != UNREACHED);
        for (j, p) in self.positions.iter().enumerate() {
            let (r, c) = (wr(p.row()), wc(p.col()));
            if r < oh && c < ow {
                let channel = if j == agent { 0 } else { 1 };
                out[channel * n + r * ow + c] = 1.0;
            }
        }
        for (row_i, row) in self.cells.chunks_exact(w).enumerate() {
            let r = wr(row_i);
            if r >= oh {
                continue;
            }
            for (col_i, &cell) in row.iter().enumerate() {
                let c = wc(col_i);
                if c >= ow {
                    continue;
                }
                let channel = match cell {
                    CELL_WALL => 2,
                    CELL_UNKNOWN => 3,
                    _ => 4,
                };
                out[channel * n + r * ow + c] = 1.0;
                if let (Some(dist), Some(mine)) = (dist, mine) {
                    let d = dist[row_i * w + col_i];
                    if d != UNREACHED {
                        out[FRONTIER_CHANNEL * n + r * ow + c] =
                            ((mine as f32 - d as f32) / FRONTIER_SCALE).clamp(-1.0, 1.0);
                    }
                }
            }
        }
    }

    /// A known free cell with an unknown 4-neighbour: where the frontier
    /// baselines go, and the sources of [`Self::frontier_distances`].
    pub fn is_frontier(&self, c: usize) -> bool {
        let (h, w) = (self.height, self.width);
        let cells = self.cells;
        if cells[c] != CELL_FREE {
            return false;
        }
        let (r, col) = (c / w, c % w);
        (r > 0 && cells[c - w] == CELL_UNKNOWN)
            || (r + 1 < h && cells[c + w] == CELL_UNKNOWN)
            || (col > 0 && cells[c - 1] == CELL_UNKNOWN)
            || (col + 1 < w && cells[c + 1] == CELL_UNKNOWN)
    }

    /// Leaves in `bfs.dist` every cell's path length through known free
    /// cells to the nearest frontier cell ([`crate::bfs::UNREACHED`] where
    /// there is no such path: walls, unknown cells, or nothing left to
    /// explore).
    pub fn frontier_distances(&self, bfs: &mut Bfs) {
        let (h, w) = (self.height, self.width);
        let sources: Vec<usize> = (0..h * w).filter(|&c| self.is_frontier(c)).collect();
        let cells = self.cells;
        bfs.run(h, w, &sources, |c| cells[c] == CELL_FREE, |_, _| false);
    }

    /// Every agent's own frontier-distance field, agent after agent, in
    /// `out` (`agents * H * W` values, replaced): the path lengths through
    /// known free cells to the nearest of the frontier cells the agent
    /// *owns*, i.e. those no team-mate reaches in fewer steps (a geodesic
    /// Voronoi split of the frontier; a tie is owned by every agent in
    /// it). An agent that owns none (all of its reachable frontier is
    /// nearer a team-mate) gets the field of every frontier cell, as in
    /// [`Self::frontier_distances`]; so does an agent alone. 2 BFS per
    /// agent. The plane of the `ego-voronoi` preset: each agent is drawn
    /// to its own part of the frontier, the split a coordinated planner
    /// makes by assignment.
    pub fn owned_frontier_distances(&self, bfs: &mut Bfs, out: &mut Vec<u32>) {
        let (h, w) = (self.height, self.width);
        let n = h * w;
        let k = self.positions.len();
        let cells = self.cells;
        let free = |c: usize| cells[c] == CELL_FREE;
        let frontier: Vec<usize> = (0..n).filter(|&c| self.is_frontier(c)).collect();
        out.clear();
        if k <= 1 {
            self.frontier_distances(bfs);
            out.extend_from_slice(&bfs.dist);
            out.resize(k * n, UNREACHED);
            return;
        }
        // d_a(f) for every agent a and frontier cell f.
        let mut to_frontier = vec![UNREACHED; k * frontier.len()];
        for (a, p) in self.positions.iter().enumerate() {
            let start = p.row() * w + p.col();
            bfs.run(h, w, &[start], free, |_, _| false);
            for (j, &f) in frontier.iter().enumerate() {
                to_frontier[a * frontier.len() + j] = bfs.dist[f];
            }
        }
        let mut owned = Vec::with_capacity(frontier.len());
        for a in 0..k {
            owned.clear();
            for (j, &f) in frontier.iter().enumerate() {
                let mine = to_frontier[a * frontier.len() + j];
                let best = (0..k)
                    .map(|b| to_frontier[b * frontier.len() + j])
                    .min()
                    .unwrap_or(UNREACHED);
                if mine != UNREACHED && mine == best {
                    owned.push(f);
                }
            }
            let sources = if owned.is_empty() { &frontier } else { &owned };
            bfs.run(h, w, sources, free, |_, _| false);
            out.extend_from_slice(&bfs.dist);
        }
    }

    /// Every agent's `ego-voronoi` input (6 x H x W each, centred on the
    /// agent): the `ego-frontier` planes with each agent's progress plane
    /// read from its own field ([`Self::owned_frontier_distances`]).
    pub fn encode_team_centered_owned(&self, out: &mut [f32]) {
        let mut fields = Vec::new();
        self.owned_frontier_distances(&mut Bfs::default(), &mut fields);
        self.encode_team_fields(&fields, true, out);
    }

    /// Every agent's 6-plane centred input from `fields`: one field per
    /// agent (`per_agent`) or one for the whole team.
    fn encode_team_fields(&self, fields: &[u32], per_agent: bool, out: &mut [f32]) {
        let (h, w) = (self.height, self.width);
        let n = h * w;
        for (a, chunk) in out.chunks_exact_mut((CHANNELS + 1) * n).enumerate() {
            let i = if per_agent { a } else { 0 };
            self.encode_agent_window_field(a, h, w, &fields[i * n..(i + 1) * n], chunk);
        }
    }

    /// Every agent's `ego-frontier` input (6 x H x W each, centred on the
    /// agent), agent after agent; one BFS per team step.
    pub fn encode_team_centered_field(&self, out: &mut [f32]) {
        let mut bfs = Bfs::default();
        self.frontier_distances(&mut bfs);
        self.encode_team_fields(&bfs.dist, false, out);
    }

    /// Every agent's centred tensor ([`Self::encode_agent_centered`]),
    /// agent after agent.
    pub fn encode_team_centered(&self, out: &mut [f32]) {
        let per = self.agent_len();
        for (a, chunk) in out.chunks_exact_mut(per).enumerate() {
            self.encode_agent_centered(a, chunk);
        }
    }

    /// Writes agent `agent`'s 5 x H x W tensor into `out`
    /// (`out.len() == self.agent_len()`).
    pub fn encode_agent<T: Plane>(&self, agent: usize, out: &mut [T]) {
        let n = self.height * self.width;
        debug_assert_eq!(out.len(), CHANNELS * n);
        let (agent_planes, map_planes) = out.split_at_mut(2 * n);
        self.write_map_channels(map_planes);
        self.write_agent_channels(agent, agent_planes);
    }

    fn write_agent_channels<T: Plane>(&self, agent: usize, planes: &mut [T]) {
        let n = self.height * self.width;
        planes.fill(T::ZERO);
        for (j, p) in self.positions.iter().enumerate() {
            let idx = p.row() * self.width + p.col();
            let channel = if j == agent { 0 } else { 1 };
            planes[channel * n + idx] = T::ONE;
        }
    }

    /// Writes every agent's tensor, agent after agent, into `out`
    /// (`out.len() == agents * agent_len`). The team-wide channels are
    /// computed once and copied.
    pub fn encode_team<T: Plane>(&self, out: &mut [T]) {
        let n = self.height * self.width;
        let per = CHANNELS * n;
        debug_assert_eq!(out.len(), self.agents() * per);
        let Some((first, rest)) = out.split_at_mut_checked(per) else {
            return;
        };
        self.write_map_channels(&mut first[2 * n..]);
        for (a, chunk) in rest.chunks_exact_mut(per).enumerate() {
            chunk[2 * n..].copy_from_slice(&first[2 * n..]);
            self.write_agent_channels(a + 1, &mut chunk[..2 * n]);
        }
        self.write_agent_channels(0, &mut first[..2 * n]);
    }

    /// Writes agent `agent`'s tensor upsampled by nearest neighbour to
    /// 5 x side x side (`out.len() == 5 * side * side`).
    pub fn encode_agent_upsampled(&self, agent: usize, side: usize, out: &mut [f32]) {
        let mut native = vec![0.0; self.agent_len()];
        self.encode_agent(agent, &mut native);
        upsample_nearest(&native, CHANNELS, self.height, self.width, side, out);
    }

    /// Every agent's upsampled tensor, agent after agent.
    pub fn encode_team_upsampled(&self, side: usize, out: &mut [f32]) {
        let per_native = self.agent_len();
        let mut native = vec![0.0; self.agents() * per_native];
        self.encode_team(&mut native);
        let per = CHANNELS * side * side;
        for (src, dst) in native
            .chunks_exact(per_native)
            .zip(out.chunks_exact_mut(per))
        {
            upsample_nearest(src, CHANNELS, self.height, self.width, side, dst);
        }
    }
}

/// Nearest-neighbour upsampling of `channels` planes of h x w to side x side:
/// output pixel (y, x) takes input (y * h / side, x * w / side).
pub fn upsample_nearest(
    src: &[f32],
    channels: usize,
    h: usize,
    w: usize,
    side: usize,
    out: &mut [f32],
) {
    let cols: Vec<usize> = (0..side).map(|x| x * w / side).collect();
    for ch in 0..channels {
        let plane = &src[ch * h * w..(ch + 1) * h * w];
        let dst = &mut out[ch * side * side..(ch + 1) * side * side];
        for y in 0..side {
            let row = &plane[(y * h / side) * w..(y * h / side + 1) * w];
            for (d, &c) in dst[y * side..(y + 1) * side].iter_mut().zip(&cols) {
                *d = row[c];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uint8_and_float_planes_are_the_same_numbers() {
        // A 3 x 3 team map (unknown, free, wall) and two agents; the u8 and
        // f32 encodings must agree cell for cell.
        let cells = [0, 1, 2, 1, 1, 0, 2, 2, 1];
        let positions = [Pos::new(1, 1), Pos::new(0, 1)];
        let obs = CompactObs {
            height: 3,
            width: 3,
            cells: &cells,
            positions: &positions,
        };
        let mut f = vec![0f32; 2 * obs.agent_len()];
        let mut u = vec![9u8; 2 * obs.agent_len()];
        obs.encode_team(&mut f);
        obs.encode_team(&mut u);
        assert!(f.iter().zip(&u).all(|(&a, &b)| a == b as f32));
        // Agent 1's self plane marks (0, 1); its known-wall plane cells 2, 6, 7.
        assert_eq!(&u[45..54], &[0, 1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(&u[45 + 18..45 + 27], &[0, 0, 1, 0, 0, 0, 1, 1, 0]);
    }

    /// Hand-worked centring of a 3 x 4 step (agent 0 at (1, 1), agent 1 at
    /// (1, 3)): rows stay (3/2 - 1 = 0), columns move by 4/2 - 1 = 1, so
    /// row 1 "W F U F" becomes "F W F U" with agent 0 at column 2.
    #[test]
    fn centring_rolls_the_map_onto_the_agent() {
        const W: u8 = CELL_WALL;
        const F: u8 = CELL_FREE;
        const U: u8 = CELL_UNKNOWN;
        let cells = [W, W, W, W, W, F, U, F, W, W, W, W];
        let positions = [Pos::new(1, 1), Pos::new(1, 3)];
        let obs = CompactObs {
            height: 3,
            width: 4,
            cells: &cells,
            positions: &positions,
        };
        let mut out = vec![0.0; obs.agent_len()];
        obs.encode_agent_centered(0, &mut out);
        fn planes(out: &[f32], ch: usize, n: usize) -> Vec<u8> {
            out[ch * n..(ch + 1) * n].iter().map(|&v| v as u8).collect()
        }
        assert_eq!(planes(&out, 0, 12), [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0]);
        assert_eq!(planes(&out, 1, 12), [0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(planes(&out, 2, 12), [1, 1, 1, 1, 0, 1, 0, 0, 1, 1, 1, 1]);
        assert_eq!(planes(&out, 3, 12), [0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0]);
        assert_eq!(planes(&out, 4, 12), [0, 0, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0]);
        // Agent 1 at (1, 3): columns move by 2 - 3 = -1 (mod 4).
        obs.encode_agent_centered(1, &mut out);
        assert_eq!(planes(&out, 0, 12), [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0]);
        assert_eq!(planes(&out, 1, 12), [0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(planes(&out, 3, 12), [0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0]);
        // A 3 x 2 window around agent 0 (window centre (1, 1)): map columns
        // 0 and 1, i.e. "W F" on row 1, the agent at (1, 1); agent 1 and
        // the unknown cell fall outside.
        let mut win = vec![0.0; CHANNELS * 6];
        obs.encode_agent_window(0, 3, 2, &mut win);

        assert_eq!(planes(&win, 0, 6), [0, 0, 0, 1, 0, 0]);
        assert_eq!(planes(&win, 1, 6), [0; 6]);
        assert_eq!(planes(&win, 2, 6), [1, 1, 1, 0, 1, 1]);
        assert_eq!(planes(&win, 3, 6), [0; 6]);
        assert_eq!(planes(&win, 4, 6), [0, 0, 0, 1, 0, 0]);
    }

    /// Hand-worked on a 4 x 6 map (`F` free, `U` unknown): row 1 "W F F F U
    /// W", row 2 "W F W W W W". The one frontier cell is (1, 3); BFS through
    /// free cells gives (1, 2) 1, (1, 1) 2, (2, 1) 3 steps. The agent at
    /// (1, 2) (d = 1; the window is the centred torus, agent at (2, 3)):
    /// (1, 3) reads (1 - 0) / 4, (1, 1) (1 - 2) / 4, (2, 1) (1 - 3) / 4; the
    /// agent's cell 0; walls and the unknown cell 0. With nothing unknown
    /// left the plane is 0.
    #[test]
    fn frontier_plane_is_progress_towards_the_nearest_frontier() {
        const W: u8 = CELL_WALL;
        const F: u8 = CELL_FREE;
        const U: u8 = CELL_UNKNOWN;
        #[rustfmt::skip]
        let mut cells = vec![
            W, W, W, W, W, W,
            W, F, F, F, U, W,
            W, F, W, W, W, W,
            W, W, W, W, W, W,
        ];
        let positions = [Pos::new(1, 2)];
        let obs = CompactObs {
            height: 4,
            width: 6,
            cells: &cells,
            positions: &positions,
        };
        let mut bfs = Bfs::default();
        obs.frontier_distances(&mut bfs);
        let u = UNREACHED;
        #[rustfmt::skip]
        let want = [
            u, u, u, u, u, u,
            u, 2, 1, 0, u, u,
            u, 3, u, u, u, u,
            u, u, u, u, u, u,
        ];
        assert_eq!(bfs.dist, want);
        assert!(obs.is_frontier(9) && !obs.is_frontier(8) && !obs.is_frontier(10));
        let mut out = vec![f32::NAN; 6 * 24];
        obs.encode_agent_window_field(0, 4, 6, &bfs.dist, &mut out);
        let plane = &out[5 * 24..];
        // Map (r, c) lands at ((r + 1) mod 4, (c + 1) mod 6).
        let mut expect = [0.0f32; 24];
        expect[2 * 6 + 4] = 0.25;
        expect[2 * 6 + 2] = -0.25;
        expect[3 * 6 + 2] = -0.5;
        assert_eq!(plane, expect);
        let mut ego = vec![0.0; 5 * 24];
        obs.encode_agent_window(0, 4, 6, &mut ego);
        assert_eq!(&out[..5 * 24], &ego[..]);

        cells[10] = F;
        let done = CompactObs {
            height: 4,
            width: 6,
            cells: &cells,
            positions: &positions,
        };
        done.frontier_distances(&mut bfs);
        assert!(bfs.dist.iter().all(|&d| d == UNREACHED));
        done.encode_agent_window_field(0, 4, 6, &bfs.dist, &mut out);
        assert!(out[5 * 24..].iter().all(|&v| v == 0.0));
    }

    /// Hand-worked on a 3 x 9 corridor (row 1 free from column 1 to 7,
    /// unknown at columns 0 and 8; in case A also above column 4). Frontier
    /// cells: (1, 1), (1, 7) and in case A (1, 4).
    /// A: agents at (1, 2) and (1, 6) are 1 step from (1, 1) and (1, 7)
    /// respectively and both 2 from (1, 4), so agent 0 owns {(1, 1), (1,
    /// 4)}, agent 1 {(1, 4), (1, 7)}; along the corridor (columns 1..=7)
    /// agent 0's field is 0 1 1 0 1 2 3 and agent 1's 3 2 1 0 1 1 0.
    /// B: agents at (1, 2), (1, 6) and (1, 4); the one in the middle is 3
    /// steps from both frontier cells, each of which a team-mate reaches
    /// in 1, so it owns none and gets the nearest-frontier field 0 1 2 3 2
    /// 1 0; the others' fields are |c - 1| and |7 - c|.
    #[test]
    fn owned_frontier_is_a_geodesic_voronoi_split() {
        const W: u8 = CELL_WALL;
        const F: u8 = CELL_FREE;
        const U: u8 = CELL_UNKNOWN;
        #[rustfmt::skip]
        let mut cells = vec![
            W, W, W, W, U, W, W, W, W,
            U, F, F, F, F, F, F, F, U,
            W, W, W, W, W, W, W, W, W,
        ];
        let corridor = |fields: &[u32], a: usize| -> Vec<u32> {
            (1..=7).map(|c| fields[a * 27 + 9 + c]).collect()
        };
        let mut bfs = Bfs::default();
        let mut fields = vec![7; 3];
        let two = [Pos::new(1, 2), Pos::new(1, 6)];
        let obs = CompactObs {
            height: 3,
            width: 9,
            cells: &cells,
            positions: &two,
        };
        obs.owned_frontier_distances(&mut bfs, &mut fields);
        assert_eq!(fields.len(), 2 * 27);
        assert_eq!(corridor(&fields, 0), [0, 1, 1, 0, 1, 2, 3]);
        assert_eq!(corridor(&fields, 1), [3, 2, 1, 0, 1, 1, 0]);
        // Walls and unknown cells are unreached.
        assert_eq!(fields[4], UNREACHED);
        assert_eq!(fields[27 + 9], UNREACHED);

        cells[4] = W;
        let three = [Pos::new(1, 2), Pos::new(1, 6), Pos::new(1, 4)];
        let obs = CompactObs {
            height: 3,
            width: 9,
            cells: &cells,
            positions: &three,
        };
        obs.owned_frontier_distances(&mut bfs, &mut fields);
        assert_eq!(corridor(&fields, 0), [0, 1, 2, 3, 4, 5, 6]);
        assert_eq!(corridor(&fields, 1), [6, 5, 4, 3, 2, 1, 0]);
        assert_eq!(corridor(&fields, 2), [0, 1, 2, 3, 2, 1, 0]);
        obs.frontier_distances(&mut bfs);
        assert_eq!(fields[2 * 27..], bfs.dist[..]);

        // Alone, an agent's field is the nearest-frontier one.
        let obs = CompactObs {
            height: 3,
            width: 9,
            cells: &cells,
            positions: &three[2..],
        };
        obs.owned_frontier_distances(&mut bfs, &mut fields);
        let mine = fields.clone();
        obs.frontier_distances(&mut bfs);
        assert_eq!(mine, bfs.dist);
    }

    /// The `ego-frontier` input is the `ego` input plus the progress plane
    /// rolled by the same torus shift: on a generated map mid-episode,
    /// plane 5 at window cell (r', c') is clamp((d_agent - d) / 4) of the
    /// map cell the other planes show there; a neighbour of the agent reads
    /// +-1/4 or 0, and the agent's cell 0.
    #[test]
    fn centred_field_plane_follows_the_other_planes() {
        use crate::env::{Action, Env, EnvConfig};
        use crate::mapgen::MapKind;
        let cfg = EnvConfig {
            height: 12,
            width: 10,
            map_kind: MapKind::Maze,
            agents: 3,
            ..EnvConfig::default()
        };
        let mut env = Env::new(cfg, 7).unwrap();
        for t in 0..15 {
            let acts: Vec<Action> = (0..3).map(|a| Action::from_index((t + a) % 4)).collect();
            if env.step(&acts).unwrap().done() {
                break;
            }
        }
        let step = env.observation().to_owned_step();
        let obs = step.view();
        let (h, w) = (12, 10);
        let n = h * w;
        let mut bfs = Bfs::default();
        obs.frontier_distances(&mut bfs);
        let dist = bfs.dist.clone();
        let mut team = vec![0.0; 3 * 6 * n];
        obs.encode_team_centered_field(&mut team);
        let mut ego = vec![0.0; 5 * n];
        let mut nonzero = 0;
        for (a, chunk) in team.chunks_exact(6 * n).enumerate() {
            obs.encode_agent_centered(a, &mut ego);
            assert_eq!(&chunk[..5 * n], &ego[..]);
            let me = obs.positions[a];
            let mine = dist[me.row() * w + me.col()];
            assert_ne!(mine, UNREACHED);
            for r in 0..h {
                for c in 0..w {
                    let mr = (me.row() + r + h - h / 2) % h;
                    let mc = (me.col() + c + w - w / 2) % w;
                    let d = dist[mr * w + mc];
                    let want = if d == UNREACHED {
                        0.0
                    } else {
                        ((mine as f32 - d as f32) / 4.0).clamp(-1.0, 1.0)
                    };
                    let got = chunk[5 * n + r * w + c];
                    assert_eq!(got, want, "agent {a} ({r}, {c})");
                    nonzero += (got != 0.0) as usize;
                }
            }
            let centre = 5 * n + (h / 2) * w + w / 2;
            assert_eq!(chunk[centre], 0.0);
            for nb in [centre - w, centre + w, centre - 1, centre + 1] {
                assert!([0.0, 0.25, -0.25].contains(&chunk[nb]), "{}", chunk[nb]);
            }
        }
        assert!(nonzero > 0);
    }
}
