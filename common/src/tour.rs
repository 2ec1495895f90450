//! `tour`: every agent holds an ordered route over the known frontier
//! clusters (a multi-agent tour of the known frontier), and walks to the
//! first cluster of its route. The routes are planned at each event (an
//! agent reached its goal, its goal holds no frontier cell any more, or it
//! can reach none of it) for the whole team, with the same goal commitment
//! as `assignment` between events.
//!
//! A route is priced by its path length: from the agent to its first
//! cluster, then from cluster to cluster (the shortest path between their
//! nearest cells through known free cells). The plan starts from
//! `assignment`'s minimum-cost first clusters (Hungarian method), inserts
//! every other reachable cluster where it adds the least length (cheapest
//! insertion), then improves the team's total length by moving one cluster
//! to its best place in any route (or-opt) and by reversing pieces of a
//! route (2-opt), first improvement, a bounded number of passes. What
//! pricing whole routes adds to `assignment`: a cluster near the end of a
//! dead end is taken before the agent walks off along the corridor, and an
//! agent is not sent to a cluster that a team-mate's route passes anyway.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::bfs::{Bfs, UNREACHED};
use crate::env::{Action, Env};
use crate::obs::{CELL_FREE, CompactObs};
use crate::planners::{assign_clusters, frontier_clusters, keep_committed};
use crate::planning::{Plans, TieBreak, walk};
use crate::policy::TeamPolicy;

/// Parameters of [`Tour`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TourConfig {
    /// Largest cluster, in frontier cells (S), as in `assignment`.
    pub cluster: usize,
    /// Weight of the longest route in the plan's [`objective`] (0: the
    /// team's total length alone).
    pub beta: f64,
    pub tie: TieBreak,
}

impl Default for TourConfig {
    fn default() -> Self {
        // Chosen on the development seeds (docs/planners.md, "Defaults").
        Self {
            cluster: 3,
            beta: 0.25,
            tie: TieBreak::Gain,
        }
    }
}

/// Passes of the improvement step (each tries every move once).
const MAX_PASSES: usize = 20;

/// Steps without a new low in an agent's path length to its goal after
/// which the team is re-planned without that goal first for it.
const STALL_STEPS: u32 = 4;

/// Path lengths a route plan is priced with. `start[i][c]`: agent `i` to
/// cluster `c`; `between[c][d]`: cluster `c` to cluster `d` (symmetric);
/// `None`: no path.
#[derive(Debug, Clone, Default)]
pub struct RouteCosts {
    pub start: Vec<Vec<Option<u32>>>,
    pub between: Vec<Vec<Option<u32>>>,
}

impl RouteCosts {
    /// The length of agent `i`'s `route`; `None` when a leg has no path.
    pub fn route_len(&self, i: usize, route: &[usize]) -> Option<u64> {
        let Some(&first) = route.first() else {
            return Some(0);
        };
        let mut total = u64::from(self.start[i][first]?);
        for pair in route.windows(2) {
            total += u64::from(self.between[pair[0]][pair[1]]?);
        }
        Some(total)
    }

    /// What inserting cluster `c` at position `p` of agent `i`'s `route`
    /// adds to its length (`None`: a leg has no path).
    fn insertion(&self, i: usize, route: &[usize], c: usize, p: usize) -> Option<i64> {
        let to_c = match p {
            0 => self.start[i][c]?,
            _ => self.between[route[p - 1]][c]?,
        };
        let Some(&next) = route.get(p) else {
            return Some(i64::from(to_c));
        };
        let old = match p {
            0 => self.start[i][next]?,
            _ => self.between[route[p - 1]][next]?,
        };
        Some(i64::from(to_c) + i64::from(self.between[c][next]?) - i64::from(old))
    }

    /// The best place for cluster `c` in any of `routes` whose lengths are
    /// `lens`: (agent, position, the plan's [`objective`] after inserting
    /// it there); ties: the first agent, then the first position.
    fn cheapest(
        &self,
        routes: &[Vec<usize>],
        lens: &mut [i64],
        c: usize,
        beta: f64,
    ) -> Option<(usize, usize, f64)> {
        let mut best: Option<(usize, usize, f64)> = None;
        for (i, r) in routes.iter().enumerate() {
            for p in 0..=r.len() {
                let Some(add) = self.insertion(i, r, c, p) else {
                    continue;
                };
                lens[i] += add;
                let j = objective(lens, beta);
                lens[i] -= add;
                if best.is_none_or(|b| j < b.2) {
                    best = Some((i, p, j));
                }
            }
        }
        best
    }

