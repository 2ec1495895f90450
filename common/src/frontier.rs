//! Classical baselines that see only the team map (exactly what the learned
//! agents see): nearest-frontier exploration (Yamauchi 1997), coordinated
//! frontier assignment (Burgard et al. 2005, paper eq. 9) and a uniformly
//! random policy. Both frontier methods re-plan every step on BFS paths
//! through known free cells.

use std::fmt;
use std::str::FromStr;

use rand::SeedableRng;
use rand::seq::IndexedRandom;
use rand_chacha::ChaCha8Rng;

use crate::bfs::{Bfs, UNREACHED};
use crate::env::{Action, random_actions};
use crate::error::CommonError;
use crate::obs::{CELL_FREE, CompactObs};

/// A policy for a whole team: one action per agent from the compact team view.
pub trait TeamPolicy: Send {
    /// Fills `actions` (one per agent) for the team state `obs`.
    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]);
}

/// The built-in policies of `learner eval`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Baseline {
    Coordinated,
    Nearest,
    Random,
}

impl Baseline {
    pub const ALL: [Baseline; 3] = [Baseline::Coordinated, Baseline::Nearest, Baseline::Random];
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Coordinated => "coordinated",
            Baseline::Nearest => "nearest",
            Baseline::Random => "random",
        }
    }
    /// A fresh policy; `seed` drives the random choices (the random policy,
    /// and the frontier methods' moves when they have no frontier to go to).
    pub fn build(self, seed: u64) -> Box<dyn TeamPolicy> {
        match self {
            Baseline::Coordinated => {
                Box::new(Frontier::coordinated(seed, CoordinatedConfig::default()))
            }
            Baseline::Nearest => Box::new(Frontier::nearest(seed)),
            Baseline::Random => Box::new(RandomPolicy::new(seed)),
        }
    }
}

impl fmt::Display for Baseline {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Baseline {
    type Err = CommonError;
    fn from_str(s: &str) -> Result<Self, CommonError> {
        Baseline::ALL
            .into_iter()
            .find(|b| b.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| CommonError::PolicyName(s.to_string()))
    }
}

/// Uniformly random actions.
#[derive(Debug)]
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl TeamPolicy for RandomPolicy {
    fn act(&mut self, _obs: CompactObs<'_>, actions: &mut [Action]) {
        random_actions(&mut self.rng, actions);
    }
}

/// Parameters of the coordinated assignment (paper eq. 9).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoordinatedConfig {
    /// Weight of the path cost V against the utility U (U starts at 1).
    pub beta: f64,
    /// After a target is assigned, targets within this Chebyshev distance of
    /// it lose one unit of utility (they will be seen on the way).
    pub discount_range: usize,
}

impl Default for CoordinatedConfig {
    fn default() -> Self {
        Self {
            // Chosen by a sweep over beta in {0.02 .. 1} and ranges 1 to 6 on
            // seeds disjoint from the tests' (README, "Frontier baselines").
            beta: 0.05,
            discount_range: 2,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    Nearest,
    Coordinated(CoordinatedConfig),
}

/// The two frontier methods, sharing their planning buffers.
#[derive(Debug)]
pub struct Frontier {
    mode: Mode,
    rng: ChaCha8Rng,
    bfs: Bfs,
    /// Per agent: BFS distances from the agent's cell.
    dists: Vec<Vec<u32>>,
    frontier: Vec<usize>,
    utility: Vec<f64>,
}

impl Frontier {
    pub fn nearest(seed: u64) -> Self {
        Self::with_mode(Mode::Nearest, seed)
    }
    pub fn coordinated(seed: u64, cfg: CoordinatedConfig) -> Self {
        Self::with_mode(Mode::Coordinated(cfg), seed)
    }
    fn with_mode(mode: Mode, seed: u64) -> Self {
        Self {
            mode,
            rng: ChaCha8Rng::seed_from_u64(seed),
            bfs: Bfs::default(),
            dists: Vec::new(),
            frontier: Vec::new(),
            utility: Vec::new(),
        }
    }

    /// Distances from agent `i` through known free cells, other agents
    /// treated as obstacles unless `through_agents`.
    fn plan_from(&mut self, obs: &CompactObs<'_>, i: usize, through_agents: bool) {
        let w = obs.width;
        let cells = obs.cells;
        let occupied: Vec<usize> = obs
            .positions
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, p)| p.row() * w + p.col())
            .collect();
        let start = obs.positions[i].row() * w + obs.positions[i].col();
        self.bfs.run(
            obs.height,
            w,
            &[start],
            |c| cells[c] == CELL_FREE && (through_agents || !occupied.contains(&c)),
            |_, _| false,
        );
        self.dists[i].clone_from(&self.bfs.dist);
    }

