//! The learner core: consumes segments, rebuilds observations from the
//! compact form, computes values, ICM intrinsic rewards and truncated GAE,
//! then runs one CMAPPO update (paper Algorithm 1): E_pi policy epochs on the
//! KL-penalty objective with early stop on KL, E_V value epochs, the ICM
//! update, and the adaptive beta rule.

use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor};
use cmappo_common::env::Action;
use cmappo_common::goals::Teacher as Imitated;
use cmappo_common::goals::{DecisionInput, add_oracle_moves, replay_with_teacher};
use cmappo_common::metrics::EpisodeMetrics;
use cmappo_common::obs::{CELL_FREE, CELL_UNKNOWN, CompactObs};
use cmappo_common::preset::{FrontierField, ModelPreset, encode_agent_input};
use cmappo_common::trajectory::Segment;
use cmappo_common::{CommonError, MapKind, Stage};
use cmappo_nn::nets::{GoalWeights, Networks, greedy_action};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::adam::Adam;
use super::gae::gae;
use super::losses::adapt_beta;
use super::phases::{Batch, icm_phase, one_hot, policy_phase, value_phase};
use super::shaping::{FrontierDists, frontier_potentials, progress_moves};
use super::teacher::{Promotion, Teacher};
use crate::config::TrainConfig;

#[derive(Debug, Error)]
pub enum LearnerError {
    #[error("tensor operation: {0}")]
    Tensor(#[from] candle_core::Error),
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Common(#[from] CommonError),
}

/// Running totals, saved in checkpoints.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Agent-steps accepted for training.
    pub samples_received: u64,
    /// Agent-steps that went through an update.
    pub samples_trained: u64,
    pub segments: u64,
    /// Segments dropped for being older than max_policy_lag versions.
    pub dropped_stale: u64,
    /// Segments refused by validation.
    pub rejected: u64,
    pub updates: u64,
    /// Optimizer steps skipped for a non-finite loss or gradient.
    pub skipped_steps: u64,
    pub episodes: u64,
}

/// What happened to an incoming segment.
#[derive(Debug)]
pub enum Ingest {
    Accepted,
    DroppedStale { lag: u64 },
    Rejected(CommonError),
}

/// A finished episode the learner heard about.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeNote {
    pub map_kind: MapKind,
    pub agents: usize,
    pub stage: u8,
    pub metrics: EpisodeMetrics,
}

/// The numbers of one update (logged as `losses/*`, `charts/*`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateStats {
    pub samples: usize,
    pub policy_loss: f32,
    pub value_loss: f32,
    /// Mean KL(pi_behaviour || pi_new) over the batch after the policy epochs.
    pub kl: f32,
    /// Beta after the adaptive rule.
    pub beta: f32,
    pub entropy: f32,
    pub explained_variance: f32,
    pub icm_inverse_loss: f32,
    pub icm_forward_loss: f32,
    pub intrinsic_reward: f32,
    pub extrinsic_reward: f32,
    pub policy_steps: usize,
    pub early_stopped: bool,
    pub skipped_steps: u64,
    pub lag_min: u64,
    pub lag_mean: f32,
    pub lag_max: u64,
    pub seconds: f32,
    /// The factor of the configured learning rates this update used
    /// (`ppo.anneal_lr`).
    pub lr_fraction: f32,
    /// Mean auxiliary progress loss of the policy steps (without its
    /// weight; NaN when `ppo.progress_loss` is off). `policy_loss` is the
    /// PPO-KL objective alone, so it compares across recipes.
    pub progress_loss: f32,
    /// Mean reward-prediction loss of the policy steps (without its weight;
    /// NaN when `ppo.reveal_loss` is off).
    pub reveal_loss: f32,
    /// Mean reach-prediction loss of the policy steps (without its weight;
    /// NaN when `ppo.reach_loss` is off).
    pub reach_loss: f32,
    /// `ppo.oracle_baseline` on: the explained variance of the lone
    /// decisions' returns to the segment's end by the critic alone, and by
    /// the fitted oracle baseline (NaN otherwise).
    pub alone_explained_variance: f32,
    pub baseline_explained_variance: f32,
}

/// One observation row: segment, step (== steps for the final state), agent.
#[derive(Debug, Clone, Copy)]
pub(super) struct Row {
    pub(super) seg: u32,
    pub(super) t: u32,
    pub(super) agent: u8,
}

pub struct Learner {
    pub cfg: TrainConfig,
    pub(super) device: Device,
    pub nets: Networks,
    pub policy_opt: Adam,
    pub value_opt: Adam,
    pub icm_opt: Adam,
    pub beta: f32,
    pub version: u64,
    pub teacher: Teacher,
    pub counters: Counters,
    pub(super) pending: Vec<Segment>,
    /// For a goal-level run: each pending segment's decisions as rebuilt
    /// at ingest ([`cmappo_common::goals::replay`]).
    pub(super) pending_goals: Vec<Vec<Option<DecisionInput>>>,
    pub(super) pending_samples: usize,
    /// Episodes and promotions since the last drain (for logging).
    pub episodes: Vec<EpisodeNote>,
    pub promotions: Vec<(u64, Promotion)>,
    /// The `start` teacher's network: the policy the run started from,
    /// frozen ([`Learner::set_start_policy`]).
    start: Option<GoalWeights>,
}

