//! Candidate goals for a goal-level policy (DESIGN.md section 10, kind
//! `goal-level`): instead of a move, an agent chooses where to go among the
//! frontier clusters of the team map (the `assignment` planner's clusters),
//! and a path planner walks there. Everything here is a pure function of the
//! compact team step and the goals the team-mates hold, so the actor and
//! the learner compute the same candidates and features and only the chosen
//! index has to travel.
//!
//! Here: the candidates and their features, the agents' features (the
//! other tokens a goal network attends to), [`GoalLevel`], which executes a
//! [`GoalChooser`]'s decisions under the simulator's rules (asynchronous per
//! agent, a shortest path on the team map to the goal) and can record them,
//! and [`replay`], which rebuilds a recorded segment's decision inputs from
//! its team maps, as the learner does. The network that scores the
//! candidates is in the `cmappo-nn` crate.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::bfs::UNREACHED;
use crate::env::{Action, Env};
use crate::error::{CommonError, Result};
use crate::obs::{CELL_FREE, CELL_WALL, CompactObs};
use crate::planners::frontier_clusters;
use crate::planning::{Plans, TieBreak, chebyshev, scan_gain, walk};
use crate::policy::TeamPolicy;
use crate::tour::{RouteCosts, between_clusters, plan_routes};
use crate::trajectory::{GoalDecision, Segment};

/// Features per candidate, each in [0, 1], in this order:
/// 0. the deciding agent's path length to the candidate's anchor cell, over
///    `2 (H + W)` (clamped at 1);
/// 1. the nearest team-mate's path length to it, the same scale (1 when
///    the agent is alone or no team-mate can reach it);
/// 2. the share of team-mates nearer to it than the agent (MinPos's count,
///    over `agents - 1`; 0 when alone);
/// 3. the cluster's size over the largest cluster allowed;
/// 4. what a scan from the anchor reveals, over the scan window's
///    `(2r + 1)^2` cells;
/// 5. the Chebyshev distance from the anchor to the nearest goal a
///    team-mate holds, over `max(H, W)` (1 when none holds one);
/// 6. and 7. the anchor's row over `H - 1` and column over `W - 1`;
/// 8. its place in the deciding agent's own route over the candidates, over
///    `candidates - 1` (0: first; 1 when alone or off the route): the
///    route of [`crate::tour::plan_routes`] for this agent alone, from the
///    nearest candidate, priced by path lengths through known free cells
///    (cheapest insertion, or-opt and 2-opt), what `tour` plans for a team
///    of one over these clusters;
/// 9. the path length from its cells to the nearest other candidate's, the
///    scale of 0 (1 when it is the only one or none is reachable).
///
/// 8 and 9 are the only features that look at the candidates together:
/// a cluster at the end of a dead end is taken before the agent walks off
/// along the corridor only if the network can see that walking off leaves
/// it behind.
pub const GOAL_FEATURES: usize = 10;

/// Features per agent token, each in [0, 1], for the deciding agent first
/// and then its team-mates in index order:
/// 0. 1 for the deciding agent, 0 for a team-mate;
/// 1. and 2. its row over `H - 1` and column over `W - 1`;
/// 3. 1 when it holds a goal;
/// 4. and 5. that goal's anchor row and column, the same scale (its own
///    cell when it holds none);
/// 6. the deciding agent's path length to it, over `2 (H + W)` (1 when no
///    path; 0 for itself);
/// 7. the share of the map's cells the team knows.
pub const AGENT_FEATURES: usize = 8;

/// The most candidates any configuration may ask for (bounds a decision's
/// logits on the wire).
pub const MAX_CANDIDATES: usize = 64;

/// Features per cell of a candidate's patch ([`GoalConfig::patch`]): 1
/// when the team knows the cell free, 1 when it knows it a wall (a cell
/// off the map counts as a wall); both 0 for an unknown cell.
pub const PATCH_CHANNELS: usize = 2;

/// The largest [`GoalConfig::patch`] radius.
pub const MAX_PATCH_RADIUS: usize = 8;

/// Features of one candidate's patch of radius `radius`:
/// [`PATCH_CHANNELS`] per cell of its `(2 radius + 1)^2` window (0 when
/// `radius` is 0: no patch).
pub fn patch_len(radius: usize) -> usize {
    if radius == 0 {
        0
    } else {
        PATCH_CHANNELS * (2 * radius + 1) * (2 * radius + 1)
    }
}

/// The team map around `anchor` in the window of Chebyshev radius `r`,
/// row after row, [`PATCH_CHANNELS`] per cell (free, wall), appended to
/// `out`: what lies beyond a candidate as far as the team has seen it.
fn push_patch(obs: &CompactObs<'_>, anchor: usize, r: usize, out: &mut Vec<f32>) {
    let (h, w) = (obs.height as isize, obs.width as isize);
    let (row, col) = ((anchor / obs.width) as isize, (anchor % obs.width) as isize);
    let r = r as isize;
    for dr in -r..=r {
        for dc in -r..=r {
            let (rr, cc) = (row + dr, col + dc);
            if rr < 0 || cc < 0 || rr >= h || cc >= w {
                out.extend_from_slice(&[0.0, 1.0]);
                continue;
            }
            let cell = obs.cells[(rr * w + cc) as usize];
            out.push(f32::from(u8::from(cell == CELL_FREE)));
            out.push(f32::from(u8::from(cell == CELL_WALL)));
        }
    }
}

/// How candidates are built and when agents decide.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GoalConfig {
    /// At most this many candidates per decision (the nearest ones).
    pub max_candidates: usize,
    /// Largest cluster, in frontier cells (the `assignment` planner's S).
    pub cluster: usize,
    /// An agent re-decides after keeping a goal this many team steps (N),
    /// besides when it is reached, emptied or unreachable.
    pub decide_every: u32,
    /// Execution: an agent whose goal shares a cell with the goal of a
    /// team-mate that is nearer to it waits (the idle rule,
    /// [`crate::planning::idle_move`]: no move counted) instead of walking
    /// behind it, as `assignment`'s left-over agents do; it keeps the goal,
    /// so it decides again when the goal is reached, emptied or kept
    /// `decide_every` steps. Off: it walks there too.
    pub wait_behind: bool,
    /// Rollout: a segment ends only with its episode (or after
    /// `segment_steps`), never at a switch of weights: an environment keeps
    /// the weights its episode began with, and new episodes take the new
    /// ones. With `segment_steps` at least the step limit and `ppo.lambda`
    /// 1, every decision's advantage is then its return to the episode's
    /// end minus the critic's value, not a bootstrap from the critic a few
    /// decisions later. Segments are older when they arrive (raise
    /// `max_policy_lag`). Off (the default): every switch cuts the open
    /// segments.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub whole_episodes: bool,
    /// Radius of each candidate's patch: the team map in the window of
    /// Chebyshev radius `patch` around its anchor ([`patch_len`] features,
    /// [`Candidates::patches`]), which the `goals-patch` network embeds
    /// beside the candidate's features. 0 (the default): no patch. It must
    /// be the network's (checked by the run's configuration).
    #[serde(skip_serializing_if = "is_zero")]
    pub patch: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl Default for GoalConfig {
    fn default() -> Self {
        Self {
            max_candidates: 16,
            cluster: 8,
            decide_every: 20,
            wait_behind: false,
            whole_episodes: false,
            patch: 0,
        }
    }
}

