//! The stronger online planners of Table I's classical side (DESIGN.md
//! section 9), on the team map only and under the same rules as every
//! other policy ([`crate::planning`]):
//!
//! * [`MinPos`]: Bautin, Simonin and Charpillet 2012. Every agent goes to
//!   the frontier cell where the fewest team-mates are closer than it, then
//!   the nearest of those, then the first in cell order.
//! * [`Utility`]: cost-utility with information gain (Burgard et al. 2005,
//!   Simmons et al. 2000). The utility of a frontier cell is the number of
//!   unknown cells its scan would reveal that no team-mate's target claims;
//!   agents are assigned one at a time to the pair with the best
//!   `utility - beta * path length`, and each assignment claims the unknown
//!   cells within `range` of its target.
//! * [`Assignment`]: frontier clusters (4-connected components of frontier
//!   cells, split into pieces of at most `cluster` cells) assigned to agents
//!   by a minimum-cost assignment ([`crate::hungarian`]) of path lengths
//!   (less `beta` times the cluster's information gain, 0 by default: on
//!   the development seeds every beta > 0 was worse), with goal commitment: an agent keeps its cluster until it stands on one
//!   of its cells, none of them is a frontier cell any more, or it can reach
//!   none of them. Then the team is re-assigned: the Hungarian method over
//!   every agent and every cluster (re-assigning only the freed agent among
//!   the clusters nobody holds was 0.3-1.5 moves worse on the development
//!   seeds, docs/planners.md). Agents left over when there are more agents
//!   than clusters (or with only unreachable ones) wait until the next
//!   re-assignment ([`Leftover::Wait`], the idle rule; [`Leftover::Share`]:
//!   they share the cheapest cluster they can reach); an agent that can
//!   reach none is idle.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::bfs::UNREACHED;
use crate::env::{Action, Env};
use crate::error::CommonError;
use crate::hungarian;
use crate::obs::{CELL_UNKNOWN, CompactObs};
use crate::planning::{Plans, TieBreak, chebyshev, count_window, walk};
use crate::policy::TeamPolicy;

/// MinPos (Bautin et al. 2012).
#[derive(Debug)]
pub struct MinPos {
    plans: Plans,
    rng: ChaCha8Rng,
    tie: TieBreak,
    scan_range: usize,
}

impl MinPos {
    pub fn new(seed: u64, tie: TieBreak) -> Self {
        Self {
            plans: Plans::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            tie,
            scan_range: 1,
        }
    }
}

impl TeamPolicy for MinPos {
    fn begin(&mut self, env: &Env) {
        self.scan_range = env.config().scan_range;
    }

    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        self.plans.update(&obs);
        let k = obs.agents();
        let p = &self.plans;
        let goals: Vec<Option<Vec<usize>>> = (0..k)
            .map(|i| {
                let mut best: Option<((usize, u32, usize), usize)> = None;
                for &f in &p.frontier {
                    let d = p.dist(i, f);
                    if d == UNREACHED {
                        continue;
                    }
                    let rank = (0..k).filter(|&j| j != i && p.dist(j, f) < d).count();
                    let key = (rank, d, f);
                    if best.is_none_or(|(b, _)| key < b) {
                        best = Some((key, f));
                    }
                }
                best.map(|(_, f)| vec![f])
            })
            .collect();
        walk(
            &mut self.plans,
            &obs,
            &goals,
            self.tie,
            self.scan_range,
            &mut self.rng,
            actions,
        );
    }
}

/// Parameters of [`Utility`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UtilityConfig {
    /// Weight of the path length against the information gain (cells).
    pub beta: f64,
    /// An assigned target claims the unknown cells within this Chebyshev
    /// distance of it: they no longer count in team-mates' utilities.
    pub range: usize,
    pub tie: TieBreak,
}

impl Default for UtilityConfig {
    fn default() -> Self {
        // Chosen on the development seeds (docs/planners.md, "Defaults").
        Self {
            beta: 2.0,
            range: 3,
            tie: TieBreak::Gain,
        }
    }
}

