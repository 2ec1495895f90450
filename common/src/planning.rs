//! What every frontier planner shares: the frontier of the team map, each
//! agent's BFS distances through known free cells, the scan gain of a cell,
//! the step towards a goal (with the scan-gain tie-break), and the one rule
//! for an agent without a useful goal.
//!
//! Everything here reads the team map only ([`CompactObs`]): what the agents
//! have seen, exactly as a learned policy sees it.

use rand::seq::IndexedRandom;
use rand_chacha::ChaCha8Rng;

use crate::bfs::{Bfs, UNREACHED};
use crate::env::Action;
use crate::error::CommonError;
use crate::obs::{CELL_FREE, CELL_UNKNOWN, CELL_WALL, CompactObs};

/// How a planner picks among the moves that are equally short towards its
/// goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum TieBreak {
    /// The first shortest path found walking back from the goal (up, down,
    /// left, right order): the original planners' rule.
    #[default]
    Order,
    /// Among the moves that bring the agent one step closer, the one to the
    /// cell whose scan would reveal the most unknown cells; then up, down,
    /// left, right. (For `nearest-gain` the goals are every frontier cell
    /// at the nearest distance, so this also picks among them.)
    Gain,
    /// `gain+M` on the command line: the [`TieBreak::Gain`] move where its
    /// scan reveals at least `M` more unknown cells than the
    /// [`TieBreak::Order`] move's, the order move otherwise (a margin that
    /// keeps the order rule's one-way sweep where the reveals differ little,
    /// as along a maze corridor). `gain+0` is `gain`.
    GainOver(u32),
}

impl std::fmt::Display for TieBreak {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TieBreak::Order => f.write_str("order"),
            TieBreak::Gain => f.write_str("gain"),
            TieBreak::GainOver(m) => write!(f, "gain+{m}"),
        }
    }
}

impl std::str::FromStr for TieBreak {
    type Err = CommonError;
    fn from_str(s: &str) -> Result<Self, CommonError> {
        let t = s.trim().to_ascii_lowercase();
        match t.as_str() {
            "order" => Ok(TieBreak::Order),
            "gain" => Ok(TieBreak::Gain),
            _ => t
                .strip_prefix("gain+")
                .and_then(|m| m.parse::<u32>().ok())
                .map(|m| {
                    if m == 0 {
                        TieBreak::Gain
                    } else {
                        TieBreak::GainOver(m)
                    }
                })
                .ok_or_else(|| CommonError::TieBreak(s.to_string())),
        }
    }
}

/// The cell one move away from `cell` in direction `a`, if it is on the grid.
pub fn neighbour(h: usize, w: usize, cell: usize, a: Action) -> Option<usize> {
    let (r, c) = (cell / w, cell % w);
    match a {
        Action::Up if r > 0 => Some(cell - w),
        Action::Down if r + 1 < h => Some(cell + w),
        Action::Left if c > 0 => Some(cell - 1),
        Action::Right if c + 1 < w => Some(cell + 1),
        _ => None,
    }
}

/// Unknown cells within Chebyshev distance `r` of `cell`: what a scan from
/// there would reveal.
pub fn scan_gain(obs: &CompactObs<'_>, cell: usize, r: usize) -> u32 {
    count_window(obs, cell, r, |c| obs.cells[c] == CELL_UNKNOWN)
}

/// Cells within Chebyshev distance `r` of `cell` for which `pred` holds.
pub fn count_window(
    obs: &CompactObs<'_>,
    cell: usize,
    r: usize,
    pred: impl Fn(usize) -> bool,
) -> u32 {
    let (h, w) = (obs.height, obs.width);
    let (row, col) = (cell / w, cell % w);
    let mut n = 0;
    for rr in row.saturating_sub(r)..=(row + r).min(h - 1) {
        for cc in col.saturating_sub(r)..=(col + r).min(w - 1) {
            n += pred(rr * w + cc) as u32;
        }
    }
    n
}

/// Chebyshev distance between two cells of a `w`-wide grid.
pub fn chebyshev(w: usize, a: usize, b: usize) -> usize {
    (a / w).abs_diff(b / w).max((a % w).abs_diff(b % w))
}

/// The first move of a shortest path from the distance field's source to
/// `target` (walking back along strictly decreasing distances, neighbours
/// in up, down, left, right order).
pub fn first_move(dist: &[u32], h: usize, w: usize, target: usize) -> Option<Action> {
    let mut cell = target;
    if dist[cell] == 0 || dist[cell] == UNREACHED {
        return None;
    }
    while dist[cell] > 1 {
        let d = dist[cell];
        cell = Action::ALL
            .into_iter()
            .filter_map(|a| neighbour(h, w, cell, a))
            .find(|&n| dist[n] == d - 1)?;
    }
    // `cell` is at distance 1: next to the source.
    Action::ALL
        .into_iter()
        .find(|&a| neighbour(h, w, cell, opposite(a)).is_some_and(|s| dist[s] == 0))
}

