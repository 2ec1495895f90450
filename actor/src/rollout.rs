//! The actor core: steps a set of environments, batches every agent of every
//! environment into one forward pass of the policy, samples actions and cuts
//! the experience into compact trajectory segments.

use std::sync::Arc;

use candle_core::Device;
use cmappo_common::goals::GoalLevel;
use cmappo_common::metrics::EpisodeMetrics;
use cmappo_common::obs::{CELL_FREE, CELL_WALL};
use cmappo_common::preset::encode_input;
use cmappo_common::trajectory::GoalTrack;
pub use cmappo_common::trajectory::RolloutConfig;
use cmappo_common::trajectory::Segment;
use cmappo_common::{Action, CommonError, Env, EnvConfig, MapKind, Stage};
use cmappo_nn::nets::{NetChooser, PolicyModel, goal_policy, sample_action};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum RolloutError {
    #[error(transparent)]
    Env(#[from] CommonError),
    #[error("policy forward pass: {0}")]
    Model(#[from] candle_core::Error),
}

struct Slot {
    env: Env,
    stage: Stage,
    /// The policy version this slot plays (the worker's, except for an
    /// episode begun before a switch under `goals.whole_episodes`).
    version: u64,
    segment: Segment,
    /// The goal-level executor of a `goals` preset (its network is the
    /// worker's model).
    goals: Option<GoalLevel<NetChooser>>,
}

/// A finished episode, as the actor saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeEnd {
    pub map_kind: MapKind,
    pub agents: usize,
    pub stage: Stage,
    pub metrics: EpisodeMetrics,
}

/// N environments and the policy that drives them.
pub struct RolloutWorker {
    cfg: RolloutConfig,
    rng: ChaCha8Rng,
    slots: Vec<Slot>,
    model: Arc<PolicyModel>,
    version: u64,
    stage: Stage,
    input: Vec<f32>,
    actions: Vec<Action>,
    action_ids: Vec<u8>,
    agent_steps: u64,
}

impl std::fmt::Debug for RolloutWorker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RolloutWorker")
            .field("envs", &self.slots.len())
            .field("version", &self.version)
            .field("stage", &self.stage)
            .finish_non_exhaustive()
    }
}

impl RolloutWorker {
    /// A worker with the given initial weights (safetensors bytes of
    /// `policy.*`), version and curriculum stage.
    pub fn new(
        cfg: RolloutConfig,
        weights: &[u8],
        version: u64,
        stage: Stage,
    ) -> Result<Self, RolloutError> {
        let model = PolicyModel::new(cfg.preset, cfg.env.height, cfg.env.width, &Device::Cpu)?;
        model.load_bytes(weights)?;
        let mut w = Self {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            slots: Vec::with_capacity(cfg.envs),
            model: Arc::new(model),
            version,
            stage,
            input: Vec::new(),
            actions: Vec::new(),
            action_ids: Vec::new(),
            agent_steps: 0,
            cfg,
        };
        for _ in 0..w.cfg.envs {
            let s = w.fresh_slot()?;
            w.slots.push(s);
        }
        Ok(w)
    }

    fn fresh_slot(&mut self) -> Result<Slot, RolloutError> {
        let cfg = EnvConfig {
            agents: self
                .rng
                .random_range(self.cfg.agents_min..=self.cfg.agents_max),
            map_kind: self.cfg.maps[self.rng.random_range(0..self.cfg.maps.len())],
            stage: self.stage,
            ..self.cfg.env.clone()
        };
        let env = Env::new(cfg, cmappo_common::training_seed(self.rng.random()))?;
        let goals = self.cfg.preset.goal_level().then(|| {
            let mut g = goal_policy(
                self.model.clone(),
                self.cfg.goals,
                false,
                1.0,
                self.rng.random(),
            )
            .recording(true);
            cmappo_common::policy::TeamPolicy::begin(&mut g, &env);
            g
        });
        let segment = self.new_segment(&env, goals.as_ref(), self.version);
        Ok(Slot {
            env,
            stage: self.stage,
            version: self.version,
            segment,
            goals,
        })
    }

