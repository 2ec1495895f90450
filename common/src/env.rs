//! The exploration simulator (DESIGN.md section 2).
//!
//! A team of agents moves on a grid of Free / Wall cells and builds one shared
//! team map (Unknown / KnownFree / KnownWall). Every step costs
//! O(agents * scan area): the team map, the target count, the occupancy grid
//! and the per-cell scan masks are all updated incrementally.

use rand::Rng;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::bfs::{Bfs, UNREACHED};
use crate::curriculum::{Region, Stage, quadrant_of};
use crate::error::{CommonError, Result};
use crate::grid::{Grid, MAX_AGENTS, Pos, agent_digit, check_size};
use crate::mapgen::{MapKind, generate};
use crate::obs::{CELL_FREE, CELL_UNKNOWN, CELL_WALL, CompactObs};

/// Largest supported scan range.
pub const MAX_SCAN_RANGE: usize = 8;

/// The four actions. There is no stay action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Action {
    Up = 0,
    Down = 1,
    Left = 2,
    Right = 3,
}

impl Action {
    /// How many actions there are: the policy's logits per agent.
    pub const COUNT: usize = 4;
    pub const ALL: [Action; Action::COUNT] =
        [Action::Up, Action::Down, Action::Left, Action::Right];
    pub fn id(self) -> u8 {
        self as u8
    }
    /// The action for an id sampled in `0..COUNT` (ids are reduced mod COUNT).
    pub fn from_index(i: usize) -> Action {
        Action::ALL[i % Action::COUNT]
    }
    /// (row, col) displacement.
    pub fn delta(self) -> (isize, isize) {
        match self {
            Action::Up => (-1, 0),
            Action::Down => (1, 0),
            Action::Left => (0, -1),
            Action::Right => (0, 1),
        }
    }
}

impl TryFrom<u8> for Action {
    type Error = CommonError;
    fn try_from(v: u8) -> Result<Self> {
        Action::ALL
            .get(v as usize)
            .copied()
            .ok_or(CommonError::Action(v))
    }
}

/// Reward terms of paper eq. 4.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// g: to an agent whose scan revealed at least one unknown cell.
    pub explore: f32,
    /// p: to every agent, every step.
    pub step: f32,
    /// f: to every agent on the step that completes the exploration.
    pub finish: f32,
    /// Not in eq. 4 (0 there): to every agent, per cell the team moved
    /// this step, divided by the team size. Summed over an episode it is
    /// this weight times the team's AMD (DESIGN.md section 8): a move cost
    /// shared by the team, so a negative weight prices what AMD counts,
    /// where `step` prices time.
    pub team_move: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            explore: 0.2,
            step: -0.001,
            finish: 1.0,
            team_move: 0.0,
        }
    }
}

/// Everything that defines an environment except the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    pub height: usize,
    pub width: usize,
    pub map_kind: MapKind,
    pub agents: usize,
    /// Chebyshev scan range r.
    pub scan_range: usize,
    pub max_steps: u32,
    pub stage: Stage,
    pub rewards: RewardConfig,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            height: 20,
            width: 20,
            map_kind: MapKind::Maze,
            agents: 4,
            scan_range: 1,
            max_steps: 1000,
            stage: Stage::FULL,
            rewards: RewardConfig::default(),
        }
    }
}

impl EnvConfig {
    /// Checks everything that can be checked without generating a map.
    pub fn validate(&self) -> Result<()> {
        check_size(self.height, self.width)?;
        if self.agents == 0 || self.agents > MAX_AGENTS {
            return Err(CommonError::AgentCount {
                agents: self.agents,
                max: MAX_AGENTS,
            });
        }
        if self.scan_range == 0 || self.scan_range > MAX_SCAN_RANGE {
            return Err(CommonError::ScanRange(self.scan_range));
        }
        if self.max_steps == 0 {
            return Err(CommonError::MaxSteps);
        }
        Ok(())
    }
}

/// One episode's world before it starts: the true map, the curriculum region
/// and the agents' starts. A pure function of (config, seed).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Scenario {
    pub grid: Grid,
    /// `None` at stage 4 (the whole map).
    pub region: Option<Region>,
    pub starts: Vec<Pos>,
}