impl GoalConfig {
    /// Checks the ranges: 1 to [`MAX_CANDIDATES`] candidates, clusters of at
    /// least one cell, N at least 1.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(CommonError::Config(m));
        if self.max_candidates == 0 || self.max_candidates > MAX_CANDIDATES {
            return bad(format!(
                "goals.max_candidates = {}, expected 1 to {MAX_CANDIDATES}",
                self.max_candidates
            ));
        }
        if self.cluster == 0 {
            return bad("goals.cluster = 0, expected at least 1".into());
        }
        if self.decide_every == 0 {
            return bad("goals.decide_every = 0, expected at least 1".into());
        }
        if self.patch > MAX_PATCH_RADIUS {
            return bad(format!(
                "goals.patch = {}, expected 0 (none) to {MAX_PATCH_RADIUS}",
                self.patch
            ));
        }
        Ok(())
    }
}

/// Whose goal the imitation warm start imitates (`ppo.imitation_teacher`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Teacher {
    /// The cluster the `assignment` planner would give the deciding agent
    /// if it re-assigned the whole team in that state.
    #[default]
    Assignment,
    /// In a team of one, the first cluster of the route the `tour` planner
    /// (its defaults) would plan in that state; in larger teams
    /// `assignment`'s. (With one agent `tour` is the best planner of the
    /// dev split in offices, `assignment` with two to four.)
    TourAlone,
    /// In a team of one, the candidate the oracle's plan gives the agent in
    /// that state ([`crate::oracle::oracle_candidate`]: the oracle re-planned
    /// on the true map from where the agent stands, the candidate its path
    /// to the first waypoint leaves the known map by); in larger teams
    /// `assignment`'s. A privileged teacher: the actors send the true map
    /// with every segment of such a run ([`RolloutConfig::true_map`](crate::trajectory::RolloutConfig)),
    /// and no decision reads it.
    OracleAlone,
    /// In a team of one, the candidate a rollout on the true map finds
    /// cheapest ([`crate::rollout::rollout_choice`]: each of the nearest
    /// candidates and `tour`'s tried from that state, walked to, then
    /// `tour` to the episode's end); in larger teams `assignment`'s. A privileged teacher, read at
    /// ingest only, like `oracle-alone`; one step of policy improvement
    /// over `tour-alone`.
    RolloutAlone,
    /// In a team of one, the greedy choice of the policy the run started
    /// from (`init_from`, its weights frozen at the start): an anchor that
    /// holds the lone decisions of a map kind where they were while other
    /// layers learn (e.g. `imitation_teacher_maps {"maze": "start"}`).
    /// Computed by the learner, which holds that network; in larger teams
    /// `assignment`'s.
    Start,
    /// In a team of one `rollout-alone`'s candidate; in larger teams the
    /// candidate a team rollout on the true map finds cheapest
    /// ([`crate::rollout::team_rollout_choice`]: each of the deciding
    /// agent's nearest candidates and `assignment`'s tried from that state,
    /// the team-mates on their held goals, every later decision
    /// `assignment`'s goal, to the episode's end): one step of policy
    /// improvement over `assignment` as goal-level decisions. Privileged
    /// like `rollout-alone`: read at ingest only.
    Rollout,
}

impl Teacher {
    /// Whether the teacher reads the true map (the segments must carry it).
    pub fn needs_true_map(self) -> bool {
        matches!(
            self,
            Teacher::OracleAlone | Teacher::RolloutAlone | Teacher::Rollout
        )
    }

    /// Whether the decisions of a team of `agents` carry this teacher's
    /// rollouts ([`DecisionInput::rollout_moves`]).
    pub fn rolls_out(self, agents: usize) -> bool {
        match self {
            Teacher::RolloutAlone => agents == 1,
            Teacher::Rollout => true,
            _ => false,
        }
    }
}

/// One candidate goal: a frontier cluster and the cell of it the agent
/// would walk to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Candidate {
    /// The cluster's cells (frontier cells of the team map).
    pub cells: Vec<usize>,
    /// Its cell nearest to the deciding agent (the lowest index on ties).
    pub anchor: usize,
}

/// The candidates of one decision, nearest first, with their features
/// (`GOAL_FEATURES` per candidate, row after row) and, with
/// [`GoalConfig::patch`], their patches ([`patch_len`] per candidate, row
/// after row; empty without).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Candidates {
    pub list: Vec<Candidate>,
    pub features: Vec<f32>,
    pub patches: Vec<f32>,
}

impl Candidates {
    pub fn len(&self) -> usize {
        self.list.len()
    }
    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }
    /// The features of candidate `c`.
    pub fn features_of(&self, c: usize) -> &[f32] {
        &self.features[c * GOAL_FEATURES..(c + 1) * GOAL_FEATURES]
    }
}

/// The candidates of agent `agent` for the team step `obs`: the frontier
/// clusters it can reach, nearest first (ties by the anchor cell), at most
/// `cfg.max_candidates`. `plans` must be updated for `obs`; `held[j]` is the
/// anchor cell of team-mate j's current goal, if it has one (`held[agent]`
/// is ignored); `scan_range` is the episode's. `scratch` is a per-cell
/// buffer kept between calls.
pub fn candidates(
    obs: &CompactObs<'_>,
    plans: &Plans,
    agent: usize,
    held: &[Option<usize>],
    scan_range: usize,
    cfg: GoalConfig,
    scratch: &mut Vec<usize>,
) -> Candidates {
    let (h, w) = (obs.height, obs.width);
    let k = obs.agents();
    let clusters = frontier_clusters(&plans.frontier, h, w, cfg.cluster, scratch);
    let mut reachable: Vec<(u32, Candidate)> = clusters
        .into_iter()
        .filter_map(|cells| {
            let (d, anchor) = cells.iter().map(|&c| (plans.dist(agent, c), c)).min()?;
            (d != UNREACHED).then_some((d, Candidate { cells, anchor }))
        })
        .collect();
    reachable.sort_by_key(|(d, c)| (*d, c.anchor));
    reachable.truncate(cfg.max_candidates);
    let scale = (2 * (h + w)) as f32;
    let path = |d: u32| {
        if d == UNREACHED {
            1.0
        } else {
            (d as f32 / scale).min(1.0)
        }
    };
    let window = ((2 * scan_range + 1) * (2 * scan_range + 1)) as f32;
    let (place, nearest_other) = route_features(obs, &reachable);
    let mut out = Candidates::default();
    for (n, (d, cand)) in reachable.into_iter().enumerate() {
        let mates = (0..k).filter(|&j| j != agent);
        let nearest_mate = mates
            .clone()
            .map(|j| plans.dist(j, cand.anchor))
            .min()
            .unwrap_or(UNREACHED);
        let nearer = mates
            .clone()
            .filter(|&j| plans.dist(j, cand.anchor) < d)
            .count();
        let held_by_mates = mates
            .filter_map(|j| held.get(j).copied().flatten())
            .map(|g| chebyshev(w, g, cand.anchor))
            .min();
        out.features.extend_from_slice(&[
            path(d),
            path(nearest_mate),
            if k > 1 {
                nearer as f32 / (k - 1) as f32
            } else {
                0.0
            },
            cand.cells.len() as f32 / cfg.cluster.max(1) as f32,
            scan_gain(obs, cand.anchor, scan_range) as f32 / window,
            held_by_mates.map_or(1.0, |c| c as f32 / h.max(w) as f32),
            (cand.anchor / w) as f32 / (h - 1).max(1) as f32,
            (cand.anchor % w) as f32 / (w - 1).max(1) as f32,
            place[n],
            path(nearest_other[n]),
        ]);
        if cfg.patch > 0 {
            push_patch(obs, cand.anchor, cfg.patch, &mut out.patches);
        }
        out.list.push(cand);
    }
    out
}