/// The move that undoes `a`.
pub fn opposite(a: Action) -> Action {
    match a {
        Action::Up => Action::Down,
        Action::Down => Action::Up,
        Action::Left => Action::Right,
        Action::Right => Action::Left,
    }
}

/// Per team step: the frontier and every agent's distance field, with the
/// buffers kept between steps.
#[derive(Debug, Default)]
pub struct Plans {
    bfs: Bfs,
    /// Per agent: BFS distances from its cell through known free cells,
    /// team-mates as obstacles (through them when that is the only way to
    /// any frontier cell: it then waits behind them).
    pub dists: Vec<Vec<u32>>,
    /// Per agent: whether its field goes through team-mates.
    pub through: Vec<bool>,
    /// Frontier cells (known free next to unknown), in cell order.
    pub frontier: Vec<usize>,
    /// Scratch: a field from a goal set.
    goal_field: Vec<u32>,
    occupied: Vec<bool>,
}

impl Plans {
    /// Recomputes the frontier and every agent's field for `obs`.
    pub fn update(&mut self, obs: &CompactObs<'_>) {
        let (h, w) = (obs.height, obs.width);
        let k = obs.agents();
        self.frontier.clear();
        self.frontier
            .extend((0..h * w).filter(|&c| obs.is_frontier(c)));
        self.dists.resize_with(k, Vec::new);
        self.through.resize(k, false);
        self.occupied.clear();
        self.occupied.resize(h * w, false);
        for p in obs.positions {
            self.occupied[p.row() * w + p.col()] = true;
        }
        for i in 0..k {
            self.field(obs, i, false);
            let reaches = self.frontier.iter().any(|&f| self.dists[i][f] != UNREACHED);
            self.through[i] = !reaches;
            if !reaches {
                self.field(obs, i, true);
            }
        }
    }

    fn field(&mut self, obs: &CompactObs<'_>, i: usize, through_agents: bool) {
        let w = obs.width;
        let start = obs.positions[i].row() * w + obs.positions[i].col();
        let cells = obs.cells;
        let occupied = &self.occupied;
        self.bfs.run(
            obs.height,
            w,
            &[start],
            |c| cells[c] == CELL_FREE && (through_agents || !occupied[c]),
            |_, _| false,
        );
        self.dists[i].clone_from(&self.bfs.dist);
    }

    /// The cell agent `i` stands on.
    pub fn cell_of(obs: &CompactObs<'_>, i: usize) -> usize {
        obs.positions[i].row() * obs.width + obs.positions[i].col()
    }

    /// Agent `i`'s distance to `cell` ([`UNREACHED`] if it has no path).
    pub fn dist(&self, i: usize, cell: usize) -> u32 {
        self.dists[i][cell]
    }

    /// Agent `i`'s nearest frontier distance, if any frontier is reachable.
    pub fn nearest_frontier(&self, i: usize) -> Option<u32> {
        self.frontier
            .iter()
            .map(|&f| self.dists[i][f])
            .filter(|&d| d != UNREACHED)
            .min()
    }