impl Scenario {
    /// Generates the map, region and starts for `seed`. The map depends only
    /// on (kind, size, seed), so every team size and stage sees the same map
    /// for the same seed.
    pub fn generate(cfg: &EnvConfig, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let grid = generate(cfg.map_kind, cfg.height, cfg.width, &mut rng)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15);
        let free = grid.free_cells();
        if free.len() < cfg.agents {
            return Err(CommonError::TooFewFreeCells {
                free: free.len(),
                agents: cfg.agents,
            });
        }
        let (region, mut pool) = if cfg.stage == Stage::FULL {
            (None, free)
        } else {
            // Start quadrant: a random one with room for every agent.
            let mut order = [0usize, 1, 2, 3];
            order.shuffle(&mut rng);
            let in_q = |q: usize| -> Vec<usize> {
                free.iter()
                    .copied()
                    .filter(|&i| {
                        quadrant_of(cfg.height, cfg.width, i / cfg.width, i % cfg.width) == q
                    })
                    .collect()
            };
            let Some((q, cells)) = order
                .iter()
                .map(|&q| (q, in_q(q)))
                .find(|(_, cells)| cells.len() >= cfg.agents)
            else {
                return Err(CommonError::TooFewFreeCells {
                    free: (0..4).map(|q| in_q(q).len()).max().unwrap_or(0),
                    agents: cfg.agents,
                });
            };
            (
                Some(Region::new(cfg.stage, cfg.height, cfg.width, q, &mut rng)),
                cells,
            )
        };
        pool.shuffle(&mut rng);
        let starts = pool[..cfg.agents].iter().map(|&i| grid.pos(i)).collect();
        Ok(Self {
            grid,
            region,
            starts,
        })
    }

    /// A scenario from a fixed map and starts (tests, fixtures, replays).
    pub fn from_parts(grid: Grid, region: Option<Region>, starts: Vec<Pos>) -> Result<Self> {
        check_size(grid.height(), grid.width())?;
        if starts.is_empty() || starts.len() > MAX_AGENTS {
            return Err(CommonError::AgentCount {
                agents: starts.len(),
                max: MAX_AGENTS,
            });
        }
        for (index, p) in starts.iter().enumerate() {
            let what = if p.row() >= grid.height() || p.col() >= grid.width() {
                Some("off the grid")
            } else if grid.is_wall(*p) {
                Some("a wall")
            } else if starts[..index].contains(p) {
                Some("taken by another agent")
            } else {
                None
            };
            if let Some(what) = what {
                return Err(CommonError::BadStart {
                    index,
                    row: p.row(),
                    col: p.col(),
                    what,
                });
            }
        }
        Ok(Self {
            grid,
            region,
            starts,
        })
    }
}

/// What a step reports besides the per-agent rewards.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepInfo {
    /// Every target cell is known: the team finished.
    pub terminated: bool,
    /// The step limit was reached without finishing.
    pub truncated: bool,
}

impl StepInfo {
    pub fn done(self) -> bool {
        self.terminated || self.truncated
    }
}

/// A running episode.
#[derive(Debug, Clone)]
pub struct Env {
    cfg: EnvConfig,
    h: usize,
    w: usize,
    grid: Grid,
    region: Option<Region>,
    starts: Vec<Pos>,
    team: Vec<u8>,
    target: Vec<bool>,
    /// Bit i set when agent i's scan covered the cell (targets only).
    seen_by: Vec<u16>,
    /// 0 for an empty cell, agent index + 1 otherwise.
    occ: Vec<u8>,
    cells: Vec<usize>,
    positions: Vec<Pos>,
    moves: Vec<u32>,
    /// Per agent: team steps since its last move.
    still: Vec<u32>,
    /// The longest run of team steps in which one agent did not move.
    longest_still: u32,
    rewards: Vec<f32>,
    total_targets: u32,
    known_targets: u32,
    initial_unknown_targets: u32,
    steps: u32,
    steps_to_90: Option<u32>,
    done: bool,
    terminated: bool,
}

impl Env {
    /// A new episode for `seed`.
    pub fn new(cfg: EnvConfig, seed: u64) -> Result<Self> {
        let scenario = Scenario::generate(&cfg, seed)?;
        Self::from_scenario(cfg, scenario)
    }