/// Features 8 and 9 of [`GOAL_FEATURES`] for `reachable` (nearest first,
/// with the deciding agent's path length to each): each candidate's place
/// in the agent's own route over them, over `n - 1`, and the path length
/// to the nearest other candidate ([`UNREACHED`] when none).
fn route_features(obs: &CompactObs<'_>, reachable: &[(u32, Candidate)]) -> (Vec<f32>, Vec<u32>) {
    let n = reachable.len();
    let cells: Vec<&[usize]> = reachable.iter().map(|(_, c)| &c.cells[..]).collect();
    let between = between_clusters(obs, &cells, &mut crate::bfs::Bfs::default());
    let nearest_other = (0..n)
        .map(|a| {
            (0..n)
                .filter(|&b| b != a)
                .filter_map(|b| between[a][b])
                .min()
                .unwrap_or(UNREACHED)
        })
        .collect();
    let mut place = vec![1.0; n];
    if n > 1 {
        let costs = RouteCosts {
            start: vec![reachable.iter().map(|(d, _)| Some(*d)).collect()],
            between,
        };
        let route = plan_routes(&costs, &[Some(0)], 0.0);
        for (p, &c) in route[0].iter().enumerate() {
            place[c] = p as f32 / (n - 1) as f32;
        }
    }
    (place, nearest_other)
}

/// The agent tokens of agent `agent`'s decision ([`AGENT_FEATURES`] per
/// agent: itself first, then the team-mates in index order) into `out`
/// (cleared first). `held[j]` is the anchor of agent j's goal.
pub fn agent_features(
    obs: &CompactObs<'_>,
    plans: &Plans,
    agent: usize,
    held: &[Option<usize>],
    out: &mut Vec<f32>,
) {
    let (h, w) = (obs.height, obs.width);
    let k = obs.agents();
    let scale = (2 * (h + w)) as f32;
    let (sr, sc) = ((h - 1).max(1) as f32, (w - 1).max(1) as f32);
    let known = obs.cells.iter().filter(|&&c| c != 0).count() as f32 / (h * w) as f32;
    out.clear();
    for j in std::iter::once(agent).chain((0..k).filter(|&j| j != agent)) {
        let here = Plans::cell_of(obs, j);
        let goal = held.get(j).copied().flatten();
        let g = goal.unwrap_or(here);
        let d = plans.dist(agent, here);
        let path = if j == agent {
            0.0
        } else if d == UNREACHED {
            1.0
        } else {
            (d as f32 / scale).min(1.0)
        };
        out.extend_from_slice(&[
            (j == agent) as u8 as f32,
            (here / w) as f32 / sr,
            (here % w) as f32 / sc,
            goal.is_some() as u8 as f32,
            (g / w) as f32 / sr,
            (g % w) as f32 / sc,
            path,
            known,
        ]);
    }
}

/// One decision as a chooser sees it.
#[derive(Debug, Clone, Copy)]
pub struct DecisionView<'a> {
    pub obs: &'a CompactObs<'a>,
    /// The executor's plans for `obs` (frontier, every agent's field).
    pub plans: &'a Plans,
    pub agent: usize,
    /// At least one candidate.
    pub cands: &'a Candidates,
    /// [`AGENT_FEATURES`] per agent, the deciding agent first.
    pub agents: &'a [f32],
    /// The anchor cell of every agent's goal before this decision (the
    /// deciding agent's included; `None` where an agent holds none, or the
    /// caller does not know).
    pub held: &'a [Option<usize>],
}

/// What picks one of an agent's candidates: a learned network, or a rule.
pub trait GoalChooser: Send {
    /// The index (below `view.cands.len()`) of the goal the agent takes.
    fn choose(&mut self, view: &DecisionView<'_>) -> usize;

    /// The logits over the candidates of the last [`Self::choose`] (what a
    /// recording executor sends as the behaviour distribution); empty for a
    /// rule.
    fn last_logits(&self) -> &[f32] {
        &[]
    }

    /// A new episode starts in `env` (called by [`GoalLevel`]'s `begin`).
    fn begin(&mut self, _env: &Env) {}
}

/// Goal decisions counted against the planners' goals in the same states.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct GoalCounts {
    pub decisions: u64,
    /// The nearest candidate: the `nearest-goal` planner's goal.
    pub nearest: u64,
    /// The cluster the `assignment` planner would give the agent if it
    /// re-assigned the whole team now ([`crate::planners::assign_clusters`]).
    pub assignment: u64,
    /// A candidate that shares a cell with the first cluster of the agent's
    /// route if the `tour` planner (its defaults) re-planned the team now
    /// ([`crate::tour::Tour::first_clusters`]).
    pub tour: u64,
    /// The candidate the `oracle-goal` rule would take in that state, with
    /// the goal this agent held ([`crate::oracle::oracle_candidate`]; it
    /// reads the true map, so only an evaluation counts it: the
    /// `oracle-alone` teacher's target).
    pub oracle: u64,
}

/// [`GoalCounts`] per cell (map kind, team size), shared by the episodes of
/// an evaluation (`learner eval --agreement` of a goal-level policy).
#[derive(Debug, Default)]
pub struct GoalAgreement {
    cells: std::sync::Mutex<std::collections::BTreeMap<(String, usize), GoalCounts>>,
}

impl GoalAgreement {
    /// The counts so far, per (map kind, agents), in order.
    pub fn cells(&self) -> Vec<((String, usize), GoalCounts)> {
        self.cells
            .lock()
            .map(|m| m.iter().map(|(k, v)| (k.clone(), *v)).collect())
            .unwrap_or_default()
    }

    fn add(&self, cell: &(String, usize), same: [bool; 4]) {
        let [nearest, assignment, tour, oracle] = same;
        if let Ok(mut m) = self.cells.lock() {
            let c = m.entry(cell.clone()).or_default();
            c.decisions += 1;
            c.nearest += nearest as u64;
            c.assignment += assignment as u64;
            c.tour += tour as u64;
            c.oracle += oracle as u64;
        }
    }
}

/// A chooser that plays `inner` and counts, for every decision, whether it
/// took the goal of the `nearest-goal` planner (the first candidate), of
/// the `assignment` planner (the cluster it would assign the agent now,
/// with clusters of `cluster` cells), of the `tour` planner (the first
/// candidate that overlaps the first cluster of the agent's route) and of
/// the `oracle-goal` rule (from the true map its `begin` reads). Measurement only: it never changes a
/// choice.
#[derive(Debug)]
pub struct Measured<C> {
    pub inner: C,
    tally: std::sync::Arc<GoalAgreement>,
    cell: (String, usize),
    cluster: usize,
    scratch: Vec<usize>,
    /// The episode's true map (free cells) and scan range, for the
    /// `oracle-goal` count.
    truth: Option<(Vec<bool>, usize)>,
    /// Per agent: the anchor of the goal it took last.
    held: Vec<Option<usize>>,
}