    /// An empty segment of `version` from the env's current state; for a
    /// goal-level policy with the goals its agents hold now.
    fn new_segment(
        &self,
        env: &Env,
        goals: Option<&GoalLevel<NetChooser>>,
        version: u64,
    ) -> Segment {
        let mut s = Segment::new(
            env.height(),
            env.width(),
            env.agents(),
            env.config().map_kind,
            env.config().stage.get(),
            version,
        );
        s.goals = goals.map(|g| {
            let a = g.anchors();
            GoalTrack {
                held: (0..env.agents())
                    .map(|i| a.get(i).copied().flatten().map(|c| c as u32))
                    .collect(),
                decisions: Vec::new(),
            }
        });
        if self.cfg.sends_true_map() {
            // The true map of a privileged critic or teacher (training-time
            // only).
            let grid = env.grid();
            s.true_cells = (0..env.height() * env.width())
                .map(|c| {
                    if grid.is_wall_at(c) {
                        CELL_WALL
                    } else {
                        CELL_FREE
                    }
                })
                .collect();
        }
        s
    }

    pub fn version(&self) -> u64 {
        self.version
    }
    pub fn agent_steps(&self) -> u64 {
        self.agent_steps
    }

    /// Agent-steps in the segments still open (not yet handed out).
    pub fn open_samples(&self) -> usize {
        self.slots.iter().map(|s| s.segment.samples()).sum()
    }

    /// Cuts every open segment now (mid-episode, bootstrapped from its final
    /// state), so that what was played can be sent.
    pub fn flush(&mut self, out: &mut Vec<Segment>) {
        for i in 0..self.slots.len() {
            if self.slots[i].segment.steps() > 0 {
                let seg = self.cut(i, false, false, None);
                out.push(seg);
            }
        }
    }

    /// Switches to new weights between steps. Segments in progress are cut
    /// so that every segment carries exactly one policy version. New
    /// episodes use `stage`.
    ///
    /// Under `goals.whole_episodes` (goal-level presets) nothing is cut:
    /// the episodes in progress keep the weights they began with (each
    /// executor holds its own reference to them), and only new episodes
    /// take the new weights, so a segment still carries one version.
    pub fn set_policy(
        &mut self,
        weights: &[u8],
        version: u64,
        stage: Stage,
        out: &mut Vec<Segment>,
    ) -> Result<(), RolloutError> {
        if self.cfg.goals.whole_episodes && self.cfg.preset.goal_level() {
            let model = PolicyModel::new(
                self.cfg.preset,
                self.cfg.env.height,
                self.cfg.env.width,
                &Device::Cpu,
            )?;
            model.load_bytes(weights)?;
            self.model = Arc::new(model);
            self.version = version;
            self.stage = stage;
            return Ok(());
        }
        self.model.load_bytes(weights)?;
        self.flush(out);
        self.version = version;
        self.stage = stage;
        for slot in &mut self.slots {
            slot.version = version;
            slot.segment.policy_version = version;
        }
        Ok(())
    }

    /// Ends slot `i`'s current segment at the env's current state.
    fn cut(
        &mut self,
        i: usize,
        terminated: bool,
        truncated: bool,
        episode: Option<EpisodeMetrics>,
    ) -> Segment {
        let slot = &self.slots[i];
        let fresh = self.new_segment(&slot.env, slot.goals.as_ref(), slot.version);
        let slot = &mut self.slots[i];
        let mut seg = std::mem::replace(&mut slot.segment, fresh);
        let obs = slot.env.observation();
        seg.final_cells = obs.cells.to_vec();
        seg.final_positions = obs.positions.to_vec();
        seg.terminated = terminated;
        seg.truncated = truncated;
        seg.episode = episode;
        seg
    }