    /// A new episode on a given scenario; `cfg.agents`, height and width are
    /// taken from the scenario.
    pub fn from_scenario(mut cfg: EnvConfig, scenario: Scenario) -> Result<Self> {
        cfg.height = scenario.grid.height();
        cfg.width = scenario.grid.width();
        cfg.agents = scenario.starts.len();
        cfg.validate()?;
        let Scenario {
            grid,
            region,
            starts,
        } = scenario;
        let (h, w) = (grid.height(), grid.width());
        let n = h * w;
        // Targets: free cells of the region that the agents can reach
        // without leaving it (paper IV.A: the first lesson is the room the
        // agents start in, not parts of their quadrant that are only reached
        // through the rest of the building). At stage 4 that is every
        // reachable free cell.
        let mut bfs = Bfs::new(n);
        let sources: Vec<usize> = starts.iter().map(|&p| grid.index(p)).collect();
        let inside = |i: usize| region.as_ref().is_none_or(|r| r.inside[i]);
        bfs.run(
            h,
            w,
            &sources,
            |c| !grid.is_wall_at(c) && inside(c),
            |_, _| false,
        );
        let target: Vec<bool> = (0..n)
            .map(|i| !grid.is_wall_at(i) && inside(i) && bfs.dist[i] != UNREACHED)
            .collect();
        // Unknown at the start: the targets and the region's walls next to
        // one (8-neighbourhood); the rest of the region starts known, as the
        // outside does.
        let near_target = |i: usize| {
            let (r, c) = ((i / w) as isize, (i % w) as isize);
            (-1..=1).any(|dr| {
                (-1..=1).any(|dc| {
                    let (rr, cc) = (r + dr, c + dc);
                    rr >= 0
                        && cc >= 0
                        && (rr as usize) < h
                        && (cc as usize) < w
                        && target[rr as usize * w + cc as usize]
                })
            })
        };
        let team = (0..n)
            .map(|i| {
                let hidden = target[i] || (inside(i) && grid.is_wall_at(i) && near_target(i));
                if hidden {
                    CELL_UNKNOWN
                } else if grid.is_wall_at(i) {
                    CELL_WALL
                } else {
                    CELL_FREE
                }
            })
            .collect();
        let total_targets = target.iter().filter(|t| **t).count() as u32;
        let mut env = Self {
            h,
            w,
            team,
            target,
            seen_by: vec![0; n],
            occ: vec![0; n],
            cells: sources,
            positions: starts.clone(),
            moves: vec![0; cfg.agents],
            still: vec![0; cfg.agents],
            longest_still: 0,
            rewards: vec![0.0; cfg.agents],
            total_targets,
            known_targets: 0,
            initial_unknown_targets: 0,
            steps: 0,
            steps_to_90: None,
            done: false,
            terminated: false,
            grid,
            region,
            starts,
            cfg,
        };
        for i in 0..env.cfg.agents {
            env.occ[env.cells[i]] = (i + 1) as u8;
        }
        for i in 0..env.cfg.agents {
            env.scan(i);
        }
        env.initial_unknown_targets = env.total_targets - env.known_targets;
        if env.reached_90() {
            env.steps_to_90 = Some(0);
        }
        Ok(env)
    }

