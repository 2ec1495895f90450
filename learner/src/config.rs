//! Training configuration: every hyperparameter, with documented defaults,
//! as serde (JSON) so a run directory records exactly what it ran.

use cmappo_common::goals::{GoalConfig, Teacher};
use cmappo_common::policy::PolicyKind;
use cmappo_common::preset::ModelPreset;
use cmappo_common::{EnvConfig, MapKind, RewardConfig, Stage};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("config: {0}")]
    Invalid(String),
    #[error("config file {path}: {source}")]
    Parse {
        path: String,
        #[source]
        source: serde_json::Error,
    },
    #[error(
        "unknown preset {0:?} (expected default, paper, smoke, table1, table1-voronoi, table1-frontier, table1-ego, table1-raw, table1-goals, table1-no-curriculum, table1-no-icm or table1-no-ci)"
    )]
    Preset(String),
}

/// PPO-KL hyperparameters (paper Algorithm 1, DESIGN.md section 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Discount gamma.
    pub gamma: f32,
    /// GAE lambda.
    pub lambda: f32,
    /// Policy Adam learning rate.
    pub policy_lr: f64,
    /// Value Adam learning rate.
    pub value_lr: f64,
    /// Adam epsilon (both optimizers).
    pub adam_eps: f64,
    /// E_pi: policy epochs per update.
    pub policy_epochs: usize,
    /// E_V: value epochs per update.
    pub value_epochs: usize,
    /// Minibatch size in agent-steps.
    pub minibatch: usize,
    /// Agent-steps per update.
    pub batch: usize,
    /// Entropy bonus coefficient.
    pub entropy: f32,
    /// Target KL(pi_old || pi).
    pub kl_target: f32,
    /// Stop the policy epochs when the mean KL exceeds kl_stop * kl_target.
    pub kl_stop: f32,
    /// Initial KL penalty beta.
    pub beta: f32,
    /// Beta multiplier alpha.
    pub beta_alpha: f32,
    /// Beta is kept within these bounds.
    pub beta_min: f32,
    pub beta_max: f32,
    /// The clipped surrogate's epsilon, used in addition to the KL penalty
    /// (the paper's "constraint parameter" 0.2); `null` for the pure
    /// KL-penalty objective.
    pub clip: Option<f32>,
    /// Global gradient-norm clipping of each optimizer step.
    pub max_grad_norm: f32,
    /// Normalize advantages per batch.
    pub normalize_advantages: bool,
    /// Goal-level runs: with `normalize_advantages`, the decisions of an
    /// agent alone and those of teams are normalized apart (each group to
    /// mean 0 and standard deviation 1), so that the scale of the team
    /// decisions' advantages does not set how much the lone decisions'
    /// weigh against the entropy bonus and the imitation. Off (the
    /// default): one normalization over the batch.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub normalize_advantages_apart: bool,
    /// k of the potential-based shaping term gamma Phi(s') - Phi(s) added
    /// to every agent's reward at the learner, with Phi(s) = -k d and d the
    /// agent's path length to the nearest frontier cell of its field (the
    /// team map's, or for `ego-voronoi` the part the agent owns; 0 when none
    /// is reachable, and in a terminal state). Potential-based
    /// shaping leaves the optimal policy unchanged (Ng, Harada and Russell
    /// 1999); it turns "a frontier 30 steps away" into a signal on every
    /// step. 0 (the default and the paper): off.
    pub frontier_shaping: f32,
    /// Anneal the policy and value learning rates linearly from their
    /// values to 0 over `max_samples` (CleanRL's `anneal_lr`): each update
    /// uses lr x (1 - samples trained before it / max_samples). Off when
    /// `max_samples` is 0 (no limit).
    pub anneal_lr: bool,
    /// With `anneal_lr`: the learning rates stay at their values for the
    /// first this many trained samples, then follow the same line from
    /// there (lr x (1 - samples / max_samples): at 16 M of 24 M they drop
    /// to 1/3 and reach 0 at the end). A run at constant rates resumed into
    /// an anneal makes the same schedule. 0 (the default): the anneal
    /// starts at the first update.
    pub anneal_lr_after: u64,
    /// Weight c of an auxiliary policy loss, c x the minibatch mean of
    /// -log sum of pi(a | s) over the moves a that bring the agent one step
    /// closer to the frontier of its field (the model's progress plane: the
    /// team's nearest frontier, or the part the agent owns); a sample where
    /// no move does counts 0. It pulls the policy towards the planner's
    /// direction where the return is too weak a signal (long transits);
    /// unlike the shaping it can change which policy is optimal. 0 (the
    /// default and the paper): off.
    pub progress_loss: f32,
    /// Goal-level runs only: weight c of a warm start by imitation of the
    /// `assignment` planner, c x the mean cross-entropy of the goal
    /// network's logits against the candidate holding the cluster the
    /// planner would assign the deciding agent in that state (decisions
    /// where that cluster is not among the candidates count 0); the weight
    /// falls linearly to 0 over `imitation_samples` trained samples, after
    /// which only the PPO objective is left, so the policy can depart from
    /// the planner where that pays. 0 (the default): off.
    pub imitation: f32,
    /// The trained samples over which `imitation` falls to 0 (0: it stays
    /// at its value for the whole run).
    pub imitation_samples: u64,
    /// Goal-level runs: whose goal the warm start imitates: `assignment`
    /// (the default), `tour-alone` (`tour`'s first cluster in a team of
    /// one, `assignment`'s in larger teams) or `oracle-alone` (in a team of
    /// one the candidate of the oracle's plan on the true map, re-planned
    /// in each state: a privileged teacher; the actors then send the true
    /// map with every segment, and no decision reads it) or `rollout-alone`
    /// (in a team of one the candidate whose rollout on the true map, the
    /// `tour` planner playing after it, needs the fewest moves: one step of policy
    /// improvement over `tour-alone`, privileged in the same way; the
    /// rollouts run at ingest, several per lone decision) or `rollout`
    /// (`rollout-alone`'s in a team of one; in larger teams the candidate
    /// whose team rollout on the true map, the team-mates on their held
    /// goals and every later decision `assignment`'s, needs the fewest team
    /// moves: one step of policy improvement over `assignment`, several
    /// rollouts per decision of every team).
    pub imitation_teacher: Teacher,
    /// Goal-level runs: the imitation weight on the decisions of teams of
    /// one never falls below this (a standing imitation of the teacher for
    /// an agent alone while the warm start of teams falls to 0); 0 (the
    /// default): the one schedule of `imitation` for every team size.
    pub imitation_alone: f32,
    /// Goal-level runs: `imitation_alone` on one map kind where it differs
    /// (`{"maze": 0.2}`: the standing imitation alone is 0.2 in mazes and
    /// `imitation_alone` on the other kinds). The kind is the episode's,
    /// which the learner reads from each segment for the loss; no decision
    /// reads it, so the policy can follow each kind's weight only as far as
    /// its observations tell the kinds apart. Empty (the default):
    /// `imitation_alone` on every kind.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub imitation_alone_maps: BTreeMap<MapKind, f32>,
    /// Goal-level runs: `imitation_teacher` on one map kind where it
    /// differs (`{"maze": "oracle-alone"}`: the oracle's candidate is the
    /// target in mazes, `imitation_teacher`'s on the other kinds), read
    /// from each segment's kind at ingest like `imitation_alone_maps`.
    /// Empty (the default): `imitation_teacher` on every kind.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub imitation_teacher_maps: BTreeMap<MapKind, Teacher>,
    /// The `vin-path` presets only: weight c of an auxiliary reward
    /// prediction (as UNREAL's, Jaderberg et al. 2016), c x the mean
    /// binary cross-entropy of the goal logit at the cell each move enters
    /// against whether that agent's scan revealed a cell at that step, read
    /// from its eq. 4 reward (the explore term was paid). The target is the
    /// environment's reward and nothing else, so a run stays `learned`. 0
    /// (the default): off.
    pub reveal_loss: f32,
    /// The `vin-path` presets only: weight of an auxiliary reach
    /// prediction, the Huber loss of the path value V at the agent's cell
    /// against minus the steps until that agent's scan next revealed a
    /// cell in its own trajectory (the same label as `reveal_loss`, read
    /// from the eq. 4 reward; steps with no reveal later in their segment
    /// are left out). It puts the learned step costs in units of steps
    /// actually taken, so that a goal's value reaches as far as a path to
    /// it goes. The target is the environment's reward and nothing else,
    /// so a run stays `learned`. 0 (the default): off.
    pub reach_loss: f32,
    /// Goal-level runs: the baseline of a lone agent's decisions is
    /// privileged (the issue's "a critic that also sees privileged
    /// training-time information ... the oracle's remaining cost"). Such a
    /// decision's advantage is its return to the segment's end (lambda 1,
    /// the critic's bootstrap after the last step) minus b = c0 + c1 V + c2
    /// O, with V the critic's value and O the oracle's remaining moves in
    /// that state on the true map ([`cmappo_common::oracle::remaining_moves`]),
    /// c fitted by least squares over the update's lone decisions. Any
    /// function of the state is an unbiased baseline; O explains what the
    /// critic cannot see (the unknown part of the map). The actors send the
    /// true map; no decision reads it, acting is unchanged, and team
    /// decisions keep the critic's GAE. Off (the default).
    pub oracle_baseline: bool,
    /// Goal-level runs with the `rollout-alone` or `rollout` teacher: the
    /// imitation term of a decision with rollouts is the policy's expected
    /// regret (in the team's AMD) over the
    /// candidates the rollouts tried, sum_a p(a) (m_a - min m) / 10, with
    /// p the policy's distribution restricted to them and m_a each
    /// rollout's moves (a cost-sensitive imitation: its optimum is the
    /// candidate of the fewest moves on average over the maps that agree
    /// with the team map), instead of the cross-entropy against the
    /// cheapest one (whose optimum spreads the policy over the candidates
    /// that are cheapest on some map). Off (the default).
    pub rollout_regret: bool,
    /// `goals-patch` runs: the policy rate of the patch layers
    /// (`*.cand_patch.*`, both networks) where it differs from
    /// `policy_lr`, annealed with it (the same fraction of each), so the
    /// patches can be learned fast while the rest of the warm-started
    /// network moves at `policy_lr`. None (the default): `policy_lr`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub patch_lr: Option<f64>,
}

