//! The update of a goal-level run (`goals` preset, DESIGN.md section 10).
//!
//! A sample is a decision, not a move. Agent i's decisions in a segment,
//! at steps t_0 < t_1 < ... (with those that found no candidate, which only
//! drop the goal), form a chain; decision j's reward is the agent's eq. 4
//! rewards from t_j up to the next decision, discounted per elapsed step,
//! R_j = sum_{s = t_j}^{t_{j+1} - 1} gamma^(s - t_j) r_s, and its next
//! value is discounted by gamma^(t_{j+1} - t_j) (semi-Markov GAE, with
//! (gamma lambda)^(t_{j+1} - t_j) between advantages). The last decision of
//! a chain runs to the segment's end and bootstraps from the value of its
//! final state, 0 when the episode terminated there. Rewards before an
//! agent's first decision in a segment belong to its previous segment's
//! last decision, which bootstrapped over them.
//!
//! The critic is the value network on the deciding agent's five planes (the
//! whole team map and every agent's position: centralised); the policy is
//! the goal network on the candidates and agents that
//! [`cmappo_common::goals::replay`] rebuilt from the team maps at ingest,
//! scored against the behaviour logits that travelled with each decision
//! (exact KL, DESIGN.md section 5).

use std::time::Instant;

use candle_core::{Module, Tensor};
use cmappo_common::CommonError;
use cmappo_common::goals::DecisionInput;
use cmappo_common::trajectory::Segment;
use cmappo_nn::nets::{GoalInputs, GoalNet, ValueNet};

use super::adam::Adam;
use super::learner::{
    Learner, LearnerError, Phases, Row, UpdateStats, encode_rows, lr_fraction, normalize_advantages,
};
use super::losses::{categorical_kl, policy_terms, value_loss};
use super::phases::{PolicyOut, ValueOut, epochs_over};
use crate::config::TrainConfig;

/// Semi-Markov GAE over one agent's decision chain: `rewards[s]` the
/// agent's reward at segment step s (of T), `events` the steps of its
/// decisions (increasing, below T), `values` the critic's value at each,
/// `bootstrap` the value after the segment's last step (`None`: the
/// episode terminated there). Writes each decision's advantage and return.
#[allow(clippy::too_many_arguments)]
pub fn smdp_gae(
    rewards: &[f32],
    events: &[usize],
    values: &[f32],
    bootstrap: Option<f32>,
    gamma: f32,
    lambda: f32,
    advantages: &mut [f32],
    returns: &mut [f32],
) {
    let end_of = |j: usize| events.get(j + 1).copied().unwrap_or(rewards.len());
    let mut last = 0.0f32;
    for j in (0..events.len()).rev() {
        let (start, end) = (events[j], end_of(j));
        let mut r = 0.0f32;
        let mut g = 1.0f32;
        for &x in &rewards[start..end] {
            r += g * x;
            g *= gamma;
        }
        let next = if j + 1 < events.len() {
            values[j + 1]
        } else {
            bootstrap.unwrap_or(0.0)
        };
        let delta = r + g * next - values[j];
        last = delta + (gamma * lambda).powi((end - start) as i32) * last;
        advantages[j] = last;
        returns[j] = last + values[j];
    }
}

/// One decision with candidates: its inputs, choice, behaviour logits and
/// critic row.
struct Sample<'a> {
    input: &'a DecisionInput,
    choice: u32,
    /// The imitation target ([`DecisionInput::teacher`]).
    teacher: Option<u32>,
    old_logits: &'a [f32],
    row: Row,
    /// The standing imitation weight if the team is one agent
    /// ([`crate::config::PpoConfig::imitation_alone_on`] for the episode's
    /// map kind).
    alone: f32,
}

/// The weight of the imitation term at `samples_trained`: `ppo.imitation`
/// falling linearly to 0 over `ppo.imitation_samples` (constant when that
/// is 0).
pub fn imitation_weight(cfg: &TrainConfig, samples_trained: u64) -> f32 {
    let p = &cfg.ppo;
    if p.imitation <= 0.0 {
        return 0.0;
    }
    if p.imitation_samples == 0 {
        return p.imitation;
    }
    let left = 1.0 - samples_trained as f64 / p.imitation_samples as f64;
    (p.imitation as f64 * left.max(0.0)) as f32
}

/// The oracle baseline (`ppo.oracle_baseline`) of decisions with returns
/// `g`, critic values `v` and oracle remaining moves `o`: b = c0 + c1 v +
/// c2 o with c the least-squares fit of g (normal equations, a ridge of
/// 1e-6 of each diagonal term so that a constant column does not make
/// them singular). Fewer than 3 decisions: the critic's values.
pub fn oracle_baseline(g: &[f32], v: &[f32], o: &[f32]) -> Vec<f32> {
    let n = g.len();
    if n < 3 || v.len() != n || o.len() != n {
        return v.to_vec();
    }
    // Centred columns: the intercept is then the means' difference.
    let mean = |x: &[f32]| x.iter().map(|&a| a as f64).sum::<f64>() / n as f64;
    let (mg, mv, mo) = (mean(g), mean(v), mean(o));
    let (mut svv, mut svo, mut soo, mut svg, mut sog) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..n {
        let (dv, dd, dg) = (v[i] as f64 - mv, o[i] as f64 - mo, g[i] as f64 - mg);
        svv += dv * dv;
        svo += dv * dd;
        soo += dd * dd;
        svg += dv * dg;
        sog += dd * dg;
    }
    let (a, d) = (svv * (1.0 + 1e-6) + 1e-12, soo * (1.0 + 1e-6) + 1e-12);
    let det = a * d - svo * svo;
    let (c1, c2) = if det.abs() > 0.0 && det.is_finite() {
        ((d * svg - svo * sog) / det, (a * sog - svo * svg) / det)
    } else {
        (0.0, 0.0)
    };
    let c0 = mg - c1 * mv - c2 * mo;
    (0..n)
        .map(|i| (c0 + c1 * v[i] as f64 + c2 * o[i] as f64) as f32)
        .collect()
}

/// [`normalize_advantages`] within each of the two groups `group` marks
/// (`ppo.normalize_advantages_apart`).
pub fn normalize_in_groups(adv: &mut [f32], group: &[bool]) {
    for g in [false, true] {
        let idx: Vec<usize> = (0..adv.len()).filter(|&i| group[i] == g).collect();
        let mut part: Vec<f32> = idx.iter().map(|&i| adv[i]).collect();
        normalize_advantages(&mut part);
        for (&i, a) in idx.iter().zip(part) {
            adv[i] = a;
        }
    }
}

/// The imitation weight of one decision of a team of `team` agents: the
/// schedule's `imitation`, or the standing weight `alone` (`ppo.imitation_alone`,
/// or its map kind's in `ppo.imitation_alone_maps`) when the agent is alone
/// and that is higher.
pub fn decision_imitation(imitation: f32, alone: f32, team: usize) -> f32 {
    if team == 1 {
        imitation.max(alone)
    } else {
        imitation
    }
}

/// Moves of regret are scaled by this in the `ppo.rollout_regret` term
/// (10 moves of regret weigh as much as a cross-entropy of 1).
pub const REGRET_MOVES: f32 = 10.0;