    /// One team step in every environment, all agents in one forward pass
    /// (a goal-level policy: one forward pass per decision). Full or
    /// finished segments go to `out`, finished episodes to `ended`.
    pub fn step(
        &mut self,
        out: &mut Vec<Segment>,
        ended: &mut Vec<EpisodeEnd>,
    ) -> Result<(), RolloutError> {
        if self.cfg.preset.goal_level() {
            return self.step_goals(out, ended);
        }
        let preset = self.cfg.preset;
        let (h, w) = (self.cfg.env.height, self.cfg.env.width);
        let per = preset.input_len(h, w);
        let rows: usize = self.slots.iter().map(|s| s.env.agents()).sum();
        self.input.resize(rows * per, 0.0);
        let mut offset = 0;
        for s in &self.slots {
            let k = s.env.agents();
            encode_input(
                preset,
                &s.env.observation(),
                &mut self.input[offset * per..(offset + k) * per],
            );
            offset += k;
        }
        let logits = self.model.logits(&self.input, rows)?;
        let mut row = 0;
        for i in 0..self.slots.len() {
            let k = self.slots[i].env.agents();
            self.actions.clear();
            self.action_ids.clear();
            for j in 0..k {
                let a = sample_action(
                    &logits[(row + j) * Action::COUNT..(row + j + 1) * Action::COUNT],
                    self.rng.random::<f32>(),
                );
                self.actions.push(Action::from_index(a));
                self.action_ids.push(a as u8);
            }
            let slot = &mut self.slots[i];
            let before = slot.env.observation().to_owned_step();
            let info = slot.env.step(&self.actions)?;
            slot.segment.push(
                &before.view(),
                &self.action_ids,
                &logits[row * Action::COUNT..(row + k) * Action::COUNT],
                slot.env.rewards(),
            );
            row += k;
            self.agent_steps += k as u64;
            self.after_step(i, info, out, ended)?;
        }
        Ok(())
    }

    /// Ends slot `i`'s segment when its episode ended (then a fresh
    /// episode) or the segment is full.
    fn after_step(
        &mut self,
        i: usize,
        info: cmappo_common::env::StepInfo,
        out: &mut Vec<Segment>,
        ended: &mut Vec<EpisodeEnd>,
    ) -> Result<(), RolloutError> {
        let slot = &self.slots[i];
        if info.done() {
            let metrics = EpisodeMetrics::of(&slot.env);
            ended.push(EpisodeEnd {
                map_kind: slot.env.config().map_kind,
                agents: slot.env.agents(),
                stage: slot.stage,
                metrics,
            });
            let seg = self.cut(i, info.terminated, info.truncated, Some(metrics));
            out.push(seg);
            self.slots[i] = self.fresh_slot()?;
        } else if slot.segment.steps() >= self.cfg.segment_steps {
            let seg = self.cut(i, false, false, None);
            out.push(seg);
        }
        Ok(())
    }