/// Cost-utility with information gain (Burgard et al. 2005 / Simmons et al.
/// 2000).
#[derive(Debug)]
pub struct Utility {
    cfg: UtilityConfig,
    plans: Plans,
    rng: ChaCha8Rng,
    scan_range: usize,
    claimed: Vec<bool>,
}

impl Utility {
    pub fn new(seed: u64, cfg: UtilityConfig) -> Self {
        Self {
            cfg,
            plans: Plans::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            scan_range: 1,
            claimed: Vec::new(),
        }
    }

    /// Unknown cells within the scan range of `cell` that no assigned
    /// target claims.
    fn utility(&self, obs: &CompactObs<'_>, cell: usize) -> f64 {
        count_window(obs, cell, self.scan_range, |c| {
            obs.cells[c] == CELL_UNKNOWN && !self.claimed[c]
        }) as f64
    }
}

impl TeamPolicy for Utility {
    fn begin(&mut self, env: &Env) {
        self.scan_range = env.config().scan_range;
    }

    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        self.plans.update(&obs);
        let (h, w) = (obs.height, obs.width);
        let k = obs.agents();
        self.claimed.clear();
        self.claimed.resize(h * w, false);
        let mut goals: Vec<Option<Vec<usize>>> = vec![None; k];
        let mut utility: Vec<f64> = self
            .plans
            .frontier
            .iter()
            .map(|&f| self.utility(&obs, f))
            .collect();
        for _ in 0..k {
            let mut best: Option<(f64, usize, usize)> = None;
            for (i, goal) in goals.iter().enumerate() {
                if goal.is_some() {
                    continue;
                }
                for (t, &f) in self.plans.frontier.iter().enumerate() {
                    let d = self.plans.dist(i, f);
                    if d == UNREACHED {
                        continue;
                    }
                    let score = utility[t] - self.cfg.beta * d as f64;
                    if best.is_none_or(|(s, _, _)| score > s) {
                        best = Some((score, i, f));
                    }
                }
            }
            let Some((_, i, target)) = best else { break };
            goals[i] = Some(vec![target]);
            let (tr, tc) = (target / w, target % w);
            let rg = self.cfg.range;
            for rr in tr.saturating_sub(rg)..=(tr + rg).min(h - 1) {
                for cc in tc.saturating_sub(rg)..=(tc + rg).min(w - 1) {
                    self.claimed[rr * w + cc] = true;
                }
            }
            // Only frontier cells whose scan window meets the claimed square
            // change.
            let reach = rg + self.scan_range;
            for (t, &f) in self.plans.frontier.iter().enumerate() {
                if chebyshev(w, f, target) <= reach {
                    utility[t] = self.utility(&obs, f);
                }
            }
        }
        walk(
            &mut self.plans,
            &obs,
            &goals,
            self.cfg.tie,
            self.scan_range,
            &mut self.rng,
            actions,
        );
    }
}

/// Parameters of [`Assignment`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AssignmentConfig {
    /// Largest cluster, in frontier cells (S).
    pub cluster: usize,
    /// Weight of a cluster's information gain against the path length: the
    /// cost of sending an agent to a cluster is `path length - beta * gain`,
    /// the gain being the unknown cells within the scan range of any of its
    /// cells (Burgard et al. 2005's cost-utility trade-off, on clusters).
    /// 0: path lengths alone.
    pub beta: f64,
    pub tie: TieBreak,
    /// What an agent does that the minimum-cost assignment leaves without a
    /// cluster of its own (more agents than reachable clusters).
    pub leftover: Leftover,
}

/// The rule for the agents a minimum-cost assignment leaves over (more
/// agents than clusters they can reach).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Leftover {
    /// Share the cheapest cluster it can reach with whoever holds it.
    Share,
    /// Wait until the next re-assignment: the idle rule
    /// ([`crate::planning::idle_move`]; a move into a known wall costs a
    /// step and no move).
    #[default]
    Wait,
}

impl std::fmt::Display for Leftover {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Leftover::Share => "share",
            Leftover::Wait => "wait",
        })
    }
}