    fn reaches_frontier(&self, i: usize) -> bool {
        self.frontier.iter().any(|&f| self.dists[i][f] != UNREACHED)
    }
}

/// The first move of a shortest path from the distance field's source to
/// `target` (walking back along strictly decreasing distances).
fn first_move(dist: &[u32], h: usize, w: usize, target: usize) -> Option<Action> {
    let mut cell = target;
    if dist[cell] == 0 || dist[cell] == UNREACHED {
        return None;
    }
    while dist[cell] > 1 {
        let d = dist[cell];
        let (r, c) = (cell / w, cell % w);
        let prev = [
            (r > 0).then(|| cell - w),
            (r + 1 < h).then(|| cell + w),
            (c > 0).then(|| cell - 1),
            (c + 1 < w).then(|| cell + 1),
        ]
        .into_iter()
        .flatten()
        .find(|&n| dist[n] == d - 1)?;
        cell = prev;
    }
    // `cell` is at distance 1: next to the source.
    let (r, c) = (cell / w, cell % w);
    let (r, c) = (r as isize, c as isize);
    Action::ALL.into_iter().find(|a| {
        let (dr, dc) = a.delta();
        let (sr, sc) = (r - dr, c - dc);
        sr >= 0
            && sc >= 0
            && (sr as usize) < h
            && (sc as usize) < w
            && dist[sr as usize * w + sc as usize] == 0
    })
}

impl TeamPolicy for Frontier {
    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        let (h, w) = (obs.height, obs.width);
        let k = obs.agents();
        self.dists.resize_with(k, Vec::new);
        self.frontier.clear();
        self.frontier
            .extend((0..h * w).filter(|&c| obs.is_frontier(c)));
        for i in 0..k {
            self.plan_from(&obs, i, false);
            if !self.reaches_frontier(i) {
                // Boxed in by team-mates: plan through them and wait behind.
                self.plan_from(&obs, i, true);
            }
        }
        let mut goals: Vec<Option<usize>> = vec![None; k];
        match self.mode {
            Mode::Nearest => {
                for (i, goal) in goals.iter_mut().enumerate() {
                    let d = &self.dists[i];
                    *goal = self
                        .frontier
                        .iter()
                        .copied()
                        .filter(|&f| d[f] != UNREACHED)
                        .min_by_key(|&f| d[f]);
                }
            }
            Mode::Coordinated(cfg) => {
                self.utility.clear();
                self.utility.resize(self.frontier.len(), 1.0);
                for _ in 0..k {
                    let mut best: Option<(f64, usize, usize)> = None;
                    for (i, goal) in goals.iter().enumerate() {
                        if goal.is_some() {
                            continue;
                        }
                        for (t, &f) in self.frontier.iter().enumerate() {
                            let d = self.dists[i][f];
                            if d == UNREACHED {
                                continue;
                            }
                            let score = self.utility[t] - cfg.beta * d as f64;
                            if best.is_none_or(|(s, _, _)| score > s) {
                                best = Some((score, i, t));
                            }
                        }
                    }
                    let Some((_, i, t)) = best else { break };
                    let target = self.frontier[t];
                    goals[i] = Some(target);
                    let (tr, tc) = (target / w, target % w);
                    for (u, &f) in self.utility.iter_mut().zip(&self.frontier) {
                        let (fr, fc) = (f / w, f % w);
                        if fr.abs_diff(tr).max(fc.abs_diff(tc)) <= cfg.discount_range {
                            *u -= 1.0;
                        }
                    }
                }
            }
        }
        for (i, action) in actions.iter_mut().enumerate() {
            *action = match goals[i].and_then(|g| first_move(&self.dists[i], h, w, g)) {
                Some(a) => a,
                None => self.idle_move(&obs, i),
            };
        }
    }
}