    fn lens(&self, routes: &[Vec<usize>]) -> Vec<i64> {
        routes
            .iter()
            .enumerate()
            .map(|(i, r)| self.route_len(i, r).map_or(UNPRICED, |v| v as i64))
            .collect()
    }
}

/// The length of a route with a leg that has no path (never planned).
const UNPRICED: i64 = 1 << 40;

/// What a plan costs: the team's total length plus `beta` x the number of
/// agents x its longest route (`beta` 0: total moves, what AMD averages;
/// large: the time until the last route ends, the team steps).
pub fn objective(lens: &[i64], beta: f64) -> f64 {
    let total: i64 = lens.iter().sum();
    let longest = lens.iter().copied().max().unwrap_or(0);
    total as f64 + beta * lens.len() as f64 * longest as f64
}

/// The team's routes: `first[i]` is agent `i`'s first cluster (from the
/// minimum-cost assignment; `None`: it reaches none); every other cluster
/// that some agent can reach is inserted once, where the plan's
/// [`objective`] grows least, then the objective is lowered by or-opt and
/// 2-opt moves. A route that holds a cluster never loses its last one (an
/// agent without a goal would stand idle while the frontier is still open).
pub fn plan_routes(costs: &RouteCosts, first: &[Option<usize>], beta: f64) -> Vec<Vec<usize>> {
    let n = costs.between.len();
    let mut routes: Vec<Vec<usize>> = first.iter().map(|f| f.iter().copied().collect()).collect();
    let mut routed = vec![false; n];
    for &c in first.iter().flatten() {
        routed[c] = true;
    }
    let mut lens = costs.lens(&routes);
    // Cheapest insertion: repeatedly the (cluster, place) that costs least.
    loop {
        let mut best: Option<(usize, usize, usize, f64)> = None;
        for c in (0..n).filter(|&c| !routed[c]) {
            if let Some((i, p, j)) = costs.cheapest(&routes, &mut lens, c, beta)
                && best.is_none_or(|b| j < b.3)
            {
                best = Some((c, i, p, j));
            }
        }
        let Some((c, i, p, _)) = best else { break };
        routes[i].insert(p, c);
        lens[i] = costs
            .route_len(i, &routes[i])
            .map_or(UNPRICED, |v| v as i64);
        routed[c] = true;
    }
    improve(costs, &mut routes, &mut lens, beta);
    routes
}

/// First-improvement local search on the plan's [`objective`].
fn improve(costs: &RouteCosts, routes: &mut [Vec<usize>], lens: &mut [i64], beta: f64) {
    let len = |routes: &[Vec<usize>], i: usize| {
        costs
            .route_len(i, &routes[i])
            .map_or(UNPRICED, |v| v as i64)
    };
    for _ in 0..MAX_PASSES {
        let mut better = false;
        // Or-opt: move one cluster to its best place in any route.
        for i in 0..routes.len() {
            let mut p = 0;
            while p < routes[i].len() {
                if routes[i].len() < 2 {
                    break;
                }
                let before = objective(lens, beta);
                let kept = lens[i];
                let c = routes[i].remove(p);
                lens[i] = len(routes, i);
                match costs.cheapest(routes, lens, c, beta) {
                    Some((j, q, after)) if after < before - 1e-9 => {
                        routes[j].insert(q, c);
                        lens[j] = len(routes, j);
                        better = true;
                        if j == i && q <= p {
                            p += 1;
                        }
                    }
                    _ => {
                        routes[i].insert(p, c);
                        lens[i] = kept;
                        p += 1;
                    }
                }
            }
        }
        // 2-opt: reverse a piece of one route (a shorter route never raises
        // the objective).
        for i in 0..routes.len() {
            let m = routes[i].len();
            for a in 0..m {
                for b in a + 1..m {
                    routes[i][a..=b].reverse();
                    let after = len(routes, i);
                    if after < lens[i] {
                        lens[i] = after;
                        better = true;
                    } else {
                        routes[i][a..=b].reverse();
                    }
                }
            }
        }
        if !better {
            break;
        }
    }
}

