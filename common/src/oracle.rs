//! `oracle`: a planner that knows the true map. It is not an online method:
//! it shows what full knowledge of the map achieves, the headroom above the
//! online planners (DESIGN.md section 9). It is an achievable value, not a
//! proof of optimality; the section 8 lower bound is printed beside it.
//!
//! Plan (at the episode's start, on the true map):
//! 1. Targets: the target cells still unknown after the initial scan. A cell
//!    x is a viewpoint of the targets within Chebyshev distance r of it;
//!    walking from a to b along a fixed shortest path covers the targets of
//!    every cell of the path.
//! 2. Greedy construction: repeatedly give the (agent, cell) pair with the
//!    shortest path, among cells that see a target not yet covered, to that
//!    agent (the team's total moves is the objective, as in the AMD).
//! 3. Local search, first improvement until none is left (or a budget of
//!    passes): drop a waypoint, move a waypoint to any position of any
//!    agent's route (or-opt of one), reverse a piece of a route (2-opt); a
//!    change is kept when it shortens the team's total path and every target
//!    is still covered.
//!
//! Execution, under the simulator's rules: each agent walks its route along
//! the planned shortest paths, stepping around a team-mate in its way where
//! an equally short move exists; two agents that stand in each other's way
//! (head on, or one with nothing left to do) swap their remaining routes,
//! so each works the side the other came from. A waypoint whose targets are all known
//! already is skipped. An agent whose route is done, while targets remain
//! that no remaining waypoint sees, goes to the nearest cell that sees one;
//! otherwise it follows the idle rule of every planner
//! ([`crate::planning::idle_move`]). An agent blocked three steps in a row
//! takes a random free move, so two agents never push against each other
//! forever.

use std::collections::{HashMap, VecDeque};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::bfs::{Bfs, UNREACHED};
use crate::env::{Action, Env};
use crate::obs::{CELL_UNKNOWN, CompactObs};
use crate::planning::{idle_move, neighbour, random_free_move};
use crate::policy::TeamPolicy;

/// Local-search passes at most (a pass tries every drop, relocation and
/// reversal once, from the routes as the pass left them).
const MAX_PASSES: usize = 40;
/// Coverage checks per episode at most: the search's budget (a check walks
/// every leg of every route).
const MAX_CHECKS: usize = 20_000;
/// Blocked steps in a row before an agent gives way with a random move.
const GIVE_WAY_AFTER: u32 = 3;

type Bits = Vec<u64>;

fn or_into(dst: &mut [u64], src: &[u64]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d |= *s;
    }
}

/// The free cells of `env`'s true map, row-major (what [`oracle_candidate`]
/// reads of it).
pub fn true_free(env: &Env) -> Vec<bool> {
    let grid = env.grid();
    (0..env.height() * env.width())
        .map(|c| !grid.is_wall_at(c))
        .collect()
}

/// The true map, its targets and the path geometry the plan works on.
#[derive(Debug)]
struct World {
    h: usize,
    w: usize,
    free: Vec<bool>,
    /// Target bit -> cell: the targets still unknown after the initial scan.
    target_cells: Vec<usize>,
    /// Per cell: the bitset of unknown targets its scan covers.
    cover: Vec<Bits>,
    words: usize,
    all: Bits,
    rows: Vec<Option<Vec<u32>>>,
    segs: HashMap<(usize, usize), Bits>,
    bfs: Bfs,
}

impl World {
    fn new(env: &Env) -> Self {
        let team = env.team_map();
        let (h, w, r) = (env.height(), env.width(), env.config().scan_range);
        Self::with_targets(h, w, r, true_free(env), |c| {
            env.is_target(c) && team[c] == CELL_UNKNOWN
        })
    }