impl std::fmt::Debug for Learner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Learner")
            .field("version", &self.version)
            .field("beta", &self.beta)
            .field("stage", &self.teacher.stage())
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl Learner {
    pub fn new(cfg: TrainConfig) -> Result<Self, LearnerError> {
        cfg.validate()?;
        let device = Device::Cpu;
        let nets = Networks::new(cfg.model, cfg.env.height, cfg.env.width, cfg.seed, &device)?;
        let mut policy_opt = Adam::new(nets.vars("policy."), cfg.ppo.policy_lr, cfg.ppo.adam_eps)?;
        if let Some(r) = cfg.ppo.patch_lr {
            // `validate` saw that the network has patch layers.
            policy_opt.scale_rate(
                cmappo_nn::goalnet::is_patch_var,
                (r / cfg.ppo.policy_lr) as f32,
            );
        }
        let value_opt = Adam::new(nets.vars("value."), cfg.ppo.value_lr, cfg.ppo.adam_eps)?;
        let icm_opt = Adam::new(nets.vars("icm."), cfg.icm.lr, cfg.ppo.adam_eps)?;
        let stage = cfg.start_stage()?;
        Ok(Self {
            teacher: Teacher::new(cfg.curriculum.clone(), stage),
            beta: cfg.ppo.beta,
            cfg,
            device,
            nets,
            policy_opt,
            value_opt,
            icm_opt,
            version: 0,
            counters: Counters::default(),
            pending: Vec::new(),
            pending_goals: Vec::new(),
            pending_samples: 0,
            episodes: Vec::new(),
            promotions: Vec::new(),
            start: None,
        })
    }

    pub fn stage(&self) -> Stage {
        self.teacher.stage()
    }

    /// Gives the `start` teacher (`ppo.imitation_teacher` or a kind of
    /// `ppo.imitation_teacher_maps`) its network: the policy the run
    /// started from, whose weights it keeps as they are now.
    pub fn set_start_policy(&mut self, policy: GoalWeights) {
        self.start = Some(policy);
    }

    /// The `start` teacher's targets of a lone segment's decisions: the
    /// greedy choice (the first of the highest logits) of the start policy.
    fn start_choices(
        &self,
        seg: &Segment,
        replayed: &mut [Option<DecisionInput>],
    ) -> Result<(), CommonError> {
        if seg.agents != 1 {
            return Ok(());
        }
        let Some(start) = &self.start else {
            return Err(CommonError::Segment(
                "the start teacher has no policy to imitate (the learner was not given its init_from policy)".into(),
            ));
        };
        for d in replayed.iter_mut().flatten() {
            let logits = start
                .logits(&d.candidates, &d.patches, &d.agents)
                .map_err(|e| CommonError::Segment(format!("the start teacher's network: {e}")))?;
            // As `learner eval --action greedy` chooses (a replayed decision
            // has at least one candidate).
            d.teacher = Some(greedy_action(&logits) as u32);
        }
        Ok(())
    }

    /// Agent-steps waiting for the next update.
    pub fn pending_samples(&self) -> usize {
        self.pending_samples
    }

    /// Whether enough samples are waiting for an update.
    pub fn ready(&self) -> bool {
        self.pending_samples >= self.cfg.ppo.batch
    }

    /// Checks a segment against the run configuration and queues it (for a
    /// goal-level run, with its decisions rebuilt from its team maps: a
    /// decision that does not match them rejects the segment).
    pub fn ingest(&mut self, seg: Segment) -> Ingest {
        let replayed = self.check(&seg).and_then(|()| {
            self.cfg
                .model
                .goal_level()
                .then(|| {
                    replay_with_teacher(
                        &seg,
                        self.cfg.goals,
                        self.cfg.env.scan_range,
                        self.cfg
                            .ppo
                            .imitates_on(seg.map_kind)
                            .then_some(self.cfg.ppo.imitation_teacher_on(seg.map_kind)),
                    )
                    .and_then(|mut r| {
                        if self.cfg.ppo.imitates_on(seg.map_kind)
                            && self.cfg.ppo.imitation_teacher_on(seg.map_kind) == Imitated::Start
                        {
                            self.start_choices(&seg, &mut r)?;
                        }
                        if self.cfg.ppo.oracle_baseline {
                            add_oracle_moves(&seg, self.cfg.env.scan_range, &mut r)?;
                        }
                        Ok(r)
                    })
                })
                .transpose()
        });
        let replayed = match replayed {
            Ok(r) => r,
            Err(e) => {
                self.counters.rejected += 1;
                return Ingest::Rejected(e);
            }
        };
        if let Some(m) = seg.episode {
            self.counters.episodes += 1;
            self.episodes.push(EpisodeNote {
                map_kind: seg.map_kind,
                agents: seg.agents,
                stage: seg.stage,
                metrics: m,
            });
            if let Ok(stage) = Stage::new(seg.stage)
                && let Some(p) = self.teacher.record(stage, &m)
            {
                tracing::info!(
                    from = p.from.get(),
                    to = p.to.get(),
                    success_rate = p.success_rate,
                    amd = p.amd,
                    samples = self.counters.samples_trained,
                    "curriculum promotion"
                );
                self.promotions.push((self.counters.samples_trained, p));
            }
        }
        let lag = self.version.saturating_sub(seg.policy_version);
        // A version newer than ours was played on weights of a timeline this
        // learner lost (it restarted from an older checkpoint): as unusable
        // as a stale one.
        if lag > self.cfg.max_policy_lag || seg.policy_version > self.version {
            self.counters.dropped_stale += 1;
            return Ingest::DroppedStale { lag };
        }
        self.counters.segments += 1;
        self.counters.samples_received += seg.samples() as u64;
        self.pending_samples += seg.samples();
        self.pending.push(seg);
        if let Some(r) = replayed {
            self.pending_goals.push(r);
        }
        Ingest::Accepted
    }

    fn check(&self, seg: &Segment) -> Result<(), CommonError> {
        let e = &self.cfg.env;
        if seg.height != e.height || seg.width != e.width {
            return Err(CommonError::Segment(format!(
                "grid {}x{}, the run uses {}x{}",
                seg.height, seg.width, e.height, e.width
            )));
        }
        if seg.agents < self.cfg.agents_min || seg.agents > self.cfg.agents_max {
            return Err(CommonError::Segment(format!(
                "{} agents, the run uses {} to {}",
                seg.agents, self.cfg.agents_min, self.cfg.agents_max
            )));
        }
        if seg.goals.is_some() != self.cfg.model.goal_level() {
            return Err(CommonError::Segment(format!(
                "a segment {} goal decisions for the {} preset",
                if seg.goals.is_some() {
                    "with"
                } else {
                    "without"
                },
                self.cfg.model
            )));
        }
        seg.validate(self.cfg.segment_steps)
    }

    /// Runs `f` over `rows` in chunks of 512 and concatenates the (n, d)
    /// outputs.
    pub(super) fn map_rows(
        &self,
        segs: &[Segment],
        frontier: Option<&FrontierDists>,
        rows: &[Row],
        f: impl Fn(&Networks, &Tensor) -> candle_core::Result<Tensor>,
    ) -> Result<Tensor, LearnerError> {
        let mut buf = Vec::new();
        let mut parts = Vec::new();
        for c in rows.chunks(512) {
            let x = encode_rows(
                self.cfg.model,
                (self.cfg.env.height, self.cfg.env.width),
                segs,
                frontier,
                c,
                &mut buf,
                &self.device,
            )?;
            parts.push(f(&self.nets, &x)?.detach());
        }
        Ok(Tensor::cat(&parts, 0)?)
    }

    /// One CMAPPO update on everything queued. Returns `None` when nothing
    /// is queued.
    pub fn update(&mut self) -> Result<Option<UpdateStats>, LearnerError> {
        if self.pending.is_empty() {
            return Ok(None);
        }
        if self.cfg.model.goal_level() {
            return self.update_goals().map(Some);
        }
        let start = Instant::now();
        let segs = std::mem::take(&mut self.pending);
        self.pending_samples = 0;
        let cfg = self.cfg.clone();
        let mut stats = UpdateStats {
            lag_min: u64::MAX,
            ..UpdateStats::default()
        };

        // 1. The batch: a row per state, a pair of rows per sample.
        let rows = BatchRows::new(&segs, self.version, &mut stats);
        let samples = Samples::new(&segs, &rows.first);
        let n = samples.cur.len();
        // Every state's frontier distances, once, for the progress plane
        // of every pass and epoch and for the shaping: the model's field,
        // or the nearest-frontier one for shaping a model without a plane.
        let field = cfg.model.frontier_field();
        let frontier =
            (field.is_some() || cfg.ppo.frontier_shaping > 0.0 || cfg.ppo.progress_loss > 0.0)
                .then(|| FrontierDists::new(&segs, field.unwrap_or(FrontierField::Nearest)));
        let frontier = frontier.as_ref();

        // 2. Values, intrinsic rewards, shaping, advantages.
        let (values, phi) = self.row_outputs(&segs, frontier, &rows.rows)?;
        let intrinsic = self.intrinsic_rewards(phi.as_ref(), &samples)?;
        let potentials = match frontier {
            Some(f) if cfg.ppo.frontier_shaping > 0.0 => {
                frontier_potentials(&segs, f, cfg.ppo.frontier_shaping)
            }
            _ => vec![0.0; rows.rows.len()],
        };
        let (advantages, returns) = advantages_and_returns(
            &cfg,
            &segs,
            &rows.first,
            &values,
            &intrinsic,
            &potentials,
            &mut stats,
        );
        // The moves towards each sample's frontier, for the progress loss.
        let progress = match frontier {
            Some(f) if cfg.ppo.progress_loss > 0.0 => {
                let (mask, weight) = progress_moves(&segs, f);
                Some((
                    Tensor::from_vec(mask, (n, Action::COUNT), &self.device)?,
                    Tensor::from_vec(weight, n, &self.device)?,
                ))
            }
            _ => None,
        };

        // The cell each move enters and whether its agent's scan revealed a
        // cell (the explore reward), for the reward prediction; the steps
        // until each agent's next reveal, for the reach prediction.
        let (reveal, reach) = if cfg.ppo.reveal_loss > 0.0 || cfg.ppo.reach_loss > 0.0 {
            let (cells, labels) = reveal_targets(&segs, cfg.env.rewards);
            let reach = if cfg.ppo.reach_loss > 0.0 {
                let (steps, weights) = reach_targets(&segs, &labels);
                Some((
                    Tensor::from_vec(steps, n, &self.device)?,
                    Tensor::from_vec(weights, n, &self.device)?,
                ))
            } else {
                None
            };
            let reveal = if cfg.ppo.reveal_loss > 0.0 {
                Some((cells, Tensor::from_vec(labels, n, &self.device)?))
            } else {
                None
            };
            (reveal, reach)
        } else {
            (None, None)
        };

        // 3. The policy phase beside the value and ICM phases.
        let actions_t = Tensor::from_slice(&samples.actions, n, &self.device)?;
        let old_logits_t =
            Tensor::from_slice(&samples.old_logits, (n, Action::COUNT), &self.device)?;
        let adv_t = Tensor::from_slice(&advantages, n, &self.device)?;
        let ret_t = Tensor::from_slice(&returns, n, &self.device)?;
        let device = self.device.clone();
        let cur_rows: Vec<Row> = samples.cur.iter().map(|&i| rows.rows[i]).collect();
        let next_rows: Vec<Row> = samples.next.iter().map(|&i| rows.rows[i]).collect();
        let batch = Batch {
            preset: cfg.model,
            height: cfg.env.height,
            width: cfg.env.width,
            device: &device,
            segs: &segs,
            frontier,
            cur: &cur_rows,
            next: &next_rows,
            actions: &samples.actions,
            actions_t: &actions_t,
            old_logits: &old_logits_t,
            advantages: &adv_t,
            returns: &ret_t,
            progress: progress.as_ref(),
            reveal: reveal.as_ref(),
            reach: reach.as_ref(),
            minibatch: cfg.ppo.minibatch.min(n),
        };
        let frac = lr_fraction(&cfg, self.counters.samples_trained);
        self.policy_opt.lr = cfg.ppo.policy_lr * frac;
        self.value_opt.lr = cfg.ppo.value_lr * frac;
        stats.lr_fraction = frac as f32;
        let phases = self.phases(&batch, &cfg)?;

        // 4. Beta, counters and the statistics of the update.
        self.record(phases, &cfg, &mut stats);
        self.version += 1;
        self.counters.updates += 1;
        self.counters.samples_trained += n as u64;
        stats.seconds = start.elapsed().as_secs_f32();
        Ok(Some(stats))
    }

    /// V(s) and, with the ICM on, phi(s) of every row, one on each core.
    fn row_outputs(
        &self,
        segs: &[Segment],
        frontier: Option<&FrontierDists>,
        rows: &[Row],
    ) -> Result<(Vec<f32>, Option<Tensor>), LearnerError> {
        let (values, phi) = std::thread::scope(|scope| {
            let phi = self.cfg.icm.enabled.then(|| {
                scope.spawn(|| self.map_rows(segs, frontier, rows, |n, x| n.icm.encoder.forward(x)))
            });
            let values = self.map_rows(segs, frontier, rows, |n, x| n.value.forward(x));
            let phi = phi.map(|h| {
                h.join().unwrap_or_else(|_| {
                    Err(LearnerError::Common(CommonError::Weights(
                        "ICM encoder thread panicked".into(),
                    )))
                })
            });
            (values, phi)
        });
        Ok((values?.flatten_all()?.to_vec1()?, phi.transpose()?))
    }

    /// The intrinsic reward eta L_F of every sample (0 without the ICM).
    fn intrinsic_rewards(
        &self,
        phi: Option<&Tensor>,
        samples: &Samples,
    ) -> Result<Vec<f32>, LearnerError> {
        let Some(phi) = phi else {
            return Ok(vec![0.0; samples.cur.len()]);
        };
        let idx = |v: &[usize]| Tensor::from_iter(v.iter().map(|&i| i as u32), &self.device);
        let p = phi.index_select(&idx(&samples.cur)?, 0)?;
        let pn = phi.index_select(&idx(&samples.next)?, 0)?;
        let one_hot = one_hot(&samples.actions, &self.device)?;
        let pred = self.nets.icm.forward_model(&p, &one_hot)?;
        Ok(super::losses::intrinsic_reward(&pred, &pn, self.cfg.icm.eta)?.to_vec1()?)
    }

    /// The policy phase on this thread while the value and ICM phases run
    /// on a second one: the three networks and optimizers are disjoint.
    fn phases(&mut self, batch: &Batch<'_>, cfg: &TrainConfig) -> Result<Phases, LearnerError> {
        let seed = cfg.seed ^ self.version.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let nets = &self.nets;
        let (popt, vopt, iopt) = (&mut self.policy_opt, &mut self.value_opt, &mut self.icm_opt);
        let beta = self.beta;
        std::thread::scope(|scope| {
            let other = scope.spawn(|| -> Result<_, LearnerError> {
                let v = value_phase(batch, &nets.value, vopt, cfg, seed ^ 1)?;
                let icm = if cfg.icm.enabled {
                    Some(icm_phase(batch, &nets.icm, iopt, cfg, seed ^ 2)?)
                } else {
                    None
                };
                Ok((v, icm))
            });
            let p = policy_phase(batch, &nets.policy, popt, beta, cfg, seed);
            let joined = other.join().unwrap_or_else(|_| {
                Err(LearnerError::Common(CommonError::Weights(
                    "value/ICM thread panicked".into(),
                )))
            });
            joined.and_then(|(value, icm)| {
                Ok(Phases {
                    policy: p?,
                    value,
                    icm,
                })
            })
        })
    }

    /// The adaptive beta rule and the phases' numbers in `stats`.
    pub(super) fn record(&mut self, ph: Phases, cfg: &TrainConfig, stats: &mut UpdateStats) {
        let p = ph.policy;
        stats.policy_steps = p.steps;
        stats.early_stopped = p.early_stopped;
        stats.policy_loss = p.loss;
        stats.entropy = p.entropy;
        stats.progress_loss = p.progress;
        stats.reveal_loss = p.reveal;
        stats.reach_loss = p.reach;
        stats.kl = p.kl;
        if p.kl.is_finite() {
            self.beta = adapt_beta(
                self.beta,
                p.kl,
                cfg.ppo.kl_target,
                cfg.ppo.beta_alpha,
                cfg.ppo.beta_min,
                cfg.ppo.beta_max,
            );
        }
        stats.beta = self.beta;
        stats.value_loss = ph.value.loss;
        let mut skipped = p.skipped + ph.value.skipped;
        if let Some(i) = ph.icm {
            stats.icm_inverse_loss = i.inverse;
            stats.icm_forward_loss = i.forward;
            skipped += i.skipped;
        }
        self.counters.skipped_steps += skipped;
        stats.skipped_steps = skipped;
    }

    /// Checks that no weight of any network is NaN or infinite.
    pub fn weights_finite(&self) -> Result<bool, LearnerError> {
        for (_, t) in self.nets.tensors("") {
            let s = t
                .abs()?
                .sum_all()?
                .to_dtype(DType::F32)?
                .to_scalar::<f32>()?;
            if !s.is_finite() {
                return Ok(false);
            }
        }
        Ok(true)
    }
}