    /// The move of agent `i` towards the nearest of `goals` (cells it can
    /// reach; those farther than the nearest are ignored), `None` when none
    /// is reachable or the agent stands on one. With [`TieBreak::Gain`] the
    /// move is the one, among those one step closer to a nearest goal,
    /// whose cell's scan (range `r`) reveals the most unknown cells.
    pub fn step_towards(
        &mut self,
        obs: &CompactObs<'_>,
        i: usize,
        goals: &[usize],
        tie: TieBreak,
        r: usize,
    ) -> Option<Action> {
        let d = &self.dists[i];
        let best = goals.iter().map(|&g| d[g]).min()?;
        if best == 0 || best == UNREACHED {
            return None;
        }
        let (h, w) = (obs.height, obs.width);
        let order_move = || {
            let g = goals.iter().copied().find(|&g| d[g] == best)?;
            first_move(d, h, w, g)
        };
        let margin = match tie {
            TieBreak::Order => return order_move(),
            TieBreak::Gain => None,
            TieBreak::GainOver(m) => Some(m),
        };
        let here = Self::cell_of(obs, i);
        // With a margin: the order move and the reveal the gain move must
        // reach to replace it.
        let order = margin.and_then(|m| {
            let a = order_move()?;
            let n = neighbour(h, w, here, a)?;
            Some((a, scan_gain(obs, n, r).saturating_add(m)))
        });
        let nearest: Vec<usize> = goals.iter().copied().filter(|&g| d[g] == best).collect();
        let cells = obs.cells;
        let occupied = &self.occupied;
        let through = self.through[i];
        self.bfs.run(
            h,
            w,
            &nearest,
            |c| cells[c] == CELL_FREE && (through || !occupied[c]),
            |_, _| false,
        );
        self.goal_field.clone_from(&self.bfs.dist);
        let mut choice: Option<(u32, Action)> = None;
        for a in Action::ALL {
            let Some(n) = neighbour(h, w, here, a) else {
                continue;
            };
            if self.dists[i][n] != 1 || self.goal_field[n] != best - 1 {
                continue;
            }
            let gain = scan_gain(obs, n, r);
            if choice.is_none_or(|(g, _)| gain > g) {
                choice = Some((gain, a));
            }
        }
        match (order, choice) {
            (Some((a, needed)), Some((g, _))) if g < needed => Some(a),
            (_, c) => c.map(|(_, a)| a),
        }
    }
}

/// The one rule for an agent without a useful goal, the same in every
/// planner: there is no stay action, so it moves into a known wall (or the
/// grid's edge) next to it (a step that costs no move), checked up, down,
/// left, right; when a
/// team-mate stands next to it, or no wall is there, it instead takes a
/// random move onto a known free neighbour (a move; it makes room in a
/// corridor), and plays up when there is none.
pub fn idle_move(obs: &CompactObs<'_>, i: usize, rng: &mut ChaCha8Rng) -> Action {
    let (h, w) = (obs.height, obs.width);
    let here = Plans::cell_of(obs, i);
    let occupied = |c: usize| {
        obs.positions
            .iter()
            .enumerate()
            .any(|(j, p)| j != i && p.row() * w + p.col() == c)
    };
    let mate_next = Action::ALL
        .into_iter()
        .filter_map(|a| neighbour(h, w, here, a))
        .any(occupied);
    if !mate_next {
        let wall = Action::ALL
            .into_iter()
            .find(|&a| neighbour(h, w, here, a).is_none_or(|n| obs.cells[n] == CELL_WALL));
        if let Some(a) = wall {
            return a;
        }
    }
    random_free_move(obs, i, rng)
}

/// A seeded random move onto a known free neighbour no team-mate stands on
/// (up when there is none).
pub fn random_free_move(obs: &CompactObs<'_>, i: usize, rng: &mut ChaCha8Rng) -> Action {
    let (h, w) = (obs.height, obs.width);
    let here = Plans::cell_of(obs, i);
    let occupied = |c: usize| obs.positions.iter().any(|p| p.row() * w + p.col() == c);
    let open: Vec<Action> = Action::ALL
        .into_iter()
        .filter(|&a| {
            neighbour(h, w, here, a).is_some_and(|n| obs.cells[n] == CELL_FREE && !occupied(n))
        })
        .collect();
    *open.choose(rng).unwrap_or(&Action::Up)
}

/// Every agent's move towards its goal set (`goals[i]`; `None`: no useful
/// goal, so the idle rule), as every planner makes it.
pub fn walk(
    plans: &mut Plans,
    obs: &CompactObs<'_>,
    goals: &[Option<Vec<usize>>],
    tie: TieBreak,
    r: usize,
    rng: &mut ChaCha8Rng,
    actions: &mut [Action],
) {
    for (i, action) in actions.iter_mut().enumerate() {
        let step = goals[i]
            .as_deref()
            .and_then(|g| plans.step_towards(obs, i, g, tie, r));
        *action = match step {
            Some(a) => a,
            None => idle_move(obs, i, rng),
        };
    }
}

#[cfg(test)]
pub(crate) mod test_maps {
    use crate::env::Action;
    use crate::grid::Pos;
    use crate::obs::{CELL_FREE, CELL_UNKNOWN, CELL_WALL, CompactObs};
    use crate::policy::TeamPolicy;

