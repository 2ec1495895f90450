//! Rollouts on maps sampled to agree with the team map: the online
//! counterpart of the `rollout-goal` rule. `rollout-goal` tries each of an
//! agent's nearest candidates (and the base planner's own) by playing the
//! episode on from the decision on the *true* map, which no online method
//! has. Here each candidate is played on `S` maps drawn from a model of the
//! unknown cells instead, and the candidate with the fewest moves summed
//! over the `S` maps is taken: one step of rollout improvement over the
//! base planner (`tour` alone, `assignment`'s goals in teams) in
//! expectation over the model rather than on the map.
//!
//! The model is a bank of maps from the episode's own generator (its kind
//! and size; seeds from [`BANK_SEED`], a range no split draws from): at a
//! decision the `S` bank maps that disagree with the fewest cells the team
//! map knows are taken, and each has the known cells written over it (so a
//! sample agrees with everything the team has seen, and its unknown cells
//! are the bank map's), then its free cells are joined to the agents'
//! through unknown walls where the overlay cut them off (every free cell
//! of a generated map is reachable, so a sample's must be: without it a
//! sample holds fewer cells to explore than the map, and waiting looks
//! cheap). A nearest-neighbour posterior: crude, but it reads
//! nothing the team has not seen besides the generator, which every
//! learned policy is trained on too. So the rule measures how much of the
//! true-map rollout's gain survives when the lookahead may only use what a
//! student of the team map could know: the gain a student of `rollout-goal`
//! can learn at most, for this kind of lookahead.
//!
//! The rule reads the episode's map kind and size at `begin` (to build the
//! bank) and never its map; the test
//! `the_rule_reads_the_team_map_not_the_true_map` checks it.

use std::collections::VecDeque;
use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::bfs::{Bfs, UNREACHED};
use crate::env::{Env, EnvConfig};
use crate::error::Result;
use crate::goals::{DecisionView, GoalChooser, GoalConfig};
use crate::grid::Grid;
use crate::mapgen::{MapKind, generate};
use crate::obs::{CELL_FREE, CELL_UNKNOWN, CELL_WALL, CompactObs};
use crate::rollout::{
    AssignmentGoals, TourGoals, cheapest_by_rollouts, grid_of, rollout_moves, team_rollout_moves,
};

/// The first seed of the bank's maps (the training seeds are below 10^9,
/// the dev split from 10^9, the test split from 2 x 10^9).
pub const BANK_SEED: u64 = 3_000_000_000;
/// A rollout choice: the candidate taken, with the cost of each tried.
pub type Choice = (usize, Vec<(usize, u32)>);

/// Maps in a bank.
pub const BANK_SIZE: usize = 512;
/// Sampled maps per decision (`--planner-samples`): with 4 the choice
/// follows the samples' noise and loses to its own base (docs/goals.md,
/// dev split); with 16 it does not.
pub const DEFAULT_SAMPLES: usize = 16;
/// The most sampled maps per decision.
pub const MAX_SAMPLES: usize = 64;

/// Maps of one kind and size from the generator, as wall flags.
#[derive(Debug)]
pub struct MapBank {
    kind: MapKind,
    height: usize,
    width: usize,
    walls: Vec<Vec<bool>>,
}

impl MapBank {
    /// `size` maps of `kind`, `height` x `width`, from the seeds
    /// `BANK_SEED..BANK_SEED + size` (the generator's rng seeded as
    /// [`crate::env::Scenario::generate`] seeds it).
    pub fn new(kind: MapKind, height: usize, width: usize, size: usize) -> Result<Self> {
        let walls = (0..size as u64)
            .map(|i| {
                let mut rng = ChaCha8Rng::seed_from_u64(BANK_SEED + i);
                let grid = generate(kind, height, width, &mut rng)?;
                Ok((0..height * width).map(|c| grid.is_wall_at(c)).collect())
            })
            .collect::<Result<Vec<Vec<bool>>>>()?;
        Ok(Self {
            kind,
            height,
            width,
            walls,
        })
    }

    /// Whether the bank holds maps of this kind and size.
    pub fn fits(&self, kind: MapKind, height: usize, width: usize) -> bool {
        (self.kind, self.height, self.width) == (kind, height, width)
    }

    /// The maps of the bank (wall flags, row-major).
    pub fn maps(&self) -> &[Vec<bool>] {
        &self.walls
    }