/// The network input of `rows` as a (rows, 5, H, W) tensor, built straight
/// from the compact segments into one reused buffer.
pub(super) fn encode_rows(
    preset: ModelPreset,
    (h, w): (usize, usize),
    segs: &[Segment],
    frontier: Option<&FrontierDists>,
    rows: &[Row],
    buf: &mut Vec<f32>,
    device: &Device,
) -> Result<Tensor, LearnerError> {
    let (ih, iw) = preset.input_hw(h, w);
    let c = preset.channels();
    let per = c * ih * iw;
    buf.resize(rows.len() * per, 0.0);
    for (r, out) in rows.iter().zip(buf.chunks_exact_mut(per)) {
        let (seg, t) = (r.seg as usize, r.t as usize);
        let dist = frontier.map(|f| f.of(seg, t, r.agent as usize));
        let obs = segs[seg].obs(t);
        // The agent's planes, then (a privileged critic only) the true
        // map's plane: each writer gets exactly its planes.
        let own = (c - preset.privileged() as usize) * ih * iw;
        let (planes, extra) = out.split_at_mut(own);
        encode_agent_input(preset, &obs, r.agent as usize, dist, planes);
        if preset.privileged() {
            privileged_plane(&obs, &segs[seg].true_cells, extra);
        }
    }
    Ok(Tensor::from_slice(buf, (rows.len(), c, ih, iw), device)?)
}