impl std::str::FromStr for Leftover {
    type Err = CommonError;
    fn from_str(s: &str) -> Result<Self, CommonError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "share" => Ok(Leftover::Share),
            "wait" => Ok(Leftover::Wait),
            _ => Err(CommonError::Leftover(s.to_string())),
        }
    }
}

impl Default for AssignmentConfig {
    fn default() -> Self {
        // Chosen on the development seeds (docs/planners.md, "Defaults").
        Self {
            cluster: 8,
            beta: 0.0,
            // The gain move only where it reveals more than the order move
            // (`gain+1`): -0.97 +- 0.69 moves against `gain` over the
            // multi-agent dev episodes.
            tie: TieBreak::GainOver(1),
            // Waiting: -3.8 moves per agent against sharing over the
            // multi-agent dev episodes, team steps within a move.
            leftover: Leftover::Wait,
        }
    }
}

/// Unknown cells within Chebyshev distance `r` of any cell of `cluster`
/// (each counted once): what scanning the whole cluster would reveal.
/// `seen` is a per-cell scratch buffer, left all false.
pub fn cluster_gain(
    obs: &CompactObs<'_>,
    cluster: &[usize],
    r: usize,
    seen: &mut Vec<bool>,
) -> u32 {
    let (h, w) = (obs.height, obs.width);
    seen.resize(h * w, false);
    let mut touched = Vec::new();
    for &cell in cluster {
        let (row, col) = (cell / w, cell % w);
        for rr in row.saturating_sub(r)..=(row + r).min(h - 1) {
            for cc in col.saturating_sub(r)..=(col + r).min(w - 1) {
                let c = rr * w + cc;
                if !seen[c] && obs.cells[c] == CELL_UNKNOWN {
                    seen[c] = true;
                    touched.push(c);
                }
            }
        }
    }
    for &c in &touched {
        seen[c] = false;
    }
    touched.len() as u32
}

/// Minimum-cost assignment of agents to frontier clusters with goal
/// commitment.
#[derive(Debug)]
pub struct Assignment {
    cfg: AssignmentConfig,
    plans: Plans,
    rng: ChaCha8Rng,
    scan_range: usize,
    /// Per agent: the cells of its committed cluster.
    goals: Vec<Option<Vec<usize>>>,
    /// Per agent: left over by the last assignment and waiting
    /// ([`Leftover::Wait`]).
    parked: Vec<bool>,
    cluster_of: Vec<usize>,
    seen: Vec<bool>,
}

/// The cluster (an index into `clusters`) the `assignment` planner gives
/// each agent of `agents` when it re-assigns them: a minimum-cost
/// assignment of agents to clusters (Hungarian method) on the path length to
/// each cluster's nearest cell, less `bonus(agent, cluster index)` (see
/// [`AssignmentConfig::beta`]; `&|_, _| 0.0`: path lengths alone); an agent left over (more
/// agents than clusters) or assigned only unreachable clusters takes its
/// cheapest reachable one, shared with whoever holds it; `None` when it
/// reaches none. `cells` is the grid's cell count.
pub fn assign_clusters(
    plans: &Plans,
    agents: &[usize],
    clusters: &[Vec<usize>],
    bonus: &dyn Fn(usize, usize) -> f64,
    cells: usize,
) -> Vec<Option<usize>> {
    assign_distinct(plans, agents, clusters, bonus, cells)
        .into_iter()
        .zip(agents)
        .map(|(pick, &i)| pick.or_else(|| cheapest_cluster(plans, i, clusters, bonus)))
        .collect()
}

/// Path length from agent `i` to the nearest cell of `cluster`.
fn cost_to(plans: &Plans, i: usize, cluster: &[usize]) -> u32 {
    cluster
        .iter()
        .map(|&x| plans.dist(i, x))
        .min()
        .unwrap_or(UNREACHED)
}