    /// The free cells of `s` maps that agree with every cell the team map
    /// `obs` knows: the `s` bank maps with the fewest disagreements on the
    /// known cells (ties to the earlier map), each with the known cells
    /// written over it. Fewer when the bank is smaller; none when `obs` is
    /// not of the bank's size.
    pub fn samples(&self, obs: &CompactObs<'_>, s: usize) -> Vec<Vec<bool>> {
        if (obs.height, obs.width) != (self.height, self.width) {
            return Vec::new();
        }
        let mut scored: Vec<(usize, usize)> = self
            .walls
            .iter()
            .enumerate()
            .map(|(i, walls)| {
                let off = obs
                    .cells
                    .iter()
                    .zip(walls)
                    .filter(|&(&cell, &wall)| {
                        (cell == CELL_WALL && !wall) || (cell == CELL_FREE && wall)
                    })
                    .count();
                (off, i)
            })
            .collect();
        scored.sort_unstable();
        let sources: Vec<usize> = obs
            .positions
            .iter()
            .map(|p| p.row() * self.width + p.col())
            .collect();
        scored
            .iter()
            .take(s)
            .map(|&(_, i)| {
                let mut free: Vec<bool> = obs
                    .cells
                    .iter()
                    .zip(&self.walls[i])
                    .map(|(&cell, &wall)| match cell {
                        CELL_UNKNOWN => !wall,
                        c => c == CELL_FREE,
                    })
                    .collect();
                connect(&mut free, obs.cells, self.height, self.width, &sources);
                free
            })
            .collect()
    }
}

/// Makes every free cell of `free` reachable from the cells `sources`, as
/// every free cell of a generated map is (`mapgen`), where a map written
/// over with the team map's known cells need not be: repeatedly the
/// nearest free cell the agents cannot reach is joined to those they can by
/// the path through the fewest walls the team map does not know (a 0-1
/// BFS: free cells cost 0, unknown walls 1; known walls and the outer
/// border are never opened), those walls opened. Free cells no such path
/// reaches (sealed off by known walls) become walls where they are unknown.
fn connect(free: &mut [bool], known: &[u8], h: usize, w: usize, sources: &[usize]) {
    let n = h * w;
    let mut bfs = Bfs::new(n);
    let mut cost = vec![u32::MAX; n];
    let mut prev = vec![usize::MAX; n];
    let mut queue = VecDeque::new();
    let border = |c: usize| c / w == 0 || c / w == h - 1 || c.is_multiple_of(w) || c % w == w - 1;
    loop {
        bfs.run(h, w, sources, |c| free[c], |_, _| false);
        let reached = |c: usize| bfs.dist[c] != UNREACHED;
        if (0..n).all(|c| !free[c] || reached(c)) {
            return;
        }
        cost.fill(u32::MAX);
        queue.clear();
        for c in (0..n).filter(|&c| reached(c)) {
            cost[c] = 0;
            queue.push_back(c);
        }
        let mut hit = None;
        while let Some(c) = queue.pop_front() {
            if free[c] && !reached(c) {
                hit = Some(c);
                break;
            }
            let (r, col) = (c / w, c % w);
            let near = [
                (r > 0).then(|| c - w),
                (r + 1 < h).then(|| c + w),
                (col > 0).then(|| c - 1),
                (col + 1 < w).then(|| c + 1),
            ];
            for nb in near.into_iter().flatten() {
                let step = u32::from(!free[nb]);
                if step == 1 && (known[nb] != CELL_UNKNOWN || border(nb)) {
                    continue;
                }
                let next = cost[c] + step;
                if next < cost[nb] {
                    cost[nb] = next;
                    prev[nb] = c;
                    if step == 0 {
                        queue.push_front(nb);
                    } else {
                        queue.push_back(nb);
                    }
                }
            }
        }
        match hit {
            Some(mut c) => {
                while !reached(c) {
                    free[c] = true;
                    c = prev[c];
                }
            }
            None => {
                for c in 0..n {
                    if free[c] && !reached(c) && known[c] == CELL_UNKNOWN {
                        free[c] = false;
                    }
                }
                return;
            }
        }
    }
}

/// The `rollout-sampled` rule: at every decision the candidate whose
/// rollouts on `samples` maps from the bank ([`MapBank::samples`]) need the
/// fewest moves in all: a team of one plays [`rollout_moves`] (`tour` on
/// from its next decision), a team [`team_rollout_moves`] (team-mates on
/// their held goals, every later decision `assignment`'s goal). The base
/// (`tour`'s candidate alone, `assignment`'s in teams) is always tried and
/// wins ties. Online: it reads the team map, the episode's map kind and
/// size, and the generator.
#[derive(Debug)]
pub struct SampledRollout {
    goals: GoalConfig,
    samples: usize,
    bank: Option<Arc<MapBank>>,
    cfg: Option<EnvConfig>,
}

impl SampledRollout {
    /// The rule for the executor `goals` (the rollouts use the same one),
    /// `samples` maps per decision (at least 1).
    pub fn new(goals: GoalConfig, samples: usize) -> Self {
        Self {
            goals,
            samples: samples.clamp(1, MAX_SAMPLES),
            bank: None,
            cfg: None,
        }
    }