    /// One team step of a goal-level policy in every environment: each
    /// executor decides for the agents that must (recorded in the segment's
    /// goal track at this step) and walks.
    fn step_goals(
        &mut self,
        out: &mut Vec<Segment>,
        ended: &mut Vec<EpisodeEnd>,
    ) -> Result<(), RolloutError> {
        use cmappo_common::policy::TeamPolicy;
        for i in 0..self.slots.len() {
            let slot = &mut self.slots[i];
            let k = slot.env.agents();
            let before = slot.env.observation().to_owned_step();
            self.actions.clear();
            self.actions.resize(k, Action::Up);
            let t = slot.segment.steps() as u32;
            if let Some(g) = slot.goals.as_mut() {
                g.act(before.view(), &mut self.actions);
                if let Some(track) = slot.segment.goals.as_mut() {
                    track.decisions.extend(g.last.drain(..).map(|mut d| {
                        d.step = t;
                        d
                    }));
                }
            }
            self.action_ids.clear();
            self.action_ids.extend(self.actions.iter().map(|&a| a.id()));
            let info = slot.env.step(&self.actions)?;
            slot.segment
                .push(&before.view(), &self.action_ids, &[], slot.env.rewards());
            self.agent_steps += k as u64;
            self.after_step(i, info, out, ended)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cmappo_common::obs::CELL_UNKNOWN;
    use cmappo_common::preset::ModelPreset;
    use cmappo_nn::nets::Networks;

    /// `steps` steps of a worker of `c` on a fresh network of its preset
    /// (10 x 10, seed 1), flushed: its segments and the weights it played.
    fn play(c: &RolloutConfig, steps: usize) -> (Vec<Segment>, Vec<u8>) {
        let nets = Networks::new(c.preset, 10, 10, 1, &Device::Cpu).unwrap();
        // `goals-patch`'s patch layers start at zero: drawn here, so that
        // the logits depend on the patches.
        for (name, var) in nets.vars("policy.") {
            if name.contains(".cand_patch.") {
                let w = candle_core::Tensor::randn(0f32, 0.5, var.dims(), &Device::Cpu).unwrap();
                var.set(&w).unwrap();
            }
        }
        let bytes = nets.policy_bytes().unwrap();
        let mut w = RolloutWorker::new(c.clone(), &bytes, 0, Stage::FULL).unwrap();
        let (mut segs, mut ended) = (Vec::new(), Vec::new());
        for _ in 0..steps {
            w.step(&mut segs, &mut ended).unwrap();
        }
        w.flush(&mut segs);
        (segs, bytes)
    }

    fn cfg() -> RolloutConfig {
        let env = EnvConfig {
            height: 10,
            width: 10,
            max_steps: 40,
            ..EnvConfig::default()
        };
        RolloutConfig {
            preset: ModelPreset::Grid,
            env,
            agents_min: 1,
            agents_max: 3,
            maps: vec![MapKind::Maze, MapKind::Office],
            envs: 5,
            segment_steps: 16,
            seed: 3,
            goals: cmappo_common::goals::GoalConfig::default(),
            true_map: false,
        }
    }

    #[test]
    fn segments_are_valid_cover_every_step_and_carry_the_version() {
        let nets = Networks::new(ModelPreset::Grid, 10, 10, 1, &Device::Cpu).unwrap();
        let bytes = nets.policy_bytes().unwrap();
        let mut w = RolloutWorker::new(cfg(), &bytes, 7, Stage::FULL).unwrap();
        let (mut segs, mut ended) = (Vec::new(), Vec::new());
        for _ in 0..100 {
            w.step(&mut segs, &mut ended).unwrap();
        }
        assert!(!ended.is_empty());
        let mut samples = 0;
        for s in &segs {
            s.validate(16).unwrap();
            assert_eq!(s.policy_version, 7);
            assert!(s.steps() <= 16);
            // A segment ends either mid-episode (cut), or with the episode.
            assert_eq!(s.episode.is_some(), s.terminated || s.truncated);
            samples += s.samples();
        }
        assert!(samples as u64 <= w.agent_steps());
        // Switching weights cuts every open segment at the new version.
        let before = segs.len();
        w.set_policy(&bytes, 8, Stage::FIRST, &mut segs).unwrap();
        assert!(segs.len() > before);
        assert!(
            segs[before..]
                .iter()
                .all(|s| s.policy_version == 7 && !s.terminated)
        );
        w.step(&mut segs, &mut ended).unwrap();
        assert_eq!(w.version(), 8);
    }

    /// A goal-level run whose imitation teacher reads the true map
    /// (`true_map`, `ppo.imitation_teacher` oracle-alone) sends it with
    /// every segment as a privileged critic's run does, and the learner's
    /// replay gives the `oracle-alone` target of every lone decision from
    /// it (one the decision's candidates hold, never the cluster the agent
    /// stands on); a lone segment without it is refused, naming the
    /// teacher.
    #[test]
    fn an_oracle_teacher_run_sends_the_true_map_the_replay_reads() {
        use cmappo_common::goals::{Teacher, replay_with_teacher};
        let mut c = cfg();
        c.preset = ModelPreset::GoalsAlone;
        c.agents_max = 1;
        c.true_map = true;
        let (segs, _) = play(&c, 30);
        let (mut decisions, mut taught) = (0, 0);
        for s in &segs {
            c.check_segment(s).unwrap();
            assert_eq!(s.true_cells.len(), 100);
            let inputs =
                replay_with_teacher(s, c.goals, c.env.scan_range, Some(Teacher::OracleAlone))
                    .unwrap();
            for d in inputs.into_iter().flatten() {
                decisions += 1;
                if let Some(k) = d.teacher {
                    assert!((k as usize) < d.candidate_count());
                    taught += 1;
                }
            }
            let mut bare = s.clone();
            bare.true_cells.clear();
            let e =
                replay_with_teacher(&bare, c.goals, c.env.scan_range, Some(Teacher::OracleAlone))
                    .unwrap_err()
                    .to_string();
            assert!(e.contains("oracle-alone teacher needs the true map"), "{e}");
        }
        assert!(decisions > 10, "{decisions} decisions");
        // The oracle's plan names a goal in most states (none once its
        // route is done, or with the agent's own cluster the only one).
        assert!(taught * 2 > decisions, "{taught} of {decisions} taught");
    }

    /// A worker of a privileged-critic run sends the true map of its
    /// episode's grid with every segment (free and wall codes, as the
    /// learner's check wants); a `goals` worker sends none.
    #[test]
    fn privileged_segments_carry_the_true_map() {
        for preset in [ModelPreset::GoalsPrivileged, ModelPreset::Goals] {
            let mut c = cfg();
            c.preset = preset;
            let (segs, _) = play(&c, 30);
            assert!(!segs.is_empty());
            for s in &segs {
                c.check_segment(s).unwrap();
                if preset.privileged() {
                    assert_eq!(s.true_cells.len(), 100);
                    // Every cell the team has seen agrees with the truth.
                    for (t, &team) in s.cells.iter().enumerate() {
                        let truth = s.true_cells[t % 100];
                        assert!(team == CELL_UNKNOWN || team == truth, "cell {t}");
                    }
                } else {
                    assert!(s.true_cells.is_empty());
                }
            }
        }
    }

    /// A goal-level worker's segments carry its decisions and no move
    /// logits; the learner's replay of each from the team maps finds the
    /// same candidates, and the network on the replayed inputs gives the
    /// logits the actor recorded (what makes the exact KL exact); with
    /// `goals-patch` the patches are rebuilt too.
    #[test]
    fn goal_segments_replay_to_the_recorded_logits() {
        for preset in [
            ModelPreset::Goals,
            ModelPreset::GoalsAlone,
            ModelPreset::GoalsPatch,
        ] {
            goal_segments_replay(preset);
        }
    }

    /// For [`ModelPreset::GoalsAlone`] the decisions of a team of one and
    /// of a team both occur, each scored by its own network on both sides.
    fn goal_segments_replay(preset: ModelPreset) {
        use cmappo_common::goals::{AGENT_FEATURES, replay};
        let mut c = cfg();
        c.preset = preset;
        c.goals.decide_every = 6;
        c.goals.patch = preset.goal_net().map_or(0, |n| n.patch);
        let (segs, bytes) = play(&c, 60);
        let model = PolicyModel::new(preset, 10, 10, &Device::Cpu).unwrap();
        model.load_bytes(&bytes).unwrap();
        let (mut decisions, mut alone) = (0, 0);
        for s in &segs {
            c.check_segment(s).unwrap();
            assert!(s.logits.is_empty());
            let track = s.goals.as_ref().unwrap();
            let inputs = replay(s, c.goals, c.env.scan_range).unwrap();
            assert_eq!(inputs.len(), track.decisions.len());
            for (d, inp) in track.decisions.iter().zip(&inputs) {
                let Some(inp) = inp else {
                    assert!(d.logits.is_empty());
                    continue;
                };
                decisions += 1;
                alone += usize::from(inp.agents.len() == AGENT_FEATURES);
                assert_eq!(inp.candidate_count(), d.logits.len());
                let again = model
                    .goal_logits(&inp.candidates, &inp.patches, &inp.agents)
                    .unwrap();
                for (a, b) in again.iter().zip(&d.logits) {
                    assert!((a - b).abs() < 1e-5, "{again:?} {:?}", d.logits);
                }
            }
        }
        assert!(decisions > 20, "{decisions} decisions");
        assert!(
            alone > 0 && alone < decisions,
            "{alone} of {decisions} alone"
        );
        // A segment whose recorded choice is changed to a candidate that
        // does not exist is refused by the replay.
        let mut bad = segs
            .iter()
            .find(|s| {
                s.goals
                    .as_ref()
                    .unwrap()
                    .decisions
                    .iter()
                    .any(|d| !d.logits.is_empty())
            })
            .unwrap()
            .clone();
        let d = bad
            .goals
            .as_mut()
            .unwrap()
            .decisions
            .iter_mut()
            .find(|d| !d.logits.is_empty())
            .unwrap();
        d.logits.push(0.0);
        assert!(replay(&bad, c.goals, c.env.scan_range).is_err());
    }

    /// `goals.whole_episodes`: a switch of weights cuts nothing; every
    /// segment is a whole episode, an episode begun before the switch
    /// carries the old version and its decisions replay to the old
    /// weights' logits, the episodes after it to the new ones'.
    #[test]
    fn whole_episodes_keep_the_weights_they_began_with() {
        use cmappo_common::goals::replay;
        let preset = ModelPreset::GoalsAlone;
        let mut c = cfg();
        c.preset = preset;
        c.goals.decide_every = 6;
        c.goals.whole_episodes = true;
        c.segment_steps = c.env.max_steps as usize;
        let weights: Vec<Vec<u8>> = [1, 2]
            .iter()
            .map(|&seed| {
                Networks::new(preset, 10, 10, seed, &Device::Cpu)
                    .unwrap()
                    .policy_bytes()
                    .unwrap()
            })
            .collect();
        assert_ne!(weights[0], weights[1]);
        let mut w = RolloutWorker::new(c.clone(), &weights[0], 0, Stage::FULL).unwrap();
        let (mut segs, mut ended) = (Vec::new(), Vec::new());
        for _ in 0..5 {
            w.step(&mut segs, &mut ended).unwrap();
        }
        let before = segs.len();
        w.set_policy(&weights[1], 1, Stage::FULL, &mut segs)
            .unwrap();
        assert_eq!(segs.len(), before, "the switch cut a segment");
        assert_eq!(w.version(), 1);
        for _ in 0..90 {
            w.step(&mut segs, &mut ended).unwrap();
        }
        let models: Vec<PolicyModel> = weights
            .iter()
            .map(|b| {
                let m = PolicyModel::new(preset, 10, 10, &Device::Cpu).unwrap();
                m.load_bytes(b).unwrap();
                m
            })
            .collect();
        let mut decisions = [0; 2];
        for s in &segs {
            c.check_segment(s).unwrap();
            assert!(s.terminated || s.truncated, "a segment ended mid-episode");
            let v = s.policy_version as usize;
            assert!(v <= 1);
            let track = s.goals.as_ref().unwrap();
            let inputs = replay(s, c.goals, c.env.scan_range).unwrap();
            for (d, inp) in track.decisions.iter().zip(&inputs) {
                let Some(inp) = inp else { continue };
                decisions[v] += 1;
                let again = models[v]
                    .goal_logits(&inp.candidates, &inp.patches, &inp.agents)
                    .unwrap();
                for (a, b) in again.iter().zip(&d.logits) {
                    assert!(
                        (a - b).abs() < 1e-5,
                        "version {v}: {again:?} {:?}",
                        d.logits
                    );
                }
            }
        }
        // The five episodes in progress at the switch finished on version
        // 0 (each env's first episode lasts more than five steps here).
        let old = segs.iter().filter(|s| s.policy_version == 0).count();
        assert_eq!(old, c.envs, "{old} segments of version 0");
        assert!(decisions[0] > 5 && decisions[1] > 5, "{decisions:?}");
    }

    #[test]
    fn truncated_episodes_are_marked_and_the_stage_is_recorded() {
        let nets = Networks::new(ModelPreset::Grid, 10, 10, 1, &Device::Cpu).unwrap();
        let mut c = cfg();
        c.env.max_steps = 5;
        let mut w = RolloutWorker::new(c, &nets.policy_bytes().unwrap(), 0, Stage::new(2).unwrap())
            .unwrap();
        let (mut segs, mut ended) = (Vec::new(), Vec::new());
        for _ in 0..5 {
            w.step(&mut segs, &mut ended).unwrap();
        }
        assert!(
            segs.len() >= 5,
            "every env hit the 5-step limit (or finished)"
        );
        assert!(
            segs.iter()
                .all(|s| s.stage == 2 && (s.terminated || (s.truncated && s.steps() == 5)))
        );
        assert!(ended.iter().all(|e| e.stage.get() == 2));
    }
}