impl PpoConfig {
    /// Whether a goal-level run imitates a teacher at all (`imitation` or
    /// `imitation_alone` above 0): then every decision's teacher is
    /// computed at ingest.
    pub fn imitates(&self) -> bool {
        self.imitation > 0.0 || self.imitates_alone()
    }

    /// Whether a team of one keeps a standing imitation on some map kind.
    pub fn imitates_alone(&self) -> bool {
        self.imitation_alone > 0.0 || self.imitation_alone_maps.values().any(|&w| w > 0.0)
    }

    /// Whether a segment of map kind `kind` carries an imitation weight
    /// anywhere (the team schedule's `imitation`, or a standing weight of a
    /// team of one on `kind`): only then is its teacher computed at ingest,
    /// so a kind weighted 0 (`imitation_alone_maps`) costs no teacher.
    pub fn imitates_on(&self, kind: MapKind) -> bool {
        self.imitation > 0.0 || self.imitation_alone_on(kind) > 0.0
    }

    /// The imitation teacher on `kind`.
    pub fn imitation_teacher_on(&self, kind: MapKind) -> Teacher {
        self.imitation_teacher_maps
            .get(&kind)
            .copied()
            .unwrap_or(self.imitation_teacher)
    }

    /// Whether a run that imitates names `teacher`, as `imitation_teacher`
    /// or as a kind's teacher in `imitation_teacher_maps`.
    pub fn uses_teacher(&self, teacher: Teacher) -> bool {
        self.imitates()
            && (self.imitation_teacher == teacher
                || self.imitation_teacher_maps.values().any(|&t| t == teacher))
    }

    /// Whether some map kind's teacher reads the true map (the actors then
    /// send it with every segment).
    pub fn teacher_needs_true_map(&self) -> bool {
        self.imitates()
            && (self.imitation_teacher.needs_true_map()
                || self
                    .imitation_teacher_maps
                    .values()
                    .any(|t| t.needs_true_map()))
    }

    /// Whether the actors send the true map with every segment (a
    /// teacher or the oracle baseline reads it at ingest).
    pub fn reads_true_map(&self) -> bool {
        self.teacher_needs_true_map() || self.oracle_baseline
    }