impl<C> Measured<C> {
    pub fn new(inner: C, tally: std::sync::Arc<GoalAgreement>, cluster: usize) -> Self {
        Self {
            inner,
            tally,
            cell: (String::new(), 0),
            cluster,
            scratch: Vec::new(),
            truth: None,
            held: Vec::new(),
        }
    }
}

impl<C: GoalChooser> GoalChooser for Measured<C> {
    fn choose(&mut self, v: &DecisionView<'_>) -> usize {
        let pick = self.inner.choose(v).min(v.cands.len() - 1);
        let assigned = assignment_at(v.obs, v.plans, self.cluster, &mut self.scratch);
        let same = teacher_candidate(v.cands, &assigned, v.agent, false) == Some(pick as u32);
        let toured = crate::tour::Tour::first_clusters(v.obs, crate::tour::TourConfig::default());
        let tour = teacher_candidate(v.cands, &toured, v.agent, true) == Some(pick as u32);
        if self.held.len() <= v.agent {
            self.held.resize(v.agent + 1, None);
        }
        let oracle = self.truth.as_ref().is_some_and(|(free, r)| {
            let held = self.held[v.agent];
            crate::oracle::oracle_candidate(free, *r, v.obs, v.agent, held, v.cands) == Some(pick)
        });
        self.held[v.agent] = Some(v.cands.list[pick].anchor);
        self.tally.add(&self.cell, [pick == 0, same, tour, oracle]);
        pick
    }

    fn last_logits(&self) -> &[f32] {
        self.inner.last_logits()
    }

    fn begin(&mut self, env: &Env) {
        self.cell = (env.config().map_kind.name().to_string(), env.agents());
        self.truth = Some((crate::oracle::true_free(env), env.config().scan_range));
        self.held = vec![None; env.agents()];
        self.inner.begin(env);
    }
}

/// The nearest candidate (the first): nearest-frontier exploration with
/// goal commitment, the reference rule for a goal-level policy.
#[derive(Debug, Clone, Copy, Default)]
pub struct NearestGoal;

impl GoalChooser for NearestGoal {
    fn choose(&mut self, _view: &DecisionView<'_>) -> usize {
        0
    }
}

/// A goal-level team policy: each agent decides on its own when its goal
/// is reached (it stands on one of the goal's cells), holds no frontier
/// cell any more, cannot be reached, or has been kept for `decide_every`
/// team steps; between decisions it walks a shortest path on the team map
/// to the goal (the planners' [`walk`], with their idle rule when it has
/// none). Agents decide in index order, so each sees the goals taken
/// before it in the same step. With [`GoalLevel::recording`] on, every
/// decision of the last step is kept for a trajectory segment.
#[derive(Debug)]
pub struct GoalLevel<C> {
    /// The chooser (a network's state, a rule).
    pub chooser: C,
    cfg: GoalConfig,
    tie: TieBreak,
    plans: Plans,
    rng: ChaCha8Rng,
    scan_range: usize,
    goals: Vec<Option<Vec<usize>>>,
    anchors: Vec<Option<usize>>,
    kept: Vec<u32>,
    scratch: Vec<usize>,
    agent_buf: Vec<f32>,
    /// The goals the agents walk to this step ([`GoalConfig::wait_behind`]).
    walking: Vec<Option<Vec<usize>>>,
    recording: bool,
    /// With recording on: the decisions of the last [`TeamPolicy::act`]
    /// (step 0; the caller knows the segment step).
    pub last: Vec<GoalDecision>,
    /// Decisions taken in this episode.
    pub decisions: u64,
}

impl<C: GoalChooser> GoalLevel<C> {
    pub fn new(chooser: C, cfg: GoalConfig, seed: u64) -> Self {
        Self {
            chooser,
            cfg: GoalConfig {
                decide_every: cfg.decide_every.max(1),
                ..cfg
            },
            tie: TieBreak::Gain,
            plans: Plans::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            scan_range: 1,
            goals: Vec::new(),
            anchors: Vec::new(),
            kept: Vec::new(),
            scratch: Vec::new(),
            agent_buf: Vec::new(),
            walking: Vec::new(),
            recording: false,
            last: Vec::new(),
            decisions: 0,
        }
    }

    /// Keeps every decision of the last step in [`GoalLevel::last`].
    pub fn recording(mut self, on: bool) -> Self {
        self.recording = on;
        self
    }

    /// The anchor cell of each agent's goal now (what a segment that starts
    /// here records as its held goals).
    pub fn anchors(&self) -> &[Option<usize>] {
        &self.anchors
    }

    /// How equally short moves towards a goal are chosen (default: by scan
    /// gain).
    pub fn with_tie(mut self, tie: TieBreak) -> Self {
        self.tie = tie;
        self
    }

    /// Whether a team-mate nearer to agent `i`'s goal holds a goal that
    /// shares a cell with it ([`GoalConfig::wait_behind`]).
    fn behind(&self, i: usize) -> bool {
        let Some(g) = &self.goals[i] else {
            return false;
        };
        let near = |j: usize| {
            g.iter()
                .map(|&c| self.plans.dist(j, c))
                .min()
                .unwrap_or(UNREACHED)
        };
        let mine = near(i);
        (0..self.goals.len()).any(|j| {
            j != i
                && self.goals[j]
                    .as_ref()
                    .is_some_and(|h| h.iter().any(|c| g.contains(c)))
                && near(j) < mine
        })
    }

    /// Gives agent `i` the goal `cand` without a decision, as if it had
    /// just chosen it (a rollout that starts from a choice made elsewhere).
    pub fn hold(&mut self, i: usize, cand: &Candidate) {
        let k = (i + 1).max(self.goals.len());
        self.goals.resize(k, None);
        self.anchors.resize(k, None);
        self.kept.resize(k, 0);
        self.goals[i] = Some(cand.cells.clone());
        self.anchors[i] = Some(cand.anchor);
        self.kept[i] = 0;
    }

    /// Whether agent `i` decides at its next [`TeamPolicy::act`] on `obs`
    /// (what a rollout that hands over to another policy after the first
    /// goal asks).
    pub fn decides_next(&mut self, obs: &CompactObs<'_>, i: usize) -> bool {
        if i >= self.goals.len() {
            return true;
        }
        self.plans.update(obs);
        self.must_decide(obs, i)
    }

    /// Whether agent `i` must decide: no goal, reached, no frontier cell
    /// left in it, unreachable, or kept `decide_every` steps.
    fn must_decide(&mut self, obs: &CompactObs<'_>, i: usize) -> bool {
        if self.kept[i] >= self.cfg.decide_every {
            return true;
        }
        let here = Plans::cell_of(obs, i);
        let plans = &self.plans;
        match self.goals[i].as_mut() {
            None => true,
            Some(g) => {
                if g.contains(&here) {
                    return true;
                }
                g.retain(|&c| obs.is_frontier(c));
                g.is_empty() || g.iter().all(|&c| plans.dist(i, c) == UNREACHED)
            }
        }
    }
}

