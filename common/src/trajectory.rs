//! Trajectory segments: what an actor sends to the learner (DESIGN.md
//! sections 2 and 6). One segment is up to T consecutive team steps of one
//! episode, in the compact form, with the behaviour policy's logits.

use crate::env::{Action, EnvConfig};
use crate::error::{CommonError, Result};
use crate::goals::GoalConfig;
use crate::grid::Pos;
use crate::mapgen::MapKind;
use crate::metrics::EpisodeMetrics;
use crate::obs::{CELL_FREE, CELL_WALL, CompactObs};
use crate::preset::ModelPreset;

/// One goal decision of a goal-level policy (DESIGN.md section 10): at
/// team step `step` of the segment agent `agent` chose candidate `choice`
/// among as many as `logits` holds (the behaviour logits over that
/// decision's candidates, nearest first, for the exact KL). Empty logits:
/// the agent had no candidate and dropped its goal.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalDecision {
    pub step: u32,
    pub agent: u8,
    pub choice: u8,
    pub logits: Vec<f32>,
}

/// The goal decisions of a segment: the goals held when it starts (anchor
/// cells) and every decision in it, in the order taken (step, then agent).
/// The candidates and their features are not sent: the learner rebuilds
/// them from the team maps ([`crate::goals::replay`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GoalTrack {
    pub held: Vec<Option<u32>>,
    pub decisions: Vec<GoalDecision>,
}

/// Consecutive team steps of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub height: usize,
    pub width: usize,
    pub agents: usize,
    pub map_kind: MapKind,
    pub stage: u8,
    /// The policy version whose weights chose these actions.
    pub policy_version: u64,
    /// Team map before each step, `steps * height * width` cell codes.
    pub cells: Vec<u8>,
    /// Agent positions before each step, `steps * agents`.
    pub positions: Vec<Pos>,
    /// Action ids, `steps * agents`.
    pub actions: Vec<u8>,
    /// Behaviour logits, `steps * agents * 4` (empty for a goal-level
    /// policy, whose behaviour is in `goals`).
    pub logits: Vec<f32>,
    /// Extrinsic rewards, `steps * agents`.
    pub rewards: Vec<f32>,
    /// The state after the last step (for bootstrapping and for the ICM's
    /// last transition).
    pub final_cells: Vec<u8>,
    pub final_positions: Vec<Pos>,
    /// The last step finished the exploration (no bootstrap).
    pub terminated: bool,
    /// The last step hit the step limit (bootstrap from the final state).
    pub truncated: bool,
    /// Set when the episode ended in this segment.
    pub episode: Option<EpisodeMetrics>,
    /// A goal-level policy's decisions (the moves in `actions` are its
    /// executor's).
    pub goals: Option<GoalTrack>,
    /// The true map (cell codes, free or wall, `height * width`), sent only
    /// in a run whose critic or imitation teacher reads it
    /// ([`RolloutConfig::sends_true_map`]), empty otherwise. No policy
    /// reads it.
    pub true_cells: Vec<u8>,
}

impl Segment {
    pub fn new(
        height: usize,
        width: usize,
        agents: usize,
        map_kind: MapKind,
        stage: u8,
        policy_version: u64,
    ) -> Self {
        Self {
            height,
            width,
            agents,
            map_kind,
            stage,
            policy_version,
            cells: Vec::new(),
            positions: Vec::new(),
            actions: Vec::new(),
            logits: Vec::new(),
            rewards: Vec::new(),
            final_cells: Vec::new(),
            final_positions: Vec::new(),
            terminated: false,
            truncated: false,
            episode: None,
            goals: None,
            true_cells: Vec::new(),
        }
    }

    pub fn steps(&self) -> usize {
        self.actions.len() / self.agents.max(1)
    }

    /// Agent-steps (training samples) in the segment.
    pub fn samples(&self) -> usize {
        self.actions.len()
    }

    /// Appends one step taken from `obs` (the state before the step).
    pub fn push(&mut self, obs: &CompactObs<'_>, actions: &[u8], logits: &[f32], rewards: &[f32]) {
        self.cells.extend_from_slice(obs.cells);
        self.positions.extend_from_slice(obs.positions);
        self.actions.extend_from_slice(actions);
        self.logits.extend_from_slice(logits);
        self.rewards.extend_from_slice(rewards);
    }