    /// The rule's choice in `view` with the cost of each candidate tried
    /// (moves summed over the sampled maps); `None` before `begin`.
    pub fn choice(&self, view: &DecisionView<'_>) -> Option<Result<Choice>> {
        let (bank, cfg) = (self.bank.as_ref()?, self.cfg.as_ref()?);
        let alone = view.obs.agents() == 1;
        let base = if alone {
            TourGoals::pick(view)
        } else {
            AssignmentGoals {
                cluster: self.goals.cluster,
            }
            .pick(view)
        };
        let grids: Vec<Grid> = match bank
            .samples(view.obs, self.samples)
            .iter()
            .map(|free| grid_of(free, view.obs.height, view.obs.width))
            .collect::<Result<_>>()
        {
            Ok(g) => g,
            Err(e) => return Some(Err(e)),
        };
        let goals = self.goals;
        Some(cheapest_by_rollouts(view.cands, base, |c| {
            grids.iter().try_fold(0u32, |sum, grid| {
                let m = if alone {
                    rollout_moves(cfg, grid.clone(), view.obs, goals, c)?
                } else {
                    team_rollout_moves(
                        cfg,
                        grid.clone(),
                        view.obs,
                        goals,
                        view.agent,
                        view.held,
                        c,
                    )?
                };
                Ok(sum.saturating_add(m))
            })
        }))
    }
}

impl GoalChooser for SampledRollout {
    fn choose(&mut self, view: &DecisionView<'_>) -> usize {
        match self.choice(view) {
            Some(Ok((k, _))) => k,
            // Before `begin`, or a sample the rollout refused: the base.
            _ if view.obs.agents() == 1 => TourGoals::pick(view).unwrap_or(0),
            _ => AssignmentGoals {
                cluster: self.goals.cluster,
            }
            .pick(view)
            .unwrap_or(0),
        }
    }

    fn begin(&mut self, env: &Env) {
        let cfg = env.config();
        let (h, w) = (env.height(), env.width());
        if !self
            .bank
            .as_ref()
            .is_some_and(|b| b.fits(cfg.map_kind, h, w))
        {
            // A size the generator refuses leaves the rule on its base.
            self.bank = MapBank::new(cfg.map_kind, h, w, BANK_SIZE)
                .ok()
                .map(Arc::new);
        }
        self.cfg = Some(cfg.clone());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Action, Scenario};
    use crate::goals::{GoalLevel, candidates};
    use crate::planning::{Plans, TieBreak};
    use crate::policy::TeamPolicy;

    fn goals() -> GoalConfig {
        GoalConfig {
            max_candidates: 32,
            cluster: 3,
            decide_every: 20,
            wait_behind: true,
            whole_episodes: false,
            patch: 0,
        }
    }

    /// The bank's maps are the generator's for the seeds from `BANK_SEED`
    /// (an independent draw of the same map through `Scenario::generate`),
    /// and a team map that knows one bank map in full samples that map
    /// first, unchanged; every sample agrees with every known cell.
    #[test]
    fn samples_agree_with_the_team_map_and_the_nearest_map_comes_first() {
        let cfg = EnvConfig {
            map_kind: MapKind::Office,
            ..EnvConfig::default()
        };
        let bank = MapBank::new(MapKind::Office, cfg.height, cfg.width, 16).unwrap();
        let seventh = Scenario::generate(&cfg, BANK_SEED + 7).unwrap().grid;
        let walls: Vec<bool> = (0..cfg.height * cfg.width)
            .map(|c| seventh.is_wall_at(c))
            .collect();
        assert_eq!(bank.maps()[7], walls);
        let full: Vec<u8> = walls
            .iter()
            .map(|&w| if w { CELL_WALL } else { CELL_FREE })
            .collect();
        let first = seventh.free_cells()[0];
        let positions = [crate::grid::Pos::new(first / cfg.width, first % cfg.width)];
        let obs = CompactObs {
            height: cfg.height,
            width: cfg.width,
            cells: &full,
            positions: &positions,
        };
        let s = bank.samples(&obs, 3);
        assert_eq!(s.len(), 3);
        let free: Vec<bool> = walls.iter().map(|w| !w).collect();
        assert_eq!(s[0], free, "the map known in full is its own nearest");
        // A real team state: each sample keeps every known cell.
        let env = Env::new(cfg.clone(), 11).unwrap();
        let o = env.observation();
        let start: Vec<usize> = o
            .positions
            .iter()
            .map(|p| p.row() * cfg.width + p.col())
            .collect();
        for m in bank.samples(&o, 5) {
            for (c, &cell) in o.cells.iter().enumerate() {
                if cell != CELL_UNKNOWN {
                    assert_eq!(m[c], cell == CELL_FREE, "cell {c}");
                }
            }
            // Every free cell is reachable from the agent (a BFS).
            let mut bfs = Bfs::new(m.len());
            bfs.run(cfg.height, cfg.width, &start, |c| m[c], |_, _| false);
            assert!((0..m.len()).all(|c| !m[c] || bfs.dist[c] != UNREACHED));
        }
    }

