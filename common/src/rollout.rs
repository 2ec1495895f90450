//! One step of policy improvement over `tour` for an agent alone: at a
//! goal decision, each of the nearest candidates (and `tour`'s own) is
//! tried on a copy of the episode that goes on from the decision's state on
//! the true map ([`Env::resumed`]): the agent walks to that candidate under
//! the goal-level executor until its next decision is due, then the `tour`
//! planner plays until the map is explored. The candidate whose rollout
//! needs the fewest moves is the rollout's choice. The rollouts are played
//! on the true map, so the choice is not an online method: the
//! `rollout-goal` evaluation policy (kind `oracle`) and the `rollout-alone`
//! imitation teacher (training time only; no decision of a trained policy
//! reads it) use it.
//!
//! Rollout policy improvement (Bertsekas and Tsitsiklis, *Neuro-Dynamic
//! Programming*, 1996, section 6.1): on the map it is rolled out on, the
//! choice costs no more than `tour`'s own candidate, which is one of those
//! tried. A student of it sees only the team map, so what it can learn is
//! the choice that is best on average over the maps that agree with what
//! the team knows.

use crate::env::{Action, Env, EnvConfig};
use crate::error::Result;
use crate::goals::{
    Candidate, Candidates, DecisionView, GoalChooser, GoalConfig, GoalLevel, NearestGoal,
    assignment_at, teacher_candidate,
};
use crate::grid::{Grid, Pos};
use crate::obs::CompactObs;
use crate::planning::TieBreak;
use crate::policy::TeamPolicy;
use crate::tour::{Tour, TourConfig};

/// How many of the nearest candidates a rollout decision tries, besides
/// `tour`'s own (each is one rollout to the episode's end).
pub const ROLLOUT_CANDIDATES: usize = 4;

/// The candidate that overlaps the first cluster of the agent's route if
/// `tour` (its defaults) re-planned the team now: `tour` as goal-level
/// decisions (the `tour-alone` teacher's target; 0, the nearest, when no
/// candidate overlaps it).
#[derive(Debug, Clone, Copy, Default)]
pub struct TourGoals;

impl TourGoals {
    /// `tour`'s candidate in the state of `view`, if one overlaps its
    /// first cluster.
    pub fn pick(view: &DecisionView<'_>) -> Option<usize> {
        let planned = Tour::first_clusters(view.obs, TourConfig::default());
        teacher_candidate(view.cands, &planned, view.agent, true).map(|k| k as usize)
    }
}

impl GoalChooser for TourGoals {
    fn choose(&mut self, view: &DecisionView<'_>) -> usize {
        Self::pick(view).unwrap_or(0)
    }
}

/// The candidate holding the cluster the `assignment` planner gives the
/// deciding agent when it re-assigns the whole team in the state of the
/// view (path lengths alone, clusters of `cluster` cells: the `assignment`
/// teacher's target), as goal-level decisions; 0, the nearest, when that
/// cluster is not a candidate. The base of the team rollouts.
#[derive(Debug, Clone, Copy)]
pub struct AssignmentGoals {
    pub cluster: usize,
}

impl AssignmentGoals {
    /// `assignment`'s candidate in the state of `view`, if it is one.
    pub fn pick(&self, view: &DecisionView<'_>) -> Option<usize> {
        let planned = assignment_at(view.obs, view.plans, self.cluster, &mut Vec::new());
        teacher_candidate(view.cands, &planned, view.agent, false).map(|k| k as usize)
    }
}

impl GoalChooser for AssignmentGoals {
    fn choose(&mut self, view: &DecisionView<'_>) -> usize {
        self.pick(view).unwrap_or(0)
    }
}

/// The map whose free cells are `free` (row-major, `h * w`).
pub(crate) fn grid_of(free: &[bool], h: usize, w: usize) -> Result<Grid> {
    let mut grid = Grid::open(h, w)?;
    for (c, &f) in free.iter().enumerate() {
        grid.set_wall(Pos::new(c / w, c % w), !f);
    }
    Ok(grid)
}