    /// The compact state before step `t`, or the final state for `t == steps()`.
    pub fn obs(&self, t: usize) -> CompactObs<'_> {
        let n = self.height * self.width;
        let (cells, positions) = if t == self.steps() {
            (&self.final_cells[..], &self.final_positions[..])
        } else {
            (
                &self.cells[t * n..(t + 1) * n],
                &self.positions[t * self.agents..(t + 1) * self.agents],
            )
        };
        CompactObs {
            height: self.height,
            width: self.width,
            cells,
            positions,
        }
    }

    /// Checks every invariant a segment from elsewhere must satisfy: sizes,
    /// cell codes, positions, action ids, finite rewards and logits, and at
    /// most one of terminated / truncated.
    pub fn validate(&self, max_steps: usize) -> Result<()> {
        let bad = |m: String| Err(CommonError::Segment(m));
        let t = self.steps();
        let k = self.agents;
        if k == 0 || k > crate::grid::MAX_AGENTS {
            return bad(format!(
                "agents = {k}, expected 1 to {}",
                crate::grid::MAX_AGENTS
            ));
        }
        if t == 0 || t > max_steps {
            return bad(format!("{t} steps, expected 1 to {max_steps}"));
        }
        let n = self.height * self.width;
        let expect = |name: &str, got: usize, want: usize| -> Result<()> {
            if got != want {
                return Err(CommonError::Segment(format!(
                    "{name} has {got} entries, expected {want}"
                )));
            }
            Ok(())
        };
        expect("actions", self.actions.len(), t * k)?;
        expect("cells", self.cells.len(), t * n)?;
        expect("positions", self.positions.len(), t * k)?;
        let per_step_logits = if self.goals.is_some() {
            0
        } else {
            t * k * Action::COUNT
        };
        expect("logits", self.logits.len(), per_step_logits)?;
        expect("rewards", self.rewards.len(), t * k)?;
        if let Some(i) = self.actions.iter().position(|&a| a > 3) {
            return bad(format!(
                "actions[{i}] = {}, expected 0 to 3",
                self.actions[i]
            ));
        }
        if let Some(i) = self.rewards.iter().position(|r| !r.is_finite()) {
            return bad(format!("rewards[{i}] is not finite"));
        }
        if let Some(i) = self
            .logits
            .iter()
            .position(|r| !r.is_finite() || r.abs() > 1e4)
        {
            return bad(format!(
                "logits[{i}] = {} is not a finite logit",
                self.logits[i]
            ));
        }
        if self.terminated && self.truncated {
            return bad("terminated and truncated are both set".into());
        }
        if let Some(i) = self.cells.iter().position(|&c| c > CELL_WALL) {
            return bad(format!("cells[{i}] = {}, expected 0 to 2", self.cells[i]));
        }
        if let Some(g) = &self.goals {
            validate_goals(g, t, k, n)?;
        }
        for step in 0..=t {
            let o = self.obs(step);
            if step == t && (o.cells.len() != n || o.positions.len() != k) {
                return bad(format!(
                    "final state has {} cells and {} positions, expected {n} and {k}",
                    o.cells.len(),
                    o.positions.len()
                ));
            }
            o.validate()
                .map_err(|e| CommonError::Segment(format!("step {step}: {e}")))?;
        }
        Ok(())
    }
}

/// The goal track's invariants: a held goal per agent on a cell of the
/// grid, decisions in order (steps non-decreasing, agents increasing
/// within a step) for existing steps and agents, at most
/// [`crate::goals::MAX_CANDIDATES`] finite logits each, the choice one of
/// them (0 when there are none).
fn validate_goals(g: &GoalTrack, steps: usize, agents: usize, cells: usize) -> Result<()> {
    let bad = |m: String| Err(CommonError::Segment(m));
    if g.held.len() != agents {
        return bad(format!(
            "goal track holds {} goals, expected one per agent ({agents})",
            g.held.len()
        ));
    }
    if let Some((i, c)) = g
        .held
        .iter()
        .enumerate()
        .find_map(|(i, c)| c.filter(|&c| c as usize >= cells).map(|c| (i, c)))
    {
        return bad(format!(
            "held goal of agent {i} at cell {c}, the grid has {cells}"
        ));
    }
    let mut prev: Option<(u32, u8)> = None;
    for (n, d) in g.decisions.iter().enumerate() {
        if d.step as usize >= steps {
            return bad(format!(
                "goal decision {n} at step {}, the segment has {steps}",
                d.step
            ));
        }
        if d.agent as usize >= agents {
            return bad(format!(
                "goal decision {n} by agent {}, the team has {agents}",
                d.agent
            ));
        }
        if prev.is_some_and(|p| p >= (d.step, d.agent)) {
            return bad(format!(
                "goal decision {n} (step {}, agent {}) is out of order",
                d.step, d.agent
            ));
        }
        prev = Some((d.step, d.agent));
        if d.logits.len() > crate::goals::MAX_CANDIDATES {
            return bad(format!(
                "goal decision {n} has {} logits, at most {} candidates exist",
                d.logits.len(),
                crate::goals::MAX_CANDIDATES
            ));
        }
        if let Some(l) = d.logits.iter().find(|l| !l.is_finite() || l.abs() > 1e4) {
            return bad(format!(
                "goal decision {n} has logit {l}, not a finite logit"
            ));
        }
        let bound = d.logits.len().max(1);
        if d.choice as usize >= bound {
            return bad(format!(
                "goal decision {n} chose {} of {} candidates",
                d.choice,
                d.logits.len()
            ));
        }
    }
    Ok(())
}