/// The cheapest cluster agent `i` can reach (path length less bonus; equal
/// costs: the first), if any.
fn cheapest_cluster(
    plans: &Plans,
    i: usize,
    clusters: &[Vec<usize>],
    bonus: &dyn Fn(usize, usize) -> f64,
) -> Option<usize> {
    clusters
        .iter()
        .enumerate()
        .filter_map(|(ci, c)| {
            let d = cost_to(plans, i, c);
            (d != UNREACHED).then(|| (d as f64 - bonus(i, ci), ci))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
        .map(|(_, ci)| ci)
}

/// The minimum-cost assignment of [`assign_clusters`] alone: each agent's
/// own reachable cluster, `None` for the agents it leaves over (more agents
/// than clusters) or gives only an unreachable one.
pub fn assign_distinct(
    plans: &Plans,
    agents: &[usize],
    clusters: &[Vec<usize>],
    bonus: &dyn Fn(usize, usize) -> f64,
    cells: usize,
) -> Vec<Option<usize>> {
    // Reachable pairs: (path length, bonus); unreachable: `None`.
    let pairs: Vec<Option<(f64, f64)>> = agents
        .iter()
        .flat_map(|&i| {
            clusters.iter().enumerate().map(move |(ci, c)| {
                let d = cost_to(plans, i, c);
                (d != UNREACHED).then(|| (d as f64, bonus(i, ci)))
            })
        })
        .collect();
    // An unreachable pair costs more than any assignment of reachable ones
    // (each path is shorter than the cell count, each bonus at most `top`),
    // so it is taken only where nothing else is left.
    let top = pairs.iter().flatten().fold(0.0f64, |m, p| m.max(p.1.abs()));
    let far = (cells as f64 + 2.0 * top) * (agents.len() + 1) as f64;
    let cost: Vec<f64> = pairs
        .iter()
        .map(|p| p.map_or(far, |(d, b)| d - b))
        .collect();
    let picks = hungarian::assign_any(&cost, agents.len(), clusters.len());
    agents
        .iter()
        .enumerate()
        .map(|(row, &i)| picks[row].filter(|&c| cost_to(plans, i, &clusters[c]) != UNREACHED))
        .collect()
}

/// Goal commitment, as `assignment` and `tour` keep their goals: agent `i`
/// keeps `goals[i]` while it does not stand on one of its cells, some of its
/// cells are still frontier cells (the others are dropped from it) and it
/// can reach one of them; otherwise the goal becomes `None`. Returns whether
/// every agent kept one (no event).
pub(crate) fn keep_committed(
    plans: &Plans,
    obs: &CompactObs<'_>,
    goals: &mut [Option<Vec<usize>>],
) -> bool {
    for (i, goal) in goals.iter_mut().enumerate() {
        let here = Plans::cell_of(obs, i);
        let keep = goal.as_mut().is_some_and(|g| {
            // Reached: standing on a cell of it (the agent's scan has just
            // made that cell known on all sides, so test this before
            // dropping the cells that are no longer frontier).
            if g.contains(&here) {
                return false;
            }
            g.retain(|&c| obs.is_frontier(c));
            !g.is_empty() && g.iter().any(|&c| plans.dist(i, c) != UNREACHED)
        });
        if !keep {
            *goal = None;
        }
    }
    goals.iter().all(Option::is_some)
}

/// Frontier clusters: the 4-connected components of `frontier` (sorted
/// cells), each split in BFS order from its first cell into pieces of at
/// most `max` cells. `scratch` is a per-cell buffer.
pub fn frontier_clusters(
    frontier: &[usize],
    h: usize,
    w: usize,
    max: usize,
    scratch: &mut Vec<usize>,
) -> Vec<Vec<usize>> {
    const NONE: usize = usize::MAX;
    const FRONTIER: usize = usize::MAX - 1;
    scratch.clear();
    scratch.resize(h * w, NONE);
    for &f in frontier {
        scratch[f] = FRONTIER;
    }
    let max = max.max(1);
    let mut clusters = Vec::new();
    let mut queue = Vec::new();
    for &f in frontier {
        if scratch[f] != FRONTIER {
            continue;
        }
        queue.clear();
        queue.push(f);
        scratch[f] = 0;
        let mut head = 0;
        while head < queue.len() {
            let c = queue[head];
            head += 1;
            for a in Action::ALL {
                if let Some(n) = crate::planning::neighbour(h, w, c, a)
                    && scratch[n] == FRONTIER
                {
                    scratch[n] = 0;
                    queue.push(n);
                }
            }
        }
        for piece in queue.chunks(max) {
            clusters.push(piece.to_vec());
        }
    }
    clusters
}

impl Assignment {
    pub fn new(seed: u64, cfg: AssignmentConfig) -> Self {
        Self {
            cfg,
            plans: Plans::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            scan_range: 1,
            goals: Vec::new(),
            parked: Vec::new(),
            cluster_of: Vec::new(),
            seen: Vec::new(),
        }
    }
}

impl TeamPolicy for Assignment {
    fn begin(&mut self, env: &Env) {
        self.scan_range = env.config().scan_range;
        self.goals.clear();
        self.parked.clear();
    }

    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        self.plans.update(&obs);
        let (h, w) = (obs.height, obs.width);
        let k = obs.agents();
        self.goals.resize(k, None);
        self.parked.resize(k, false);
        // An event (some agent needs a goal) re-optimises the whole team:
        // every agent is re-assigned, so the assignment stays a minimum-cost
        // one over all agents; between events every goal is kept (and a
        // waiting agent waits).
        keep_committed(&self.plans, &obs, &mut self.goals);
        let event = (0..k).any(|i| self.goals[i].is_none() && !self.parked[i]);
        if event {
            for g in &mut self.goals {
                *g = None;
            }
            self.parked.fill(false);
            let clusters = frontier_clusters(
                &self.plans.frontier,
                h,
                w,
                self.cfg.cluster,
                &mut self.cluster_of,
            );
            let gain: Vec<f64> = if self.cfg.beta > 0.0 {
                clusters
                    .iter()
                    .map(|c| {
                        self.cfg.beta
                            * cluster_gain(&obs, c, self.scan_range, &mut self.seen) as f64
                    })
                    .collect()
            } else {
                vec![0.0; clusters.len()]
            };
            let bonus = |_: usize, c: usize| gain[c];
            let team: Vec<usize> = (0..k).collect();
            let mut picks = assign_distinct(&self.plans, &team, &clusters, &bonus, h * w);
            let left: Vec<usize> = (0..k).filter(|&i| picks[i].is_none()).collect();
            match self.cfg.leftover {
                Leftover::Share => {
                    for &i in &left {
                        picks[i] = cheapest_cluster(&self.plans, i, &clusters, &bonus);
                    }
                }
                Leftover::Wait => {
                    for &i in &left {
                        // Nothing reachable at all: the idle rule either way.
                        self.parked[i] =
                            cheapest_cluster(&self.plans, i, &clusters, &bonus).is_some();
                    }
                }
            }
            for (i, pick) in picks.into_iter().enumerate() {
                self.goals[i] = pick.map(|c| clusters[c].clone());
            }
        }
        let goals = self.goals.clone();
        walk(
            &mut self.plans,
            &obs,
            &goals,
            self.cfg.tie,
            self.scan_range,
            &mut self.rng,
            actions,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::test_maps::act;

    #[test]
    fn minpos_sends_the_second_agent_away_from_the_first_agents_frontier() {
        // Agent 0 at (1, 3) is 1 step from the left frontier (1, 2); agent 1
        // at (1, 4) is 3 steps (around agent 0) from (2, 2) and 5 from the
        // right frontier (1, 9). Nearest sends agent 1 left too (down, then
        // left); MinPos counts agent 0 closer to every left frontier cell
        // (1 and 2 steps) and none closer to the right ones (agent 0 needs
        // 8 around agent 1), so agent 1 goes right.
        let map = "
            ############
            #?.01.....?#
            #?........?#
            ############";
        let mut m = MinPos::new(0, TieBreak::Order);
        assert_eq!(act(&mut m, map), vec![Action::Left, Action::Right]);
        let mut n = crate::frontier::Frontier::nearest(0);
        assert_eq!(act(&mut n, map), vec![Action::Left, Action::Down]);
    }

    #[test]
    fn minpos_ties_go_to_the_nearest_then_the_first_cell() {
        // One agent: rank 0 everywhere, so it is nearest-frontier; (1, 3),
        // (2, 2) and (2, 4) are all 1 away, the first in cell order, (1, 3),
        // wins: up. Then the nearest: (1, 2) at 1 before (1, 5) at 2.
        let map = "
            #######
            ##?.?##
            #..0..#
            #######";
        let mut m = MinPos::new(0, TieBreak::Order);
        assert_eq!(act(&mut m, map), vec![Action::Up]);
        let map = "
            #######
            #?.0..?
            #######";
        assert_eq!(act(&mut m, map), vec![Action::Left]);
    }

    #[test]
    fn utility_prefers_the_frontier_cell_that_reveals_more() {
        // Frontier cells (2, 1) and (2, 7) are both 3 steps from the agent
        // at (2, 4); (2, 1)'s scan reveals one unknown cell, (1, 1), and
        // (2, 7)'s three, (1..=3, 8). Nearest takes the first in cell order
        // (left).
        let mut u = Utility::new(0, UtilityConfig::default());
        assert_eq!(act(&mut u, GAIN_MAP), vec![Action::Right]);
        let mut n = crate::frontier::Frontier::nearest(0);
        assert_eq!(act(&mut n, GAIN_MAP), vec![Action::Left]);
    }

    /// Two frontier cells 3 steps from the agent, (2, 1) revealing 1
    /// unknown cell, (2, 7) revealing 3.
    const GAIN_MAP: &str = "
        #########
        #?######?
        #...0...?
        ########?
        #########";

    /// Two rooms: agent 0 stands in the corridor between the left
    /// frontier F1 (1, 1) and the right frontier F2 (1, 4); agent 1 is in
    /// the side room below F1. Path lengths: agent 0 is 1 from F1 and 2
    /// from F2, agent 1 is 2 from F1 and cannot reach F2 past agent 0.
    /// Greedy pairing (coordinated, eq. 9) gives F1 to agent 0 first and
    /// then F1 again to agent 1 (F2 is out of its reach): both go to F1 and
    /// F2 waits. The minimum-cost assignment sends agent 0 to F2 and agent
    /// 1 to F1: 2 + 2 moves and both frontiers in work.
    const TWO_ROOMS: &str = "
        #######
        ?.0..??
        #.#####
        #1#####
        #######";

    #[test]
    fn the_assignment_beats_greedy_on_two_rooms() {
        let mut a = Assignment::new(0, AssignmentConfig::default());
        assert_eq!(act(&mut a, TWO_ROOMS), vec![Action::Right, Action::Up]);
        let mut c = crate::frontier::Frontier::coordinated(
            0,
            crate::frontier::CoordinatedConfig::default(),
        );
        assert_eq!(act(&mut c, TWO_ROOMS), vec![Action::Left, Action::Up]);
    }

    /// One frontier cell (1, 5) and two agents: agent 1 is 1 step from it,
    /// agent 0 (at (1, 1)) is 4 steps away behind agent 1.
    const ONE_CLUSTER: &str = "
        #######
        #0..1.?
        #######";

    #[test]
    fn an_agent_the_assignment_leaves_over_waits_until_the_next_event() {
        // The Hungarian method gives the one cluster to agent 1; agent 0 is
        // left over. Waiting, it moves into the wall above it (no move is
        // counted); sharing, it walks towards agent 1's cluster.
        let mut wait = Assignment::new(0, AssignmentConfig::default());
        assert_eq!(act(&mut wait, ONE_CLUSTER), vec![Action::Up, Action::Right]);
        assert_eq!((wait.goals[0].is_none(), wait.parked[0]), (true, true));
        let share_cfg = AssignmentConfig {
            leftover: Leftover::Share,
            ..AssignmentConfig::default()
        };
        let mut share = Assignment::new(0, share_cfg);
        assert_eq!(
            act(&mut share, ONE_CLUSTER),
            vec![Action::Right, Action::Right]
        );
        // A waiting agent is no event: while agent 1 keeps its goal, agent
        // 0 keeps waiting.
        assert_eq!(act(&mut wait, ONE_CLUSTER), vec![Action::Up, Action::Right]);
        assert!(wait.parked[0]);
        // Agent 1 reaches its cell and a second frontier is known: the
        // event re-assigns the team and agent 0 walks again.
        let reached = "
            ##?####
            #0...1?
            #######";
        let acts = act(&mut wait, reached);
        assert_eq!(acts[0], Action::Right, "agent 0 takes the frontier (1, 2)");
        assert!(!wait.parked[0] && wait.goals[0].is_some());
    }

    #[test]
    fn the_assignment_keeps_its_goal_until_it_is_reached() {
        // One step later agent 0 (at (1, 3)) is 1 from F2 and 2 from F1,
        // agent 1 (at (2, 1)) 1 from F1: both keep the goals they hold.
        let mut a = Assignment::new(0, AssignmentConfig::default());
        assert_eq!(act(&mut a, TWO_ROOMS), vec![Action::Right, Action::Up]);
        let w = 7;
        let first = vec![Some(vec![w + 4]), Some(vec![w + 1])];
        assert_eq!(a.goals, first);
        let moved = "
            #######
            ?..0.??
            #1#####
            #.#####
            #######";
        assert_eq!(act(&mut a, moved), vec![Action::Right, Action::Up]);
        assert_eq!(a.goals, first);
        // Agent 1 reaches F1 (its own cell is no frontier cell any more once
        // it has scanned; here F1 stays one, and standing on it counts):
        // it is re-assigned, agent 0 keeps F2.
        let reached = "
            #######
            ?1.0.??
            #.#####
            #.#####
            #######";
        act(&mut a, reached);
        assert_eq!(a.goals[0], first[0]);
    }

    #[test]
    fn cluster_gain_counts_each_unknown_cell_once() {
        // Cluster {(2, 7), (3, 7)} on the map below, scan range 1: the
        // unknown cells within one cell of either are (1, 8), (2, 8),
        // (3, 8) and (4, 8): (2, 8) and (3, 8) are near both, counted once.
        let map = "
            #########
            #?######?
            #...0...?
            #.......?
            ########?";
        crate::planning::test_maps::with_obs(map, |obs| {
            let w = obs.width;
            let mut seen = Vec::new();
            assert_eq!(cluster_gain(obs, &[2 * w + 7, 3 * w + 7], 1, &mut seen), 4);
            assert!(seen.iter().all(|s| !s), "the scratch buffer is left clear");
            // (2, 1) alone: (1, 1) only.
            assert_eq!(cluster_gain(obs, &[2 * w + 1], 1, &mut seen), 1);
        });
    }

    #[test]
    fn the_gain_weight_sends_the_agent_to_the_cluster_that_reveals_more() {
        // The utility test's map: clusters {(2, 1)} and {(2, 7)} are both 3
        // steps away; the first reveals 1 unknown cell, the second 3. Path
        // lengths alone tie, and the Hungarian method keeps the first
        // cluster (left); a gain weight of 0.5 prices the right one 1 lower.
        let map = GAIN_MAP;
        let mut plain = Assignment::new(0, AssignmentConfig::default());
        assert_eq!(act(&mut plain, map), vec![Action::Left]);
        let cfg = AssignmentConfig {
            beta: 0.5,
            ..AssignmentConfig::default()
        };
        let mut gain = Assignment::new(0, cfg);
        assert_eq!(act(&mut gain, map), vec![Action::Right]);
    }

    #[test]
    fn clusters_are_connected_and_split_to_the_size_limit() {
        // Frontier: a run of 5 cells in row 1 and an isolated cell (3, 1).
        let (h, w) = (5, 8);
        let f: Vec<usize> = vec![9, 10, 11, 12, 13, 25];
        let mut scratch = Vec::new();
        let c = frontier_clusters(&f, h, w, 2, &mut scratch);
        assert_eq!(c, vec![vec![9, 10], vec![11, 12], vec![13], vec![25]]);
        let c = frontier_clusters(&f, h, w, 10, &mut scratch);
        assert_eq!(c, vec![vec![9, 10, 11, 12, 13], vec![25]]);
    }
}