/// The moves a team of one needs from the state `obs` on the true map
/// `grid` to the end of the episode when it takes the goal `first` (one of
/// its candidates under the executor `goals`, with the scan range and step
/// limit of `cfg`): it walks there under the executor until its next
/// decision is due, then `tour` (its defaults, started afresh) plays to the
/// end. The step limit counts from `obs`.
pub fn rollout_moves(
    cfg: &EnvConfig,
    grid: Grid,
    obs: &CompactObs<'_>,
    goals: GoalConfig,
    first: &Candidate,
) -> Result<u32> {
    let mut env = Env::resumed(cfg.clone(), grid, obs)?;
    // The executor walks to `first`; its chooser is never asked.
    let mut leg = GoalLevel::new(NearestGoal, goals, 0).with_tie(TieBreak::Gain);
    leg.begin(&env);
    leg.hold(0, first);
    let mut actions = vec![Action::Up; env.agents()];
    while !env.is_done() && !leg.decides_next(&env.observation(), 0) {
        leg.act(env.observation(), &mut actions);
        env.step(&actions)?;
    }
    let mut tour = Tour::new(0, TourConfig::default());
    tour.begin(&env);
    while !env.is_done() {
        tour.act(env.observation(), &mut actions);
        env.step(&actions)?;
    }
    Ok(env.moves().iter().sum())
}

/// The moves of the whole team (summed over its agents) from the state
/// `obs` on the true map `grid` to the end of the episode when agent
/// `agent` takes the goal `first` (one of its candidates under the
/// executor `goals`): the team plays the executor from there, `agent` on
/// `first` and each team-mate on the anchor of the goal it holds (`held`,
/// while that cell is a frontier cell), and every later decision of any
/// agent takes [`AssignmentGoals`]' goal (the executor's cluster size), to
/// the episode's end. The step limit (`cfg`, with the team's size) counts
/// from `obs`.
pub fn team_rollout_moves(
    cfg: &EnvConfig,
    grid: Grid,
    obs: &CompactObs<'_>,
    goals: GoalConfig,
    agent: usize,
    held: &[Option<usize>],
    first: &Candidate,
) -> Result<u32> {
    let base = AssignmentGoals {
        cluster: goals.cluster,
    };
    let team = GoalLevel::new(base, goals, 0).with_tie(TieBreak::Gain);
    team_rollout_moves_by(cfg, grid, obs, agent, held, first, team)
}

/// [`team_rollout_moves`] with the later decisions taken by `team` (a
/// fresh executor over any chooser, e.g. a learned policy's, whose
/// settings the rollout plays) in place of `assignment`'s goals.
pub fn team_rollout_moves_by<C: GoalChooser>(
    cfg: &EnvConfig,
    grid: Grid,
    obs: &CompactObs<'_>,
    agent: usize,
    held: &[Option<usize>],
    first: &Candidate,
    mut team: GoalLevel<C>,
) -> Result<u32> {
    let mut env = Env::resumed(cfg.clone(), grid, obs)?;
    team.begin(&env);
    for (j, h) in held.iter().enumerate().take(env.agents()) {
        if let Some(a) = h.filter(|&a| j != agent && obs.is_frontier(a)) {
            let goal = Candidate {
                cells: vec![a],
                anchor: a,
            };
            team.hold(j, &goal);
        }
    }
    team.hold(agent, first);
    let mut actions = vec![Action::Up; env.agents()];
    while !env.is_done() {
        team.act(env.observation(), &mut actions);
        env.step(&actions)?;
    }
    Ok(env.moves().iter().sum())
}

/// The candidate of `cands` whose cost (`cost`, one rollout each) is the
/// least among the first [`ROLLOUT_CANDIDATES`] and the base policy's own
/// (`base`): ties go to the base's, then to the nearer. With the cost of
/// each candidate tried. The rollouts are independent: two threads share
/// them.
pub(crate) fn cheapest_by_rollouts(
    cands: &Candidates,
    base: Option<usize>,
    cost: impl Fn(&Candidate) -> Result<u32> + Sync,
) -> Result<(usize, Vec<(usize, u32)>)> {
    let mut tried: Vec<usize> = (0..cands.len().min(ROLLOUT_CANDIDATES)).collect();
    if let Some(t) = base.filter(|&t| t < cands.len() && !tried.contains(&t)) {
        tried.push(t);
    }
    let roll = |ks: &[usize]| -> Result<Vec<(usize, u32)>> {
        ks.iter().map(|&k| Ok((k, cost(&cands.list[k])?))).collect()
    };
    let (a, b) = tried.split_at(tried.len() / 2);
    let (ra, rb) = std::thread::scope(|s| {
        let other = s.spawn(|| roll(b));
        (roll(a), other.join())
    });
    let mut costs = ra?;
    match rb {
        Ok(r) => costs.extend(r?),
        Err(panic) => std::panic::resume_unwind(panic),
    }
    let best = costs
        .iter()
        .min_by_key(|&&(k, m)| (m, Some(k) != base, k))
        .map_or(0, |&(k, _)| k);
    Ok((best, costs))
}