    /// An episode on `grid` that goes on from the team state `obs` (its
    /// known cells and the agents' cells) with its counters at zero: what
    /// a rollout from the middle of an episode starts from. Every target is
    /// reachable from the agents (stage 4: no region); a cell `obs` knows
    /// must agree with `grid` (a known wall is a wall), else the state is
    /// not one of this map's and an error names the cell.
    pub fn resumed(cfg: EnvConfig, grid: Grid, obs: &CompactObs<'_>) -> Result<Self> {
        if obs.height != grid.height() || obs.width != grid.width() {
            return Err(CommonError::Config(format!(
                "a resumed episode of {} x {} on a map of {} x {}",
                obs.height,
                obs.width,
                grid.height(),
                grid.width()
            )));
        }
        obs.validate()?;
        for (c, &cell) in obs.cells.iter().enumerate() {
            let known = match cell {
                CELL_WALL => Some(true),
                CELL_FREE => Some(false),
                _ => None,
            };
            if known.is_some_and(|wall| wall != grid.is_wall_at(c)) {
                return Err(CommonError::Config(format!(
                    "the team map's cell ({}, {}) disagrees with the map it resumes on",
                    c / obs.width,
                    c % obs.width
                )));
            }
        }
        let scenario = Scenario::from_parts(grid, None, obs.positions.to_vec())?;
        let mut env = Self::from_scenario(cfg, scenario)?;
        env.team.copy_from_slice(obs.cells);
        env.known_targets = (0..env.team.len())
            .filter(|&c| env.target[c] && env.team[c] != CELL_UNKNOWN)
            .count() as u32;
        env.initial_unknown_targets = env.total_targets - env.known_targets;
        env.done = env.known_targets == env.total_targets;
        env.terminated = env.done;
        env.steps_to_90 = env.reached_90().then_some(0);
        Ok(env)
    }

    /// Reveals every cell within Chebyshev distance r of agent `i`; returns
    /// whether any of them was unknown.
    #[inline]
    #[allow(clippy::needless_range_loop)] // three arrays share the index
    fn scan(&mut self, i: usize) -> bool {
        let r = self.cfg.scan_range;
        let cell = self.cells[i];
        let (row, col) = (cell / self.w, cell % self.w);
        let (r0, r1) = (row.saturating_sub(r), (row + r).min(self.h - 1));
        let (c0, c1) = (col.saturating_sub(r), (col + r).min(self.w - 1));
        let bit = 1u16 << i;
        let walls = self.grid.walls();
        let mut revealed = false;
        let mut newly_known = 0;
        for rr in r0..=r1 {
            let base = rr * self.w;
            for idx in base + c0..=base + c1 {
                if self.team[idx] == CELL_UNKNOWN {
                    revealed = true;
                    if walls[idx] {
                        self.team[idx] = CELL_WALL;
                    } else {
                        self.team[idx] = CELL_FREE;
                        newly_known += self.target[idx] as u32;
                    }
                }
                if self.target[idx] {
                    self.seen_by[idx] |= bit;
                }
            }
        }
        self.known_targets += newly_known;
        revealed
    }

    fn reached_90(&self) -> bool {
        self.known_targets as u64 * 10 >= self.total_targets as u64 * 9
    }