    /// The world of an `h` x `w` true map with free cells `free` and scan
    /// range `r`, with the targets `target` picks.
    fn with_targets(
        h: usize,
        w: usize,
        r: usize,
        free: Vec<bool>,
        target: impl Fn(usize) -> bool,
    ) -> Self {
        let target_cells: Vec<usize> = (0..h * w).filter(|&c| target(c)).collect();
        let n = target_cells.len();
        let mut index = vec![usize::MAX; h * w];
        for (t, &c) in target_cells.iter().enumerate() {
            index[c] = t;
        }
        let words = n.div_ceil(64).max(1);
        let mut all = vec![0u64; words];
        for t in 0..n {
            all[t / 64] |= 1 << (t % 64);
        }
        let cover = (0..h * w)
            .map(|c| {
                let mut b = vec![0u64; words];
                let (row, col) = (c / w, c % w);
                for rr in row.saturating_sub(r)..=(row + r).min(h - 1) {
                    for cc in col.saturating_sub(r)..=(col + r).min(w - 1) {
                        let t = index[rr * w + cc];
                        if t != usize::MAX {
                            b[t / 64] |= 1 << (t % 64);
                        }
                    }
                }
                b
            })
            .collect();
        Self {
            h,
            w,
            free,
            target_cells,
            cover,
            words,
            all,
            rows: vec![None; h * w],
            segs: HashMap::new(),
            bfs: Bfs::new(h * w),
        }
    }

    /// BFS distances from `src` on the true map (cached).
    fn row(&mut self, src: usize) -> &[u32] {
        if self.rows[src].is_none() {
            let free = &self.free;
            self.bfs
                .run(self.h, self.w, &[src], |c| free[c], |_, _| false);
            self.rows[src] = Some(self.bfs.dist.clone());
        }
        self.rows[src].as_deref().unwrap_or(&[])
    }

    fn dist(&mut self, a: usize, b: usize) -> u32 {
        self.row(b)[a]
    }

    /// The next cell from `at` on the fixed shortest path to `to` (the first
    /// neighbour one step closer, up, down, left, right).
    fn next_on_path(&mut self, at: usize, to: usize) -> Option<usize> {
        let (h, w) = (self.h, self.w);
        let row = self.row(to);
        let d = row[at];
        if d == 0 || d == UNREACHED {
            return None;
        }
        Action::ALL
            .into_iter()
            .filter_map(|a| neighbour(h, w, at, a))
            .find(|&n| row[n] == d - 1)
    }

    /// The targets covered walking the fixed shortest path from `a` to `b`.
    fn seg(&mut self, a: usize, b: usize) -> Bits {
        if let Some(s) = self.segs.get(&(a, b)) {
            return s.clone();
        }
        let mut bits = self.cover[a].clone();
        let mut at = a;
        while let Some(n) = self.next_on_path(at, b) {
            or_into(&mut bits, &self.cover[n]);
            at = n;
        }
        self.segs.insert((a, b), bits.clone());
        bits
    }

    /// Whether every target of `bits` is known on the team map `obs`.
    fn known(&self, obs: &CompactObs<'_>, bits: &[u64]) -> bool {
        bits.iter().enumerate().all(|(wi, &word)| {
            let mut m = word;
            while m != 0 {
                let b = m.trailing_zeros() as usize;
                m &= m - 1;
                if obs.cells[self.target_cells[wi * 64 + b]] == CELL_UNKNOWN {
                    return false;
                }
            }
            true
        })
    }

    fn route_cost(&mut self, start: usize, route: &[usize]) -> u64 {
        let mut prev = start;
        let mut total = 0u64;
        for &x in route {
            total += self.dist(prev, x) as u64;
            prev = x;
        }
        total
    }

    fn covers_all(&mut self, starts: &[usize], routes: &[Vec<usize>]) -> bool {
        let mut bits = vec![0u64; self.words];
        for (i, route) in routes.iter().enumerate() {
            let mut prev = starts[i];
            for &x in route {
                let s = self.seg(prev, x);
                or_into(&mut bits, &s);
                prev = x;
            }
        }
        bits == self.all
    }
}