impl<C: GoalChooser> TeamPolicy for GoalLevel<C> {
    fn begin(&mut self, env: &Env) {
        self.chooser.begin(env);
        self.scan_range = env.config().scan_range;
        self.goals.clear();
        self.anchors.clear();
        self.kept.clear();
        self.last.clear();
        self.decisions = 0;
    }

    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        self.plans.update(&obs);
        let k = obs.agents();
        self.goals.resize(k, None);
        self.anchors.resize(k, None);
        self.kept.resize(k, 0);
        self.last.clear();
        for i in 0..k {
            if !self.must_decide(&obs, i) {
                continue;
            }
            let cands = candidates(
                &obs,
                &self.plans,
                i,
                &self.anchors,
                self.scan_range,
                self.cfg,
                &mut self.scratch,
            );
            self.kept[i] = 0;
            if cands.is_empty() {
                self.goals[i] = None;
                self.anchors[i] = None;
                if self.recording {
                    self.last.push(GoalDecision {
                        step: 0,
                        agent: i as u8,
                        choice: 0,
                        logits: Vec::new(),
                    });
                }
                continue;
            }
            agent_features(&obs, &self.plans, i, &self.anchors, &mut self.agent_buf);
            let view = DecisionView {
                obs: &obs,
                plans: &self.plans,
                agent: i,
                cands: &cands,
                agents: &self.agent_buf,
                held: &self.anchors,
            };
            let pick = self.chooser.choose(&view).min(cands.len() - 1);
            if self.recording {
                self.last.push(GoalDecision {
                    step: 0,
                    agent: i as u8,
                    choice: pick as u8,
                    logits: self.chooser.last_logits().to_vec(),
                });
            }
            self.decisions += 1;
            let Candidate { cells, anchor } = cands.list[pick].clone();
            self.goals[i] = Some(cells);
            self.anchors[i] = Some(anchor);
        }
        // With waiting: the goals of the agents that walk, in a buffer kept
        // between steps (`clone_from` reuses its cells' allocations).
        let mut walking = std::mem::take(&mut self.walking);
        if self.cfg.wait_behind {
            walking.resize(k, None);
            for (i, w) in walking.iter_mut().enumerate() {
                if self.behind(i) {
                    *w = None;
                } else {
                    w.clone_from(&self.goals[i]);
                }
            }
        }
        walk(
            &mut self.plans,
            &obs,
            if self.cfg.wait_behind {
                &walking
            } else {
                &self.goals
            },
            self.tie,
            self.scan_range,
            &mut self.rng,
            actions,
        );
        self.walking = walking;
        for kept in &mut self.kept {
            *kept += 1;
        }
    }
}

/// The inputs of one recorded decision, rebuilt from its segment's team
/// map: what the network scored when the actor decided.
#[derive(Debug, Clone, PartialEq)]
pub struct DecisionInput {
    /// The segment step and the deciding agent.
    pub step: usize,
    pub agent: usize,
    /// The candidates' features, [`GOAL_FEATURES`] per candidate, nearest
    /// first (as many candidates as the decision's logits).
    pub candidates: Vec<f32>,
    /// [`AGENT_FEATURES`] per agent, the deciding agent first.
    pub agents: Vec<f32>,
    /// The candidates' patches ([`Candidates::patches`]), empty without
    /// [`GoalConfig::patch`].
    pub patches: Vec<f32>,
    /// The candidate holding the cluster the `assignment` planner would
    /// give the deciding agent if it re-assigned the whole team in this
    /// state ([`crate::planners::assign_clusters`], path lengths alone, the
    /// run's cluster size); `None` when that cluster is not a candidate, or
    /// when the replay was not asked for it ([`replay_with_teacher`]).
    pub teacher: Option<u32>,
    /// The oracle's remaining team moves in this state
    /// ([`crate::oracle::remaining_moves`] on the segment's true map), for
    /// a decision of a team of one when asked for ([`add_oracle_moves`]):
    /// privileged, read by the learner's baseline only.
    pub oracle_moves: Option<f32>,
    /// The `rollout-alone` and `rollout` teachers' rollouts: per candidate
    /// the team's AMD to the episode's end of its rollout (alone its moves,
    /// [`crate::rollout::rollout_choice`]; in a team its moves over the team
    /// size, [`crate::rollout::team_rollout_choice`]), NaN for a candidate
    /// not tried; empty without such a teacher (and in a team with
    /// `rollout-alone`). Privileged, read by the imitation term only.
    pub rollout_moves: Vec<f32>,
}

impl DecisionInput {
    pub fn candidate_count(&self) -> usize {
        self.candidates.len() / GOAL_FEATURES
    }
    /// The team's size (one agent token each).
    pub fn agent_count(&self) -> usize {
        self.agents.len() / AGENT_FEATURES
    }
}

/// Rebuilds every decision of `seg`'s goal track in order (`None` for a
/// recorded decision without candidates, which only clears the goal): the
/// held goals start as the track's and follow the recorded choices, the
/// candidates are recomputed from each step's team map, and a decision
/// whose logits do not count exactly the candidates found here, or whose
/// choice is not one of them, is an error (the actor ran other rules or
/// another map). `scan_range` is the run's.
pub fn replay(
    seg: &Segment,
    cfg: GoalConfig,
    scan_range: usize,
) -> Result<Vec<Option<DecisionInput>>> {
    replay_with_teacher(seg, cfg, scan_range, None)
}

/// The `assignment` planner's clusters (of `cluster` cells) in the state
/// `obs` and the cluster it gives each agent when it re-assigns the whole
/// team ([`crate::planners::assign_clusters`], path lengths alone).
pub(crate) fn assignment_at(
    obs: &CompactObs<'_>,
    plans: &Plans,
    cluster: usize,
    scratch: &mut Vec<usize>,
) -> (Vec<Vec<usize>>, Vec<Option<usize>>) {
    let (h, w) = (obs.height, obs.width);
    let clusters = frontier_clusters(&plans.frontier, h, w, cluster, scratch);
    let agents: Vec<usize> = (0..obs.agents()).collect();
    let picks = crate::planners::assign_clusters(plans, &agents, &clusters, &|_, _| 0.0, h * w);
    (clusters, picks)
}

/// The index of the candidate holding the cluster `planned` gives
/// `agent`: the one whose anchor lies in it ([`assignment_at`]'s clusters
/// are the candidates'), or with `overlap` the first (nearest) that shares
/// a cell with it (`tour`'s clusters, [`crate::tour::Tour::first_clusters`],
/// are smaller than the candidates', so they overlap rather than nest).
pub(crate) fn teacher_candidate(
    cands: &Candidates,
    planned: &(Vec<Vec<usize>>, Vec<Option<usize>>),
    agent: usize,
    overlap: bool,
) -> Option<u32> {
    let c = planned.1.get(agent).copied().flatten()?;
    let cluster = &planned.0[c];
    cands
        .list
        .iter()
        .position(|k| {
            if overlap {
                k.cells.iter().any(|x| cluster.contains(x))
            } else {
                cluster.contains(&k.anchor)
            }
        })
        .map(|k| k as u32)
}