    /// A corridor `#.?????#` between known walls, the agent on (1, 1), a
    /// sample with walls at columns 2 and 4 (`#.#.#.#` on row 1): by hand,
    /// the nearest cut-off cell (1, 3) is one unknown wall away, then (1, 5)
    /// one more, so both walls open. With column 4 a known wall, (1, 5) is
    /// sealed off and becomes a wall; (1, 3) is still joined.
    #[test]
    fn cut_off_free_cells_are_joined_through_unknown_walls() {
        let (h, w) = (3, 7);
        let mut known = vec![CELL_WALL; h * w];
        known[w + 1] = CELL_FREE;
        for c in 2..6 {
            known[w + c] = CELL_UNKNOWN;
        }
        let row = |free: &[bool]| -> String {
            (0..w)
                .map(|c| if free[w + c] { '.' } else { '#' })
                .collect()
        };
        let sample = |known: &[u8]| {
            let mut free = vec![false; h * w];
            for c in [1, 3, 5] {
                free[w + c] = true;
            }
            if known[w + 4] == CELL_WALL {
                free[w + 4] = false;
            }
            free
        };
        let mut free = sample(&known);
        connect(&mut free, &known, h, w, &[w + 1]);
        assert_eq!(row(&free), "#.....#");
        assert!(
            (0..w).all(|c| !free[c] && !free[2 * w + c]),
            "rows 0 and 2 stay"
        );
        known[w + 4] = CELL_WALL;
        let mut free = sample(&known);
        connect(&mut free, &known, h, w, &[w + 1]);
        assert_eq!(row(&free), "#...###");
    }

    /// Two episodes with the same team map and different true maps (the
    /// second resumed on a sample of the first's team map) get the same
    /// choice: the rule never reads the map it plays on.
    #[test]
    fn the_rule_reads_the_team_map_not_the_true_map() {
        for (kind, agents) in [(MapKind::Maze, 1), (MapKind::Office, 2)] {
            let cfg = EnvConfig {
                map_kind: kind,
                agents,
                ..EnvConfig::default()
            };
            let real = Env::new(cfg.clone(), 5).unwrap();
            let obs = real.observation();
            let bank = MapBank::new(kind, cfg.height, cfg.width, 32).unwrap();
            let other = bank.samples(&obs, 32).pop().unwrap();
            assert_ne!(other, crate::oracle::true_free(&real), "a different map");
            let grid = grid_of(&other, cfg.height, cfg.width).unwrap();
            let fake = Env::resumed(cfg.clone(), grid, &obs).unwrap();
            let mut plans = Plans::default();
            plans.update(&obs);
            let held = vec![None; agents];
            let cands = candidates(&obs, &plans, 0, &held, 1, goals(), &mut Vec::new());
            assert!(!cands.is_empty());
            let view = DecisionView {
                obs: &obs,
                plans: &plans,
                agent: 0,
                cands: &cands,
                agents: &[],
                held: &held,
            };
            let mut a = SampledRollout::new(goals(), 2);
            let mut b = SampledRollout::new(goals(), 2);
            a.begin(&real);
            b.begin(&fake);
            let (ka, ca) = a.choice(&view).unwrap().unwrap();
            let (kb, cb) = b.choice(&view).unwrap().unwrap();
            assert_eq!((ka, &ca), (kb, &cb), "{kind} {agents}");
            // The choice is the cheapest tried.
            let least = ca.iter().map(|&(_, m)| m).min().unwrap();
            assert!(ca.contains(&(ka, least)), "{ca:?}");
        }
    }

    /// The rule finishes episodes alone and in a team (small maps).
    #[test]
    fn the_rule_finishes_episodes() {
        for (kind, agents) in [(MapKind::Maze, 1), (MapKind::Office, 3)] {
            let cfg = EnvConfig {
                map_kind: kind,
                agents,
                height: 12,
                width: 12,
                ..EnvConfig::default()
            };
            let mut env = Env::new(cfg, 3).unwrap();
            let mut rule = GoalLevel::new(SampledRollout::new(goals(), 2), goals(), 0)
                .with_tie(TieBreak::Gain);
            rule.begin(&env);
            let mut actions = vec![Action::Up; agents];
            while !env.is_done() {
                rule.act(env.observation(), &mut actions);
                env.step(&actions).unwrap();
            }
            assert!(env.coverage() >= 1.0 - 1e-9, "{kind} {agents}");
        }
    }
}