/// Longest segment any run may ask for (team steps); bounds the size of one
/// trajectory message.
pub const MAX_SEGMENT_STEPS: usize = 1024;

/// What an actor plays, from the run configuration: the learner hands it to
/// every actor that joins.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutConfig {
    pub preset: ModelPreset,
    /// Size, scan range, step limit and rewards (`agents`, `map_kind` and
    /// `stage` are drawn per episode).
    pub env: EnvConfig,
    pub agents_min: usize,
    pub agents_max: usize,
    pub maps: Vec<MapKind>,
    pub envs: usize,
    /// Team steps per segment at most.
    pub segment_steps: usize,
    pub seed: u64,
    /// Candidates and decision rule of a goal-level preset (unused by the
    /// others).
    pub goals: GoalConfig,
    /// The segments carry the true map for a teacher that reads it
    /// ([`crate::goals::Teacher::needs_true_map`]); a privileged critic's
    /// preset sends it anyway ([`Self::sends_true_map`]).
    pub true_map: bool,
}

impl RolloutConfig {
    /// Whether every segment carries the true map ([`Segment::true_cells`]):
    /// for a privileged critic, or a teacher that reads it. No policy
    /// reads it.
    pub fn sends_true_map(&self) -> bool {
        self.preset.privileged() || self.true_map
    }

    /// Checks a configuration that came from elsewhere.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(CommonError::Config(m));
        EnvConfig {
            agents: self.agents_max.max(1),
            ..self.env.clone()
        }
        .validate()?;
        if self.agents_min == 0 || self.agents_min > self.agents_max {
            return bad(format!(
                "agents {}-{}: expected 1 <= min <= max",
                self.agents_min, self.agents_max
            ));
        }
        if self.maps.is_empty() {
            return bad("maps is empty".into());
        }
        if self.envs == 0 {
            return bad("envs must be at least 1".into());
        }
        if self.segment_steps == 0 || self.segment_steps > MAX_SEGMENT_STEPS {
            return bad(format!(
                "segment_steps = {}, expected 1 to {MAX_SEGMENT_STEPS}",
                self.segment_steps
            ));
        }
        self.goals.validate()
    }

    /// Checks that `seg` could have been played under this configuration:
    /// its own invariants ([`Segment::validate`]) plus grid size, team size,
    /// map kind and segment length.
    pub fn check_segment(&self, seg: &Segment) -> Result<()> {
        let bad = |m: String| Err(CommonError::Segment(m));
        if (seg.height, seg.width) != (self.env.height, self.env.width) {
            return bad(format!(
                "grid is {}x{}, the run plays {}x{}",
                seg.height, seg.width, self.env.height, self.env.width
            ));
        }
        if seg.agents < self.agents_min || seg.agents > self.agents_max {
            return bad(format!(
                "agents = {}, the run plays {} to {}",
                seg.agents, self.agents_min, self.agents_max
            ));
        }
        if !self.maps.contains(&seg.map_kind) {
            return bad(format!(
                "map_kind {} is not played by this run",
                seg.map_kind
            ));
        }
        if seg.stage == 0 || seg.stage > 4 {
            return bad(format!("stage = {}, expected 1 to 4", seg.stage));
        }
        if seg.goals.is_some() != self.preset.goal_level() {
            return bad(format!(
                "a segment {} goal decisions, the {} preset {}",
                if seg.goals.is_some() {
                    "with"
                } else {
                    "without"
                },
                self.preset,
                if self.preset.goal_level() {
                    "decides goals"
                } else {
                    "chooses moves"
                }
            ));
        }
        let n = seg.height * seg.width;
        if self.sends_true_map() {
            if seg.true_cells.len() != n {
                return bad(format!(
                    "true map of {} cells, this run (preset {}) needs the {n} of the grid",
                    seg.true_cells.len(),
                    self.preset
                ));
            }
            if let Some(c) = seg
                .true_cells
                .iter()
                .position(|&c| c != CELL_FREE && c != CELL_WALL)
            {
                return bad(format!(
                    "true map cell {c} has code {}, expected free ({CELL_FREE}) or wall ({CELL_WALL})",
                    seg.true_cells[c]
                ));
            }
        } else if !seg.true_cells.is_empty() {
            return bad(format!(
                "a true map was sent, this run (preset {}) reads none",
                self.preset
            ));
        }
        seg.validate(self.segment_steps)
    }
}