/// The team rollout's choice among `cands` (agent `agent`'s candidates in
/// the state `obs` of a team, by the executor `goals`) on the true map
/// `free`: each of the first [`ROLLOUT_CANDIDATES`] and `assignment`'s own
/// (`base`, [`AssignmentGoals`]) is rolled out ([`team_rollout_moves`],
/// the team-mates on their `held` goals), and the one whose rollout needs
/// the fewest team moves is taken; ties go to `assignment`'s, then to the
/// nearer. With the team moves of each candidate tried, nearest first.
#[allow(clippy::too_many_arguments)]
pub fn team_rollout_choice(
    cfg: &EnvConfig,
    free: &[bool],
    obs: &CompactObs<'_>,
    goals: GoalConfig,
    cands: &Candidates,
    agent: usize,
    held: &[Option<usize>],
    base: Option<usize>,
) -> Result<(usize, Vec<(usize, u32)>)> {
    let grid = grid_of(free, obs.height, obs.width)?;
    cheapest_by_rollouts(cands, base, |c| {
        team_rollout_moves(cfg, grid.clone(), obs, goals, agent, held, c)
    })
}

/// [`team_rollout_choice`] with the later decisions of every rollout taken
/// by a fresh executor from `make` (one per rollout, e.g. a learned
/// policy's greedy choice) and `base` that chooser's own candidate here;
/// ties go to `base`, then to the nearer.
#[allow(clippy::too_many_arguments)]
pub fn team_rollout_choice_by<C: GoalChooser>(
    cfg: &EnvConfig,
    free: &[bool],
    obs: &CompactObs<'_>,
    cands: &Candidates,
    agent: usize,
    held: &[Option<usize>],
    base: Option<usize>,
    make: impl Fn() -> GoalLevel<C> + Sync,
) -> Result<(usize, Vec<(usize, u32)>)> {
    let grid = grid_of(free, obs.height, obs.width)?;
    cheapest_by_rollouts(cands, base, |c| {
        team_rollout_moves_by(cfg, grid.clone(), obs, agent, held, c, make())
    })
}

/// The rule "one rolled-out step over a chooser": at every decision (any
/// team size) the candidate whose team rollout on the true map
/// ([`team_rollout_choice_by`], the team-mates on their held goals) is
/// cheapest when every later decision is the chooser's own (`make`: a
/// fresh executor per rollout) and the chooser's own candidate here is
/// the base. With a learned policy's greedy choice as the chooser, this
/// is one step of policy improvement over that policy, privileged (the
/// true map is read at `begin`).
pub struct RolloutOver<C, F> {
    make: F,
    /// The chooser's own pick at a decision (from one `make`).
    base: C,
    truth: Option<(Vec<bool>, EnvConfig)>,
}

impl<C, F> std::fmt::Debug for RolloutOver<C, F> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RolloutOver").finish_non_exhaustive()
    }
}

impl<C: GoalChooser, F: Fn() -> GoalLevel<C> + Sync + Send> RolloutOver<C, F> {
    pub fn new(make: F) -> Self {
        let base = make().chooser;
        Self {
            make,
            base,
            truth: None,
        }
    }
}

impl<C: GoalChooser, F: Fn() -> GoalLevel<C> + Sync + Send> GoalChooser for RolloutOver<C, F> {
    fn choose(&mut self, view: &DecisionView<'_>) -> usize {
        let base = self.base.choose(view).min(view.cands.len() - 1);
        let Some((free, cfg)) = &self.truth else {
            return base;
        };
        team_rollout_choice_by(
            cfg,
            free,
            view.obs,
            view.cands,
            view.agent,
            view.held,
            Some(base),
            &self.make,
        )
        .map_or(base, |(k, _)| k)
    }

