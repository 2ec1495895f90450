//! The built-in team policies of `learner eval` and their registry: the
//! classical baselines that see only the team map (exactly what the learned
//! agents see): nearest-frontier exploration (Yamauchi 1997), coordinated
//! frontier assignment (Burgard et al. 2005, paper eq. 9), the stronger
//! planners of [`crate::planners`], a uniformly random policy, and the
//! full-map [`crate::oracle`] (not an online method). Both frontier methods
//! here re-plan every step on BFS paths through known free cells.

use std::fmt;
use std::str::FromStr;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::env::{Action, Env, random_actions};
use crate::error::CommonError;
use crate::obs::CompactObs;
use crate::oracle::Oracle;
use crate::planners::{Assignment, AssignmentConfig, Leftover, MinPos, Utility, UtilityConfig};
use crate::planning::{Plans, TieBreak, walk};
use crate::policy::{PolicyKind, TeamPolicy};

/// The built-in policies of `learner eval`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Baseline {
    Coordinated,
    CoordinatedGain,
    Nearest,
    NearestGain,
    MinPos,
    Utility,
    Assignment,
    /// [`crate::tour::Tour`]: routes over the known frontier clusters.
    Tour,
    /// [`crate::goals::GoalLevel`] with [`crate::goals::NearestGoal`]: the
    /// reference rule of goal-level policies.
    NearestGoal,
    Random,
    Oracle,
    /// [`crate::goals::GoalLevel`] with [`crate::oracle::OracleGoals`]: the
    /// oracle's plan as goal-level decisions (knows the true map).
    OracleGoal,
    /// [`crate::goals::GoalLevel`] with [`crate::rollout::RolloutGoals`]:
    /// one step of rollout improvement on the true map (knows it) over
    /// `tour` alone and over `assignment`'s goals in teams.
    RolloutGoal,
    /// [`crate::goals::GoalLevel`] with [`crate::sampled::SampledRollout`]:
    /// `rollout-goal`'s step on maps sampled to agree with the team map in
    /// place of the true map (online).
    RolloutSampled,
}

/// Planner parameters from the command line: `None` keeps each planner's
/// default. Only the planners that have a parameter read it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlannerParams {
    /// `coordinated`: the path-cost weight of eq. 9; `utility`: the weight
    /// of a step against one cell of information gain.
    pub beta: Option<f64>,
    /// `coordinated`: the utility-discount range around an assigned target;
    /// `utility`: the claim range around an assigned target.
    pub range: Option<usize>,
    /// `assignment`: the largest frontier cluster, in cells.
    pub cluster: Option<usize>,
    /// Every frontier planner: how equally short moves are chosen.
    pub tie_break: Option<TieBreak>,
    /// `assignment`: what the agents it leaves over do.
    pub leftover: Option<Leftover>,
    /// `rollout-sampled`: the sampled maps per decision.
    pub samples: Option<usize>,
}

/// Which of the [`PlannerParams`] a policy reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Reads {
    pub beta: bool,
    pub range: bool,
    pub cluster: bool,
    pub tie_break: bool,
    pub leftover: bool,
    pub samples: bool,
}