/// A decision's rollouts (`moves`: per candidate, NaN where none was tried,
/// empty when the decision has none) as `width` slots (the padded logits'):
/// the mask of the candidates tried (1), and each one's regret, its moves
/// minus the fewest over [`REGRET_MOVES`] (0 elsewhere). Without rollouts
/// every slot is on and costs 0, so the softmax stays finite and the term
/// is 0.
pub fn rollout_regrets(moves: &[f32], width: usize) -> (Vec<u8>, Vec<f32>) {
    let least = moves
        .iter()
        .copied()
        .filter(|m| m.is_finite())
        .fold(f32::INFINITY, f32::min);
    if !least.is_finite() {
        return (vec![1; width], vec![0.0; width]);
    }
    let mut mask = vec![0; width];
    let mut cost = vec![0.0; width];
    for (k, &m) in moves.iter().enumerate().take(width) {
        if m.is_finite() {
            mask[k] = 1;
            cost[k] = (m - least) / REGRET_MOVES;
        }
    }
    (mask, cost)
}

impl Learner {
    /// One CMAPPO update on the queued goal-level segments: values of every
    /// decision and final state, semi-Markov GAE per agent chain, then the
    /// policy phase on the decisions beside the value phase.
    pub(super) fn update_goals(&mut self) -> Result<UpdateStats, LearnerError> {
        let start = Instant::now();
        let segs = std::mem::take(&mut self.pending);
        let replays = std::mem::take(&mut self.pending_goals);
        self.pending_samples = 0;
        if replays.len() != segs.len() {
            return Err(LearnerError::Common(CommonError::Segment(format!(
                "{} segments queued with {} replayed goal tracks",
                segs.len(),
                replays.len()
            ))));
        }
        let cfg = self.cfg.clone();
        let mut stats = UpdateStats {
            lag_min: u64::MAX,
            ..UpdateStats::default()
        };
        for s in &segs {
            let lag = self.version.saturating_sub(s.policy_version);
            stats.lag_min = stats.lag_min.min(lag);
            stats.lag_max = stats.lag_max.max(lag);
            stats.lag_mean += lag as f32 / segs.len() as f32;
        }

        // 1. Rows: every decision's state, then each segment's final state
        //    per agent (for the bootstrap).
        let mut rows = Vec::new();
        let mut chains = Vec::new();
        for (si, seg) in segs.iter().enumerate() {
            let Some(track) = &seg.goals else { continue };
            for agent in 0..seg.agents {
                let events: Vec<usize> = track
                    .decisions
                    .iter()
                    .enumerate()
                    .filter(|(_, d)| d.agent as usize == agent)
                    .map(|(n, _)| n)
                    .collect();
                if events.is_empty() {
                    continue;
                }
                let first = rows.len();
                for &n in &events {
                    rows.push(Row {
                        seg: si as u32,
                        t: track.decisions[n].step,
                        agent: agent as u8,
                    });
                }
                chains.push((si, agent, events, first));
            }
        }
        let mut boot_at = Vec::with_capacity(segs.len());
        for (si, seg) in segs.iter().enumerate() {
            boot_at.push(rows.len());
            for agent in 0..seg.agents {
                rows.push(Row {
                    seg: si as u32,
                    t: seg.steps() as u32,
                    agent: agent as u8,
                });
            }
        }
        let values: Vec<f32> = if rows.is_empty() {
            Vec::new()
        } else {
            self.map_rows(&segs, None, &rows, |n, x| n.value.forward(x))?
                .flatten_all()?
                .to_vec1()?
        };

        // 2. Advantages and returns per chain; the decisions with
        //    candidates are the samples.
        let mut samples = Vec::new();
        let (mut advantages, mut returns, mut v_old) = (Vec::new(), Vec::new(), Vec::new());
        // The lone decisions with an oracle cost: (sample, return to the
        // segment's end, value, oracle's remaining moves).
        let mut privileged: Vec<(usize, f32, f32, f32)> = Vec::new();
        let mut ext_sum = 0.0f64;
        for s in &segs {
            ext_sum += s.rewards.iter().map(|&r| r as f64).sum::<f64>();
        }
        for (si, agent, events, first) in &chains {
            let seg = &segs[*si];
            let Some(track) = &seg.goals else { continue };
            let k = seg.agents;
            let rewards: Vec<f32> = (0..seg.steps())
                .map(|t| seg.rewards[t * k + agent])
                .collect();
            let steps: Vec<usize> = events
                .iter()
                .map(|&n| track.decisions[n].step as usize)
                .collect();
            let vals = &values[*first..*first + events.len()];
            let boot = (!seg.terminated).then(|| values[boot_at[*si] + agent]);
            let mut adv = vec![0.0; events.len()];
            let mut ret = vec![0.0; events.len()];
            smdp_gae(
                &rewards,
                &steps,
                vals,
                boot,
                cfg.ppo.gamma,
                cfg.ppo.lambda,
                &mut adv,
                &mut ret,
            );
            // The returns to the segment's end (lambda 1) of a lone agent's
            // decisions, for the oracle baseline.
            let mut full = vec![f32::NAN; events.len()];
            if cfg.ppo.oracle_baseline && seg.agents == 1 && cfg.ppo.lambda == 1.0 {
                full.copy_from_slice(&ret);
            } else if cfg.ppo.oracle_baseline && seg.agents == 1 {
                let mut a1 = vec![0.0; events.len()];
                smdp_gae(
                    &rewards,
                    &steps,
                    vals,
                    boot,
                    cfg.ppo.gamma,
                    1.0,
                    &mut a1,
                    &mut full,
                );
            }
            // The replayed decision n of segment si is `replays[si][n]`.
            for (j, &n) in events.iter().enumerate() {
                let Some(input) = replays[*si][n].as_ref() else {
                    continue;
                };
                let d = &track.decisions[n];
                samples.push(Sample {
                    input,
                    choice: d.choice as u32,
                    teacher: input.teacher,
                    old_logits: &d.logits,
                    row: rows[first + j],
                    alone: cfg.ppo.imitation_alone_on(seg.map_kind),
                });
                if let (Some(o), true) = (input.oracle_moves, full[j].is_finite()) {
                    privileged.push((advantages.len(), full[j], vals[j], o));
                }
                advantages.push(adv[j]);
                returns.push(ret[j]);
                v_old.push(vals[j]);
            }
        }
        stats.alone_explained_variance = f32::NAN;
        stats.baseline_explained_variance = f32::NAN;
        if !privileged.is_empty() {
            let g: Vec<f32> = privileged.iter().map(|p| p.1).collect();
            let v: Vec<f32> = privileged.iter().map(|p| p.2).collect();
            let o: Vec<f32> = privileged.iter().map(|p| p.3).collect();
            let b = oracle_baseline(&g, &v, &o);
            stats.alone_explained_variance = super::learner::explained_variance(&v, &g);
            stats.baseline_explained_variance = super::learner::explained_variance(&b, &g);
            for (p, b) in privileged.iter().zip(b) {
                advantages[p.0] = p.1 - b;
            }
        }
        let agent_steps: usize = segs.iter().map(Segment::samples).sum();
        let n = samples.len();
        stats.samples = agent_steps;
        stats.extrinsic_reward = (ext_sum / agent_steps.max(1) as f64) as f32;
        stats.intrinsic_reward = 0.0;
        stats.icm_inverse_loss = f32::NAN;
        stats.icm_forward_loss = f32::NAN;
        stats.progress_loss = f32::NAN;
        stats.explained_variance = super::learner::explained_variance(&v_old, &returns);
        if cfg.ppo.normalize_advantages && cfg.ppo.normalize_advantages_apart {
            let alone: Vec<bool> = samples
                .iter()
                .map(|s| cmappo_nn::goalnet::decides_alone(s.input.agent_count()))
                .collect();
            normalize_in_groups(&mut advantages, &alone);
        } else if cfg.ppo.normalize_advantages {
            normalize_advantages(&mut advantages);
        }

        // 3. The policy phase beside the value phase.
        let frac = lr_fraction(&cfg, self.counters.samples_trained);
        self.policy_opt.lr = cfg.ppo.policy_lr * frac;
        self.value_opt.lr = cfg.ppo.value_lr * frac;
        stats.lr_fraction = frac as f32;
        if n > 0 {
            let seed = cfg.seed ^ self.version.wrapping_mul(0x9e37_79b9_7f4a_7c15);
            let Some(net) = self.nets.policy.goal() else {
                return Err(LearnerError::Common(CommonError::Config(
                    "a goal-level run without a goal network".into(),
                )));
            };
            let data = GoalBatch {
                samples: &samples,
                advantages: &advantages,
                returns: &returns,
                segs: &segs,
                device: &self.device,
                plen: net.patch_len(),
            };
            let value_net = &self.nets.value;
            let (popt, vopt) = (&mut self.policy_opt, &mut self.value_opt);
            let beta = self.beta;
            let imitation = imitation_weight(&cfg, self.counters.samples_trained);
            let phases = std::thread::scope(|scope| {
                let other = scope.spawn(|| data.value_phase(value_net, vopt, &cfg, seed ^ 1));
                let policy = data.policy_phase(net, popt, beta, imitation, &cfg, seed);
                let value = other.join().unwrap_or_else(|_| {
                    Err(LearnerError::Common(CommonError::Weights(
                        "value thread panicked".into(),
                    )))
                });
                Ok::<_, LearnerError>(Phases {
                    policy: policy?,
                    value: value?,
                    icm: None,
                })
            })?;
            self.record(phases, &cfg, &mut stats);
        }
        tracing::debug!(decisions = n, agent_steps, "goal-level update");
        self.version += 1;
        self.counters.updates += 1;
        self.counters.samples_trained += agent_steps as u64;
        stats.seconds = start.elapsed().as_secs_f32();
        Ok(stats)
    }
}