/// [`replay`], and with a `teacher` each decision's
/// [`DecisionInput::teacher`]: the target of the imitation warm start
/// (`ppo.imitation`).
pub fn replay_with_teacher(
    seg: &Segment,
    cfg: GoalConfig,
    scan_range: usize,
    teacher: Option<Teacher>,
) -> Result<Vec<Option<DecisionInput>>> {
    let bad = |m: String| Err(CommonError::Segment(m));
    let Some(track) = &seg.goals else {
        return bad("no goal decisions in a segment of a goal-level run".into());
    };
    let mut held: Vec<Option<usize>> = track.held.iter().map(|h| h.map(|c| c as usize)).collect();
    let mut plans = Plans::default();
    let mut scratch = Vec::new();
    let mut at = None;
    // The assignment planner's clusters and picks at step `at` (they do not
    // depend on the deciding agent or the held goals).
    let mut assigned: (Vec<Vec<usize>>, Vec<Option<usize>>) = (Vec::new(), Vec::new());
    let mut out = Vec::with_capacity(track.decisions.len());
    // The start policy's choice is the learner's to fill in, alone.
    let teacher = teacher.filter(|&t| !(t == Teacher::Start && seg.agents == 1));
    // `tour`'s first cluster is the target in a team of one.
    let touring = teacher == Some(Teacher::TourAlone) && seg.agents == 1;
    // The oracle's candidate is, from the true map.
    let oracle_free: Option<Vec<bool>> = (teacher == Some(Teacher::OracleAlone) && seg.agents == 1)
        .then(|| true_free_of(seg, "the oracle-alone teacher"))
        .transpose()?;
    // The rollout's candidate: rollouts on the true map, the step limit a
    // bound on the rollout (4 moves per cell), not the episode's.
    let rollout_free: Option<Vec<bool>> = teacher
        .filter(|t| t.rolls_out(seg.agents))
        .map(|t| {
            let name = if t == Teacher::Rollout {
                "the rollout teacher"
            } else {
                "the rollout-alone teacher"
            };
            true_free_of(seg, name)
        })
        .transpose()?;
    let rollout_env = crate::env::EnvConfig {
        height: seg.height,
        width: seg.width,
        agents: seg.agents,
        scan_range,
        max_steps: (4 * seg.height * seg.width) as u32,
        ..crate::env::EnvConfig::default()
    };
    for (n, d) in track.decisions.iter().enumerate() {
        let (t, i) = (d.step as usize, d.agent as usize);
        let obs = seg.obs(t);
        if at != Some(t) {
            plans.update(&obs);
            at = Some(t);
            if oracle_free.is_some() {
                // Per decision, below.
            } else if touring || (rollout_free.is_some() && seg.agents == 1) {
                assigned =
                    crate::tour::Tour::first_clusters(&obs, crate::tour::TourConfig::default());
            } else if teacher.is_some() {
                assigned = assignment_at(&obs, &plans, cfg.cluster, &mut scratch);
            }
        }
        let cands = candidates(&obs, &plans, i, &held, scan_range, cfg, &mut scratch);
        if cands.len() != d.logits.len() {
            return bad(format!(
                "goal decision {n} (step {t}, agent {i}) has {} logits, the team map gives {} candidates",
                d.logits.len(),
                cands.len()
            ));
        }
        if cands.is_empty() {
            held[i] = None;
            out.push(None);
            continue;
        }
        let choice = d.choice as usize;
        if choice >= cands.len() {
            return bad(format!(
                "goal decision {n} chose {choice} of {} candidates",
                cands.len()
            ));
        }
        let mut agents = Vec::new();
        agent_features(&obs, &plans, i, &held, &mut agents);
        let mut rollout_moves = Vec::new();
        let target = match (&oracle_free, &rollout_free) {
            (Some(free), _) => {
                crate::oracle::oracle_candidate(free, scan_range, &obs, i, held[i], &cands)
                    .map(|k| k as u32)
            }
            (None, Some(free)) => {
                let (k, tried) = if seg.agents == 1 {
                    let tour = teacher_candidate(&cands, &assigned, i, true).map(|k| k as usize);
                    crate::rollout::rollout_choice(&rollout_env, free, &obs, cfg, &cands, tour)?
                } else {
                    let base = teacher_candidate(&cands, &assigned, i, false).map(|k| k as usize);
                    crate::rollout::team_rollout_choice(
                        &rollout_env,
                        free,
                        &obs,
                        cfg,
                        &cands,
                        i,
                        &held,
                        base,
                    )?
                };
                rollout_moves = vec![f32::NAN; cands.len()];
                for (c, m) in tried {
                    rollout_moves[c] = m as f32 / seg.agents as f32;
                }
                Some(k as u32)
            }
            (None, None) => teacher.and_then(|_| teacher_candidate(&cands, &assigned, i, touring)),
        };
        held[i] = Some(cands.list[choice].anchor);
        out.push(Some(DecisionInput {
            step: t,
            agent: i,
            candidates: cands.features,
            agents,
            patches: cands.patches,
            teacher: target,
            oracle_moves: None,
            rollout_moves,
        }));
    }
    Ok(out)
}

/// The free cells of the true map a segment carries, row-major; an error
/// naming `reader` when it holds none of the grid's size.
fn true_free_of(seg: &Segment, reader: &str) -> Result<Vec<bool>> {
    let n = seg.height * seg.width;
    if seg.true_cells.len() == n {
        Ok(seg.true_cells.iter().map(|&c| c == CELL_FREE).collect())
    } else {
        Err(CommonError::Segment(format!(
            "{reader} needs the true map of {n} cells, the segment holds {}",
            seg.true_cells.len()
        )))
    }
}