    /// Applies one team step: moves in agent index order, then every agent
    /// scans (the first scan to reveal a cell gets the credit), then rewards.
    /// The per-agent rewards are in [`Env::rewards`] afterwards.
    pub fn step(&mut self, actions: &[Action]) -> Result<StepInfo> {
        if self.done {
            return Err(CommonError::EpisodeOver);
        }
        let k = self.cfg.agents;
        if actions.len() != k {
            return Err(CommonError::ActionCount {
                expected: k,
                got: actions.len(),
            });
        }
        self.steps += 1;
        for s in &mut self.still {
            *s += 1;
        }
        let walls = self.grid.walls();
        let mut moved = 0u32;
        for (i, &a) in actions.iter().enumerate() {
            let cell = self.cells[i];
            let (row, col) = (cell / self.w, cell % self.w);
            let next = match a {
                Action::Up if row > 0 => cell - self.w,
                Action::Down if row + 1 < self.h => cell + self.w,
                Action::Left if col > 0 => cell - 1,
                Action::Right if col + 1 < self.w => cell + 1,
                _ => continue, // off the grid
            };
            if walls[next] || self.occ[next] != 0 {
                continue; // blocked: the agent stays, the step counts
            }
            self.still[i] = 0;
            self.occ[cell] = 0;
            self.occ[next] = (i + 1) as u8;
            self.cells[i] = next;
            self.positions[i] = Pos::new(next / self.w, next % self.w);
            self.moves[i] += 1;
            moved += 1;
        }
        self.longest_still = self
            .still
            .iter()
            .copied()
            .fold(self.longest_still, u32::max);
        let rw = self.cfg.rewards;
        let shared = rw.step + rw.team_move * moved as f32 / k as f32;
        for i in 0..k {
            let revealed = self.scan(i);
            self.rewards[i] = shared + if revealed { rw.explore } else { 0.0 };
        }
        if self.steps_to_90.is_none() && self.reached_90() {
            self.steps_to_90 = Some(self.steps);
        }
        let terminated = self.known_targets == self.total_targets;
        if terminated {
            for r in &mut self.rewards {
                *r += rw.finish;
            }
        }
        let truncated = !terminated && self.steps >= self.cfg.max_steps;
        self.done = terminated || truncated;
        self.terminated = terminated;
        Ok(StepInfo {
            terminated,
            truncated,
        })
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    pub fn height(&self) -> usize {
        self.h
    }
    pub fn width(&self) -> usize {
        self.w
    }
    pub fn agents(&self) -> usize {
        self.cfg.agents
    }
    pub fn grid(&self) -> &Grid {
        &self.grid
    }
    pub fn region(&self) -> Option<&Region> {
        self.region.as_ref()
    }
    pub fn starts(&self) -> &[Pos] {
        &self.starts
    }
    /// The team map, one cell code per cell (see [`crate::obs`]).
    pub fn team_map(&self) -> &[u8] {
        &self.team
    }
    pub fn positions(&self) -> &[Pos] {
        &self.positions
    }
    /// Rewards of the last step, per agent.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    /// Cells each agent actually moved so far.
    pub fn moves(&self) -> &[u32] {
        &self.moves
    }
    pub fn steps(&self) -> u32 {
        self.steps
    }
    /// Moves that left their agent where it was (into a wall, off the grid
    /// or into a team-mate), summed over the team.
    pub fn blocked_moves(&self) -> u32 {
        self.steps * self.cfg.agents as u32 - self.moves.iter().sum::<u32>()
    }
    /// The longest run of team steps in which some agent did not move.
    pub fn longest_still(&self) -> u32 {
        self.longest_still
    }
    pub fn is_done(&self) -> bool {
        self.done
    }
    pub fn is_terminated(&self) -> bool {
        self.terminated
    }
    pub fn is_target(&self, index: usize) -> bool {
        self.target[index]
    }
    pub fn total_targets(&self) -> u32 {
        self.total_targets
    }
    pub fn known_targets(&self) -> u32 {
        self.known_targets
    }
    /// Target cells still unknown after the initial scan.
    pub fn initial_unknown_targets(&self) -> u32 {
        self.initial_unknown_targets
    }
    /// Share of target cells known (1.0 when there are none).
    pub fn coverage(&self) -> f64 {
        if self.total_targets == 0 {
            1.0
        } else {
            self.known_targets as f64 / self.total_targets as f64
        }
    }
    pub fn steps_to_90(&self) -> Option<u32> {
        self.steps_to_90
    }
    /// Share of target cells covered by the scans of two or more agents.
    pub fn overlap(&self) -> f64 {
        if self.total_targets == 0 {
            return 0.0;
        }
        let multi = self
            .seen_by
            .iter()
            .zip(&self.target)
            .filter(|(m, t)| **t && m.count_ones() >= 2)
            .count();
        multi as f64 / self.total_targets as f64
    }

    /// The compact form of the current team state (what crosses the wire).
    pub fn observation(&self) -> CompactObs<'_> {
        CompactObs {
            height: self.h,
            width: self.w,
            cells: &self.team,
            positions: &self.positions,
        }
    }

    /// The team's view in ASCII: `?` unknown, `#` known wall, `.` known free,
    /// digits for agents.
    pub fn team_ascii(&self) -> String {
        let mut out = String::with_capacity((self.w + 1) * self.h);
        for r in 0..self.h {
            for c in 0..self.w {
                let i = r * self.w + c;
                let ch = match self.occ[i] {
                    0 => match self.team[i] {
                        CELL_UNKNOWN => '?',
                        CELL_WALL => '#',
                        _ => '.',
                    },
                    a => agent_digit(a as usize - 1) as char,
                };
                out.push(ch);
            }
            out.push('\n');
        }
        out
    }
}

/// Uniformly random actions for every agent (the `random` policy's core).
pub fn random_actions(rng: &mut impl Rng, out: &mut [Action]) {
    for a in out {
        *a = Action::from_index(rng.random_range(0..Action::COUNT));
    }
}