    fn begin(&mut self, env: &Env) {
        self.truth = Some((crate::oracle::true_free(env), env.config().clone()));
        self.base.begin(env);
    }
}

/// The rollout's choice among `cands` (agent 0's candidates, alone, in
/// the state `obs`, by the executor `goals`) on the true map `free`:
/// each of the first [`ROLLOUT_CANDIDATES`] and `tour`'s own (`tour_pick`)
/// is rolled out ([`rollout_moves`]), and the one with the fewest moves is
/// taken; ties go to `tour`'s, then to the nearer. With the moves of each
/// candidate tried, nearest first.
pub fn rollout_choice(
    cfg: &EnvConfig,
    free: &[bool],
    obs: &CompactObs<'_>,
    goals: GoalConfig,
    cands: &Candidates,
    tour_pick: Option<usize>,
) -> Result<(usize, Vec<(usize, u32)>)> {
    let grid = grid_of(free, obs.height, obs.width)?;
    cheapest_by_rollouts(cands, tour_pick, |c| {
        rollout_moves(cfg, grid.clone(), obs, goals, c)
    })
}

/// The `rollout-goal` rule: a team of one takes [`rollout_choice`]'s
/// candidate at every decision, a larger team [`team_rollout_choice`]'s
/// (the true map read at `begin`).
#[derive(Debug)]
pub struct RolloutGoals {
    goals: GoalConfig,
    truth: Option<(Vec<bool>, EnvConfig)>,
}

impl RolloutGoals {
    /// The rule for the executor `goals` (the rollouts use the same one).
    pub fn new(goals: GoalConfig) -> Self {
        Self { goals, truth: None }
    }
}

impl GoalChooser for RolloutGoals {
    fn choose(&mut self, view: &DecisionView<'_>) -> usize {
        let Some((free, cfg)) = &self.truth else {
            return TourGoals::pick(view).unwrap_or(0);
        };
        if view.obs.agents() == 1 {
            let tour = TourGoals::pick(view);
            rollout_choice(cfg, free, view.obs, self.goals, view.cands, tour)
                .map_or(tour.unwrap_or(0), |(k, _)| k)
        } else {
            let base = AssignmentGoals {
                cluster: self.goals.cluster,
            }
            .pick(view);
            team_rollout_choice(
                cfg, free, view.obs, self.goals, view.cands, view.agent, view.held, base,
            )
            .map_or(base.unwrap_or(0), |(k, _)| k)
        }
    }