/// Sets [`DecisionInput::oracle_moves`] of every replayed decision of
/// `seg` (`replayed`, from [`replay_with_teacher`]) when its team is one
/// agent: the oracle's remaining moves from that decision's state, planned
/// on the segment's true map (an error when it carries none). Decisions of
/// one step share one plan.
pub fn add_oracle_moves(
    seg: &Segment,
    scan_range: usize,
    replayed: &mut [Option<DecisionInput>],
) -> Result<()> {
    if seg.agents != 1 {
        return Ok(());
    }
    let free = true_free_of(seg, "the oracle baseline")?;
    let mut last: Option<(usize, Option<f32>)> = None;
    for input in replayed.iter_mut().flatten() {
        let moves = match last {
            Some((t, m)) if t == input.step => m,
            _ => {
                let m = crate::oracle::remaining_moves(&free, scan_range, &seg.obs(input.step))
                    .map(|m| m as f32);
                last = Some((input.step, m));
                m
            }
        };
        input.oracle_moves = moves;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::test_maps::{act, with_obs};

    fn build(text: &str, agent: usize, held: &[Option<usize>], cfg: GoalConfig) -> Candidates {
        with_obs(text, |obs| {
            let mut plans = Plans::default();
            plans.update(obs);
            candidates(obs, &plans, agent, held, 1, cfg, &mut Vec::new())
        })
    }

    // Two frontiers: the free cells (1, 2) and (2, 2) beside the unknown
    // column 1, and (1, 9) and (2, 9) beside the unknown column 10; agent 0
    // at (1, 3), agent 1 at (2, 8).
    const MAP: &str = "
        ############
        #?.0......?#
        #?......1.?#
        ############";

    /// The imitation target is the assignment planner's cluster, not the
    /// nearest one: on the planners' two-rooms map (`planners.rs`, where
    /// the assignment sends agent 0 to the right frontier F2, 2 steps,
    /// and agent 1 to the left one F1) agent 0's candidates are F1 (1
    /// step) then F2, so its teacher is candidate 1; agent 1 reaches only
    /// F1 (agent 0 blocks the corridor), its teacher is candidate 0.
    #[test]
    fn the_imitation_target_is_the_assignment_planners_cluster() {
        let text = "
            #######
            ?.0..??
            #.#####
            #1#####
            #######";
        with_obs(text, |obs| {
            let w = obs.width;
            let mut plans = Plans::default();
            plans.update(obs);
            let cfg = GoalConfig::default();
            let mut scratch = Vec::new();
            let assigned = assignment_at(obs, &plans, cfg.cluster, &mut scratch);
            let held = [None, None];
            let c0 = candidates(obs, &plans, 0, &held, 1, cfg, &mut scratch);
            assert_eq!(c0.list[0].anchor, w + 1, "F1 is agent 0's nearest");
            assert_eq!(teacher_candidate(&c0, &assigned, 0, false), Some(1));
            let c1 = candidates(obs, &plans, 1, &held, 1, cfg, &mut scratch);
            assert_eq!(c1.list[0].anchor, w + 1);
            assert_eq!(teacher_candidate(&c1, &assigned, 1, false), Some(0));
        });
    }

    /// `tour`'s dead-end map (`tour.rs`): alone, `assignment` takes the
    /// nearest cluster L1 (1, 7), candidate 0; `tour` prices whole routes
    /// and takes the dead end R (1, 10) first, candidate 1.
    #[test]
    fn the_touring_teacher_takes_the_dead_end_first() {
        let text = "
            #?##?##?##?#
            #.......0..#
            ############";
        with_obs(text, |obs| {
            let w = obs.width;
            let mut plans = Plans::default();
            plans.update(obs);
            let cands = candidates(
                obs,
                &plans,
                0,
                &[None],
                1,
                GoalConfig::default(),
                &mut Vec::new(),
            );
            let anchors: Vec<usize> = cands.list.iter().map(|c| c.anchor).collect();
            assert_eq!(anchors, vec![w + 7, w + 10, w + 4, w + 1]);
            // The agent's own route (feature 8), by hand from column 8:
            // 10, 7, 4, 1 is 2 + 3 + 3 + 3 = 11 steps, against 13 for 7, 10,
            // 4, 1 and 16 for 7, 4, 1, 10; so the dead end (candidate 1) is
            // first, the nearest cluster second. Every cluster is 3 steps
            // from its nearest neighbour (feature 9, over 2 (3 + 12)).
            let place: Vec<f32> = (0..4).map(|c| cands.features_of(c)[8]).collect();
            assert_eq!(place, vec![1.0 / 3.0, 0.0, 2.0 / 3.0, 1.0]);
            for c in 0..4 {
                assert!((cands.features_of(c)[9] - 0.1).abs() < 1e-6);
            }
            let assigned = assignment_at(obs, &plans, 8, &mut Vec::new());
            assert_eq!(teacher_candidate(&cands, &assigned, 0, false), Some(0));
            let toured = crate::tour::Tour::first_clusters(obs, crate::tour::TourConfig::default());
            assert_eq!(teacher_candidate(&cands, &toured, 0, true), Some(1));
        });
    }

    #[test]
    fn candidates_are_the_reachable_clusters_nearest_first_with_hand_worked_features() {
        let c = build(MAP, 0, &[None, None], GoalConfig::default());
        assert_eq!(c.len(), 2);
        let w = 12;
        // Left cluster: frontier cells (1, 2) and (2, 2) (free, unknown on
        // their left); its anchor for agent 0 is (1, 2), 1 step away.
        assert_eq!(c.list[0].cells, vec![w + 2, 2 * w + 2]);
        assert_eq!(c.list[0].anchor, w + 2);
        // Right cluster: (1, 9) and (2, 9); nearest to agent 0 is (1, 9),
        // 6 steps.
        assert_eq!(c.list[1].anchor, w + 9);
        let scale = 2.0 * (4.0 + 12.0);
        let f0 = c.features_of(0);
        // Agent 1 at (2, 8) to (1, 2): 7 steps (6 left, 1 up); nobody
        // nearer; size 2 of 8; the scan from (1, 2) sees (1, 1) and (2, 1)
        // unknown (the row above is wall): 2 of 9; no held goals; row 1 of
        // 3, column 2 of 11.
        let want0 = [
            1.0 / scale,
            7.0 / scale,
            0.0,
            0.25,
            2.0 / 9.0,
            1.0,
            1.0 / 3.0,
            2.0 / 11.0,
            // First of agent 0's own route (left, then right); the right
            // cluster's nearest cell is 7 steps from the left one's.
            0.0,
            7.0 / scale,
        ];
        for (a, b) in f0.iter().zip(want0) {
            assert!((a - b).abs() < 1e-6, "{f0:?}");
        }
        // The right cluster: agent 1 is 2 steps from (1, 9) (up, right),
        // nearer than agent 0's 6: MinPos counts 1 of 1 team-mate.
        let f1 = c.features_of(1);
        assert!((f1[0] - 6.0 / scale).abs() < 1e-6 && (f1[1] - 2.0 / scale).abs() < 1e-6);
        assert_eq!(f1[2], 1.0);
        assert_eq!(f1[8], 1.0, "second and last of the route");
        assert!((f1[9] - 7.0 / scale).abs() < 1e-6);
    }

    /// Patches read off MAP by hand: the 3 x 3 window around each anchor,
    /// row after row, (free, wall) per cell, unknown (0, 0); with radius
    /// 2 the row above the map is off it and reads as walls. Without a
    /// patch radius there are none.
    #[test]
    fn patches_are_the_team_map_around_each_anchor() {
        let cfg = GoalConfig {
            patch: 1,
            ..GoalConfig::default()
        };
        let c = build(MAP, 0, &[None, None], cfg);
        let n = patch_len(1);
        assert_eq!(n, 18);
        assert_eq!(c.patches.len(), 2 * n);
        let (wall, free, unknown) = ([0.0, 1.0], [1.0, 0.0], [0.0, 0.0]);
        // Left anchor (1, 2): walls above; (1, 1) unknown, (1, 2) free,
        // (1, 3) agent 0 (free); (2, 1) unknown, (2, 2) and (2, 3) free.
        let left = [wall, wall, wall, unknown, free, free, unknown, free, free].concat();
        assert_eq!(&c.patches[..n], &left[..]);
        // Right anchor (1, 9): walls above; (1, 8), (1, 9) free, (1, 10)
        // unknown; (2, 8) agent 1 (free), (2, 9) free, (2, 10) unknown.
        let right = [wall, wall, wall, free, free, unknown, free, free, unknown].concat();
        assert_eq!(&c.patches[n..], &right[..]);
        let wide = build(
            MAP,
            0,
            &[None, None],
            GoalConfig {
                patch: 2,
                ..GoalConfig::default()
            },
        );
        let m = patch_len(2);
        assert_eq!(wide.patches.len(), 2 * m);
        // The window's first row, (-1, 0) to (-1, 4), is off the map.
        assert!(wide.patches[..10].chunks(2).all(|p| p == wall));
        // Its centre, 12 cells in, is the anchor (free).
        assert_eq!(&wide.patches[24..26], &free);
        assert!(
            build(MAP, 0, &[None, None], GoalConfig::default())
                .patches
                .is_empty()
        );
        let bad = GoalConfig {
            patch: MAX_PATCH_RADIUS + 1,
            ..GoalConfig::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("goals.patch = 9")
        );
    }

    #[test]
    fn held_goals_the_candidate_limit_and_an_agent_alone() {
        let w = 12;
        // Agent 1 holds the right cluster's (2, 9): Chebyshev 1 from (1, 9),
        // over max(H, W) = 12; 7 from the left anchor (1, 2).
        let c = build(MAP, 0, &[None, Some(2 * w + 9)], GoalConfig::default());
        assert!((c.features_of(1)[5] - 1.0 / 12.0).abs() < 1e-6);
        assert!((c.features_of(0)[5] - 7.0 / 12.0).abs() < 1e-6);
        // One candidate at most: the nearest.
        let one = build(
            MAP,
            0,
            &[None, None],
            GoalConfig {
                max_candidates: 1,
                ..GoalConfig::default()
            },
        );
        assert_eq!(one.len(), 1);
        assert_eq!(one.list[0].anchor, w + 2);
        // Clusters of one cell: four candidates.
        let small = build(
            MAP,
            1,
            &[None, None],
            GoalConfig {
                cluster: 1,
                ..GoalConfig::default()
            },
        );
        assert_eq!(small.len(), 4);
        // Alone: no team-mate features.
        let alone = build(
            "
            ######
            #?.0.#
            ######",
            0,
            &[None],
            GoalConfig::default(),
        );
        assert_eq!(alone.len(), 1);
        assert_eq!(&alone.features_of(0)[1..3], &[1.0, 0.0]);
        assert_eq!(alone.features_of(0)[5], 1.0);
        // The only candidate: off any route of two, no other candidate.
        assert_eq!(&alone.features_of(0)[8..], &[1.0, 1.0]);
    }

    #[test]
    fn no_frontier_no_candidates() {
        let c = build(
            "
            #####
            #.0.#
            #####",
            0,
            &[None],
            GoalConfig::default(),
        );
        assert!(c.is_empty() && c.features.is_empty());
    }

    fn every(n: u32) -> GoalConfig {
        GoalConfig {
            decide_every: n,
            ..GoalConfig::default()
        }
    }

    /// A chooser that records how many candidates each decision saw and
    /// takes the farthest.
    struct Farthest(Vec<usize>);

    impl GoalChooser for Farthest {
        fn choose(&mut self, v: &DecisionView<'_>) -> usize {
            self.0.push(v.cands.len());
            v.cands.len() - 1
        }
    }

    #[test]
    fn goal_level_walks_to_the_chosen_goal() {
        // Nearest: agent 0 to the left cluster (one step left); agent 1 to
        // the right one, whose cell (2, 9) is one step right of it (the walk
        // heads for the goal's nearest cell).
        let mut near = GoalLevel::new(NearestGoal, every(25), 0);
        assert_eq!(act(&mut near, MAP), vec![Action::Left, Action::Right]);
        assert_eq!(near.decisions, 2);
        // The farthest candidate: agent 0 goes right; agent 1 then has the
        // left cluster as its farthest and goes left.
        let mut far = GoalLevel::new(Farthest(Vec::new()), every(25), 0);
        assert_eq!(act(&mut far, MAP), vec![Action::Right, Action::Left]);
        assert_eq!(far.chooser.0, vec![2, 2]);
    }

    #[test]
    fn an_agent_behind_a_nearer_team_mate_with_its_goal_waits() {
        // One cluster, (1, 5): both agents take it (the nearest rule);
        // agent 1 is 1 step from it, agent 0 4 steps (through agent 1).
        // Waiting behind, agent 0 moves into the wall above it (no move);
        // otherwise it walks right, behind agent 1.
        let map = "
            #######
            #0..1.?
            #######";
        let wait = GoalConfig {
            wait_behind: true,
            ..every(25)
        };
        let mut p = GoalLevel::new(NearestGoal, wait, 0);
        assert_eq!(act(&mut p, map), vec![Action::Up, Action::Right]);
        assert_eq!(p.goals[0], p.goals[1], "it keeps the goal it chose");
        let mut p = GoalLevel::new(NearestGoal, every(25), 0);
        assert_eq!(act(&mut p, map), vec![Action::Right, Action::Right]);
    }

    /// 100 seeds per cell: the nearest-goal rule finishes every episode on
    /// both map kinds for 1 to 4 agents, re-deciding every 5 steps or only
    /// at events, waiting behind nearer team-mates or not, and never
    /// decides more often than the agents can.
    #[test]
    fn the_nearest_goal_rule_finishes_every_episode() {
        use crate::env::EnvConfig;
        use crate::episode::run_episode;
        use crate::mapgen::MapKind;
        for kind in MapKind::ALL {
            for agents in 1..=4 {
                let cfg = EnvConfig {
                    map_kind: kind,
                    agents,
                    ..EnvConfig::default()
                };
                for (every, wait_behind) in [(5, false), (1000, false), (5, true), (20, true)] {
                    for seed in 0..100 {
                        let cfg_goals = GoalConfig {
                            wait_behind,
                            ..self::every(every)
                        };
                        let mut p = GoalLevel::new(NearestGoal, cfg_goals, seed);
                        let rec = run_episode(&cfg, seed, "nearest-goal", &mut p).unwrap();
                        assert!(
                            rec.metrics.success,
                            "{kind} {agents} agents, every {every}, wait {wait_behind}, seed {seed}"
                        );
                        assert!(p.decisions <= rec.metrics.team_steps as u64 * agents as u64);
                    }
                }
            }
        }
    }

    /// Checks every decision's features: each in [0, 1]; the candidates'
    /// places on the route distinct multiples of 1 / (n - 1) (every
    /// candidate on it once, exactly one first); a lone candidate's route
    /// features both 1.
    struct RouteChecked(u64);

    impl GoalChooser for RouteChecked {
        fn choose(&mut self, v: &DecisionView<'_>) -> usize {
            let n = v.cands.len();
            let place: Vec<f32> = (0..n).map(|c| v.cands.features_of(c)[8]).collect();
            for c in 0..n {
                let f = v.cands.features_of(c);
                assert!(f.iter().all(|x| (0.0..=1.0).contains(x)), "{f:?}");
            }
            if n == 1 {
                assert_eq!(&v.cands.features_of(0)[8..], &[1.0, 1.0]);
            } else {
                let mut slots: Vec<u32> = place
                    .iter()
                    .map(|p| (p * (n - 1) as f32).round() as u32)
                    .collect();
                assert_eq!(slots.iter().filter(|&&s| s == 0).count(), 1, "{place:?}");
                slots.sort_unstable();
                slots.dedup();
                assert_eq!(
                    slots.len(),
                    n,
                    "every candidate on the route once: {place:?}"
                );
            }
            self.0 += 1;
            0
        }
    }

    #[test]
    fn every_candidate_has_one_place_on_the_agents_route() {
        use crate::env::EnvConfig;
        use crate::episode::run_episode;
        use crate::mapgen::MapKind;
        for kind in MapKind::ALL {
            for agents in [1, 3] {
                let cfg = EnvConfig {
                    map_kind: kind,
                    agents,
                    ..EnvConfig::default()
                };
                for seed in 0..10 {
                    let goals = GoalConfig {
                        cluster: 3,
                        max_candidates: 32,
                        ..GoalConfig::default()
                    };
                    let mut p = GoalLevel::new(RouteChecked(0), goals, seed);
                    run_episode(&cfg, seed, "route-checked", &mut p).unwrap();
                    assert!(p.chooser.0 > 10, "{kind} {agents} seed {seed}");
                }
            }
        }
    }
}