/// The privileged critic's plane ([`ModelPreset::GoalsPrivileged`]): 1 at
/// the cells free on the true map `true_cells` that the team map of `obs`
/// has not seen, 0 elsewhere (also everywhere when the true map is absent,
/// which ingest rejects for such a run).
pub(super) fn privileged_plane(obs: &CompactObs<'_>, true_cells: &[u8], out: &mut [f32]) {
    out.fill(0.0);
    for ((o, &team), &truth) in out.iter_mut().zip(obs.cells).zip(true_cells) {
        if team == CELL_UNKNOWN && truth == CELL_FREE {
            *o = 1.0;
        }
    }
}

/// Every state of every segment as a row (the final state included), and
/// where each segment's rows start.
struct BatchRows {
    rows: Vec<Row>,
    first: Vec<usize>,
}

impl BatchRows {
    /// The rows of `segs`; the policy lag of each segment goes into `stats`.
    fn new(segs: &[Segment], version: u64, stats: &mut UpdateStats) -> Self {
        let mut rows = Vec::new();
        let mut first = Vec::with_capacity(segs.len());
        for (si, s) in segs.iter().enumerate() {
            first.push(rows.len());
            for t in 0..=s.steps() {
                for a in 0..s.agents {
                    rows.push(Row {
                        seg: si as u32,
                        t: t as u32,
                        agent: a as u8,
                    });
                }
            }
            let lag = version.saturating_sub(s.policy_version);
            stats.lag_min = stats.lag_min.min(lag);
            stats.lag_max = stats.lag_max.max(lag);
            stats.lag_mean += lag as f32 / segs.len() as f32;
        }
        Self { rows, first }
    }
}

/// One sample per agent per step: the rows of s_t and s_t+1, the action and
/// the behaviour logits.
/// Per sample, in [`Samples`]' order: the flat cell its move enters (its
/// own cell for a move off the grid) and 1 where its agent's scan revealed
/// a cell at that step, 0 elsewhere, read from the eq. 4 reward (less the
/// step term, less the finish bonus on a segment's terminal step).
fn reveal_targets(segs: &[Segment], rw: cmappo_common::env::RewardConfig) -> (Vec<u32>, Vec<f32>) {
    let (mut cells, mut labels) = (Vec::new(), Vec::new());
    for seg in segs {
        let (k, h, w) = (seg.agents, seg.height, seg.width);
        let steps = seg.steps();
        for t in 0..steps {
            for a in 0..k {
                let i = t * k + a;
                let p = seg.positions[i];
                let (row, col) = (p.row as usize, p.col as usize);
                let (dy, dx) = Action::from_index(seg.actions[i] as usize).delta();
                let (ny, nx) = (row as isize + dy, col as isize + dx);
                let inside = ny >= 0 && nx >= 0 && (ny as usize) < h && (nx as usize) < w;
                let (ey, ex) = if inside {
                    (ny as usize, nx as usize)
                } else {
                    (row, col)
                };
                cells.push((ey * w + ex) as u32);
                let mut e = seg.rewards[i] - rw.step;
                if seg.terminated && t + 1 == steps {
                    e -= rw.finish;
                }
                labels.push(f32::from(e > 0.5 * rw.explore));
            }
        }
    }
    (cells, labels)
}