/// Multi-agent tours over the known frontier clusters, with goal commitment.
#[derive(Debug)]
pub struct Tour {
    cfg: TourConfig,
    plans: Plans,
    rng: ChaCha8Rng,
    scan_range: usize,
    /// Per agent: the cells of its committed cluster (the first of its route).
    goals: Vec<Option<Vec<usize>>>,
    cluster_of: Vec<usize>,
    bfs: Bfs,
    costs: RouteCosts,
    /// Per agent: the lowest path length to its goal since it got it, and
    /// the steps since that low.
    progress: Vec<(u32, u32)>,
}

impl Tour {
    pub fn new(seed: u64, cfg: TourConfig) -> Self {
        Self {
            cfg,
            plans: Plans::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            scan_range: 1,
            goals: Vec::new(),
            cluster_of: Vec::new(),
            bfs: Bfs::default(),
            costs: RouteCosts::default(),
            progress: Vec::new(),
        }
    }

    /// The first cluster of each agent's route if the team were planned on
    /// `obs` now, as at an event with no barred pair: the clusters (of
    /// `cfg.cluster` cells) and one pick per agent (`None`: it reaches
    /// none). What `tour` would give a team that re-plans in this state.
    pub fn first_clusters(
        obs: &CompactObs<'_>,
        cfg: TourConfig,
    ) -> (Vec<Vec<usize>>, Vec<Option<usize>>) {
        let mut t = Tour::new(0, cfg);
        t.plans.update(obs);
        let (clusters, routes) = t.plan(obs, &vec![None; obs.agents()]);
        let picks = routes.iter().map(|r| r.first().copied()).collect();
        (clusters, picks)
    }

    /// The team's routes on `obs` (the plans updated for it) over the
    /// clusters of `cfg.cluster` cells: the minimum-cost first clusters,
    /// then [`plan_routes`]. `barred[i]`: cells agent `i` may not take
    /// first unless they hold its only cluster (a cluster sharing a cell
    /// with them costs more than any path in the assignment and is no
    /// first cluster but the assigned one in the routes).
    fn plan(
        &mut self,
        obs: &CompactObs<'_>,
        barred: &[Option<Vec<usize>>],
    ) -> (Vec<Vec<usize>>, Vec<Vec<usize>>) {
        let (h, w) = (obs.height, obs.width);
        let clusters = frontier_clusters(
            &self.plans.frontier,
            h,
            w,
            self.cfg.cluster,
            &mut self.cluster_of,
        );
        let is_barred = |i: usize, c: usize| {
            barred[i]
                .as_ref()
                .is_some_and(|b| clusters[c].iter().any(|x| b.contains(x)))
        };
        // A barred pair costs more than any path (it stays possible when
        // it is the agent's only cluster).
        let penalty = (h * w) as f64;
        let bonus = |i: usize, c: usize| if is_barred(i, c) { -penalty } else { 0.0 };
        let team: Vec<usize> = (0..obs.agents()).collect();
        let first = assign_clusters(&self.plans, &team, &clusters, &bonus, h * w);
        self.price(obs, &clusters);
        for (i, f) in first.iter().enumerate() {
            for c in 0..clusters.len() {
                if is_barred(i, c) && *f != Some(c) {
                    self.costs.start[i][c] = None;
                }
            }
        }
        let routes = plan_routes(&self.costs, &first, self.cfg.beta);
        (clusters, routes)
    }

    /// The path lengths of [`RouteCosts`] for `clusters` on `obs`: agents'
    /// from their fields, between clusters by [`between_clusters`].
    fn price(&mut self, obs: &CompactObs<'_>, clusters: &[Vec<usize>]) {
        let k = obs.agents();
        self.costs.start = (0..k)
            .map(|i| {
                clusters
                    .iter()
                    .map(|c| nearest_cell(&self.plans.dists[i], c))
                    .collect()
            })
            .collect();
        self.costs.between = between_clusters(obs, clusters, &mut self.bfs);
    }
}