/// Builds the team's routes (waypoint cells per agent).
fn plan(world: &mut World, starts: &[usize]) -> Vec<Vec<usize>> {
    let k = starts.len();
    let n = world.h * world.w;
    let mut routes = vec![Vec::new(); k];
    let mut pos = starts.to_vec();
    let mut covered = vec![0u64; world.words];
    for &s in starts {
        or_into(&mut covered, &world.cover[s].clone());
    }
    // Greedy construction.
    while covered != world.all {
        let mut best: Option<(u32, usize, usize)> = None;
        for (i, &p) in pos.iter().enumerate() {
            let row = world.row(p).to_vec();
            for (x, &d) in row.iter().enumerate().take(n) {
                if d == UNREACHED || best.is_some_and(|(bd, _, _)| d >= bd) {
                    continue;
                }
                if world.cover[x]
                    .iter()
                    .zip(&covered)
                    .any(|(c, k)| c & !k != 0)
                {
                    best = Some((d, i, x));
                }
            }
        }
        let Some((_, i, x)) = best else { break };
        let s = world.seg(pos[i], x);
        or_into(&mut covered, &s);
        routes[i].push(x);
        pos[i] = x;
    }
    improve(world, starts, &mut routes);
    routes
}

/// The world, the agents' start cells and the planned routes of `env`'s
/// episode.
fn plan_episode(env: &Env) -> (World, Vec<usize>, Vec<Vec<usize>>) {
    let mut world = World::new(env);
    let starts: Vec<usize> = env.starts().iter().map(|&p| env.grid().index(p)).collect();
    let routes = plan(&mut world, &starts);
    (world, starts, routes)
}

/// The local search on the routes, first improvement: drop a waypoint,
/// move one to any position of any agent's route, reverse a piece of a
/// route. Each move's change of the team's total path is computed from the
/// few legs it touches (path lengths on the true map are symmetric); the
/// coverage of every target is checked only for a move that shortens the
/// total, and at most [`MAX_CHECKS`] times per episode, so the search is
/// bounded on any map.
fn improve(world: &mut World, starts: &[usize], routes: &mut [Vec<usize>]) {
    let k = routes.len();
    let mut checks = 0usize;
    let d = |world: &mut World, a: usize, b: usize| world.dist(a, b) as i64;
    for _ in 0..MAX_PASSES {
        let mut improved = false;
        // Drop a waypoint: (prev -> x -> next) becomes (prev -> next).
        for i in 0..k {
            let mut j = 0;
            while j < routes[i].len() && checks < MAX_CHECKS {
                let prev = if j == 0 { starts[i] } else { routes[i][j - 1] };
                let x = routes[i][j];
                let delta = match routes[i].get(j + 1).copied() {
                    Some(n) => d(world, prev, n) - d(world, prev, x) - d(world, x, n),
                    None => -d(world, prev, x),
                };
                if delta <= 0 {
                    routes[i].remove(j);
                    checks += 1;
                    if world.covers_all(starts, routes) {
                        improved |= delta < 0;
                        continue;
                    }
                    routes[i].insert(j, x);
                }
                j += 1;
            }
        }
        // Relocate a waypoint (to any agent, any position).
        for i in 0..k {
            let mut j = 0;
            while j < routes[i].len() && checks < MAX_CHECKS {
                let prev = if j == 0 { starts[i] } else { routes[i][j - 1] };
                let x = routes[i][j];
                let gain = match routes[i].get(j + 1).copied() {
                    Some(n) => d(world, prev, x) + d(world, x, n) - d(world, prev, n),
                    None => d(world, prev, x),
                };
                routes[i].remove(j);
                let mut moved = false;
                'search: for t in 0..k {
                    for p in 0..=routes[t].len() {
                        if t == i && p == j {
                            continue;
                        }
                        let a = if p == 0 { starts[t] } else { routes[t][p - 1] };
                        let cost = match routes[t].get(p).copied() {
                            Some(b) => d(world, a, x) + d(world, x, b) - d(world, a, b),
                            None => d(world, a, x),
                        };
                        if cost >= gain {
                            continue;
                        }
                        routes[t].insert(p, x);
                        checks += 1;
                        if world.covers_all(starts, routes) {
                            moved = true;
                            break 'search;
                        }
                        routes[t].remove(p);
                        if checks >= MAX_CHECKS {
                            break 'search;
                        }
                    }
                }
                if moved {
                    improved = true;
                } else {
                    routes[i].insert(j, x);
                    j += 1;
                }
            }
        }
        // Reverse a piece a..=b of one route (2-opt on an open path): the
        // legs into a and out of b change, the inside is walked backwards at
        // the same length.
        for i in 0..k {
            let len = routes[i].len();
            for a in 0..len {
                for b in a + 1..len {
                    if checks >= MAX_CHECKS {
                        break;
                    }
                    let r = &routes[i];
                    let before = if a == 0 { starts[i] } else { r[a - 1] };
                    let (ra, rb, after) = (r[a], r[b], r.get(b + 1).copied());
                    let mut delta = d(world, before, rb) - d(world, before, ra);
                    if let Some(n) = after {
                        delta += d(world, ra, n) - d(world, rb, n);
                    }
                    if delta >= 0 {
                        continue;
                    }
                    routes[i][a..=b].reverse();
                    checks += 1;
                    if world.covers_all(starts, routes) {
                        improved = true;
                    } else {
                        routes[i][a..=b].reverse();
                    }
                }
            }
        }
        if !improved || checks >= MAX_CHECKS {
            break;
        }
    }
}