/// Per sample, in [`Samples`]' order, from the reveal labels of
/// [`reveal_targets`]: the steps from that step to its agent's next step
/// with a reveal, counting both (1 when the step itself revealed), and
/// weight 1; where no later step of the segment revealed, 0 and weight 0.
fn reach_targets(segs: &[Segment], labels: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let (mut steps, mut weights) = (vec![0f32; labels.len()], vec![0f32; labels.len()]);
    let mut base = 0;
    for seg in segs {
        let (k, n) = (seg.agents, seg.steps());
        for a in 0..k {
            let mut next: Option<usize> = None;
            for t in (0..n).rev() {
                let i = base + t * k + a;
                if labels.get(i).is_some_and(|&l| l > 0.5) {
                    next = Some(t);
                }
                if let Some(r) = next {
                    steps[i] = (r - t + 1) as f32;
                    weights[i] = 1.0;
                }
            }
        }
        base += n * k;
    }
    (steps, weights)
}

struct Samples {
    cur: Vec<usize>,
    next: Vec<usize>,
    actions: Vec<u32>,
    old_logits: Vec<f32>,
}

impl Samples {
    fn new(segs: &[Segment], first_row: &[usize]) -> Self {
        let n: usize = segs.iter().map(Segment::samples).sum();
        let mut s = Self {
            cur: Vec::with_capacity(n),
            next: Vec::with_capacity(n),
            actions: Vec::with_capacity(n),
            old_logits: Vec::with_capacity(n * Action::COUNT),
        };
        for (si, seg) in segs.iter().enumerate() {
            let k = seg.agents;
            for t in 0..seg.steps() {
                for a in 0..k {
                    s.cur.push(first_row[si] + t * k + a);
                    s.next.push(first_row[si] + (t + 1) * k + a);
                    s.actions.push(seg.actions[t * k + a] as u32);
                }
            }
            s.old_logits.extend_from_slice(&seg.logits);
        }
        s
    }
}

/// What the three phases of an update return.
pub(super) struct Phases {
    pub(super) policy: super::phases::PolicyOut,
    pub(super) value: super::phases::ValueOut,
    pub(super) icm: Option<super::phases::IcmOut>,
}

/// Truncated GAE per segment and agent on the rewards with the ICM's and
/// the shaping's terms: (advantages, normalised when configured, returns).
/// The batch's reward means and explained variance go into `stats`.
fn advantages_and_returns(
    cfg: &TrainConfig,
    segs: &[Segment],
    first_row: &[usize],
    values: &[f32],
    intrinsic: &[f32],
    potentials: &[f32],
    stats: &mut UpdateStats,
) -> (Vec<f32>, Vec<f32>) {
    let n = intrinsic.len();
    let mut advantages = vec![0.0f32; n];
    let mut returns = vec![0.0f32; n];
    let mut v_old = vec![0.0f32; n];
    let mut offset = 0;
    let mut ext_sum = 0.0f64;
    for (si, s) in segs.iter().enumerate() {
        let (k, t_len) = (s.agents, s.steps());
        let m = t_len * k;
        let base = first_row[si];
        let rewards = segment_rewards(
            s,
            &intrinsic[offset..offset + m],
            &potentials[base..base + m + k],
            cfg.icm.zeta,
            cfg.ppo.gamma,
        );
        ext_sum += s.rewards.iter().map(|&r| r as f64).sum::<f64>();
        let vals = &values[base..base + m];
        let boot = &values[base + m..base + m + k];
        v_old[offset..offset + m].copy_from_slice(vals);
        gae(
            &rewards,
            vals,
            (!s.terminated).then_some(boot),
            k,
            cfg.ppo.gamma,
            cfg.ppo.lambda,
            &mut advantages[offset..offset + m],
            &mut returns[offset..offset + m],
        );
        offset += m;
    }
    stats.samples = n;
    stats.extrinsic_reward = (ext_sum / n as f64) as f32;
    stats.intrinsic_reward = intrinsic.iter().sum::<f32>() / n as f32;
    stats.explained_variance = explained_variance(&v_old, &returns);
    stats.alone_explained_variance = f32::NAN;
    stats.baseline_explained_variance = f32::NAN;
    if cfg.ppo.normalize_advantages {
        normalize_advantages(&mut advantages);
    }
    (advantages, returns)
}

/// Normalizes `adv` to mean 0 and standard deviation 1 (sample, n - 1;
/// 1e-8 added to the deviation); fewer than two are left as they are.
pub(super) fn normalize_advantages(adv: &mut [f32]) {
    let n = adv.len();
    if n < 2 {
        return;
    }
    let mean = adv.iter().sum::<f32>() / n as f32;
    let var = adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / (n - 1) as f32;
    let sd = var.sqrt() + 1e-8;
    for a in adv {
        *a = (*a - mean) / sd;
    }
}

/// The rewards GAE sees for one segment (agent after agent per step): the
/// environment's, plus zeta times the intrinsic reward, plus the shaping
/// gamma Phi(s_t+1) - Phi(s_t) from `potentials` (the segment's rows, final
/// state included; Phi of a terminal state is 0).
fn segment_rewards(
    s: &Segment,
    intrinsic: &[f32],
    potentials: &[f32],
    zeta: f32,
    gamma: f32,
) -> Vec<f32> {
    let (k, m) = (s.agents, s.samples());
    (0..m)
        .map(|j| {
            let phi_next = if j + k >= m && s.terminated {
                0.0
            } else {
                potentials[j + k]
            };
            s.rewards[j] + zeta * intrinsic[j] + gamma * phi_next - potentials[j]
        })
        .collect()
}

/// The factor of the configured learning rates for an update that starts
/// after `samples` trained samples: 1 without `ppo.anneal_lr` (or without a
/// budget) or before `ppo.anneal_lr_after` samples, else 1 - samples /
/// max_samples, floored at 0.
pub(super) fn lr_fraction(cfg: &TrainConfig, samples: u64) -> f64 {
    if !cfg.ppo.anneal_lr || cfg.max_samples == 0 || samples < cfg.ppo.anneal_lr_after {
        return 1.0;
    }
    (1.0 - samples as f64 / cfg.max_samples as f64).max(0.0)
}