impl Baseline {
    pub const ALL: [Baseline; 14] = [
        Baseline::Coordinated,
        Baseline::CoordinatedGain,
        Baseline::Nearest,
        Baseline::NearestGain,
        Baseline::MinPos,
        Baseline::Utility,
        Baseline::Assignment,
        Baseline::Tour,
        Baseline::NearestGoal,
        Baseline::Random,
        Baseline::Oracle,
        Baseline::OracleGoal,
        Baseline::RolloutGoal,
        Baseline::RolloutSampled,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Baseline::Coordinated => "coordinated",
            Baseline::CoordinatedGain => "coordinated-gain",
            Baseline::Nearest => "nearest",
            Baseline::NearestGain => "nearest-gain",
            Baseline::MinPos => "minpos",
            Baseline::Utility => "utility",
            Baseline::Assignment => "assignment",
            Baseline::Tour => "tour",
            Baseline::NearestGoal => "nearest-goal",
            Baseline::Random => "random",
            Baseline::Oracle => "oracle",
            Baseline::OracleGoal => "oracle-goal",
            Baseline::RolloutGoal => "rollout-goal",
            Baseline::RolloutSampled => "rollout-sampled",
        }
    }
    /// One line on what the policy does (the tables' legend).
    pub fn describe(self) -> &'static str {
        match self {
            Baseline::Coordinated => {
                "paper eq. 9 (Burgard et al. 2005), utility 1, beta 0.05, range 2"
            }
            Baseline::CoordinatedGain => "coordinated, equally short moves by scan gain",
            Baseline::Nearest => "nearest frontier (Yamauchi 1997)",
            Baseline::NearestGain => "nearest frontier, equally short moves by scan gain",
            Baseline::MinPos => {
                "MinPos (Bautin et al. 2012): fewest team-mates closer, then nearest"
            }
            Baseline::Utility => "cost-utility with information gain (Burgard 2005 / Simmons 2000)",
            Baseline::Assignment => {
                "Hungarian assignment of agents to frontier clusters, goal commitment"
            }
            Baseline::Tour => {
                "routes over the known frontier clusters (cheapest insertion, or-opt, 2-opt), goal commitment"
            }
            Baseline::NearestGoal => {
                "goal-level: each agent takes its nearest frontier cluster, kept until reached or emptied"
            }
            Baseline::Random => "uniformly random moves",
            Baseline::Oracle => "knows the true map: greedy + local-search tour (not online)",
            Baseline::OracleGoal => {
                "goal-level with the oracle's routes as goals (table1-goals' executor; knows the true map, not online)"
            }
            Baseline::RolloutGoal => {
                "goal-level: the candidate whose rollout on the true map is cheapest, alone of tour's goals, in teams of assignment's with team-mates on their goals (table1-goals' executor; knows the true map, not online)"
            }
            Baseline::RolloutSampled => {
                "goal-level: rollout-goal's step on maps sampled from a bank of generated maps to agree with the team map (16 per decision, or --planner-samples), not on the true map (table1-goals' executor; online)"
            }
        }
    }
    /// Which of the [`PlannerParams`] this policy reads.
    pub fn reads(self) -> Reads {
        let tie_break = !matches!(self, Baseline::Random | Baseline::Oracle);
        Reads {
            beta: matches!(
                self,
                Baseline::Coordinated
                    | Baseline::CoordinatedGain
                    | Baseline::Utility
                    | Baseline::Assignment
                    | Baseline::Tour
            ),
            range: matches!(
                self,
                Baseline::Coordinated | Baseline::CoordinatedGain | Baseline::Utility
            ),
            cluster: matches!(
                self,
                Baseline::Assignment
                    | Baseline::Tour
                    | Baseline::NearestGoal
                    | Baseline::OracleGoal
                    | Baseline::RolloutGoal
                    | Baseline::RolloutSampled
            ),
            tie_break,
            leftover: self == Baseline::Assignment,
            samples: self == Baseline::RolloutSampled,
        }
    }
    /// The name, with every parameter of `params` that this policy reads
    /// and that overrides its default, e.g. `utility (beta 1, range 2)`.
    pub fn label_with(self, params: &PlannerParams) -> String {
        let set = self.overrides(params);
        if set.is_empty() {
            self.name().to_string()
        } else {
            format!("{} ({})", self.name(), set.join(", "))
        }
    }
    /// [`Self::describe`], with the parameters `params` overrides.
    pub fn describe_with(self, params: &PlannerParams) -> String {
        let set = self.overrides(params);
        if set.is_empty() {
            self.describe().to_string()
        } else {
            format!("{}; set here: {}", self.describe(), set.join(", "))
        }
    }
    /// The parameters of `params` this policy reads, as `beta 1`, ...
    fn overrides(self, params: &PlannerParams) -> Vec<String> {
        let reads = self.reads();
        let mut set = Vec::new();
        if let (true, Some(v)) = (reads.beta, params.beta) {
            set.push(format!("beta {v}"));
        }
        if let (true, Some(v)) = (reads.range, params.range) {
            set.push(format!("range {v}"));
        }
        if let (true, Some(v)) = (reads.cluster, params.cluster) {
            set.push(format!("cluster {v}"));
        }
        if let (true, Some(v)) = (reads.tie_break, params.tie_break) {
            set.push(format!("tie-break {v}"));
        }
        if let (true, Some(v)) = (reads.leftover, params.leftover) {
            set.push(format!("leftover {v}"));
        }
        if let (true, Some(v)) = (reads.samples, params.samples) {
            set.push(format!("samples {v}"));
        }
        set
    }
    pub fn kind(self) -> PolicyKind {
        match self {
            Baseline::Oracle | Baseline::OracleGoal | Baseline::RolloutGoal => PolicyKind::Oracle,
            _ => PolicyKind::Planner,
        }
    }
    /// A fresh policy with every parameter at its default; `seed` drives the
    /// random choices (the random policy, and the idle rule).
    pub fn build(self, seed: u64) -> Box<dyn TeamPolicy> {
        self.build_with(seed, &PlannerParams::default())
    }
    /// A fresh policy with `params` overriding its defaults.
    pub fn build_with(self, seed: u64, params: &PlannerParams) -> Box<dyn TeamPolicy> {
        let tie = |default: TieBreak| params.tie_break.unwrap_or(default);
        let coordinated = |t: TieBreak| {
            let d = CoordinatedConfig::default();
            CoordinatedConfig {
                beta: params.beta.unwrap_or(d.beta),
                discount_range: params.range.unwrap_or(d.discount_range),
                tie: tie(t),
            }
        };
        match self {
            Baseline::Coordinated => {
                Box::new(Frontier::coordinated(seed, coordinated(TieBreak::Order)))
            }
            Baseline::CoordinatedGain => {
                Box::new(Frontier::coordinated(seed, coordinated(TieBreak::Gain)))
            }
            Baseline::Nearest => Box::new(Frontier::nearest_with(seed, tie(TieBreak::Order))),
            Baseline::NearestGain => Box::new(Frontier::nearest_with(seed, tie(TieBreak::Gain))),
            Baseline::MinPos => Box::new(MinPos::new(seed, tie(TieBreak::Gain))),
            Baseline::Utility => {
                let d = UtilityConfig::default();
                Box::new(Utility::new(
                    seed,
                    UtilityConfig {
                        beta: params.beta.unwrap_or(d.beta),
                        range: params.range.unwrap_or(d.range),
                        tie: tie(d.tie),
                    },
                ))
            }
            Baseline::Assignment => {
                let d = AssignmentConfig::default();
                Box::new(Assignment::new(
                    seed,
                    AssignmentConfig {
                        cluster: params.cluster.unwrap_or(d.cluster),
                        beta: params.beta.unwrap_or(d.beta),
                        tie: tie(d.tie),
                        leftover: params.leftover.unwrap_or(d.leftover),
                    },
                ))
            }
            Baseline::Tour => {
                let d = crate::tour::TourConfig::default();
                Box::new(crate::tour::Tour::new(
                    seed,
                    crate::tour::TourConfig {
                        cluster: params.cluster.unwrap_or(d.cluster),
                        beta: params.beta.unwrap_or(d.beta),
                        tie: tie(d.tie),
                    },
                ))
            }
            Baseline::NearestGoal => {
                let d = crate::goals::GoalConfig::default();
                let cfg = crate::goals::GoalConfig {
                    cluster: params.cluster.unwrap_or(d.cluster),
                    decide_every: u32::MAX,
                    ..d
                };
                Box::new(
                    crate::goals::GoalLevel::new(crate::goals::NearestGoal, cfg, seed)
                        .with_tie(tie(TieBreak::Gain)),
                )
            }
            Baseline::Random => Box::new(RandomPolicy::new(seed)),
            Baseline::Oracle => Box::new(Oracle::new(seed)),
            Baseline::OracleGoal => {
                let cfg = table1_goals_executor(params);
                Box::new(
                    crate::goals::GoalLevel::new(crate::oracle::OracleGoals::new(), cfg, seed)
                        .with_tie(tie(TieBreak::Gain)),
                )
            }
            Baseline::RolloutGoal => {
                // Its rollouts use the same executor.
                let cfg = table1_goals_executor(params);
                Box::new(
                    crate::goals::GoalLevel::new(crate::rollout::RolloutGoals::new(cfg), cfg, seed)
                        .with_tie(tie(TieBreak::Gain)),
                )
            }
            Baseline::RolloutSampled => {
                let cfg = table1_goals_executor(params);
                let samples = params.samples.unwrap_or(crate::sampled::DEFAULT_SAMPLES);
                Box::new(
                    crate::goals::GoalLevel::new(
                        crate::sampled::SampledRollout::new(cfg, samples),
                        cfg,
                        seed,
                    )
                    .with_tie(tie(TieBreak::Gain)),
                )
            }
        }
    }
}