    /// The actions `policy` takes on the team map `text` (see [`team_view`]).
    pub fn act(policy: &mut dyn TeamPolicy, text: &str) -> Vec<Action> {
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

    /// `f` of the team map `text` (see [`team_view`]) as a [`CompactObs`].
    pub fn with_obs<R>(text: &str, f: impl FnOnce(&CompactObs<'_>) -> R) -> R {
        let (h, w, cells, positions) = team_view(text);
        f(&CompactObs {
            height: h,
            width: w,
            cells: &cells,
            positions: &positions,
        })
    }

    /// A team map from ASCII: `#` known wall, `.` known free, `?` unknown,
    /// digits agents on known free cells.
    pub fn team_view(text: &str) -> (usize, usize, Vec<u8>, Vec<Pos>) {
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
}

#[cfg(test)]
mod tests {
    use super::test_maps::team_view;
    use super::*;
    use rand::SeedableRng;

    fn obs_of<'a>(v: &'a (usize, usize, Vec<u8>, Vec<crate::Pos>)) -> CompactObs<'a> {
        CompactObs {
            height: v.0,
            width: v.1,
            cells: &v.2,
            positions: &v.3,
        }
    }

    #[test]
    fn scan_gain_counts_unknown_cells_in_the_window() {
        // Around (1, 2): the 3 x 3 window holds the two '?' of row 0 and the
        // one of row 2; at range 2 also (1, 4).
        let v = team_view(
            "
            #??..
            #...?
            #.?..",
        );
        let o = obs_of(&v);
        assert_eq!(scan_gain(&o, 7, 1), 3);
        assert_eq!(scan_gain(&o, 7, 2), 4);
    }

    /// An agent at (2, 2) below a row of unknown cells, its goal (1, 4).
    const FRONT_ROW: &str = "
        #?????
        #.....
        #.0...
        #.....
        ######";

    #[test]
    fn gain_tie_break_takes_the_move_that_reveals_more() {
        // The agent at (2, 2) is 3 steps from the frontier cell (1, 4); Up
        // and Right both bring it one step closer. The order rule walks back
        // from the goal (down first, then left) and goes Right; the gain
        // rule compares the scans: Up's cell (1, 2) sees the three '?' at
        // (0, 1..=3), Right's cell (2, 3) sees none, so it goes Up.
        let v = team_view(FRONT_ROW);
        let o = obs_of(&v);
        let mut p = Plans::default();
        p.update(&o);
        let goal = [v.1 + 4]; // (1, 4)
        assert_eq!(
            p.step_towards(&o, 0, &goal, TieBreak::Order, 1),
            Some(Action::Right)
        );
        assert_eq!(
            p.step_towards(&o, 0, &goal, TieBreak::Gain, 1),
            Some(Action::Up)
        );
    }

    #[test]
    fn the_gain_margin_keeps_the_order_move_unless_the_reveal_beats_it() {
        // The map of the test above: the order move (Right) reveals 0 cells,
        // the gain move (Up) 3. A margin of 3 still takes Up (3 >= 0 + 3), a
        // margin of 4 keeps Right.
        let v = team_view(FRONT_ROW);
        let o = obs_of(&v);
        let mut p = Plans::default();
        p.update(&o);
        let goal = [v.1 + 4];
        assert_eq!(
            p.step_towards(&o, 0, &goal, TieBreak::GainOver(3), 1),
            Some(Action::Up)
        );
        assert_eq!(
            p.step_towards(&o, 0, &goal, TieBreak::GainOver(4), 1),
            Some(Action::Right)
        );
    }

    #[test]
    fn tie_breaks_parse_and_print_back() {
        for (text, tie) in [
            ("order", TieBreak::Order),
            ("gain", TieBreak::Gain),
            ("gain+0", TieBreak::Gain),
            ("Gain+3", TieBreak::GainOver(3)),
        ] {
            let parsed: TieBreak = text.parse().unwrap();
            assert_eq!(parsed, tie, "{text}");
            assert_eq!(parsed.to_string().parse::<TieBreak>().unwrap(), tie);
        }
        for bad in ["gain+", "gain+-1", "gain+x", "random"] {
            assert!(bad.parse::<TieBreak>().is_err(), "{bad}");
        }
    }

    #[test]
    fn idle_agents_bump_a_wall_unless_a_team_mate_is_next_to_them() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let v = team_view(
            "
            #####
            #0..#
            #...#
            #..1#
            #####",
        );
        let o = obs_of(&v);
        // Agent 0 has walls up and left: up first.
        assert_eq!(idle_move(&o, 0, &mut rng), Action::Up);
        assert_eq!(idle_move(&o, 1, &mut rng), Action::Down);
        let v = team_view(
            "
            #####
            #01.#
            #####",
        );
        let o = obs_of(&v);
        // Agent 1 is next to agent 0: it steps away, right (the only free move).
        assert_eq!(idle_move(&o, 1, &mut rng), Action::Right);
    }
}