/// 1 - Var(returns - values) / Var(returns) (CleanRL's explained variance).
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f32 {
    let n = returns.len() as f32;
    if n < 2.0 {
        return f32::NAN;
    }
    let mean = |x: &mut dyn Iterator<Item = f32>| x.sum::<f32>() / n;
    let mr = mean(&mut returns.iter().copied());
    let var_r = mean(&mut returns.iter().map(|r| (r - mr).powi(2)));
    let diff: Vec<f32> = returns.iter().zip(values).map(|(r, v)| r - v).collect();
    let md = mean(&mut diff.iter().copied());
    let var_d = mean(&mut diff.iter().map(|d| (d - md).powi(2)));
    if var_r == 0.0 {
        f32::NAN
    } else {
        1.0 - var_d / var_r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cmappo_common::Pos;
    use cmappo_common::bfs::UNREACHED;

    fn cfg() -> TrainConfig {
        let mut c = TrainConfig::smoke();
        c.env.height = 10;
        c.env.width = 10;
        c.ppo.batch = 64;
        c.ppo.minibatch = 32;
        c
    }

    /// The privileged plane marks exactly the cells free on the true map
    /// that the team map has not seen (hand-worked on a 2 x 3 map).
    #[test]
    fn the_privileged_plane_is_the_unseen_free_cells() {
        // team: unknown, free, unknown / wall, unknown, unknown
        // truth: free, free, wall / wall, free, free
        let cells = [0u8, 1, 0, 2, 0, 0];
        let truth = [1u8, 1, 2, 2, 1, 1];
        let p = [Pos::new(0, 1)];
        let obs = CompactObs {
            height: 2,
            width: 3,
            cells: &cells,
            positions: &p,
        };
        let mut out = [7.0f32; 6];
        privileged_plane(&obs, &truth, &mut out);
        assert_eq!(out, [1.0, 0.0, 0.0, 0.0, 1.0, 1.0]);
        privileged_plane(&obs, &[], &mut out);
        assert_eq!(out, [0.0; 6]);
    }

    /// A valid 2-step, 1-agent segment on the 10x10 smoke grid.
    fn segment() -> Segment {
        let mut s = Segment::new(10, 10, 1, MapKind::Office, 1, 0);
        let mut cells = vec![0u8; 100];
        cells[11] = 1;
        cells[12] = 1;
        let p = [Pos::new(1, 1)];
        let obs = CompactObs {
            height: 10,
            width: 10,
            cells: &cells,
            positions: &p,
        };
        s.push(&obs, &[3], &[0.1, 0.2, 0.3, 0.4], &[0.199]);
        s.push(&obs, &[3], &[0.1, 0.2, 0.3, 0.4], &[-0.001]);
        s.final_cells = cells.clone();
        s.final_positions = vec![Pos::new(1, 2)];
        s
    }

    /// A walled 10 x 10 map whose only open cells are the corridor (1, 1),
    /// (1, 2), (1, 3) and the unknown (1, 4); one agent at (1, 1), then
    /// (1, 2), ending at (1, 1).
    fn corridor() -> Segment {
        let mut cells = vec![2u8; 100];
        cells[11..14].fill(1);
        cells[14] = 0;
        let mut s = Segment::new(10, 10, 1, MapKind::Office, 1, 0);
        for (col, r) in [(1, 0.199f32), (2, -0.001)] {
            let p = [Pos::new(1, col)];
            let obs = CompactObs {
                height: 10,
                width: 10,
                cells: &cells,
                positions: &p,
            };
            s.push(&obs, &[3], &[0.0; 4], &[r]);
        }
        s.final_cells = cells.clone();
        s.final_positions = vec![Pos::new(1, 1)];
        s
    }

    /// A walled 10 x 10 map whose only open cells are the corridor (1, 1),
    /// (1, 2), (1, 3) and the unknown (1, 4): (1, 3) is the one frontier
    /// cell. The agent stands at (1, 1) (2 steps from it), then (1, 2)
    /// (1 step), and ends back at (1, 1). With k = 0.1, Phi = -0.2, -0.1,
    /// -0.2; with gamma 0.9 the shaping gamma Phi' - Phi is 0.9 * -0.1 +
    /// 0.2 = 0.11, then 0.9 * -0.2 + 0.1 = -0.08; had the episode
    /// terminated there, Phi' = 0 and the second term is 0.1.
    #[test]
    fn frontier_shaping_is_gamma_phi_next_minus_phi() {
        let mut s = corridor();
        let segs = std::slice::from_ref(&s);
        let phi = frontier_potentials(segs, &FrontierDists::new(segs, FrontierField::Nearest), 0.1);
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        assert!(close(&phi, &[-0.2, -0.1, -0.2]), "{phi:?}");
        let r = segment_rewards(&s, &[0.0; 2], &phi, 0.01, 0.9);
        assert!(close(&r, &[0.199 + 0.11, -0.001 - 0.08]), "{r:?}");
        s.terminated = true;
        let r = segment_rewards(&s, &[1.0; 2], &phi, 0.01, 0.9);
        assert!(
            close(&r, &[0.199 + 0.01 + 0.11, -0.001 + 0.01 + 0.1]),
            "{r:?}"
        );
    }

    /// The corridor's moves enter (1, 2) and (1, 3); the first step paid
    /// the explore reward (0.199 = 0.2 - 0.001), the second did not. On a
    /// terminal step the finish bonus is not a reveal; a move off the grid
    /// enters the agent's own cell.
    #[test]
    fn reveal_targets_read_the_explore_reward() {
        let rw = cfg().env.rewards;
        let mut s = corridor();
        let (cells, labels) = reveal_targets(std::slice::from_ref(&s), rw);
        assert_eq!((cells, labels), (vec![12, 13], vec![1.0, 0.0]));
        s.terminated = true;
        s.rewards[1] = -0.001 + rw.finish;
        let (_, labels) = reveal_targets(std::slice::from_ref(&s), rw);
        assert_eq!(labels, vec![1.0, 0.0]);
        s.positions[0] = Pos::new(0, 5);
        s.actions[0] = Action::Up as u8;
        let (cells, _) = reveal_targets(std::slice::from_ref(&s), rw);
        assert_eq!(cells[0], 5);
    }

    /// Two corridor segments (one agent, two steps each) with reveals at
    /// the second step of the first and the first step of the second: the
    /// first segment's steps are 2 and 1 steps from a reveal, the second's
    /// first 1, its last has none after it (weight 0). By hand.
    #[test]
    fn reach_targets_count_the_steps_to_the_next_reveal() {
        let segs = [corridor(), corridor()];
        let (steps, weights) = reach_targets(&segs, &[0.0, 1.0, 1.0, 0.0]);
        assert_eq!(steps, vec![2.0, 1.0, 1.0, 0.0]);
        assert_eq!(weights, vec![1.0, 1.0, 1.0, 0.0]);
    }

    /// Five updates of `c` on 40 corridor segments each: the logged loss that
    /// `pick` reads from each update's stats (each must be finite), and the
    /// weights must stay finite.
    fn corridor_losses(c: TrainConfig, pick: fn(&UpdateStats) -> f32) -> Vec<f32> {
        let mut l = Learner::new(c).unwrap();
        let mut losses = Vec::new();
        for _ in 0..5 {
            for _ in 0..40 {
                let mut seg = corridor();
                seg.policy_version = l.version;
                l.ingest(seg);
            }
            let s = l.update().unwrap().unwrap();
            assert!(pick(&s).is_finite(), "{s:?}");
            losses.push(pick(&s));
        }
        assert!(l.weights_finite().unwrap());
        losses
    }

    /// With a large `ppo.reach_loss`, repeated updates on the corridor
    /// (whose one reveal is the first step's) lower the logged Huber loss of
    /// the path value at the agent's cell; off by default.
    #[test]
    fn the_reach_loss_trains_the_path_value() {
        let mut c = cfg();
        c.model = ModelPreset::VinPathFar;
        c.ppo.reach_loss = 10.0;
        c.ppo.kl_stop = f32::INFINITY;
        c.icm.enabled = false;
        let losses = corridor_losses(c, |s| s.reach_loss);
        assert!(losses[4] < losses[0], "{losses:?}");
        let mut l = Learner::new(cfg()).unwrap();
        for _ in 0..40 {
            l.ingest(corridor());
        }
        assert!(l.update().unwrap().unwrap().reach_loss.is_nan());
    }

    /// With a large `ppo.reveal_loss`, repeated updates on the corridor lower
    /// the logged cross-entropy of the goal logits at the entered cells.
    #[test]
    fn the_reveal_loss_trains_the_goal_logits() {
        let mut c = cfg();
        c.model = ModelPreset::VinPath;
        c.ppo.reveal_loss = 10.0;
        c.ppo.kl_stop = f32::INFINITY;
        c.icm.enabled = false;
        let losses = corridor_losses(c, |s| s.reveal_loss);
        assert!(losses[4] < losses[0], "{losses:?}");
        // Off by default.
        let mut l = Learner::new(cfg()).unwrap();
        for _ in 0..40 {
            l.ingest(segment());
        }
        assert!(l.update().unwrap().unwrap().reveal_loss.is_nan());
    }

    /// In the corridor, (1, 1) is 2 steps from the frontier cell (1, 3) and
    /// (1, 2) one: Right is the one move closer from both; the other three
    /// lead into walls.
    #[test]
    fn progress_moves_mark_the_steps_towards_the_frontier() {
        let s = corridor();
        let segs = std::slice::from_ref(&s);
        let (mask, weight) =
            progress_moves(segs, &FrontierDists::new(segs, FrontierField::Nearest));
        assert_eq!(mask, [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(weight, [1.0, 1.0]);
    }

    /// On a real 3-agent segment, for both fields: a marked move lands on a
    /// cell of the grid strictly closer in the agent's field, every move
    /// that does is marked, and the weight says whether one is.
    #[test]
    fn progress_moves_are_exactly_the_closer_neighbours() {
        let s = team_segment();
        let segs = std::slice::from_ref(&s);
        for field in [FrontierField::Nearest, FrontierField::Owned] {
            let f = FrontierDists::new(segs, field);
            let (mask, weight) = progress_moves(segs, &f);
            assert_eq!(weight.len(), s.samples());
            assert_eq!(mask.len(), 4 * s.samples());
            let mut marked = 0;
            for t in 0..s.steps() {
                for (a, p) in s.obs(t).positions.iter().enumerate() {
                    let i = t * s.agents + a;
                    let dist = f.of(0, t, a);
                    let d = dist[p.row() * s.width + p.col()];
                    let steps = [(-1isize, 0isize), (1, 0), (0, -1), (0, 1)];
                    for (m, (dr, dc)) in steps.into_iter().enumerate() {
                        let (r, c) = (p.row() as isize + dr, p.col() as isize + dc);
                        let inside =
                            r >= 0 && c >= 0 && r < s.height as isize && c < s.width as isize;
                        let q = inside.then(|| dist[r as usize * s.width + c as usize]);
                        let closer = d != UNREACHED && q.is_some_and(|q| q < d);
                        assert_eq!(
                            mask[4 * i + m] == 1.0,
                            closer,
                            "{field:?} t {t} agent {a} move {m}"
                        );
                        // Path lengths of neighbours differ by at most 1: a
                        // marked move is exactly one step closer, onto a
                        // known free cell (reached in the field).
                        if closer {
                            assert_eq!(q, Some(d - 1), "{field:?} t {t} agent {a} move {m}");
                            let cell = s.obs(t).cells[r as usize * s.width + c as usize];
                            assert_eq!(cell, 1, "marked move onto a known free cell");
                        }
                    }
                    let any = mask[4 * i..4 * i + 4].contains(&1.0);
                    assert_eq!(weight[i] == 1.0, any);
                    marked += any as usize;
                }
            }
            assert!(
                marked > 0,
                "{field:?}: some sample has a move towards a frontier"
            );
        }
    }

    /// CleanRL's linear schedule: the full rate first, half at half the
    /// budget, 0 at (and past) the end; always 1 when off or unbounded.
    #[test]
    fn learning_rate_anneals_linearly_over_the_budget() {
        let mut c = cfg();
        c.max_samples = 1000;
        assert_eq!(lr_fraction(&c, 500), 1.0, "off by default");
        c.ppo.anneal_lr = true;
        assert_eq!(lr_fraction(&c, 0), 1.0);
        assert_eq!(lr_fraction(&c, 250), 0.75);
        assert_eq!(lr_fraction(&c, 500), 0.5);
        assert_eq!(lr_fraction(&c, 1000), 0.0);
        assert_eq!(lr_fraction(&c, 1500), 0.0);
        c.max_samples = 0;
        assert_eq!(lr_fraction(&c, 1500), 1.0);
    }

    /// `anneal_lr_after`: the full rate until then, then the same line
    /// (by hand: 1 - 16/24 = 1/3 at 16 M of 24 M, 1 - 20/24 = 1/6 at 20 M).
    #[test]
    fn a_delayed_anneal_drops_onto_the_line() {
        let mut c = cfg();
        c.max_samples = 24_000_000;
        c.ppo.anneal_lr = true;
        c.ppo.anneal_lr_after = 16_000_000;
        assert_eq!(lr_fraction(&c, 0), 1.0);
        assert_eq!(lr_fraction(&c, 15_999_999), 1.0);
        assert!((lr_fraction(&c, 16_000_000) - 1.0 / 3.0).abs() < 1e-12);
        assert!((lr_fraction(&c, 20_000_000) - 1.0 / 6.0).abs() < 1e-12);
        assert_eq!(lr_fraction(&c, 24_000_000), 0.0);
    }

    /// A 3-agent segment of 6 team steps on a generated 10 x 10 maze.
    fn team_segment() -> Segment {
        use cmappo_common::env::{Env, EnvConfig};
        let cfg = EnvConfig {
            height: 10,
            width: 10,
            map_kind: MapKind::Maze,
            agents: 3,
            ..EnvConfig::default()
        };
        let mut env = Env::new(cfg, 11).unwrap();
        let mut s = Segment::new(10, 10, 3, MapKind::Maze, 4, 0);
        for t in 0..6 {
            let acts: Vec<Action> = (0..3)
                .map(|a| Action::from_index((t + 2 * a) % 4))
                .collect();
            let codes: Vec<u8> = acts.iter().map(|&a| a as u8).collect();
            let obs = env.observation().to_owned_step();
            env.step(&acts).unwrap();
            s.push(&obs.view(), &codes, &[0.25; 12], env.rewards());
        }
        let last = env.observation().to_owned_step();
        s.final_cells = last.cells.clone();
        s.final_positions = last.positions.clone();
        s
    }

    /// The learner's once-per-update frontier fields give the same
    /// `ego-frontier` and `ego-voronoi` input as computing them per row,
    /// for every agent of a team; the two presets differ on a team.
    #[test]
    fn cached_frontier_distances_encode_like_fresh_ones() {
        let segs = vec![corridor(), segment(), team_segment()];
        let rows: Vec<Row> = segs
            .iter()
            .enumerate()
            .flat_map(|(seg, s)| {
                (0..=s.steps() as u32).flat_map(move |t| {
                    (0..s.agents as u8).map(move |agent| Row {
                        seg: seg as u32,
                        t,
                        agent,
                    })
                })
            })
            .collect();
        let enc = |preset: ModelPreset, f: Option<&FrontierDists>| {
            let mut buf = Vec::new();
            encode_rows(preset, (10, 10), &segs, f, &rows, &mut buf, &Device::Cpu)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let mut planes = Vec::new();
        for preset in [ModelPreset::EgoFrontier, ModelPreset::EgoVoronoi] {
            let field = preset.frontier_field().unwrap();
            let frontier = FrontierDists::new(&segs, field);
            let (cached, fresh) = (enc(preset, Some(&frontier)), enc(preset, None));
            assert_eq!(cached, fresh, "{preset}");
            assert!(cached.iter().any(|&v| v != 0.0 && v != 1.0));
            planes.push(cached);
        }
        // One agent: the same; the team's rows (the last 7 x 3): not.
        let per = 6 * 100;
        let single = (rows.len() - 21) * per;
        assert_eq!(planes[0][..single], planes[1][..single]);
        assert_ne!(planes[0][single..], planes[1][single..]);
    }

    #[test]
    fn ingest_validates_and_drops_stale_segments() {
        let mut l = Learner::new(cfg()).unwrap();
        assert!(matches!(l.ingest(segment()), Ingest::Accepted));
        let mut s = segment();
        s.rewards[1] = f32::NAN;
        assert!(matches!(l.ingest(s), Ingest::Rejected(e) if e.to_string().contains("rewards[1]")));
        let mut s = segment();
        s.actions[0] = 7;
        assert!(
            matches!(l.ingest(s), Ingest::Rejected(e) if e.to_string().contains("actions[0] = 7"))
        );
        let mut s = segment();
        s.height = 12;
        assert!(matches!(l.ingest(s), Ingest::Rejected(e) if e.to_string().contains("12x10")));
        let mut s = segment();
        s.cells.pop();
        assert!(matches!(l.ingest(s), Ingest::Rejected(_)));
        assert_eq!(l.counters.rejected, 4);
        // A version from a timeline the learner lost (it restarted from an
        // older checkpoint) is dropped like a stale one.
        let mut s = segment();
        s.policy_version = 3;
        assert!(matches!(l.ingest(s), Ingest::DroppedStale { lag: 0 }));
        l.version = 10;
        assert!(matches!(
            l.ingest(segment()),
            Ingest::DroppedStale { lag: 10 }
        ));
        assert_eq!(l.counters.dropped_stale, 2);
        assert_eq!(l.pending_samples(), 2);
    }

    #[test]
    fn an_update_trains_finite_weights_and_moves_the_version() {
        let mut l = Learner::new(cfg()).unwrap();
        for _ in 0..40 {
            l.ingest(segment());
        }
        assert!(l.ready());
        let before = l.nets.policy_bytes().unwrap();
        let s = l.update().unwrap().unwrap();
        assert_eq!(l.version, 1);
        assert_eq!(s.samples, 80);
        assert!(s.policy_steps > 0 && s.value_loss.is_finite() && s.kl.is_finite());
        assert!(l.weights_finite().unwrap());
        assert_ne!(before, l.nets.policy_bytes().unwrap());
        assert!(l.update().unwrap().is_none(), "nothing queued");
        assert!(s.progress_loss.is_nan(), "off by default");
    }

    /// With a large `ppo.progress_loss` (it outweighs the surrogate, whose
    /// normalised advantages push Right up in one state and down in the
    /// other), repeated updates on the corridor, whose one move towards the
    /// frontier is Right, lower the logged loss -log pi(Right) (no KL early
    /// stop, which such a weight would trigger at once).
    #[test]
    fn the_progress_loss_pulls_towards_the_frontier() {
        let mut c = cfg();
        c.ppo.progress_loss = 10.0;
        c.ppo.kl_stop = f32::INFINITY;
        c.icm.enabled = false;
        let mut l = Learner::new(c).unwrap();
        let mut losses = Vec::new();
        for _ in 0..5 {
            for _ in 0..40 {
                let mut seg = corridor();
                seg.policy_version = l.version;
                l.ingest(seg);
            }
            let s = l.update().unwrap().unwrap();
            assert!(s.progress_loss.is_finite(), "{s:?}");
            losses.push(s.progress_loss);
        }
        assert!(l.weights_finite().unwrap());
        assert!(losses[4] < losses[0], "{losses:?}");
    }
}