impl Frontier {
    /// A random move onto a known free neighbour (or any move if none).
    fn idle_move(&mut self, obs: &CompactObs<'_>, i: usize) -> Action {
        let (h, w) = (obs.height as isize, obs.width as isize);
        let p = obs.positions[i];
        let (r, c) = (p.row() as isize, p.col() as isize);
        let open: Vec<Action> = Action::ALL
            .into_iter()
            .filter(|a| {
                let (dr, dc) = a.delta();
                let (nr, nc) = (r + dr, c + dc);
                nr >= 0
                    && nc >= 0
                    && nr < h
                    && nc < w
                    && obs.cells[(nr * w + nc) as usize] == CELL_FREE
            })
            .collect();
        *open.choose(&mut self.rng).unwrap_or(&Action::Up)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::run_episode;
    use crate::grid::Pos;
    use crate::mapgen::MapKind;
    use crate::obs::{CELL_UNKNOWN, CELL_WALL};
    use crate::{EnvConfig, Stage};

    /// A team map from ASCII: `#` known wall, `.` known free, `?` unknown,
    /// digits agents on known free cells.
    fn team_view(text: &str) -> (usize, usize, Vec<u8>, Vec<Pos>) {
        let rows: Vec<&str> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .collect();
        let (h, w) = (rows.len(), rows[0].len());
        let mut cells = Vec::new();
        let mut agents = vec![];
        for (r, row) in rows.iter().enumerate() {
            for (c, ch) in row.bytes().enumerate() {
                cells.push(match ch {
                    b'#' => CELL_WALL,
                    b'?' => CELL_UNKNOWN,
                    _ => CELL_FREE,
                });
                if ch.is_ascii_digit() {
                    agents.push(((ch - b'0') as usize, Pos::new(r, c)));
                }
            }
        }
        agents.sort();
        (h, w, cells, agents.into_iter().map(|(_, p)| p).collect())
    }

    fn act(policy: &mut dyn TeamPolicy, text: &str) -> Vec<Action> {
        let (h, w, cells, positions) = team_view(text);
        let obs = CompactObs {
            height: h,
            width: w,
            cells: &cells,
            positions: &positions,
        };
        let mut actions = vec![Action::Up; positions.len()];
        policy.act(obs, &mut actions);
        actions
    }

    const TWO_FRONTIERS: &str = "
        ############
        #?........?#
        #?.0......?#
        #?.1......?#
        #?........?#
        ############";

    #[test]
    fn nearest_sends_both_agents_to_the_closest_frontier() {
        // Both agents are 1 step from the left frontier (column 2) and 6 from
        // the right one (column 9).
        assert_eq!(
            act(&mut Frontier::nearest(0), TWO_FRONTIERS),
            vec![Action::Left, Action::Left]
        );
    }

    #[test]
    fn coordinated_splits_the_team() {
        // Agent 0 takes the left frontier (score 1 - 0.05 * 1); every left
        // frontier cell lies within 2 of it and drops to utility 0, so agent 1
        // scores 0 - 0.05 on the left and 1 - 0.05 * 6 = 0.7 on the right.
        let mut p = Frontier::coordinated(0, CoordinatedConfig::default());
        assert_eq!(
            act(&mut p, TWO_FRONTIERS),
            vec![Action::Left, Action::Right]
        );
    }

    #[test]
    fn paths_go_around_walls() {
        // The only way to the unknown cell is down, along column 1, and right.
        let text = "
            #######
            #0#?..#
            #.#####
            #.....#
            #######";
        assert_eq!(act(&mut Frontier::nearest(0), text), vec![Action::Down]);
        // Unknown at the top-right: the frontier is (1, 4), reached via row 3.
        let text = "
            #######
            #0#..?#
            #.#.###
            #.....#
            #######";
        assert_eq!(act(&mut Frontier::nearest(0), text), vec![Action::Down]);
    }

    #[test]
    fn an_agent_in_the_way_is_walked_around_when_possible() {
        // Agent 1 blocks the direct way right; the detour through row 2 is
        // taken instead of bumping into it.
        let text = "
            ########
            #01...?#
            #.....?#
            ########";
        let a = act(&mut Frontier::nearest(0), text);
        assert_eq!(a[0], Action::Down, "{a:?}");
        assert_eq!(a[1], Action::Right);
    }

    #[test]
    fn first_move_walks_back_along_the_distance_field() {
        // 1 x 4 corridor as a 3 x 6 grid: distances 0 1 2 3 from column 1.
        let mut dist = vec![UNREACHED; 18];
        for (i, c) in (7..11).enumerate() {
            dist[c] = i as u32;
        }
        assert_eq!(first_move(&dist, 3, 6, 10), Some(Action::Right));
        assert_eq!(first_move(&dist, 3, 6, 7), None, "already there");
        assert_eq!(first_move(&dist, 3, 6, 0), None, "unreachable");
    }

    #[test]
    fn names_parse() {
        assert_eq!(
            "Coordinated".parse::<Baseline>().unwrap(),
            Baseline::Coordinated
        );
        let e = "greedy".parse::<Baseline>().unwrap_err().to_string();
        assert!(e.contains("greedy") && e.contains("coordinated"), "{e}");
    }

    /// The 100-seed sweep of the issue: every episode finishes on both map
    /// kinds for 1 to 4 agents, and coordination never loses on average.
    #[test]
    fn baselines_finish_every_episode_and_coordination_pays() {
        for kind in MapKind::ALL {
            for agents in 1..=4 {
                let cfg = EnvConfig {
                    map_kind: kind,
                    agents,
                    ..EnvConfig::default()
                };
                let mut amd = [0.0f64; 2];
                for (slot, b) in [Baseline::Coordinated, Baseline::Nearest]
                    .into_iter()
                    .enumerate()
                {
                    for seed in 0..100 {
                        let mut p = b.build(seed);
                        let rec = run_episode(&cfg, seed, b.name(), p.as_mut()).unwrap();
                        assert!(
                            rec.metrics.success,
                            "{b} {kind} {agents} agents seed {seed} did not finish"
                        );
                        assert!(rec.metrics.amd >= rec.metrics.lower_bound_amd);
                        assert!(rec.metrics.team_steps >= rec.metrics.lower_bound_steps);
                        amd[slot] += rec.metrics.amd / 100.0;
                    }
                }
                if agents >= 2 {
                    assert!(
                        amd[0] <= amd[1],
                        "{kind}, {agents} agents: coordinated {:.1} > nearest {:.1}",
                        amd[0],
                        amd[1]
                    );
                } else {
                    assert_eq!(amd[0], amd[1], "one agent: both methods coincide");
                }
            }
        }
    }

    #[test]
    fn baselines_finish_curriculum_stages_and_large_teams() {
        for stage in 1..=3 {
            for seed in 0..20 {
                let cfg = EnvConfig {
                    map_kind: if seed % 2 == 0 {
                        MapKind::Office
                    } else {
                        MapKind::Maze
                    },
                    agents: 1 + (seed as usize % 4),
                    stage: Stage::new(stage).unwrap(),
                    ..EnvConfig::default()
                };
                let mut p = Baseline::Coordinated.build(seed);
                assert!(
                    run_episode(&cfg, seed, "c", p.as_mut())
                        .unwrap()
                        .metrics
                        .success
                );
            }
        }
        for seed in 0..10 {
            let cfg = EnvConfig {
                height: 32,
                width: 32,
                agents: 8,
                ..EnvConfig::default()
            };
            let mut p = Baseline::Coordinated.build(seed);
            assert!(
                run_episode(&cfg, seed, "c", p.as_mut())
                    .unwrap()
                    .metrics
                    .success
            );
        }
    }
}