/// The full-knowledge planner (not an online method).
#[derive(Debug)]
pub struct Oracle {
    rng: ChaCha8Rng,
    world: Option<World>,
    /// Per agent: its remaining waypoints with the targets each one's
    /// planned path covers.
    routes: Vec<VecDeque<(usize, Bits)>>,
    last: Vec<Option<usize>>,
    blocked: Vec<u32>,
}

impl Oracle {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            world: None,
            routes: Vec::new(),
            last: Vec::new(),
            blocked: Vec::new(),
        }
    }

    /// The planned team total of moves (the sum of the route lengths), for
    /// the episode begun last.
    pub fn planned_moves(&mut self, env: &Env) -> u64 {
        let (mut world, starts, routes) = plan_episode(env);
        routes
            .iter()
            .zip(&starts)
            .map(|(r, &s)| world.route_cost(s, r))
            .sum()
    }
}

impl TeamPolicy for Oracle {
    fn begin(&mut self, env: &Env) {
        let (mut world, starts, routes) = plan_episode(env);
        self.routes = routes
            .iter()
            .zip(&starts)
            .map(|(route, &s)| {
                let mut prev = s;
                route
                    .iter()
                    .map(|&x| {
                        let bits = world.seg(prev, x);
                        prev = x;
                        (x, bits)
                    })
                    .collect()
            })
            .collect();
        self.last = vec![None; starts.len()];
        self.blocked = vec![0; starts.len()];
        self.world = Some(world);
    }

    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        let world = self
            .world
            .take()
            .filter(|_| self.routes.len() == obs.agents());
        let Some(mut world) = world else {
            // Not begun on this episode (no true map, or another team):
            // the idle rule.
            for (i, a) in actions.iter_mut().enumerate() {
                *a = idle_move(&obs, i, &mut self.rng);
            }
            return;
        };
        let (h, w) = (obs.height, obs.width);
        let k = obs.agents();
        let cells: Vec<usize> = obs
            .positions
            .iter()
            .map(|p| p.row() * w + p.col())
            .collect();
        #[allow(clippy::needless_range_loop)] // routes, last, blocked and cells share i
        for i in 0..k {
            // Blocked last step: the cell did not change after a move.
            if self.last[i] == Some(cells[i]) {
                self.blocked[i] += 1;
            } else {
                self.blocked[i] = 0;
            }
            self.last[i] = None;
            while let Some((x, bits)) = self.routes[i].front() {
                if *x == cells[i] || world.known(&obs, bits) {
                    self.routes[i].pop_front();
                } else {
                    break;
                }
            }
            if self.routes[i].is_empty() {
                // Targets no remaining waypoint will see: go and see one.
                let mut pending = vec![0u64; world.words];
                for route in &self.routes {
                    for (_, b) in route {
                        or_into(&mut pending, b);
                    }
                }
                let orphan = (0..world.target_cells.len()).find(|&t| {
                    obs.cells[world.target_cells[t]] == CELL_UNKNOWN
                        && pending[t / 64] & (1 << (t % 64)) == 0
                });
                if let Some(t) = orphan {
                    let row = world.row(cells[i]).to_vec();
                    let bit = (t / 64, 1u64 << (t % 64));
                    let goal = (0..h * w)
                        .filter(|&x| row[x] != UNREACHED && world.cover[x][bit.0] & bit.1 != 0)
                        .min_by_key(|&x| row[x]);
                    if let Some(x) = goal {
                        let bits = world.cover[x].clone();
                        self.routes[i].push_back((x, bits));
                    }
                }
            }
        }
        // Two agents in each other's way (each one's next cell is the
        // other's, or the one in the way has nothing left to do) swap their
        // remaining routes: each turns to work the other's side, and no
        // move is spent passing.
        let next: Vec<Option<usize>> = (0..k)
            .map(|i| {
                let goal = self.routes[i].front().map(|(g, _)| *g)?;
                world.next_on_path(cells[i], goal)
            })
            .collect();
        for i in 0..k {
            for j in 0..k {
                let head_on = next[i] == Some(cells[j])
                    && (next[j] == Some(cells[i]) || self.routes[j].is_empty());
                if i < j && head_on || (i > j && head_on && self.routes[j].is_empty()) {
                    self.routes.swap(i, j);
                    self.blocked[i] = 0;
                    self.blocked[j] = 0;
                    // A swapped route may begin where its new owner stands.
                    for a in [i, j] {
                        while self.routes[a].front().is_some_and(|(x, _)| *x == cells[a]) {
                            self.routes[a].pop_front();
                        }
                    }
                }
            }
        }
        for i in 0..k {
            let Some(goal) = self.routes[i].front().map(|(g, _)| *g) else {
                actions[i] = idle_move(&obs, i, &mut self.rng);
                continue;
            };
            if self.blocked[i] >= GIVE_WAY_AFTER {
                actions[i] = random_free_move(&obs, i, &mut self.rng);
                self.blocked[i] = 0;
                continue;
            }
            let occupied = |c: usize| cells.iter().enumerate().any(|(j, &o)| j != i && o == c);
            let row = world.row(goal).to_vec();
            let d = row[cells[i]];
            let closer: Vec<Action> = match d.checked_sub(1) {
                Some(step) if d != UNREACHED => Action::ALL
                    .into_iter()
                    .filter(|&a| neighbour(h, w, cells[i], a).is_some_and(|n| row[n] == step))
                    .collect(),
                _ => Vec::new(),
            };
            let pick = closer
                .iter()
                .copied()
                .find(|&a| neighbour(h, w, cells[i], a).is_some_and(|n| !occupied(n)))
                .or(closer.first().copied());
            actions[i] = match pick {
                Some(a) => {
                    self.last[i] = Some(cells[i]);
                    a
                }
                None => idle_move(&obs, i, &mut self.rng),
            };
        }
        self.world = Some(world);
    }
}