    /// The standing imitation weight of a team of one on `kind`.
    pub fn imitation_alone_on(&self, kind: MapKind) -> f32 {
        self.imitation_alone_maps
            .get(&kind)
            .copied()
            .unwrap_or(self.imitation_alone)
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            gamma: 0.95,
            lambda: 0.95,
            policy_lr: 1e-3,
            value_lr: 2e-3,
            adam_eps: 1e-5,
            policy_epochs: 4,
            value_epochs: 2,
            minibatch: 128,
            batch: 1024,
            entropy: 0.003,
            kl_target: 0.05,
            kl_stop: 4.0,
            beta: 1.0,
            beta_alpha: 2.0,
            beta_min: 1e-4,
            beta_max: 1e3,
            clip: Some(0.2),
            max_grad_norm: 0.5,
            normalize_advantages: true,
            normalize_advantages_apart: false,
            frontier_shaping: 0.0,
            anneal_lr: false,
            anneal_lr_after: 0,
            progress_loss: 0.0,
            imitation: 0.0,
            imitation_samples: 0,
            imitation_teacher: Teacher::Assignment,
            imitation_alone: 0.0,
            imitation_alone_maps: BTreeMap::new(),
            imitation_teacher_maps: BTreeMap::new(),
            reveal_loss: 0.0,
            reach_loss: 0.0,
            oracle_baseline: false,
            rollout_regret: false,
            patch_lr: None,
        }
    }
}

/// Intrinsic Curiosity Module settings (paper IV.B).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcmConfig {
    pub enabled: bool,
    /// Intrinsic reward = eta * L_F per sample.
    pub eta: f32,
    /// Weight of the intrinsic reward in the total reward.
    pub zeta: f32,
    /// ICM loss = (1 - beta_icm) L_I + beta_icm L_F.
    pub beta_icm: f32,
    pub lr: f64,
    pub epochs: usize,
}

impl Default for IcmConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            eta: 1.0 / 128.0,
            zeta: 0.01,
            beta_icm: 0.2,
            lr: 1e-3,
            epochs: 1,
        }
    }
}

/// The curriculum teacher (paper IV.A, DESIGN.md section 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CurriculumConfig {
    pub enabled: bool,
    /// Stage of a fresh run (4 when disabled).
    pub start_stage: u8,
    /// Finished episodes in the rolling window.
    pub window: usize,
    /// Promote when the window's success rate is at least this...
    pub promote_success: f64,
    /// ...and its mean AMD at most `promote_amd[stage - 1]`.
    pub promote_amd: [f64; 3],
}

impl Default for CurriculumConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            start_stage: 1,
            window: 200,
            promote_success: 0.9,
            promote_amd: [120.0, 220.0, 320.0],
        }
    }
}

/// Everything a training run needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelPreset,
    /// Size, scan range, step limit and rewards (team size, map kind and
    /// stage are set per episode).
    pub env: EnvConfig,
    /// Team sizes drawn uniformly per episode, inclusive.
    pub agents_min: usize,
    pub agents_max: usize,
    /// Map kinds drawn uniformly per episode.
    pub maps: Vec<MapKind>,
    /// Environments per actor.
    pub envs_per_actor: usize,
    /// Team steps per segment at most (T).
    pub segment_steps: usize,
    /// Segments whose policy version is older than this many versions are dropped.
    pub max_policy_lag: u64,
    pub ppo: PpoConfig,
    pub icm: IcmConfig,
    pub curriculum: CurriculumConfig,
    /// Stop after this many trained agent-steps (0: no limit).
    pub max_samples: u64,
    /// Checkpoint every N updates (and at the end).
    pub checkpoint_every: u64,
    /// Checkpoints kept in the run directory.
    pub keep_checkpoints: usize,
    pub seed: u64,
    /// The kind of policy the run promises (DESIGN.md section 10), if it
    /// promises one: validation refuses a configuration whose features make
    /// it another kind (a `learned` run that switches on a planner's
    /// distance plane, the frontier shaping or the progress loss), whether
    /// they come from the preset, `--config` or `--model`. `null`: the kind
    /// is whatever the features make it ([`TrainConfig::kind`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub declared_kind: Option<PolicyKind>,
    /// Candidates and the decision rule of a goal-level model (`goals`);
    /// the other models ignore it.
    pub goals: GoalConfig,
    /// A warm start: the run begins with the weights of this checkpoint,
    /// run directory or exported policy (`learner export`; same preset and
    /// grid size), with a fresh optimizer and counters; the tensors it
    /// lacks (an exported policy has no critic) start as a new run's.
    /// `--resume` continues from the run's own checkpoints instead.
    /// `null` (the default): new weights.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_from: Option<std::path::PathBuf>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            model: ModelPreset::Grid,
            env: EnvConfig::default(),
            agents_min: 1,
            agents_max: 4,
            maps: vec![MapKind::Maze, MapKind::Office],
            envs_per_actor: 16,
            segment_steps: 64,
            max_policy_lag: 2,
            ppo: PpoConfig::default(),
            icm: IcmConfig::default(),
            curriculum: CurriculumConfig::default(),
            max_samples: 3_000_000,
            checkpoint_every: 20,
            keep_checkpoints: 3,
            seed: 0,
            declared_kind: None,
            goals: GoalConfig::default(),
            init_from: None,
        }
    }
}

impl TrainConfig {
    /// The kind of policy this configuration trains (DESIGN.md section
    /// 10): `hybrid` when a planner's output reaches the policy (the
    /// `ego-frontier` / `ego-voronoi` distance planes, the frontier
    /// shaping, the progress loss towards the planner's moves), `learned`
    /// otherwise (the five planes in any form, eq. 4 rewards and ICM).
    pub fn kind(&self) -> PolicyKind {
        if self.model.goal_level() {
            PolicyKind::GoalLevel
        } else if self.planner_features().is_empty() {
            PolicyKind::Learned
        } else {
            PolicyKind::Hybrid
        }
    }

    /// The planner features this configuration switches on, each named as
    /// the configuration spells it: what makes a run `hybrid`.
    pub fn planner_features(&self) -> Vec<String> {
        let mut on = Vec::new();
        if self.model.frontier_field().is_some() {
            on.push(format!(
                "model {} (a planner's frontier distances as an input plane)",
                self.model
            ));
        }
        if self.ppo.frontier_shaping > 0.0 {
            on.push(format!(
                "ppo.frontier_shaping {} (reward shaping on frontier distances)",
                self.ppo.frontier_shaping
            ));
        }
        if self.ppo.progress_loss > 0.0 {
            on.push(format!(
                "ppo.progress_loss {} (a loss towards the planner's moves)",
                self.ppo.progress_loss
            ));
        }
        on
    }