    fn begin(&mut self, env: &Env) {
        self.truth = Some((crate::oracle::true_free(env), env.config().clone()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::goals::candidates;
    use crate::planning::Plans;
    use crate::planning::test_maps::with_obs;

    /// A corridor with a dead end on each side of the agent, one unknown
    /// cell deep on the left and three on the right (true map
    /// `#..0....#` in a map of walls; the grid's smallest height is 6). The team map knows the
    /// agent's 3 x 3 scan; the frontier cells are (1, 2) and (1, 4), one
    /// move each. Worked by hand, with scans of range 1:
    /// - left first: 1 move to (1, 2) reveals (1, 1); then right, 2 moves
    ///   to (1, 4) and 2 more to (1, 6), whose scan reveals (1, 7), the
    ///   last unknown cell: 5 moves;
    /// - right first: 1 move to (1, 4), then `tour` goes on right (its
    ///   route (1, 5) then (1, 2) costs 1 + 3 against 2 + 3), 2 moves to
    ///   (1, 6), then 4 back to (1, 2): 7 moves.
    ///
    /// The rollout takes the left end first; `tour`'s candidate after the
    /// first move right is the nearer one, (1, 5).
    #[test]
    fn the_rollout_takes_the_short_dead_end_first() {
        let team = "
            #########
            #?.0.???#
            #########
            #########
            #########
            #########";
        let truth = "#########\n#..0....#\n#########\n#########\n#########\n#########";
        with_obs(team, |obs| {
            let free: Vec<bool> = truth
                .lines()
                .flat_map(|l| l.bytes())
                .map(|b| b != b'#')
                .collect();
            let goals = GoalConfig {
                cluster: 1,
                ..GoalConfig::default()
            };
            let mut plans = Plans::default();
            plans.update(obs);
            let cands = candidates(obs, &plans, 0, &[None], 1, goals, &mut Vec::new());
            assert_eq!(cands.len(), 2);
            let cfg = EnvConfig {
                height: 6,
                width: 9,
                agents: 1,
                ..EnvConfig::default()
            };
            let (best, costs) = rollout_choice(&cfg, &free, obs, goals, &cands, None).unwrap();
            let left = cands.list.iter().position(|c| c.anchor == 9 + 2).unwrap();
            let right = 1 - left;
            let moves = |k: usize| costs.iter().find(|c| c.0 == k).unwrap().1;
            assert_eq!(moves(left), 5);
            assert_eq!(moves(right), 7);
            assert_eq!(best, left);
        });
    }

    /// On generated offices and mazes, alone: a resumed episode goes on as
    /// the episode itself does (the same actions give the same team maps,
    /// moves and end), and at every decision of `tour`'s goals the
    /// rollout's choice costs the fewest moves of those tried, never more
    /// than `tour`'s own candidate.
    #[test]
    fn a_resumed_episode_goes_on_and_the_rollout_is_never_worse_than_tour() {
        use crate::mapgen::MapKind;
        for (kind, seed) in [(MapKind::Office, 3), (MapKind::Maze, 4)] {
            let cfg = EnvConfig {
                map_kind: kind,
                agents: 1,
                ..EnvConfig::default()
            };
            let goals = GoalConfig {
                max_candidates: 32,
                cluster: 3,
                ..GoalConfig::default()
            };
            let mut env = Env::new(cfg.clone(), seed).unwrap();
            let free = crate::oracle::true_free(&env);
            let mut policy = GoalLevel::new(TourGoals, goals, 0).with_tie(TieBreak::Gain);
            policy.begin(&env);
            let mut actions = vec![Action::Up];
            let (mut checked, mut t) = (0, 0);
            while !env.is_done() {
                if t % 15 == 5 {
                    let obs = env.observation();
                    let mut plans = Plans::default();
                    plans.update(&obs);
                    let cands = candidates(&obs, &plans, 0, &[None], 1, goals, &mut Vec::new());
                    if !cands.is_empty() {
                        let view = DecisionView {
                            obs: &obs,
                            plans: &plans,
                            agent: 0,
                            cands: &cands,
                            agents: &[],
                            held: &[None],
                        };
                        let tour = TourGoals::pick(&view);
                        let (best, costs) =
                            rollout_choice(&cfg, &free, &obs, goals, &cands, tour).unwrap();
                        let cost = |k: usize| costs.iter().find(|c| c.0 == k).map(|c| c.1);
                        let least = costs.iter().map(|c| c.1).min().unwrap();
                        assert_eq!(cost(best), Some(least));
                        if let Some(tour) = tour {
                            assert!(cost(best) <= cost(tour));
                        }
                        checked += 1;
                    }
                    // The resumed copy, stepped with the episode's own
                    // actions from here, stays the same episode.
                    let mut copy = Env::resumed(cfg.clone(), env.grid().clone(), &obs).unwrap();
                    let mut twin = env.clone();
                    let mut p2 = GoalLevel::new(TourGoals, goals, 0).with_tie(TieBreak::Gain);
                    p2.begin(&twin);
                    let before = twin.moves()[0];
                    while !twin.is_done() {
                        p2.act(twin.observation(), &mut actions);
                        twin.step(&actions).unwrap();
                        copy.step(&actions).unwrap();
                        assert_eq!(copy.team_map(), twin.team_map());
                        assert_eq!(copy.positions(), twin.positions());
                        assert_eq!(copy.is_done(), twin.is_done());
                    }
                    assert_eq!(copy.moves()[0], twin.moves()[0] - before);
                }
                policy.act(env.observation(), &mut actions);
                env.step(&actions).unwrap();
                t += 1;
            }
            assert!(checked >= 5, "{kind:?}: {checked} states checked");
        }
    }

    /// On generated teams (3 agents in an office, 2 in a maze), played by
    /// `assignment`'s goals: at a decision of each agent in turn, (a) the
    /// team rollout of a candidate on an episode resumed from the team map
    /// costs what the same team play costs on a copy of the episode itself
    /// (its true state, not a resumed one: the resumed team goes on as the
    /// episode would), (b) the team rollout's choice costs the fewest
    /// team moves of those tried, never more than `assignment`'s own, and
    /// (c) the rollout over a chooser ([`team_rollout_choice_by`]) with
    /// `assignment`'s goals as the chooser gives the same choice and costs.
    #[test]
    fn a_resumed_team_goes_on_and_the_team_rollout_is_never_worse_than_assignment() {
        use crate::mapgen::MapKind;
        for (kind, agents, seed) in [(MapKind::Office, 3, 5), (MapKind::Maze, 2, 6)] {
            let cfg = EnvConfig {
                map_kind: kind,
                agents,
                ..EnvConfig::default()
            };
            let goals = GoalConfig {
                max_candidates: 32,
                cluster: 3,
                wait_behind: true,
                decide_every: 20,
                ..GoalConfig::default()
            };
            let base = AssignmentGoals { cluster: 3 };
            let mut env = Env::new(cfg.clone(), seed).unwrap();
            let free = crate::oracle::true_free(&env);
            let mut policy = GoalLevel::new(base, goals, 0).with_tie(TieBreak::Gain);
            policy.begin(&env);
            let mut actions = vec![Action::Up; agents];
            let (mut checked, mut differ, mut t) = (0, 0, 0);
            while !env.is_done() {
                let i = t % agents;
                if t % 7 == 3 {
                    let obs = env.observation();
                    let held = policy.anchors().to_vec();
                    let mut plans = Plans::default();
                    plans.update(&obs);
                    let cands = candidates(&obs, &plans, i, &held, 1, goals, &mut Vec::new());
                    if !cands.is_empty() {
                        let view = DecisionView {
                            obs: &obs,
                            plans: &plans,
                            agent: i,
                            cands: &cands,
                            agents: &[],
                            held: &held,
                        };
                        let pick = base.pick(&view);
                        let (best, costs) =
                            team_rollout_choice(&cfg, &free, &obs, goals, &cands, i, &held, pick)
                                .unwrap();
                        let cost = |k: usize| costs.iter().find(|c| c.0 == k).map(|c| c.1);
                        let least = costs.iter().map(|c| c.1).min().unwrap();
                        assert_eq!(cost(best), Some(least));
                        if let Some(p) = pick {
                            assert!(cost(best) <= cost(p));
                        }
                        // The generic rollout over a chooser, with
                        // `assignment`'s goals as the chooser, is the same.
                        let make = || GoalLevel::new(base, goals, 0).with_tie(TieBreak::Gain);
                        let by =
                            team_rollout_choice_by(&cfg, &free, &obs, &cands, i, &held, pick, make)
                                .unwrap();
                        assert_eq!(by, (best, costs.clone()), "{kind:?} step {t}");
                        differ += usize::from(Some(best) != pick);
                        // (a): the same play on a copy of the episode.
                        let k = best;
                        let mut twin = env.clone();
                        let before: u32 = twin.moves().iter().sum();
                        let mut team = GoalLevel::new(base, goals, 0).with_tie(TieBreak::Gain);
                        team.begin(&twin);
                        for (j, h) in held.iter().enumerate() {
                            if let Some(a) = h.filter(|&a| j != i && obs.is_frontier(a)) {
                                let g = Candidate {
                                    cells: vec![a],
                                    anchor: a,
                                };
                                team.hold(j, &g);
                            }
                        }
                        team.hold(i, &cands.list[k]);
                        while !twin.is_done() {
                            team.act(twin.observation(), &mut actions);
                            twin.step(&actions).unwrap();
                        }
                        let after: u32 = twin.moves().iter().sum();
                        assert_eq!(cost(k), Some(after - before), "{kind:?} step {t}");
                        checked += 1;
                    }
                }
                policy.act(env.observation(), &mut actions);
                env.step(&actions).unwrap();
                t += 1;
            }
            assert!(checked >= 5, "{kind:?}: {checked} states checked");
            eprintln!("{kind:?}: {differ} of {checked} team rollouts leave assignment's goal");
        }
    }
}