/// The oracle's plan from the state `obs` on the true map `free` (of the
/// grid's size, checked by the callers): the world whose targets are the
/// cells free there and unknown on the team map, the agents' cells, and
/// their routes ([`plan`]).
fn plan_from(
    free: &[bool],
    scan_range: usize,
    obs: &CompactObs<'_>,
) -> (World, Vec<usize>, Vec<Vec<usize>>) {
    let (h, w) = (obs.height, obs.width);
    let mut world = World::with_targets(h, w, scan_range, free.to_vec(), |c| {
        free[c] && obs.cells[c] == CELL_UNKNOWN
    });
    let starts: Vec<usize> = obs
        .positions
        .iter()
        .map(|p| p.row() * w + p.col())
        .collect();
    let routes = plan(&mut world, &starts);
    (world, starts, routes)
}

/// The candidate of `cands` the oracle's plan gives `agent` in the state
/// `obs`, on the true map whose free cells are `free` (row-major, the
/// grid's size) with scan range `scan_range`: the oracle's routes
/// ([`plan`]: greedy construction and local search) for the whole team
/// from where it stands, over the cells free on the true map and unknown
/// on the team map (the targets left: a free cell starts unknown only if
/// it is a target), and of the agent's first waypoint the candidate
/// through which the true map's shortest path to it leaves the known map:
/// the first cell of that path that belongs to a candidate (a frontier
/// cluster), or, when the path crosses none (a waypoint seen from known
/// cells), the candidate whose anchor is nearest the waypoint on the true
/// map; never one the agent stands on. With `held` (the anchor of the goal
/// the agent holds) still in a candidate, that candidate: goal commitment,
/// so only a goal reached or emptied re-plans. `None`: no waypoint for the agent,
/// no other candidate, or `free` does not fit the grid. The
/// `oracle-goal` rule ([`OracleGoals`]) and the `oracle-alone` imitation
/// teacher ([`crate::goals::Teacher::OracleAlone`]) both take it.
pub fn oracle_candidate(
    free: &[bool],
    scan_range: usize,
    obs: &CompactObs<'_>,
    agent: usize,
    held: Option<usize>,
    cands: &crate::goals::Candidates,
) -> Option<usize> {
    let (h, w) = (obs.height, obs.width);
    let n = h * w;
    if free.len() != n || obs.cells.len() != n {
        return None;
    }
    let at = obs.positions.get(agent).map(|p| p.row() * w + p.col())?;
    // Goal commitment: a decision the N-step rule forces keeps the goal
    // while a candidate still holds its anchor (the plan re-made from each
    // cell on the way can swap two goals back and forth for ever).
    if let Some(k) = held.and_then(|a| {
        cands
            .list
            .iter()
            .position(|k| k.cells.contains(&a) && !k.cells.contains(&at))
    }) {
        return Some(k);
    }
    let (mut world, _, routes) = plan_from(free, scan_range, obs);
    let goal = *routes.get(agent)?.first()?;
    // A cluster the agent stands on is reached already: taking it again
    // would only re-decide in place.
    let open = |k: &crate::goals::Candidate| !k.cells.contains(&at);
    let holds = |c: usize| {
        cands
            .list
            .iter()
            .position(|k| open(k) && k.cells.contains(&c))
    };
    let mut c = at;
    // A shortest path has fewer steps than the map has cells.
    for _ in 0..n {
        if let Some(k) = holds(c) {
            return Some(k);
        }
        match world.next_on_path(c, goal) {
            Some(next) => c = next,
            None => break,
        }
    }
    cands
        .list
        .iter()
        .enumerate()
        .filter(|(_, k)| open(k))
        .min_by_key(|(_, k)| world.dist(k.anchor, goal))
        .map(|(k, _)| k)
}