    /// A named preset: `default`, `paper` (the paper's network and
    /// hyperparameters), `smoke` (tiny, for tests).
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "default" => Ok(Self::default()),
            "paper" => Ok(Self::paper()),
            "smoke" => Ok(Self::smoke()),
            "table1" => Ok(Self::table1()),
            "table1-voronoi" => Ok(Self::table1_voronoi()),
            "table1-ego" => Ok(Self::table1_ego()),
            "table1-raw" => Ok(Self::table1_raw()),
            "table1-goals" => Ok(Self::table1_goals()),
            "table1-frontier" => Ok(Self::table1_frontier()),
            "table1-no-curriculum" => {
                let mut c = Self::table1();
                c.curriculum.enabled = false;
                c.env.stage = Stage::FULL;
                Ok(c)
            }
            "table1-no-icm" => {
                let mut c = Self::table1();
                c.icm.enabled = false;
                Ok(c)
            }
            // The paper's "No C&I" (Fig. 4): neither.
            "table1-no-ci" => {
                let mut c = Self::preset("table1-no-curriculum")?;
                c.icm.enabled = false;
                Ok(c)
            }
            other => Err(ConfigError::Preset(other.to_string())),
        }
    }

    /// The paper's values: the 84 x 84 network, gamma 0.7, lambda 0.95,
    /// entropy 0.001, rewards 0.2 / -0.001 / 1.0, eta 1/128, zeta 0.01,
    /// 1000 steps, clipping epsilon 0.2 available as `ppo.clip`.
    pub fn paper() -> Self {
        let mut c = Self {
            model: ModelPreset::Paper,
            ..Self::default()
        };
        c.ppo.gamma = 0.7;
        c.ppo.lambda = 0.95;
        c.ppo.entropy = 0.001;
        c.env.max_steps = 1000;
        c
    }

    /// The run behind the README's Table I: one shared policy for 1 to 4
    /// agents on 20 x 20 maze and office maps, curriculum stages 1 to 4,
    /// ICM, the `ego-voronoi` network (the grid network on agent-centred
    /// input plus the progress towards the frontier cells the agent owns),
    /// potential-based shaping on the same field (k = 0.02), the auxiliary
    /// progress loss towards that field (c = 0.1), learning rates annealed
    /// to 0, 4 M trained samples. The ablations `table1-no-curriculum`
    /// (stage 4 from the start) and `table1-no-icm` change one thing each;
    /// `table1-no-ci` both (the paper's "No C&I"). The recipes before it,
    /// newest first: `table1-voronoi` (no progress loss), `table1-frontier`
    /// (the `ego-frontier` network, constant learning rates) and
    /// `table1-ego` (the paper's five input channels and rewards, `ego`
    /// network).
    pub fn table1() -> Self {
        let mut c = Self::table1_voronoi();
        c.ppo.progress_loss = 0.1;
        c
    }

    /// [`Self::table1`] without the progress loss.
    pub fn table1_voronoi() -> Self {
        let mut c = Self::table1_frontier();
        c.model = ModelPreset::EgoVoronoi;
        c.ppo.anneal_lr = true;
        c
    }

    /// [`Self::table1_voronoi`] with the `ego-frontier` network (the
    /// progress towards the team's nearest frontier) and constant learning
    /// rates.
    pub fn table1_frontier() -> Self {
        let mut c = Self::table1_ego();
        c.model = ModelPreset::EgoFrontier;
        c.ppo.frontier_shaping = 0.02;
        c.max_samples = 4_000_000;
        c
    }

    /// [`Self::table1`] with the paper's five input channels (the `ego`
    /// network) and rewards, and 8 M samples (73 minutes alone on two
    /// cores): the policy reaches stage 2 and stays there.
    pub fn table1_ego() -> Self {
        let mut c = Self {
            model: ModelPreset::Ego,
            max_samples: 8_000_000,
            checkpoint_every: 50,
            seed: 1,
            ..Self::default()
        };
        // An episode that fails counts 1000 in the AMD, so the default
        // thresholds (120 / 220 / 320) with 90% success ask for nearly
        // every episode to succeed; these ask for 90% success at an AMD a
        // policy that succeeds 90% of the time can reach.
        c.curriculum.promote_amd = [250.0, 350.0, 450.0];
        c
    }

    /// The paper's task learned from the five planes alone (kind
    /// `learned`, declared, so that no planner feature can be switched on):
    /// the `vin-path-far` network (a max-plus value iteration over learned
    /// goal and step-cost maps, known walls blocking it as they block the
    /// moves, run until its values settle, read out as value differences
    /// towards the four moves), eq. 4 rewards plus ICM, two predictions of
    /// the agent's own explore reward: `ppo.reveal_loss` 1 (the goal map at
    /// each entered cell predicts whether the scan revealed a cell) and
    /// `ppo.reach_loss` 0.5 (the path value at the agent's cell predicts
    /// minus the steps to its next reveal), curriculum from stage 1 with
    /// `table1-ego`'s thresholds, gamma 0.99 (a transit to a distant
    /// frontier is tens of steps), two policy epochs (docs/training.md has
    /// the runs that chose it on the dev split).
    pub fn table1_raw() -> Self {
        let mut c = Self::table1_ego();
        c.model = ModelPreset::VinPathFar;
        c.declared_kind = Some(PolicyKind::Learned);
        c.ppo.gamma = 0.99;
        c.ppo.reveal_loss = 1.0;
        c.ppo.reach_loss = 0.5;
        // Two policy epochs instead of four: the value iteration makes the
        // policy's update the learner's slowest phase.
        c.ppo.policy_epochs = 2;
        // With goals only on cells a move enters (run 16), training success
        // was 100% in every cell from 0.2 M samples on, and the checkpoint
        // at 0.67 M was already at least as good on the dev split as run
        // 15's at 2.5 M; both seeds of the recipe are trained for 1 M.
        c.max_samples = 1_000_000;
        c
    }

    /// Goal-level decisions (kind `goal-level`, declared): the `goals`
    /// network picks one of the agent's 32 nearest frontier clusters (of
    /// at most 3 cells) when its goal is reached, emptied or unreachable,
    /// or after 20 team steps, and a shortest path on the team map walks
    /// there; an agent whose goal a nearer team-mate also holds waits
    /// (`goals.wait_behind`). A team objective instead of eq. 4: every
    /// agent pays 0.002 per team step and 0.01 per cell the team moves
    /// divided by the team size, until the team has seen every target cell
    /// (no explore or finish reward), undiscounted (gamma 1), so a
    /// decision's return is minus the AMD (and a fifth of the steps) left;
    /// a warm start by imitation of the `assignment`
    /// planner, weight 1 falling to 0 over the first 1.5 M samples, and for
    /// an agent alone a standing imitation of `tour`'s first cluster
    /// (weight 1 throughout: `tour` is the best planner alone in offices,
    /// and PPO alone drifted from it, docs/goals.md); no ICM
    /// (its inverse model predicts moves, which the policy does not
    /// choose), curriculum from stage 1 with `table1-ego`'s thresholds;
    /// updates of 8192 agent-steps in minibatches of 256 decisions, two
    /// policy epochs, 24 M agent-steps, the last 8 M with the learning
    /// rates annealed (docs/goals.md has the runs that chose it).
    pub fn table1_goals() -> Self {
        let mut c = Self::table1_ego();
        c.model = ModelPreset::Goals;
        c.declared_kind = Some(PolicyKind::GoalLevel);
        c.icm.enabled = false;
        // A move objective: summed over an episode, minus 0.01 x the team's
        // AMD and 0.002 x its steps (chosen on the dev split against the
        // team objective, step -0.01 alone, docs/goals.md).
        c.env.rewards = RewardConfig {
            explore: 0.0,
            step: -0.002,
            finish: 0.0,
            team_move: -0.01,
        };
        c.ppo.gamma = 1.0;
        c.ppo.imitation = 1.0;
        c.ppo.imitation_samples = 1_500_000;
        c.ppo.batch = 8192;
        c.ppo.minibatch = 256;
        c.ppo.policy_lr = 3e-4;
        c.ppo.value_lr = 1e-3;
        c.ppo.entropy = 0.01;
        c.ppo.policy_epochs = 2;
        // 24 M samples (both seeds better on the dev split than at 16 M and
        // than the 6 M recipe before), the last 8 M with the rates annealed
        // from 1/3 to 0: the schedule of the shipped model; 24 M at constant
        // rates was level with it on the dev split (docs/goals.md).
        c.max_samples = 24_000_000;
        c.ppo.anneal_lr = true;
        c.ppo.anneal_lr_after = 16_000_000;
        // Alone, `tour`'s first cluster is the target throughout (clusters
        // of 3, `tour`'s size; the candidates' route features make it
        // learnable), chosen on the dev split against the warm start alone
        // (docs/goals.md).
        c.ppo.imitation_teacher = Teacher::TourAlone;
        c.ppo.imitation_alone = 1.0;
        // A network of its own for an agent alone (`goals-alone`), with no
        // standing imitation in mazes (1 in offices): chosen on the dev
        // split against one network and against 0.2 in mazes
        // (docs/goals.md).
        c.model = ModelPreset::GoalsAlone;
        c.ppo.imitation_alone_maps = BTreeMap::from([(MapKind::Maze, 0.0)]);
        c.goals = GoalConfig {
            wait_behind: true,
            cluster: 3,
            max_candidates: 32,
            ..GoalConfig::default()
        };
        c
    }

    /// A tiny run for tests and smoke checks (about half a minute): 8 x 8
    /// offices at stage 1, one or two agents, 100-step episodes, gamma 0.9,
    /// updates of 512 samples.
    pub fn smoke() -> Self {
        let mut c = Self::default();
        c.env.height = 8;
        c.env.width = 8;
        c.env.max_steps = 100;
        c.env.stage = Stage::FIRST;
        c.agents_min = 1;
        c.agents_max = 2;
        c.maps = vec![MapKind::Office];
        c.envs_per_actor = 8;
        c.segment_steps = 32;
        c.ppo.batch = 512;
        c.ppo.gamma = 0.9;
        c.ppo.policy_lr = 2e-3;
        c.ppo.entropy = 0.001;
        c.curriculum.enabled = false;
        c.max_samples = 40_000;
        c.checkpoint_every = 20;
        c
    }

    pub fn from_json(path: &str, text: &str) -> Result<Self, ConfigError> {
        let c: Self = serde_json::from_str(text).map_err(|source| ConfigError::Parse {
            path: path.to_string(),
            source,
        })?;
        c.validate()?;
        Ok(c)
    }

    /// The stage a fresh run starts at.
    pub fn start_stage(&self) -> Result<Stage, ConfigError> {
        if self.curriculum.enabled {
            Stage::new(self.curriculum.start_stage).map_err(|e| ConfigError::Invalid(e.to_string()))
        } else {
            Ok(self.env.stage)
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: &str| Err(ConfigError::Invalid(m.to_string()));
        let env = EnvConfig {
            agents: self.agents_max,
            ..self.env.clone()
        };
        env.validate()
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        let r = &self.env.rewards;
        for (name, v) in [
            ("explore", r.explore),
            ("step", r.step),
            ("finish", r.finish),
            ("team_move", r.team_move),
        ] {
            if !v.is_finite() {
                return Err(ConfigError::Invalid(format!(
                    "env.rewards.{name} must be a finite number, got {v}"
                )));
            }
        }
        if self.agents_min == 0 || self.agents_min > self.agents_max {
            return bad("agents_min must be at least 1 and at most agents_max");
        }
        if self.maps.is_empty() {
            return bad("maps must list at least one map kind");
        }
        if self.envs_per_actor == 0 || self.segment_steps == 0 {
            return bad("envs_per_actor and segment_steps must be at least 1");
        }
        let p = &self.ppo;
        if !(0.0..=1.0).contains(&p.gamma) || !(0.0..=1.0).contains(&p.lambda) {
            return bad("ppo.gamma and ppo.lambda must lie in [0, 1]");
        }
        if p.anneal_lr_after > 0 && !p.anneal_lr {
            return bad("ppo.anneal_lr_after is set but ppo.anneal_lr is off: it delays an anneal");
        }
        if !(p.frontier_shaping.is_finite() && p.frontier_shaping >= 0.0) {
            return bad("ppo.frontier_shaping must be a finite number >= 0");
        }
        if !(p.progress_loss.is_finite() && p.progress_loss >= 0.0) {
            return bad("ppo.progress_loss must be a finite number >= 0");
        }
        if !(p.reveal_loss.is_finite() && p.reveal_loss >= 0.0) {
            return bad("ppo.reveal_loss must be a finite number >= 0");
        }
        if !(p.reach_loss.is_finite() && p.reach_loss >= 0.0) {
            return bad("ppo.reach_loss must be a finite number >= 0");
        }
        if !(p.imitation.is_finite() && p.imitation >= 0.0) {
            return bad("ppo.imitation must be a finite number >= 0");
        }
        if !(p.imitation_alone.is_finite() && p.imitation_alone >= 0.0) {
            return bad("ppo.imitation_alone must be a finite number >= 0");
        }
        // A per-kind setting for a kind the run does not play, by name.
        let unplayed = |field: &str, kind: &MapKind| {
            let maps: Vec<&str> = self.maps.iter().map(|m| m.name()).collect();
            format!(
                "ppo.{field} names {kind}, which this run does not play (maps: {})",
                maps.join(", ")
            )
        };
        for kind in p.imitation_teacher_maps.keys() {
            if !self.maps.contains(kind) {
                return bad(&unplayed("imitation_teacher_maps", kind));
            }
        }
        for (kind, &w) in &p.imitation_alone_maps {
            if !(w.is_finite() && w >= 0.0) {
                return bad(&format!(
                    "ppo.imitation_alone_maps.{kind} must be a finite number >= 0"
                ));
            }
            if !self.maps.contains(kind) {
                return bad(&unplayed("imitation_alone_maps", kind));
            }
        }
        if p.imitates() && !self.model.goal_level() {
            return bad(
                "ppo.imitation is the goal-level warm start (it imitates the assignment planner's goals); a move-level model has ppo.progress_loss instead",
            );
        }
        if p.rollout_regret
            && !(p.uses_teacher(Teacher::RolloutAlone) || p.uses_teacher(Teacher::Rollout))
        {
            return bad(
                "ppo.rollout_regret weighs the rollout teachers' candidates; set ppo.imitation_teacher (or a kind of ppo.imitation_teacher_maps) to rollout-alone or rollout with an imitation weight",
            );
        }
        if p.uses_teacher(Teacher::Start) && self.init_from.is_none() {
            return bad(
                "ppo.imitation_teacher start imitates the policy the run starts from; set init_from (or --init-from) to that policy",
            );
        }
        if p.oracle_baseline && !self.model.goal_level() {
            return bad(
                "ppo.oracle_baseline is the baseline of a goal-level run's lone decisions; a move-level model has none",
            );
        }
        if self.goals.whole_episodes && !self.model.goal_level() {
            return bad(
                "goals.whole_episodes keeps each episode on the weights it began with, which only a goal-level model's executors can do",
            );
        }
        if p.minibatch == 0 || p.batch < p.minibatch {
            return bad("ppo.minibatch must be at least 1 and at most ppo.batch");
        }
        if !(p.kl_target > 0.0
            && p.beta > 0.0
            && p.beta_alpha > 1.0
            && p.beta_min > 0.0
            && p.beta_max >= p.beta_min)
        {
            return bad(
                "ppo.kl_target and ppo.beta must be positive, ppo.beta_alpha above 1, 0 < beta_min <= beta_max",
            );
        }
        if !(p.policy_lr > 0.0 && p.value_lr > 0.0 && self.icm.lr > 0.0 && p.max_grad_norm > 0.0) {
            return bad("learning rates and ppo.max_grad_norm must be positive");
        }
        if let Some(r) = p.patch_lr {
            if !(r.is_finite() && r > 0.0) {
                return bad(&format!("ppo.patch_lr = {r}, expected a positive rate"));
            }
            if self.model.goal_net().is_none_or(|n| n.patch == 0) {
                return bad(&format!(
                    "ppo.patch_lr sets the rate of the patch layers, which the {} network does not have (goals-patch does)",
                    self.model
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.icm.beta_icm) {
            return bad("icm.beta_icm must lie in [0, 1]");
        }
        let c = &self.curriculum;
        if c.enabled && (c.window == 0 || !(1..=4).contains(&c.start_stage)) {
            return bad("curriculum.window must be at least 1 and curriculum.start_stage 1 to 4");
        }
        if self.keep_checkpoints == 0 || self.checkpoint_every == 0 {
            return bad("keep_checkpoints and checkpoint_every must be at least 1");
        }
        if self.model.goal_level() {
            self.goals
                .validate()
                .map_err(|e| ConfigError::Invalid(e.to_string()))?;
            let net_patch = self.model.goal_net().map_or(0, |n| n.patch);
            if self.goals.patch != net_patch {
                return bad(&format!(
                    "goals.patch = {} but the {} network embeds patches of radius {net_patch}; set goals.patch to {net_patch}",
                    self.goals.patch, self.model
                ));
            }
            if self.icm.enabled {
                return bad(
                    "icm.enabled: the ICM's inverse model predicts moves, which a goal-level model does not choose; set it to false",
                );
            }
            if p.frontier_shaping > 0.0 || p.progress_loss > 0.0 {
                return bad(
                    "ppo.frontier_shaping and ppo.progress_loss act on moves; a goal-level model chooses goals",
                );
            }
        }
        if let Some(declared) = self.declared_kind
            && declared != self.kind()
        {
            let features = self.planner_features();
            let why = if features.is_empty() {
                "no planner feature is on".to_string()
            } else {
                format!("it switches on {}", features.join(", "))
            };
            return Err(ConfigError::Invalid(format!(
                "the run declares kind {} (declared_kind) but would train a {} policy: {why}; a {} run may use the five planes, eq. 4 rewards and ICM only",
                declared.name(),
                self.kind().name(),
                declared.name()
            )));
        }
        // After the kind: a learned run given a planner's network hears
        // about the planner first.
        for (name, weight, trains) in [
            ("ppo.reveal_loss", p.reveal_loss, "the goal map"),
            ("ppo.reach_loss", p.reach_loss, "the path value"),
        ] {
            if weight > 0.0 && self.model.path().is_none() {
                return bad(&format!(
                    "{name} trains {trains} of a vin-path model; this model has none"
                ));
            }
            if weight > 0.0 && self.env.rewards.explore <= 0.0 {
                return bad(&format!(
                    "{name} reads the explore reward, which env.rewards.explore = 0 switches off"
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The patch radius the candidates are built with is the network's:
    /// `goals-patch` without `goals.patch`, or a patch for a network that
    /// takes none, is refused with both named.
    #[test]
    fn the_patch_radius_is_the_networks() {
        let mut c = TrainConfig::table1_goals();
        c.model = ModelPreset::GoalsPatch;
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains("goals.patch = 0")
                && err.contains("goals-patch")
                && err.contains("radius 4"),
            "{err}"
        );
        c.goals.patch = 4;
        c.validate().unwrap();
        c.model = ModelPreset::GoalsAlone;
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains("goals.patch = 4") && err.contains("radius 0"),
            "{err}"
        );
    }

    #[test]
    fn kinds_follow_what_reaches_the_policy() {
        for name in [
            "table1",
            "table1-voronoi",
            "table1-frontier",
            "table1-no-icm",
        ] {
            assert_eq!(
                TrainConfig::preset(name).unwrap().kind(),
                PolicyKind::Hybrid,
                "{name}"
            );
        }
        // The paper's five planes, eq. 4 rewards and ICM only.
        for name in ["default", "paper", "table1-ego", "table1-raw", "smoke"] {
            assert_eq!(
                TrainConfig::preset(name).unwrap().kind(),
                PolicyKind::Learned,
                "{name}"
            );
        }
        let mut c = TrainConfig::preset("table1-ego").unwrap();
        c.ppo.frontier_shaping = 0.01;
        assert_eq!(c.kind(), PolicyKind::Hybrid);
    }

    #[test]
    fn a_learned_run_refuses_every_planner_feature() {
        let raw = TrainConfig::preset("table1-raw").unwrap();
        assert_eq!(raw.declared_kind, Some(PolicyKind::Learned));
        assert_eq!(raw.kind(), PolicyKind::Learned);
        raw.validate().unwrap();
        // Every network over the planes alone is allowed.
        for model in [
            ModelPreset::VinPath,
            ModelPreset::VinPathCritic,
            ModelPreset::VinPathWalls,
            ModelPreset::VinPathFar,
        ] {
            let mut c = raw.clone();
            c.model = model;
            assert_eq!(c.kind(), PolicyKind::Learned, "{model}");
            c.validate().unwrap();
        }
        // The reward prediction reads only the eq. 4 reward: still learned;
        // refused without a goal map or an explore reward.
        let reveal = raw.clone();
        assert_eq!(reveal.ppo.reveal_loss, 1.0);
        let mut no_map = reveal.clone();
        no_map.model = ModelPreset::Vin;
        assert!(
            no_map
                .validate()
                .unwrap_err()
                .to_string()
                .contains("ppo.reveal_loss")
        );
        let mut no_reward = reveal.clone();
        no_reward.env.rewards.explore = 0.0;
        assert!(
            no_reward
                .validate()
                .unwrap_err()
                .to_string()
                .contains("explore")
        );
        let mut negative = reveal.clone();
        negative.ppo.reveal_loss = -1.0;
        assert!(
            negative
                .validate()
                .unwrap_err()
                .to_string()
                .contains("ppo.reveal_loss")
        );
        // The reach prediction likewise: learned, refused without a path
        // value or an explore reward, or when negative.
        let mut reach = raw.clone();
        reach.ppo.reach_loss = 1.0;
        assert_eq!(reach.kind(), PolicyKind::Learned);
        reach.validate().unwrap();
        for (edit, named) in [
            (
                (|c: &mut TrainConfig| c.model = ModelPreset::Vin) as fn(&mut TrainConfig),
                "ppo.reach_loss",
            ),
            (|c| c.env.rewards.explore = 0.0, "explore"),
            (|c| c.ppo.reach_loss = -1.0, "ppo.reach_loss"),
        ] {
            let mut c = reach.clone();
            c.ppo.reveal_loss = 0.0;
            edit(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(named), "{e}");
        }
        // The model (as --model sets it), the shaping and the progress loss
        // (as --config sets them): each refused, named in the error.
        let mut by_model = raw.clone();
        by_model.model = ModelPreset::EgoVoronoi;
        let mut by_shaping = raw.clone();
        by_shaping.ppo.frontier_shaping = 0.02;
        let mut by_loss = raw.clone();
        by_loss.ppo.progress_loss = 0.1;
        for (c, named) in [
            (by_model, "model ego-voronoi"),
            (by_shaping, "ppo.frontier_shaping 0.02"),
            (by_loss, "ppo.progress_loss 0.1"),
        ] {
            let e = c.validate().unwrap_err().to_string();
            assert!(
                e.contains("declares kind learned") && e.contains(named),
                "{e}"
            );
        }
        // From a config file: the same refusal.
        let text = r#"{"model": "ego-frontier", "declared_kind": "learned"}"#;
        let e = TrainConfig::from_json("c.json", text)
            .unwrap_err()
            .to_string();
        assert!(e.contains("model ego-frontier"), "{e}");
        // The declared kind is written to config.json and read back; a run
        // that declares none writes none (older configs stay byte-identical).
        let json = serde_json::to_string(&raw).unwrap();
        assert!(json.contains(r#""declared_kind":"learned""#));
        assert_eq!(TrainConfig::from_json("c.json", &json).unwrap(), raw);
        let plain = serde_json::to_string(&TrainConfig::preset("table1").unwrap()).unwrap();
        assert!(!plain.contains("declared_kind"));
    }

    /// The goal-level warm start is a goal-level switch: a move-level run
    /// (a learned one included) that sets it is refused by name, and a
    /// goal-level run with it stays of kind goal-level.
    #[test]
    fn imitation_is_for_goal_level_runs_only() {
        let mut g = TrainConfig::table1_goals();
        g.ppo.imitation = 1.0;
        g.ppo.imitation_samples = 1_000_000;
        g.validate().unwrap();
        assert_eq!(g.kind(), PolicyKind::GoalLevel);
        for mut c in [TrainConfig::table1_raw(), TrainConfig::table1()] {
            c.ppo.imitation = 1.0;
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("ppo.imitation"), "{e}");
        }
        g.ppo.imitation = f32::NAN;
        assert!(
            g.validate()
                .unwrap_err()
                .to_string()
                .contains("ppo.imitation")
        );
    }

    /// Whole-episode segments are a goal-level switch: a move-level run
    /// that sets it is refused by name.
    #[test]
    fn whole_episodes_are_for_goal_level_runs_only() {
        let mut g = TrainConfig::table1_goals();
        g.goals.whole_episodes = true;
        g.validate().unwrap();
        let mut c = TrainConfig::table1();
        c.goals.whole_episodes = true;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("goals.whole_episodes"), "{e}");
    }

    /// The preset's move objective and waiting rule, and a reward that is
    /// not a number refused by name.
    #[test]
    fn the_goal_preset_prices_moves_and_waits() {
        let g = TrainConfig::table1_goals();
        assert_eq!(
            (g.env.rewards.step, g.env.rewards.team_move),
            (-0.002, -0.01)
        );
        assert!(g.goals.wait_behind);
        let json = serde_json::to_string(&g).unwrap();
        let back: TrainConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, g);
        let mut bad = g.clone();
        bad.env.rewards.team_move = f32::INFINITY;
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("env.rewards.team_move"), "{e}");
        assert_eq!(g.ppo.imitation_teacher, Teacher::TourAlone);
        assert_eq!((g.goals.cluster, g.goals.max_candidates), (3, 32));
        let json = serde_json::to_string(&g).unwrap();
        assert!(json.contains("\"tour-alone\""), "{json}");
        bad = g.clone();
        bad.ppo.imitation_alone = -1.0;
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.imitation_alone"), "{e}");
        // A standing imitation alone per map kind: the kind's weight where
        // one is given, imitation_alone elsewhere; not written when empty.
        assert_eq!(g.model, ModelPreset::GoalsAlone);
        assert_eq!(g.ppo.imitation_alone_on(MapKind::Maze), 0.0);
        assert_eq!(g.ppo.imitation_alone_on(MapKind::Office), 1.0);
        let mut one = g.clone();
        one.ppo.imitation_alone_maps.clear();
        assert!(
            !serde_json::to_string(&one)
                .unwrap()
                .contains("imitation_alone_maps")
        );
        let mut kinds = one.clone();
        kinds.ppo.imitation_alone_maps.insert(MapKind::Maze, 0.2);
        kinds.validate().unwrap();
        assert_eq!(kinds.ppo.imitation_alone_on(MapKind::Maze), 0.2);
        assert_eq!(kinds.ppo.imitation_alone_on(MapKind::Office), 1.0);
        let json = serde_json::to_string(&kinds).unwrap();
        assert!(
            json.contains(r#""imitation_alone_maps":{"maze":0.2}"#),
            "{json}"
        );
        assert_eq!(serde_json::from_str::<TrainConfig>(&json).unwrap(), kinds);
        let mut only = one.clone();
        only.ppo.imitation_alone = 0.0;
        only.ppo.imitation = 0.0;
        assert!(!only.ppo.imitates());
        only.ppo.imitation_alone_maps.insert(MapKind::Office, 0.5);
        assert!(only.ppo.imitates());
        bad = kinds.clone();
        bad.ppo
            .imitation_alone_maps
            .insert(MapKind::Office, f32::NAN);
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.imitation_alone_maps.office"), "{e}");
        bad = kinds.clone();
        bad.maps = vec![MapKind::Office];
        let e = bad.validate().unwrap_err().to_string();
        assert!(
            e.contains("names maze, which this run does not play"),
            "{e}"
        );
        bad = kinds.clone();
        bad.ppo.anneal_lr = false;
        bad.ppo.anneal_lr_after = 1000;
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.anneal_lr_after"), "{e}");
        let mut moves = TrainConfig::table1();
        moves.ppo.imitation_alone = 1.0;
        let e = moves.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.imitation"), "{e}");
    }

    #[test]
    fn presets_are_valid_and_paper_carries_the_paper_values() {
        for name in [
            "default",
            "paper",
            "smoke",
            "table1",
            "table1-voronoi",
            "table1-ego",
            "table1-raw",
            "table1-frontier",
            "table1-no-curriculum",
            "table1-no-icm",
            "table1-no-ci",
        ] {
            TrainConfig::preset(name).unwrap().validate().unwrap();
        }
        let p = TrainConfig::paper();
        assert_eq!(p.model, ModelPreset::Paper);
        assert_eq!(
            (p.ppo.gamma, p.ppo.lambda, p.ppo.entropy),
            (0.7, 0.95, 0.001)
        );
        assert_eq!(
            (
                p.env.rewards.explore,
                p.env.rewards.step,
                p.env.rewards.finish
            ),
            (0.2, -0.001, 1.0)
        );
        assert_eq!(
            (p.icm.eta, p.icm.zeta, p.icm.beta_icm),
            (1.0 / 128.0, 0.01, 0.2)
        );
        assert_eq!(p.env.max_steps, 1000);
        assert!(TrainConfig::preset("huge").is_err());
        // The ablations differ from table1 in exactly one switch.
        let t = TrainConfig::table1();
        let nc = TrainConfig::preset("table1-no-curriculum").unwrap();
        assert!(!nc.curriculum.enabled && nc.start_stage().unwrap() == Stage::FULL);
        assert_eq!(
            (nc.icm.clone(), nc.max_samples),
            (t.icm.clone(), t.max_samples)
        );
        let ni = TrainConfig::preset("table1-no-icm").unwrap();
        assert!(!ni.icm.enabled && ni.curriculum == t.curriculum);
        let nci = TrainConfig::preset("table1-no-ci").unwrap();
        assert!(!nci.icm.enabled && !nci.curriculum.enabled && nci.env.stage == Stage::FULL);
        // table1-voronoi: table1 without the progress loss.
        let mut v = TrainConfig::preset("table1-voronoi").unwrap();
        assert_eq!((t.ppo.progress_loss, v.ppo.progress_loss), (0.1, 0.0));
        v.ppo.progress_loss = t.ppo.progress_loss;
        assert_eq!(v, t);
        // table1-frontier: the nearest-frontier plane and constant rates,
        // otherwise table1-voronoi.
        let t = TrainConfig::preset("table1-voronoi").unwrap();
        assert_eq!((t.model, t.ppo.anneal_lr), (ModelPreset::EgoVoronoi, true));
        let mut f = TrainConfig::preset("table1-frontier").unwrap();
        assert_eq!(
            (f.model, f.ppo.anneal_lr),
            (ModelPreset::EgoFrontier, false)
        );
        f.model = t.model;
        f.ppo.anneal_lr = true;
        assert_eq!(f, t);
        // table1-ego: the paper's channels and rewards, otherwise
        // table1-frontier.
        let f = TrainConfig::preset("table1-frontier").unwrap();
        let mut e = TrainConfig::preset("table1-ego").unwrap();
        assert_eq!(
            (e.model, e.ppo.frontier_shaping, e.max_samples),
            (ModelPreset::Ego, 0.0, 8_000_000)
        );
        e.model = f.model;
        e.ppo.frontier_shaping = f.ppo.frontier_shaping;
        e.max_samples = f.max_samples;
        assert_eq!(e, f);
    }

    #[test]
    fn json_round_trip_and_errors_name_the_field() {
        let c = TrainConfig::smoke();
        let text = serde_json::to_string(&c).unwrap();
        assert_eq!(TrainConfig::from_json("x.json", &text).unwrap(), c);
        let e = TrainConfig::from_json("x.json", r#"{"ppo": {"gama": 0.9}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("gama") && e.contains("x.json"), "{e}");
        let e = TrainConfig::from_json("x.json", r#"{"ppo": {"minibatch": 0}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("minibatch"), "{e}");
        let e = TrainConfig::from_json("x.json", r#"{"agents_max": 20}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("20 agents"), "{e}");
    }
}