/// The executor of the `table1-goals` preset, for the rules that decide
/// as its policy does (`oracle-goal`, `rollout-goal`): clusters of 3 cells
/// (or `--planner-cluster`), 32 candidates, N = 20, waiting behind a
/// nearer team-mate.
fn table1_goals_executor(params: &PlannerParams) -> crate::goals::GoalConfig {
    crate::goals::GoalConfig {
        max_candidates: 32,
        cluster: params.cluster.unwrap_or(3),
        decide_every: 20,
        wait_behind: true,
        whole_episodes: false,
        patch: 0,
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
    pub tie: TieBreak,
}

impl Default for CoordinatedConfig {
    fn default() -> Self {
        Self {
            // The paper's baseline, kept as it was first set: beta 0.05 and
            // range 2, from a sweep over beta in {0.02 .. 1} and ranges 1 to
            // 6 on seeds disjoint from the tests'.
            beta: 0.05,
            discount_range: 2,
            tie: TieBreak::Order,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    Nearest(TieBreak),
    Coordinated(CoordinatedConfig),
}

/// The two frontier methods, sharing their planning buffers.
#[derive(Debug)]
pub struct Frontier {
    mode: Mode,
    rng: ChaCha8Rng,
    plans: Plans,
    utility: Vec<f64>,
    scan_range: usize,
}

impl Frontier {
    pub fn nearest(seed: u64) -> Self {
        Self::nearest_with(seed, TieBreak::Order)
    }
    pub fn nearest_with(seed: u64, tie: TieBreak) -> Self {
        Self::with_mode(Mode::Nearest(tie), seed)
    }
    pub fn coordinated(seed: u64, cfg: CoordinatedConfig) -> Self {
        Self::with_mode(Mode::Coordinated(cfg), seed)
    }
    fn with_mode(mode: Mode, seed: u64) -> Self {
        Self {
            mode,
            rng: ChaCha8Rng::seed_from_u64(seed),
            plans: Plans::default(),
            utility: Vec::new(),
            scan_range: 1,
        }
    }
}

impl TeamPolicy for Frontier {
    fn begin(&mut self, env: &Env) {
        self.scan_range = env.config().scan_range;
    }

    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        let w = obs.width;
        let k = obs.agents();
        self.plans.update(&obs);
        let p = &self.plans;
        // Per agent the goal cells it walks to (several for nearest: every
        // frontier cell at the nearest distance, which the gain tie-break
        // chooses among).
        let mut goals: Vec<Option<Vec<usize>>> = vec![None; k];
        let tie = match self.mode {
            Mode::Nearest(tie) => {
                for (i, goal) in goals.iter_mut().enumerate() {
                    if let Some(d) = p.nearest_frontier(i) {
                        let at: Vec<usize> = p
                            .frontier
                            .iter()
                            .copied()
                            .filter(|&f| p.dist(i, f) == d)
                            .collect();
                        *goal = Some(match tie {
                            TieBreak::Order => at[..1].to_vec(),
                            TieBreak::Gain | TieBreak::GainOver(_) => at,
                        });
                    }
                }
                tie
            }
            Mode::Coordinated(cfg) => {
                self.utility.clear();
                self.utility.resize(p.frontier.len(), 1.0);
                for _ in 0..k {
                    let mut best: Option<(f64, usize, usize)> = None;
                    for (i, goal) in goals.iter().enumerate() {
                        if goal.is_some() {
                            continue;
                        }
                        for (t, &f) in p.frontier.iter().enumerate() {
                            let d = p.dist(i, f);
                            if d == crate::bfs::UNREACHED {
                                continue;
                            }
                            let score = self.utility[t] - cfg.beta * d as f64;
                            if best.is_none_or(|(s, _, _)| score > s) {
                                best = Some((score, i, t));
                            }
                        }
                    }
                    let Some((_, i, t)) = best else { break };
                    let target = p.frontier[t];
                    goals[i] = Some(vec![target]);
                    for (u, &f) in self.utility.iter_mut().zip(&p.frontier) {
                        if crate::planning::chebyshev(w, f, target) <= cfg.discount_range {
                            *u -= 1.0;
                        }
                    }
                }
                cfg.tie
            }
        };
        walk(
            &mut self.plans,
            &obs,
            &goals,
            tie,
            self.scan_range,
            &mut self.rng,
            actions,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bfs::UNREACHED;
    use crate::episode::run_episode;
    use crate::mapgen::MapKind;
    use crate::planning::first_move;
    use crate::planning::test_maps::act;
    use crate::{EnvConfig, Stage};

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
        // The unknown cell borders only (1, 4), which the agent cannot reach:
        // no useful goal, so the idle rule bumps the wall above (no move).
        let text = "
            #######
            #0#?..#
            #.#####
            #.....#
            #######";
        assert_eq!(act(&mut Frontier::nearest(0), text), vec![Action::Up]);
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

    /// The 100-seed sweep: every planner and the oracle finish every episode
    /// on both map kinds for 1 to 4 agents; the oracle's mean AMD is below
    /// every online planner's in every cell; coordination never loses to
    /// nearest on average, and with one agent the two coincide.
    #[test]
    fn every_planner_finishes_every_episode_and_the_oracle_is_below_them() {
        // `rollout-goal` rolls out several candidates per decision (minutes
        // here); `rollout.rs` tests it.
        let planners: Vec<Baseline> = Baseline::ALL
            .into_iter()
            .filter(|b| {
                !matches!(
                    b,
                    Baseline::Random | Baseline::RolloutGoal | Baseline::RolloutSampled
                )
            })
            .collect();
        let cells: Vec<(MapKind, usize)> = MapKind::ALL
            .into_iter()
            .flat_map(|k| (1..=4).map(move |a| (k, a)))
            .collect();
        let results: Vec<((MapKind, usize), Vec<f64>)> = std::thread::scope(|s| {
            let handles: Vec<_> = cells
                .chunks(cells.len().div_ceil(2))
                .map(|chunk| {
                    let planners = &planners;
                    s.spawn(move || {
                        chunk
                            .iter()
                            .map(|&(kind, agents)| {
                                let cfg = EnvConfig {
                                    map_kind: kind,
                                    agents,
                                    ..EnvConfig::default()
                                };
                                let means = planners
                                    .iter()
                                    .map(|b| {
                                        let mut sum = 0.0;
                                        for seed in 0..100 {
                                            let mut p = b.build(seed);
                                            let rec =
                                                run_episode(&cfg, seed, b.name(), p.as_mut()).unwrap();
                                            assert!(
                                                rec.metrics.success,
                                                "{b} {kind} {agents} agents seed {seed} did not finish"
                                            );
                                            assert!(rec.metrics.amd >= rec.metrics.lower_bound_amd);
                                            assert!(
                                                rec.metrics.team_steps >= rec.metrics.lower_bound_steps
                                            );
                                            sum += rec.metrics.amd;
                                        }
                                        sum / 100.0
                                    })
                                    .collect();
                                ((kind, agents), means)
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().unwrap())
                .collect()
        });
        let at = |b: Baseline| planners.iter().position(|&p| p == b).unwrap();
        for ((kind, agents), means) in results {
            let oracle = means[at(Baseline::Oracle)];
            for (b, m) in planners.iter().zip(&means) {
                if b.kind().online() {
                    assert!(
                        oracle < *m,
                        "{kind}, {agents} agents: oracle {oracle:.1} >= {b} {m:.1}"
                    );
                }
            }
            let (c, n) = (
                means[at(Baseline::Coordinated)],
                means[at(Baseline::Nearest)],
            );
            if agents >= 2 {
                assert!(
                    c <= n,
                    "{kind}, {agents} agents: coordinated {c:.1} > nearest {n:.1}"
                );
            } else {
                assert_eq!(c, n, "one agent: both methods coincide");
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