/// The oracle's remaining cost in the state `obs`: the team's total of
/// planned moves ([`plan`]: greedy construction and local search) from
/// where the agents stand to see every cell free on the true map `free`
/// (row-major, the grid's size) and unknown on the team map, with scan
/// range `scan_range`. 0 when nothing is left to see; `None` when `free`
/// does not fit the grid. The privileged baseline of a lone agent's
/// decisions (`ppo.oracle_baseline`) reads it; no decision does.
pub fn remaining_moves(free: &[bool], scan_range: usize, obs: &CompactObs<'_>) -> Option<u64> {
    let (h, w) = (obs.height, obs.width);
    if free.len() != h * w || obs.cells.len() != h * w {
        return None;
    }
    let (mut world, starts, routes) = plan_from(free, scan_range, obs);
    Some(
        routes
            .iter()
            .zip(&starts)
            .map(|(r, &s)| world.route_cost(s, r))
            .sum(),
    )
}

/// The oracle's plan taken as goal-level decisions: a
/// [`crate::goals::GoalChooser`] that knows the true map (not an online
/// method) and re-plans at each decision ([`oracle_candidate`]); with no
/// waypoint for the agent it takes the nearest candidate (the
/// `nearest-goal` rule). So `oracle-goal` measures what full knowledge of
/// the map gives the goal-level executor (frontier clusters as goals, a
/// shortest path on the team map to each): the headroom of goal-level
/// decisions, against the `oracle`'s free moves.
#[derive(Debug, Default)]
pub struct OracleGoals {
    /// The episode's free cells and scan range.
    truth: Option<(Vec<bool>, usize)>,
    /// Per agent: the anchor of the goal it took last.
    held: Vec<Option<usize>>,
}