/// The decisions of one update, shared by the two phases' threads.
struct GoalBatch<'a> {
    samples: &'a [Sample<'a>],
    advantages: &'a [f32],
    returns: &'a [f32],
    segs: &'a [Segment],
    device: &'a candle_core::Device,
    /// Patch features per candidate the network takes (0: none).
    plen: usize,
}

impl GoalBatch<'_> {
    fn inputs(&self, chunk: &[usize]) -> candle_core::Result<GoalInputs> {
        GoalInputs::with_patches(
            chunk.iter().map(|&i| {
                let s = &self.samples[i];
                (
                    &s.input.candidates[..],
                    &s.input.agents[..],
                    &s.input.patches[..],
                )
            }),
            self.plen,
            self.device,
        )
    }

    fn old_logits(&self, x: &GoalInputs, chunk: &[usize]) -> candle_core::Result<Tensor> {
        let l: Vec<&[f32]> = chunk.iter().map(|&i| self.samples[i].old_logits).collect();
        x.pad_logits(&l, self.device)
    }

    /// E_pi epochs on the KL-penalty objective over decisions (early stop
    /// on KL), then the mean KL(pi_old || pi_new) for the beta rule.
    /// With `imitation` > 0 the loss also holds `imitation` x the
    /// cross-entropy against each decision's teacher (logged as the
    /// progress loss, unweighted).
    fn policy_phase(
        &self,
        net: &GoalNet,
        opt: &mut Adam,
        beta: f32,
        imitation: f32,
        cfg: &TrainConfig,
        seed: u64,
    ) -> Result<PolicyOut, LearnerError> {
        let p = &cfg.ppo;
        let n = self.samples.len();
        let out = epochs_over(
            (n, p.minibatch.min(n)),
            p.policy_epochs,
            seed,
            opt,
            p.max_grad_norm,
            |chunk| {
                let x = self.inputs(chunk)?;
                let logits = net.forward(&x)?;
                let old = self.old_logits(&x, chunk)?;
                let acts =
                    Tensor::from_iter(chunk.iter().map(|&i| self.samples[i].choice), self.device)?;
                let adv =
                    Tensor::from_iter(chunk.iter().map(|&i| self.advantages[i]), self.device)?;
                let terms = policy_terms(&logits, &old, &acts, &adv, beta, p.entropy, p.clip)?;
                if terms.kl.to_scalar::<f32>()? > p.kl_stop * p.kl_target {
                    return Ok(None);
                }
                let (loss, ce) = if imitation > 0.0 || p.imitates_alone() {
                    let (ce, weighted) =
                        self.imitation_loss(&logits, chunk, imitation, p.rollout_regret)?;
                    ((terms.loss + weighted)?, ce.to_scalar::<f32>()?)
                } else {
                    (terms.loss, f32::NAN)
                };
                let logged = [
                    loss.to_scalar::<f32>()?,
                    terms.entropy.to_scalar::<f32>()?,
                    ce,
                ];
                Ok(Some((loss, logged)))
            },
        )?;
        let mut kl_sum = 0.0f64;
        let all: Vec<usize> = (0..n).collect();
        for chunk in all.chunks(512) {
            let x = self.inputs(chunk)?;
            let old = self.old_logits(&x, chunk)?;
            let kl = categorical_kl(&old, &net.forward(&x)?)?;
            kl_sum += kl.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let [loss, entropy, progress] = out.means;
        Ok(PolicyOut {
            loss,
            entropy,
            progress,
            reveal: f32::NAN,
            reach: f32::NAN,
            kl: (kl_sum / n.max(1) as f64) as f32,
            steps: out.steps,
            early_stopped: out.early_stopped,
            skipped: out.skipped,
        })
    }

    /// The mean over `chunk`'s decisions of -log softmax(logits)[teacher],
    /// a decision without a teacher counting 0 (`logits` padded as
    /// [`GoalInputs`] pads them: a padded slot's logit is far below any
    /// real one, so it takes no probability), and the loss term: the same
    /// mean with each decision weighted by [`decision_imitation`]. With
    /// `regret` (`ppo.rollout_regret`) a decision that carries rollouts
    /// ([`DecisionInput::rollout_moves`]) puts its weight on its expected
    /// regret instead, [`rollout_regrets`]; the logged mean stays the
    /// cross-entropy.
    fn imitation_loss(
        &self,
        logits: &Tensor,
        chunk: &[usize],
        imitation: f32,
        regret: bool,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let targets: Vec<u32> = chunk
            .iter()
            .map(|&i| self.samples[i].teacher.unwrap_or(0))
            .collect();
        let width = logits.dim(1)?;
        let (mut has, mut weights, mut on_regret) = (Vec::new(), Vec::new(), Vec::new());
        let (mut mask, mut costs) = (Vec::new(), Vec::new());
        for &i in chunk {
            let s = &self.samples[i];
            let on = s.teacher.map_or(0.0, |_| 1.0);
            let w = on * decision_imitation(imitation, s.alone, s.input.agent_count());
            has.push(on);
            let (m, c) = rollout_regrets(&s.input.rollout_moves, width);
            if regret && !s.input.rollout_moves.is_empty() {
                weights.push(0.0);
                on_regret.push(w);
            } else {
                weights.push(w);
                on_regret.push(0.0);
            }
            mask.extend(m);
            costs.extend(c);
        }
        let logp = candle_nn::ops::log_softmax(logits, 1)?;
        let idx = Tensor::from_vec(targets, (chunk.len(), 1), self.device)?;
        let picked = logp.gather(&idx, 1)?.squeeze(1)?;
        let n = chunk.len() as f64;
        let b = chunk.len();
        let mean = |w: Vec<f32>| -> candle_core::Result<Tensor> {
            let w = Tensor::from_vec(w, b, self.device)?;
            (&picked * w)?.sum_all()?.neg()? / n
        };
        let logged = mean(has)?;
        let mut term = mean(weights)?;
        if on_regret.iter().any(|&w| w > 0.0) {
            let mask = Tensor::from_vec(mask, (b, width), self.device)?;
            let costs = Tensor::from_vec(costs, (b, width), self.device)?;
            let far = Tensor::full(-1e9f32, (b, width), self.device)?;
            let p = candle_nn::ops::softmax(&mask.where_cond(logits, &far)?, 1)?;
            let expected = (p * costs)?.sum(1)?;
            let w = Tensor::from_vec(on_regret, b, self.device)?;
            term = (term + ((expected * w)?.sum_all()? / n)?)?;
        }
        Ok((logged, term))
    }

    /// E_V epochs of the critic on the decisions' returns.
    fn value_phase(
        &self,
        net: &ValueNet,
        opt: &mut Adam,
        cfg: &TrainConfig,
        seed: u64,
    ) -> Result<ValueOut, LearnerError> {
        let p = &cfg.ppo;
        let n = self.samples.len();
        let mut buf = Vec::new();
        let out = epochs_over(
            (n, p.minibatch.min(n)),
            p.value_epochs,
            seed,
            opt,
            p.max_grad_norm,
            |chunk| {
                let rows: Vec<Row> = chunk.iter().map(|&i| self.samples[i].row).collect();
                let x = encode_rows(
                    cfg.model,
                    (cfg.env.height, cfg.env.width),
                    self.segs,
                    None,
                    &rows,
                    &mut buf,
                    self.device,
                )?;
                let ret = Tensor::from_iter(chunk.iter().map(|&i| self.returns[i]), self.device)?;
                let loss = value_loss(&net.forward(&x)?, &ret)?;
                let l = loss.to_scalar::<f32>()?;
                Ok(Some((loss, [l])))
            },
        )?;
        Ok(ValueOut {
            loss: out.means[0],
            skipped: out.skipped,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::gae::gae;
    use cmappo_common::MapKind;

    /// With a decision at every step the semi-Markov GAE is the per-step
    /// GAE (the golden values of `gae`'s own test come from CleanRL's loop).
    #[test]
    fn one_decision_per_step_is_plain_gae() {
        let r = [0.199, -0.001, 0.199, 1.199];
        let v = [0.5, 0.4, 0.3, 0.2];
        for boot in [None, Some(0.6)] {
            let (mut a1, mut r1) = ([0.0; 4], [0.0; 4]);
            let (mut a2, mut r2) = ([0.0; 4], [0.0; 4]);
            let b = boot.map(|x| vec![x]);
            gae(&r, &v, b.as_deref(), 1, 0.7, 0.95, &mut a1, &mut r1);
            smdp_gae(&r, &[0, 1, 2, 3], &v, boot, 0.7, 0.95, &mut a2, &mut r2);
            for i in 0..4 {
                assert!((a1[i] - a2[i]).abs() < 1e-6 && (r1[i] - r2[i]).abs() < 1e-6);
            }
        }
    }

    /// Worked by hand: rewards [1, 2, 3, 4, 5] over 5 steps, decisions at
    /// steps 1 and 3 (step 0 belongs to an earlier decision), values 10
    /// and 20, bootstrap 30, gamma 0.5, lambda 0.5.
    ///   R_0 = 2 + 0.5 * 3 = 3.5, delta_0 = 3.5 + 0.25 * 20 - 10 = -1.5;
    ///   R_1 = 4 + 0.5 * 5 = 6.5, delta_1 = 6.5 + 0.25 * 30 - 20 = -6;
    ///   A_1 = -6, A_0 = -1.5 + 0.25^2 * -6 = -1.875; returns A + V.
    #[test]
    fn rewards_between_decisions_are_discounted_per_step() {
        let (mut a, mut r) = ([0.0; 2], [0.0; 2]);
        smdp_gae(
            &[1.0, 2.0, 3.0, 4.0, 5.0],
            &[1, 3],
            &[10.0, 20.0],
            Some(30.0),
            0.5,
            0.5,
            &mut a,
            &mut r,
        );
        assert!(
            (a[1] + 6.0).abs() < 1e-6 && (a[0] + 1.875).abs() < 1e-6,
            "{a:?}"
        );
        assert!((r[0] - 8.125).abs() < 1e-6 && (r[1] - 14.0).abs() < 1e-6);
        // Terminated: no bootstrap, delta_1 = 6.5 - 20.
        smdp_gae(
            &[1.0, 2.0, 3.0, 4.0, 5.0],
            &[1, 3],
            &[10.0, 20.0],
            None,
            0.5,
            0.5,
            &mut a,
            &mut r,
        );
        assert!((a[1] + 13.5).abs() < 1e-6, "{a:?}");
    }

    /// Two groups normalized apart, by hand: {1, 3} (mean 2, sd sqrt 2)
    /// and {10, 20, 30} (mean 20, sd 10); one group is the plain
    /// normalization; a group of one stays.
    #[test]
    fn advantages_normalize_within_their_group() {
        let mut a = [1.0, 10.0, 3.0, 20.0, 30.0];
        normalize_in_groups(&mut a, &[true, false, true, false, false]);
        let r = 1.0 / 2f32.sqrt();
        for (x, want) in a.iter().zip([-r, -1.0, r, 0.0, 1.0]) {
            assert!((x - want).abs() < 1e-5, "{a:?}");
        }
        let mut b = [1.0, 3.0, 5.0];
        normalize_in_groups(&mut b, &[false; 3]);
        assert!((b[0] + 1.0).abs() < 1e-6 && b[1].abs() < 1e-6 && (b[2] - 1.0).abs() < 1e-6);
        let mut c = [7.0, 1.0, 3.0];
        normalize_in_groups(&mut c, &[true, false, false]);
        assert_eq!(c[0], 7.0);
    }

    /// By hand: g = 1 + 2 v + 3 o exactly is fitted exactly (so the
    /// advantages g - b vanish); with fewer than 3 decisions the baseline
    /// is the critic's values; a constant oracle column leaves the fit of
    /// g on v alone (g = 2 v here: b = g).
    #[test]
    fn the_oracle_baseline_is_the_least_squares_fit() {
        let v = [0.0f32, 1.0, 2.0, 0.5, -1.0];
        let o = [3.0f32, 1.0, 0.0, 2.0, 5.0];
        let g: Vec<f32> = v
            .iter()
            .zip(&o)
            .map(|(v, o)| 1.0 + 2.0 * v + 3.0 * o)
            .collect();
        for (b, g) in oracle_baseline(&g, &v, &o).iter().zip(&g) {
            assert!((b - g).abs() < 1e-3, "{b} against {g}");
        }
        assert_eq!(
            oracle_baseline(&[1.0, 2.0], &[0.5, 0.25], &[1.0, 1.0]),
            vec![0.5, 0.25]
        );
        let g2: Vec<f32> = v.iter().map(|v| 2.0 * v).collect();
        for (b, g) in oracle_baseline(&g2, &v, &[4.0; 5]).iter().zip(&g2) {
            assert!((b - g).abs() < 1e-3, "{b} against {g}");
        }
    }

    /// `ppo.oracle_baseline` on real lone segments: the actors send the
    /// true map, ingest gives every lone decision the oracle's remaining
    /// moves (what [`cmappo_common::oracle::remaining_moves`] plans in
    /// that state), the update logs both explained variances, and the
    /// baseline's fit explains at least what the critic alone does (it
    /// holds the critic's values as a column). A lone segment without the
    /// true map is refused, naming the baseline.
    #[test]
    fn the_oracle_baseline_reads_the_oracle_at_ingest() {
        let mut c = small_alone();
        c.ppo.oracle_baseline = true;
        c.validate().unwrap();
        assert!(c.ppo.reads_true_map() && !c.ppo.teacher_needs_true_map());
        let mut l = Learner::new(c.clone()).unwrap();
        let segs = rollout(&c, &l, 3);
        let mut stripped = segs[0].clone();
        ingest_all(&mut l, segs.clone());
        let mut decisions = 0;
        for (seg, got) in segs.iter().zip(&l.pending_goals) {
            let free: Vec<bool> = seg
                .true_cells
                .iter()
                .map(|&x| x == cmappo_common::obs::CELL_FREE)
                .collect();
            for d in got.iter().flatten() {
                let want = cmappo_common::oracle::remaining_moves(
                    &free,
                    c.env.scan_range,
                    &seg.obs(d.step),
                );
                assert_eq!(d.oracle_moves, want.map(|m| m as f32));
                decisions += 1;
            }
        }
        assert!(decisions > 20, "{decisions} decisions");
        let st = l.update().unwrap().unwrap();
        assert!(st.alone_explained_variance.is_finite(), "{st:?}");
        assert!(
            st.baseline_explained_variance >= st.alone_explained_variance - 1e-4,
            "{st:?}"
        );
        stripped.true_cells.clear();
        let mut open = c.clone();
        open.ppo.oracle_baseline = false;
        let mut r = replay_with_teacher_of(&stripped, &open);
        let e = cmappo_common::goals::add_oracle_moves(&stripped, c.env.scan_range, &mut r)
            .unwrap_err()
            .to_string();
        assert!(e.contains("the oracle baseline needs the true map"), "{e}");
        let mut move_level = TrainConfig::table1();
        move_level.ppo.oracle_baseline = true;
        let e = move_level.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.oracle_baseline"), "{e}");
    }

    fn replay_with_teacher_of(seg: &Segment, c: &TrainConfig) -> Vec<Option<DecisionInput>> {
        cmappo_common::goals::replay_with_teacher(seg, c.goals, c.env.scan_range, None).unwrap()
    }

    /// [`small`] with teams of one only.
    fn small_alone() -> TrainConfig {
        let mut c = small();
        c.agents_min = 1;
        c.agents_max = 1;
        c
    }

    /// A small goal-level config on 10 x 10 offices and mazes.
    fn small() -> TrainConfig {
        let mut c = TrainConfig::table1_goals();
        c.env.height = 10;
        c.env.width = 10;
        c.env.max_steps = 60;
        c.ppo.batch = 600;
        c.ppo.minibatch = 32;
        c.goals.decide_every = 5;
        c
    }

    fn rollout(c: &TrainConfig, l: &Learner, seed: u64) -> Vec<Segment> {
        use cmappo_actor::rollout::{RolloutConfig, RolloutWorker};
        let rc = RolloutConfig {
            preset: c.model,
            env: c.env.clone(),
            agents_min: c.agents_min,
            agents_max: c.agents_max,
            maps: c.maps.clone(),
            envs: 4,
            segment_steps: c.segment_steps,
            seed,
            goals: c.goals,
            true_map: c.ppo.reads_true_map(),
        };
        let bytes = l.nets.policy_bytes().unwrap();
        let mut w = RolloutWorker::new(rc, &bytes, l.version, l.stage()).unwrap();
        let (mut segs, mut ended) = (Vec::new(), Vec::new());
        while segs.iter().map(Segment::samples).sum::<usize>() < c.ppo.batch {
            w.step(&mut segs, &mut ended).unwrap();
        }
        segs
    }

    /// Ingests `segs` into `l`, each of which must be accepted.
    fn ingest_all(l: &mut Learner, segs: Vec<Segment>) {
        for s in segs {
            assert!(matches!(
                l.ingest(s),
                super::super::learner::Ingest::Accepted
            ));
        }
    }

    /// Real goal-level segments go through ingest (replayed) and one
    /// update: the version moves, the policy's weights change and stay
    /// finite, the KL and value loss are numbers; a segment of move logits
    /// is refused by a goal-level learner.
    #[test]
    fn an_update_on_goal_segments_trains_the_goal_network() {
        let c = small();
        let mut l = Learner::new(c.clone()).unwrap();
        let segs = rollout(&c, &l, 5);
        ingest_all(&mut l, segs);
        assert!(l.ready());
        let before = l.nets.policy_bytes().unwrap();
        // The preset's two networks (`goals-alone`): the update moves both,
        // the team network on the team decisions and the other on the
        // decisions alone.
        assert_eq!(c.model, cmappo_common::preset::ModelPreset::GoalsAlone);
        let values = |l: &Learner, prefix: &str| -> Vec<f32> {
            l.nets
                .tensors(prefix)
                .iter()
                .flat_map(|(_, t)| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect()
        };
        let (alone, team) = (values(&l, "policy.alone."), values(&l, "policy.b0."));
        assert!(!alone.is_empty() && !team.is_empty());
        let st = l.update().unwrap().unwrap();
        assert_ne!(alone, values(&l, "policy.alone."));
        assert_ne!(team, values(&l, "policy.b0."));
        assert_eq!(l.version, 1);
        assert!(st.policy_steps > 0, "{st:?}");
        assert!(
            st.kl.is_finite() && st.value_loss.is_finite() && st.entropy > 0.0,
            "{st:?}"
        );
        assert!(l.weights_finite().unwrap());
        assert_ne!(before, l.nets.policy_bytes().unwrap());
        let mut moves = Segment::new(10, 10, 1, MapKind::Office, 1, 1);
        moves.goals = None;
        assert!(matches!(
            l.ingest(moves),
            super::super::learner::Ingest::Rejected(e) if e.to_string().contains("without goal decisions")
        ));
    }

    /// Mean -log pi(teacher) of the goal network over the decisions of
    /// `replays` that have a teacher, and how many have one.
    fn teacher_ce(l: &Learner, replays: &[Vec<Option<DecisionInput>>]) -> (f32, usize) {
        let inputs: Vec<&DecisionInput> = replays
            .iter()
            .flatten()
            .flatten()
            .filter(|d| d.teacher.is_some())
            .collect();
        let net = l.nets.policy.goal().unwrap();
        let x = GoalInputs::with_patches(
            inputs
                .iter()
                .map(|d| (&d.candidates[..], &d.agents[..], &d.patches[..])),
            net.patch_len(),
            &l.device,
        )
        .unwrap();
        let logp = candle_nn::ops::log_softmax(&net.forward(&x).unwrap(), 1).unwrap();
        let rows: Vec<Vec<f32>> = logp.to_vec2().unwrap();
        let sum: f32 = inputs
            .iter()
            .zip(&rows)
            .map(|(d, r)| -r[d.teacher.unwrap() as usize])
            .sum();
        (sum / inputs.len() as f32, inputs.len())
    }

    /// `ppo.imitation_alone_maps`: the standing imitation of a team of one
    /// follows the episode's map kind. On maze segments alone, a weight
    /// for mazes pulls the network to the teacher; a weight for offices is
    /// never applied, so the update is the one without any imitation, and
    /// the maze decisions are replayed without a teacher (none computed).
    #[test]
    fn the_standing_imitation_alone_follows_the_map_kind() {
        let mut base = small_alone();
        base.ppo.imitation = 0.0;
        base.ppo.imitation_alone = 0.0;
        base.ppo.imitation_alone_maps.clear();
        // `tour`'s teacher on both kinds (the weights are what is tested).
        base.ppo.imitation_teacher_maps.clear();
        base.ppo.kl_stop = 1e6;
        base.ppo.policy_epochs = 4;
        let mut mazes = base.clone();
        mazes.maps = vec![MapKind::Maze];
        let updated = |c: &TrainConfig| {
            c.validate().unwrap();
            let mut l = Learner::new(c.clone()).unwrap();
            let segs = rollout(&mazes, &l, 11);
            ingest_all(&mut l, segs);
            let replays = l.pending_goals.clone();
            l.update().unwrap().unwrap();
            (l, replays)
        };
        let mut on_mazes = base.clone();
        on_mazes
            .ppo
            .imitation_alone_maps
            .insert(MapKind::Maze, 10.0);
        let (l, replays) = updated(&on_mazes);
        let fresh = Learner::new(on_mazes.clone()).unwrap();
        let (before, n) = teacher_ce(&fresh, &replays);
        let (after, _) = teacher_ce(&l, &replays);
        assert!(n > 20, "{n} decisions with a teacher");
        assert!(after < 0.9 * before, "cross-entropy {before} -> {after}");

        let mut on_offices = base.clone();
        on_offices
            .ppo
            .imitation_alone_maps
            .insert(MapKind::Office, 10.0);
        let (l_off, off_replays) = updated(&on_offices);
        // No weight on mazes: their decisions get no teacher at all.
        assert!(
            off_replays
                .iter()
                .all(|r| teachers(r).iter().all(Option::is_none))
        );
        let (l_none, _) = updated(&base);
        assert_eq!(
            l_off.nets.policy_bytes().unwrap(),
            l_none.nets.policy_bytes().unwrap()
        );
    }

    /// `ppo.patch_lr`: the patch layers of `goals-patch` step at their own
    /// rate. With it equal to `policy_lr` the update is the one without it
    /// (byte for byte); at 100 x `policy_lr` the patch layers (zero at the
    /// start) move more than 10 x as far in one update, the rest of the
    /// network less than 3 x as far. A network without patch layers
    /// refuses it, naming the field.
    #[test]
    fn the_patch_rate_moves_the_patch_layers_alone() {
        use cmappo_common::preset::ModelPreset;
        let mut base = small_alone();
        base.model = ModelPreset::GoalsPatch;
        base.goals.patch = ModelPreset::GoalsPatch.goal_net().unwrap().patch;
        base.ppo.policy_lr = 1e-4;
        base.ppo.kl_stop = 1e6;
        base.ppo.imitation = 0.0;
        base.ppo.imitation_alone = 0.0;
        base.ppo.imitation_alone_maps.clear();
        let segs = {
            let l = Learner::new(base.clone()).unwrap();
            rollout(&base, &l, 7)
        };
        // The L2 norm of the change of the patch layers and of the rest.
        let moved = |c: &TrainConfig| {
            c.validate().unwrap();
            let mut l = Learner::new(c.clone()).unwrap();
            let before: Vec<(String, Vec<f32>)> = l
                .nets
                .vars("policy.")
                .into_iter()
                .map(|(n, v)| (n, v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()))
                .collect();
            ingest_all(&mut l, segs.clone());
            l.update().unwrap().unwrap();
            let (mut patch, mut rest) = (0f64, 0f64);
            for ((n, v), (_, b)) in l.nets.vars("policy.").into_iter().zip(&before) {
                let a: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                let d: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
                if cmappo_nn::goalnet::is_patch_var(&n) {
                    patch += d;
                } else {
                    rest += d;
                }
            }
            (l.nets.policy_bytes().unwrap(), patch.sqrt(), rest.sqrt())
        };
        let (bytes, patch, rest) = moved(&base);
        let mut same = base.clone();
        same.ppo.patch_lr = Some(base.ppo.policy_lr);
        assert_eq!(moved(&same).0, bytes);
        let mut fast = base.clone();
        fast.ppo.patch_lr = Some(100.0 * base.ppo.policy_lr);
        let (_, fast_patch, fast_rest) = moved(&fast);
        assert!(patch > 0.0 && rest > 0.0, "{patch} {rest}");
        assert!(
            fast_patch > 10.0 * patch,
            "patch layers {patch} -> {fast_patch}"
        );
        assert!(fast_rest < 3.0 * rest, "the rest {rest} -> {fast_rest}");

        let mut plain = small_alone();
        plain.ppo.patch_lr = Some(1e-3);
        let e = plain.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.patch_lr"), "{e}");
    }

    /// The imitation targets of replayed decisions, in order.
    fn teachers(r: &[Option<DecisionInput>]) -> Vec<Option<u32>> {
        r.iter()
            .map(|d| d.as_ref().and_then(|d| d.teacher))
            .collect()
    }

    /// `ppo.imitation_teacher_maps`: the teacher follows the segment's map
    /// kind. With `tour-alone` and `{"maze": "oracle-alone"}` the run's
    /// segments carry the true map, every lone maze decision's target is
    /// the one `replay_with_teacher` gives with the oracle's teacher (and
    /// not all of them `tour`'s), and an office's is `tour`'s. A kind the
    /// run does not play is refused, naming the field.
    #[test]
    fn the_teacher_follows_the_map_kind() {
        use cmappo_common::goals::{Teacher, replay_with_teacher};
        let mut c = small_alone();
        c.ppo.imitation_alone = 1.0;
        c.ppo.imitation_teacher = Teacher::TourAlone;
        c.ppo
            .imitation_teacher_maps
            .insert(MapKind::Maze, Teacher::OracleAlone);
        c.validate().unwrap();
        assert!(c.ppo.teacher_needs_true_map());
        let mut l = Learner::new(c.clone()).unwrap();
        let segs = rollout(&c, &l, 5);
        assert!(segs.iter().any(|s| s.map_kind == MapKind::Maze));
        assert!(segs.iter().any(|s| s.map_kind == MapKind::Office));
        ingest_all(&mut l, segs.clone());
        let (mut differ, mut maze) = (0, 0);
        for (seg, got) in segs.iter().zip(&l.pending_goals) {
            let want = |t| replay_with_teacher(seg, c.goals, c.env.scan_range, Some(t)).unwrap();
            let tour = teachers(&want(Teacher::TourAlone));
            if seg.map_kind == MapKind::Maze {
                let oracle = teachers(&want(Teacher::OracleAlone));
                assert_eq!(teachers(got), oracle);
                maze += oracle.len();
                differ += oracle.iter().zip(&tour).filter(|(a, b)| a != b).count();
            } else {
                assert_eq!(teachers(got), tour);
            }
        }
        assert!(
            maze > 10 && differ > 0,
            "{differ} of {maze} maze decisions differ"
        );
        let mut wrong = c.clone();
        wrong.maps = vec![MapKind::Office];
        let e = wrong.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.imitation_teacher_maps names maze"), "{e}");
    }

    /// `start`: a lone maze decision's target is the greedy choice of the
    /// network given by `set_start_policy` (here one of another seed, so
    /// not the learner's own), an office's `tour`'s; without that network
    /// a maze segment is refused, naming the teacher, and the config
    /// refuses the teacher without `init_from`.
    #[test]
    fn the_start_teacher_is_the_start_policys_greedy_choice() {
        use cmappo_common::goals::{Teacher, replay_with_teacher};
        use cmappo_nn::nets::GoalWeights;
        let mut c = small_alone();
        c.ppo.imitation_alone = 1.0;
        c.ppo.imitation_teacher = Teacher::TourAlone;
        c.ppo.imitation_teacher_maps = [(MapKind::Maze, Teacher::Start)].into();
        c.init_from = None;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("start") && e.contains("init_from"), "{e}");
        c.init_from = Some("unused-by-this-test".into());
        c.validate().unwrap();
        assert!(!c.ppo.reads_true_map());
        let mut l = Learner::new(c.clone()).unwrap();
        let segs = rollout(&c, &l, 7);
        let maze = segs.iter().find(|s| s.map_kind == MapKind::Maze).unwrap();
        match l.ingest(maze.clone()) {
            super::super::learner::Ingest::Rejected(e) => {
                assert!(e.to_string().contains("the start teacher"), "{e}")
            }
            other => panic!("{other:?}"),
        }
        let mut other = c.clone();
        other.seed = c.seed + 1;
        let start = Learner::new(other).unwrap();
        let start = GoalWeights::of(start.nets.policy.goal().unwrap()).unwrap();
        let own = GoalWeights::of(l.nets.policy.goal().unwrap()).unwrap();
        l.set_start_policy(start.clone());
        let before = l.pending_goals.len();
        ingest_all(&mut l, segs.clone());
        let greedy = |w: &GoalWeights, d: &DecisionInput| {
            let z = w.logits(&d.candidates, &d.patches, &d.agents).unwrap();
            let m = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            z.iter().position(|&x| x == m).unwrap() as u32
        };
        let (mut mazes, mut not_own) = (0, 0);
        for (seg, got) in segs.iter().zip(&l.pending_goals[before..]) {
            if seg.map_kind == MapKind::Maze {
                for d in got.iter().flatten() {
                    assert_eq!(d.teacher, Some(greedy(&start, d)));
                    mazes += 1;
                    not_own += usize::from(d.teacher != Some(greedy(&own, d)));
                }
            } else {
                let tour =
                    replay_with_teacher(seg, c.goals, c.env.scan_range, Some(Teacher::TourAlone))
                        .unwrap();
                assert_eq!(teachers(got), teachers(&tour));
            }
        }
        assert!(
            mazes > 10 && not_own > 0,
            "{not_own} of {mazes} maze decisions"
        );
    }

    /// `rollout-alone`: the segments carry the true map, and every lone
    /// decision has a target, the one `replay_with_teacher` gives with the
    /// rollout teacher, not always `tour`'s; without the true map the
    /// replay is refused, naming the teacher.
    #[test]
    fn the_rollout_teacher_reads_the_true_map_at_ingest() {
        use cmappo_common::goals::{Teacher, replay_with_teacher};
        let mut c = small_alone();
        c.ppo.imitation_alone = 1.0;
        c.ppo.imitation_teacher = Teacher::RolloutAlone;
        c.ppo.imitation_teacher_maps.clear();
        c.validate().unwrap();
        assert!(c.ppo.teacher_needs_true_map() && c.ppo.reads_true_map());
        let mut l = Learner::new(c.clone()).unwrap();
        let segs = rollout(&c, &l, 6);
        assert!(
            segs.iter()
                .all(|s| s.true_cells.len() == s.height * s.width)
        );
        ingest_all(&mut l, segs.clone());
        let (mut n, mut differ) = (0, 0);
        for (seg, got) in segs.iter().zip(&l.pending_goals) {
            let want = |t| replay_with_teacher(seg, c.goals, c.env.scan_range, Some(t)).unwrap();
            let rolled = teachers(&want(Teacher::RolloutAlone));
            assert_eq!(teachers(got), rolled);
            // A rollout always finds a cheapest candidate.
            assert!(got.iter().flatten().all(|d| d.teacher.is_some()));
            let tour = teachers(&want(Teacher::TourAlone));
            n += rolled.iter().flatten().count();
            differ += rolled.iter().zip(&tour).filter(|(a, b)| a != b).count();
        }
        assert!(n > 10 && differ > 0, "{differ} of {n} decisions differ");
        let mut stripped = segs[0].clone();
        stripped.true_cells.clear();
        let e = replay_with_teacher(
            &stripped,
            c.goals,
            c.env.scan_range,
            Some(Teacher::RolloutAlone),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("the rollout-alone teacher needs the true map"),
            "{e}"
        );
    }

    /// `rollout`: in teams of 2-3 the segments carry the true map and
    /// every team decision with two candidates or more carries its team
    /// rollouts (the team's AMD, so whole moves over the team size), its
    /// target the cheapest of them, and not always `assignment`'s; with
    /// `ppo.rollout_regret` the config is valid (it was refused for any
    /// teacher but `rollout-alone`).
    #[test]
    fn the_team_rollout_teacher_reads_the_true_map_at_ingest() {
        use cmappo_common::goals::{Teacher, replay_with_teacher};
        let mut c = small();
        c.agents_min = 2;
        c.agents_max = 3;
        c.ppo.imitation = 1.0;
        c.ppo.imitation_samples = 0;
        c.ppo.imitation_teacher = Teacher::Rollout;
        c.ppo.imitation_teacher_maps.clear();
        c.ppo.rollout_regret = true;
        c.validate().unwrap();
        assert!(c.ppo.teacher_needs_true_map());
        let mut l = Learner::new(c.clone()).unwrap();
        let segs = rollout(&c, &l, 7);
        assert!(segs.iter().all(|s| s.agents >= 2));
        ingest_all(&mut l, segs.clone());
        let (mut n, mut differ) = (0, 0);
        for (seg, got) in segs.iter().zip(&l.pending_goals) {
            let plain =
                replay_with_teacher(seg, c.goals, c.env.scan_range, Some(Teacher::Assignment))
                    .unwrap();
            for (d, a) in got.iter().zip(&plain) {
                let (Some(d), Some(a)) = (d, a) else {
                    continue;
                };
                let tried: Vec<(usize, f32)> = d
                    .rollout_moves
                    .iter()
                    .copied()
                    .enumerate()
                    .filter(|m| m.1.is_finite())
                    .collect();
                assert_eq!(d.rollout_moves.len(), d.candidate_count());
                assert!(!tried.is_empty());
                let least = tried.iter().map(|m| m.1).fold(f32::INFINITY, f32::min);
                let target = d.teacher.unwrap() as usize;
                assert_eq!(d.rollout_moves[target], least);
                for &(_, m) in &tried {
                    let whole = m * seg.agents as f32;
                    assert!(
                        (whole - whole.round()).abs() < 1e-3,
                        "{m} over {}",
                        seg.agents
                    );
                }
                if tried.len() >= 2 {
                    n += 1;
                    differ += usize::from(d.teacher != a.teacher);
                }
            }
        }
        assert!(
            n > 10 && differ > 0,
            "{differ} of {n} team decisions differ"
        );
    }

    /// Hand-worked: rollouts of 12, NaN (not tried) and 7 moves over 4
    /// slots: candidates 0 and 2 on, regrets (12 - 7) / 10 = 0.5 and 0;
    /// no rollouts: every slot on, no cost.
    #[test]
    fn the_rollout_regrets_are_the_moves_over_the_fewest() {
        let (m, c) = rollout_regrets(&[12.0, f32::NAN, 7.0], 4);
        assert_eq!(m, vec![1, 0, 1, 0]);
        assert_eq!(c, vec![0.5, 0.0, 0.0, 0.0]);
        let (m, c) = rollout_regrets(&[], 3);
        assert_eq!(m, vec![1, 1, 1]);
        assert_eq!(c, vec![0.0; 3]);
    }

    /// `ppo.rollout_regret`: with a large weight one update on real lone
    /// segments lowers the policy's expected regret over the candidates
    /// the rollouts tried (sum_a p(a) regret(a), p restricted to them,
    /// computed here from the network's logits), and the logged progress
    /// loss is still the cross-entropy against the cheapest. Without a
    /// rollout teacher the setting is refused, naming it.
    #[test]
    fn the_rollout_regret_lowers_the_expected_regret() {
        use cmappo_common::goals::Teacher;
        let mut c = small_alone();
        c.ppo.imitation_alone = 200.0;
        c.ppo.imitation_teacher = Teacher::RolloutAlone;
        c.ppo.imitation_teacher_maps.clear();
        c.ppo.rollout_regret = true;
        c.ppo.kl_stop = 1e6;
        c.ppo.policy_epochs = 8;
        c.ppo.policy_lr = 3e-3;
        c.validate().unwrap();
        let mut l = Learner::new(c.clone()).unwrap();
        let segs = rollout(&c, &l, 7);
        ingest_all(&mut l, segs);
        let replays = l.pending_goals.clone();
        let inputs: Vec<&DecisionInput> = replays
            .iter()
            .flatten()
            .flatten()
            .filter(|d| d.rollout_moves.iter().filter(|m| m.is_finite()).count() >= 2)
            .collect();
        let expected = |l: &Learner| -> (f32, usize) {
            let net = l.nets.policy.goal().unwrap();
            let x = GoalInputs::new(
                inputs.iter().map(|d| (&d.candidates[..], &d.agents[..])),
                &l.device,
            )
            .unwrap();
            let rows: Vec<Vec<f32>> = net.forward(&x).unwrap().to_vec2().unwrap();
            let mut sum = 0.0;
            for (d, logits) in inputs.iter().zip(&rows) {
                let (mask, cost) = rollout_regrets(&d.rollout_moves, logits.len());
                let top = logits
                    .iter()
                    .zip(&mask)
                    .filter(|(_, m)| **m == 1)
                    .map(|(x, _)| *x)
                    .fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f32> = logits
                    .iter()
                    .zip(&mask)
                    .map(|(x, m)| if *m == 1 { (x - top).exp() } else { 0.0 })
                    .collect();
                let z: f32 = e.iter().sum();
                sum += e.iter().zip(&cost).map(|(p, r)| p / z * r).sum::<f32>();
            }
            (sum / inputs.len().max(1) as f32, inputs.len())
        };
        let (before, n) = expected(&l);
        assert!(n > 10, "{n} decisions with two rollouts or more");
        let st = l.update().unwrap().unwrap();
        let (after, _) = expected(&l);
        assert!(after < 0.8 * before, "expected regret {before} -> {after}");
        assert!(st.progress_loss.is_finite(), "{st:?}");
        let mut wrong = small_alone();
        wrong.ppo.rollout_regret = true;
        let e = wrong.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.rollout_regret"), "{e}");
    }

    /// The warm start: with a large `ppo.imitation` (it outweighs the
    /// surrogate) one update on real segments lowers the cross-entropy
    /// against the assignment planner's goals, which the logged progress
    /// loss reports; off, no teacher is computed and the loss is NaN. The
    /// weight falls linearly to 0 over `imitation_samples`.
    #[test]
    fn the_imitation_warm_start_pulls_towards_the_assignment_planner() {
        let mut c = small();
        c.ppo.imitation = 10.0;
        c.ppo.kl_stop = 1e6;
        c.ppo.policy_epochs = 4;
        let mut l = Learner::new(c.clone()).unwrap();
        let segs = rollout(&c, &l, 9);
        ingest_all(&mut l, segs);
        let replays = l.pending_goals.clone();
        let (before, n) = teacher_ce(&l, &replays);
        assert!(n > 20, "{n} decisions with a teacher");
        let st = l.update().unwrap().unwrap();
        let (after, _) = teacher_ce(&l, &replays);
        assert!(after < 0.9 * before, "cross-entropy {before} -> {after}");
        assert!(st.progress_loss.is_finite(), "{st:?}");

        let mut plain = small();
        plain.ppo.imitation = 0.0;
        plain.ppo.imitation_alone = 0.0;
        plain.ppo.imitation_alone_maps.clear();
        let mut l = Learner::new(plain.clone()).unwrap();
        for s in rollout(&plain, &l, 9) {
            l.ingest(s);
        }
        assert!(
            l.pending_goals
                .iter()
                .flatten()
                .flatten()
                .all(|d| d.teacher.is_none())
        );
        assert!(l.update().unwrap().unwrap().progress_loss.is_nan());

        let mut sched = small();
        sched.ppo.imitation = 2.0;
        sched.ppo.imitation_samples = 1000;
        assert_eq!(imitation_weight(&sched, 0), 2.0);
        assert_eq!(imitation_weight(&sched, 250), 1.5);
        assert_eq!(imitation_weight(&sched, 1000), 0.0);
        assert_eq!(imitation_weight(&sched, 5000), 0.0);
        sched.ppo.imitation_samples = 0;
        assert_eq!(imitation_weight(&sched, 5000), 2.0);
        assert_eq!(imitation_weight(&plain, 0), 0.0);
        // A standing imitation for an agent alone: teams of one keep it
        // once the schedule is below it, larger teams follow the schedule.
        assert_eq!(decision_imitation(0.0, 0.5, 1), 0.5);
        assert_eq!(decision_imitation(2.0, 0.5, 1), 2.0);
        assert_eq!(decision_imitation(0.0, 0.5, 3), 0.0);
        assert_eq!(decision_imitation(1.5, 0.5, 2), 1.5);
    }
}