/// The path length in `dist` to the nearest of `cells` (`None`: none is
/// reached).
fn nearest_cell(dist: &[u32], cells: &[usize]) -> Option<u32> {
    cells
        .iter()
        .map(|&x| dist[x])
        .min()
        .filter(|&v| v != UNREACHED)
}

/// [`RouteCosts::between`] for `clusters` on `obs`: from each cluster's
/// cells (a BFS through known free cells; team-mates move, so they are no
/// obstacles here) to the nearest cell of every cluster.
pub fn between_clusters<C: AsRef<[usize]>>(
    obs: &CompactObs<'_>,
    clusters: &[C],
    bfs: &mut Bfs,
) -> Vec<Vec<Option<u32>>> {
    let cells = obs.cells;
    clusters
        .iter()
        .map(|c| {
            bfs.run(
                obs.height,
                obs.width,
                c.as_ref(),
                |x| cells[x] == CELL_FREE,
                |_, _| false,
            );
            clusters
                .iter()
                .map(|d| nearest_cell(&bfs.dist, d.as_ref()))
                .collect()
        })
        .collect()
}

impl TeamPolicy for Tour {
    fn begin(&mut self, env: &Env) {
        self.scan_range = env.config().scan_range;
        self.goals.clear();
        self.progress.clear();
    }

    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        self.plans.update(&obs);
        let k = obs.agents();
        self.goals.resize(k, None);
        self.progress.resize(k, (UNREACHED, 0));
        let mut event = !keep_committed(&self.plans, &obs, &mut self.goals);
        // Progress: an agent whose path length to its goal has not reached a
        // new low for STALL_STEPS steps (two agents whose paths cross, each
        // detouring around the other in turn) ends the plan, and the next
        // one may not give it the same goal first.
        let mut barred: Vec<Option<Vec<usize>>> = vec![None; k];
        for (i, bar) in barred.iter_mut().enumerate() {
            let Some(g) = &self.goals[i] else { continue };
            let d = g
                .iter()
                .map(|&c| self.plans.dist(i, c))
                .min()
                .unwrap_or(UNREACHED);
            let p = &mut self.progress[i];
            if d < p.0 {
                *p = (d, 0);
            } else {
                p.1 += 1;
            }
            if p.1 >= STALL_STEPS {
                *bar = Some(g.clone());
                event = true;
            }
        }
        if event {
            let (clusters, routes) = self.plan(&obs, &barred);
            for (i, route) in routes.iter().enumerate() {
                self.goals[i] = route.first().map(|&c| clusters[c].clone());
                self.progress[i] = (UNREACHED, 0);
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
    use crate::planners::{Assignment, AssignmentConfig};
    use crate::planning::test_maps::act;
    use proptest::prelude::*;

    /// A corridor with four frontier cells under unknown cells of row 0:
    /// L3 (1, 1), L2 (1, 4), L1 (1, 7) to the left of the agent at (1, 8),
    /// and R (1, 10), a dead end, to its right. Path lengths from the agent:
    /// L1 1, R 2, L2 4, L3 7; between clusters L1-L2 3, L2-L3 3, R-L1 3.
    /// `assignment` (one agent: the nearest cluster) goes left to L1, and
    /// would walk back past its start for R at the end: 1 + 3 + 3 + 9 = 16
    /// moves. Routes priced whole take the dead end first: 2 + 3 + 3 + 3 =
    /// 11.
    const DEAD_END: &str = "
        #?##?##?##?#
        #.......0..#
        ############";

    #[test]
    fn the_tour_takes_the_dead_end_before_walking_off() {
        let mut t = Tour::new(0, TourConfig::default());
        assert_eq!(act(&mut t, DEAD_END), vec![Action::Right]);
        let w = 12;
        assert_eq!(t.goals, vec![Some(vec![w + 10])]);
        let mut a = Assignment::new(0, AssignmentConfig::default());
        assert_eq!(act(&mut a, DEAD_END), vec![Action::Left]);
    }

    /// Office, two agents, seed 2,000,000,019 (a test-split seed, where the
    /// first version of this planner ran to the step limit): from step 71
    /// each agent's path to its goal crossed the other's and detoured
    /// around it in turn, a two-step cycle with the goals committed. The
    /// stall rule re-plans and the episode finishes.
    #[test]
    fn crossing_paths_do_not_cycle_to_the_step_limit() {
        let cfg = crate::env::EnvConfig {
            map_kind: crate::mapgen::MapKind::Office,
            agents: 2,
            ..crate::env::EnvConfig::default()
        };
        let seed = 2_000_000_019;
        let mut t = Tour::new(seed, TourConfig::default());
        let rec = crate::episode::run_episode(&cfg, seed, "tour", &mut t).unwrap();
        assert!(rec.metrics.success, "{:?}", rec.metrics);
        assert!(rec.metrics.amd < 200.0, "{:?}", rec.metrics);
    }

    #[test]
    fn the_dead_end_routes_are_priced_by_hand() {
        // Clusters in cell order: L3 (0), L2 (1), L1 (2), R (3).
        let s = |v: u32| Some(v);
        let costs = RouteCosts {
            start: vec![vec![s(7), s(4), s(1), s(2)]],
            between: vec![
                vec![s(0), s(3), s(6), s(9)],
                vec![s(3), s(0), s(3), s(6)],
                vec![s(6), s(3), s(0), s(3)],
                vec![s(9), s(6), s(3), s(0)],
            ],
        };
        // The Hungarian pick is L1; the plan moves R in front of it.
        let routes = plan_routes(&costs, &[Some(2)], 0.0);
        assert_eq!(routes, vec![vec![3, 2, 1, 0]]);
        assert_eq!(costs.route_len(0, &routes[0]), Some(11));
        assert_eq!(costs.route_len(0, &[2, 1, 0, 3]), Some(16));
    }

    #[test]
    fn the_objective_adds_the_longest_route_per_agent() {
        // Routes of 3, 7 and 0 moves: total 10, longest 7, three agents.
        assert_eq!(objective(&[3, 7, 0], 0.0), 10.0);
        assert_eq!(objective(&[3, 7, 0], 0.5), 10.0 + 0.5 * 3.0 * 7.0);
        assert_eq!(objective(&[], 1.0), 0.0);
    }

    /// Random symmetric instances: points on a line segment per agent
    /// (distances |x - y|), some clusters unreachable from everyone.
    fn instance() -> impl Strategy<Value = (RouteCosts, Vec<Option<usize>>)> {
        (1usize..4, 1usize..9)
            .prop_flat_map(|(k, n)| {
                (
                    prop::collection::vec(0u32..30, k),
                    prop::collection::vec((0u32..30, prop::bool::weighted(0.85)), n),
                )
            })
            .prop_map(|(agents, clusters)| {
                let d = |a: u32, b: u32| a.abs_diff(b);
                let start = agents
                    .iter()
                    .map(|&a| {
                        clusters
                            .iter()
                            .map(|&(x, ok)| ok.then(|| d(a, x)))
                            .collect()
                    })
                    .collect::<Vec<Vec<Option<u32>>>>();
                let between = clusters
                    .iter()
                    .map(|&(x, ok)| {
                        clusters
                            .iter()
                            .map(|&(y, ok2)| (ok && ok2).then(|| d(x, y)))
                            .collect()
                    })
                    .collect();
                // First clusters: agent i takes reachable cluster i if there is one.
                let first = (0..agents.len())
                    .map(|i| (i < clusters.len() && clusters[i].1).then_some(i))
                    .collect();
                (RouteCosts { start, between }, first)
            })
    }

    proptest! {
        /// Every reachable cluster is routed exactly once, unreachable ones
        /// never, every route has a finite length and no agent loses its
        /// goal.
        #[test]
        fn routes_cover_every_reachable_cluster_once(
            (costs, first) in instance(),
            beta in prop::sample::select(vec![0.0, 0.5, 4.0]),
        ) {
            let routes = plan_routes(&costs, &first, beta);
            let n = costs.between.len();
            let mut count = vec![0; n];
            for r in &routes {
                for &c in r {
                    count[c] += 1;
                }
            }
            for c in 0..n {
                let reachable = costs.start.iter().any(|s| s[c].is_some());
                prop_assert_eq!(count[c], usize::from(reachable), "cluster {}", c);
            }
            for (i, r) in routes.iter().enumerate() {
                prop_assert!(costs.route_len(i, r).is_some());
                prop_assert!(first[i].is_none() || !r.is_empty());
            }
        }
    }
}