impl OracleGoals {
    pub fn new() -> Self {
        Self::default()
    }
}

impl crate::goals::GoalChooser for OracleGoals {
    fn choose(&mut self, v: &crate::goals::DecisionView<'_>) -> usize {
        if self.held.len() <= v.agent {
            self.held.resize(v.agent + 1, None);
        }
        let held = self.held[v.agent];
        let pick = self
            .truth
            .as_ref()
            .and_then(|(free, r)| oracle_candidate(free, *r, v.obs, v.agent, held, v.cands))
            .unwrap_or(0);
        self.held[v.agent] = v.cands.list.get(pick).map(|k| k.anchor);
        pick
    }

    fn begin(&mut self, env: &Env) {
        self.truth = Some((true_free(env), env.config().scan_range));
        self.held = vec![None; env.agents()];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EnvConfig;

    /// The teacher goes where the true map still hides a free cell: on the
    /// team map `#?..0..?#` the two frontier cells (1, 2) and (1, 6) are 2
    /// steps from the agent each, so the nearest-first order puts the left
    /// one first (candidate 0, the lower index). If the true map has a
    /// wall at (1, 1), the only target left is (1, 7), which the scan from
    /// (1, 6) sees (range 1): the oracle's first waypoint is that cell,
    /// candidate 1; with the wall at (1, 7) instead it is candidate 0.
    /// Worked by hand; no candidate the agent stands on is ever given.
    #[test]
    fn the_oracle_candidate_follows_the_true_map() {
        let text = "
            #########
            #?..0..?#
            #########";
        crate::planning::test_maps::with_obs(text, |obs| {
            let w = obs.width;
            let mut plans = crate::planning::Plans::default();
            plans.update(obs);
            let cfg = crate::goals::GoalConfig::default();
            let cands = crate::goals::candidates(obs, &plans, 0, &[None], 1, cfg, &mut Vec::new());
            assert_eq!(cands.len(), 2);
            assert_eq!(cands.list[0].anchor, w + 2);
            assert_eq!(cands.list[1].anchor, w + 6);
            let free_but = |wall: usize| -> Vec<bool> {
                (0..obs.cells.len())
                    .map(|c| c / w == 1 && (1..=7).contains(&(c % w)) && c != wall)
                    .collect()
            };
            assert_eq!(
                oracle_candidate(&free_but(w + 1), 1, obs, 0, None, &cands),
                Some(1)
            );
            assert_eq!(
                oracle_candidate(&free_but(w + 7), 1, obs, 0, None, &cands),
                Some(0)
            );
            // A goal held is kept while a candidate holds its anchor.
            assert_eq!(
                oracle_candidate(&free_but(w + 1), 1, obs, 0, Some(w + 2), &cands),
                Some(0)
            );
            // A true map of the wrong size gives nothing.
            assert_eq!(oracle_candidate(&[true; 3], 1, obs, 0, None, &cands), None);
        });
    }

    /// By hand: from column 4 with scan range 1, the two unknown ends
    /// (columns 1 and 7) are seen from columns 2 and 6, 2 + 4 = 6 moves
    /// either way round; with column 1 a wall only column 7 is left, 2
    /// moves; with both ends walls nothing is left.
    #[test]
    fn the_remaining_moves_are_the_plan_on_the_true_map() {
        let text = "
            #########
            #?..0..?#
            #########";
        crate::planning::test_maps::with_obs(text, |obs| {
            let w = obs.width;
            let free_but = |walls: &[usize]| -> Vec<bool> {
                (0..obs.cells.len())
                    .map(|c| c / w == 1 && (1..=7).contains(&(c % w)) && !walls.contains(&c))
                    .collect()
            };
            assert_eq!(remaining_moves(&free_but(&[]), 1, obs), Some(6));
            assert_eq!(remaining_moves(&free_but(&[w + 1]), 1, obs), Some(2));
            assert_eq!(remaining_moves(&free_but(&[w + 1, w + 7]), 1, obs), Some(0));
            assert_eq!(remaining_moves(&[true; 3], 1, obs), None);
        });
    }
    use crate::env::Scenario;
    use crate::episode::run_episode;
    use crate::grid::parse_ascii;

    /// A corridor map with the agents' digits (6 rows: the simulator's
    /// smallest grid), the corridor in row 2.
    fn corridor(row: &str) -> Env {
        let wall = "#".repeat(row.len());
        let text = format!("{wall}\n{wall}\n{row}\n{wall}\n{wall}\n{wall}");
        let m = parse_ascii(&text).unwrap();
        let s = Scenario::from_parts(m.grid, None, m.starts).unwrap();
        Env::from_scenario(EnvConfig::default(), s).unwrap()
    }

    #[test]
    fn a_corridor_is_walked_once_to_its_far_end() {
        // One agent at the left end of a 1 x 8 corridor, scan range 1: the
        // last target (2, 8) is seen from (2, 7), 6 moves away; nothing
        // shorter covers it.
        let env = corridor("#0.......#");
        assert_eq!(Oracle::new(0).planned_moves(&env), 6);
    }

    #[test]
    fn two_agents_split_a_corridor_between_them() {
        // Agents at both ends of a 1 x 12 corridor: after the initial scans
        // columns 3 to 10 are unknown, and every move reveals at most one
        // of them: 8 moves in all, shared between the two.
        let env = corridor("#0..........1#");
        let mut o = Oracle::new(0);
        assert_eq!(o.planned_moves(&env), 8);
        // Played under the simulator's rules it finishes in those moves.
        let s = Scenario::from_parts(env.grid().clone(), None, env.starts().to_vec()).unwrap();
        let mut played = Env::from_scenario(EnvConfig::default(), s).unwrap();
        o.begin(&played);
        let mut actions = vec![Action::Up; 2];
        while !played.is_done() {
            o.act(played.observation(), &mut actions);
            played.step(&actions).unwrap();
        }
        assert!(played.is_terminated());
        assert_eq!(played.moves().iter().sum::<u32>(), 8);
    }

    #[test]
    fn the_plan_covers_every_target_on_generated_maps() {
        for (kind, agents) in [(crate::MapKind::Maze, 1), (crate::MapKind::Office, 3)] {
            for seed in 0..5 {
                let cfg = EnvConfig {
                    map_kind: kind,
                    agents,
                    ..EnvConfig::default()
                };
                let mut o = Oracle::new(seed);
                let rec = run_episode(&cfg, seed, "oracle", &mut o).unwrap();
                assert!(rec.metrics.success, "{kind} {agents} seed {seed}");
                assert!(rec.metrics.amd >= rec.metrics.lower_bound_amd);
            }
        }
    }
}
