//! The three training phases of one update, on a shared [`Batch`]: the
//! policy on the KL-penalty objective (early stop on KL), the value on the
//! returns, and the ICM; each a sequence of shuffled minibatch epochs.

use candle_core::{Device, Module, Tensor};
use cmappo_common::env::Action;
use cmappo_common::preset::ModelPreset;
use cmappo_common::trajectory::Segment;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::adam::Adam;
use super::learner::{LearnerError, Row, encode_rows};
use super::losses::{
    forward_error, inverse_loss, policy_terms, progress_loss, reach_loss, reveal_loss, value_loss,
};
use super::shaping::FrontierDists;
use crate::config::TrainConfig;

/// Everything the three training phases read, shared between threads.
pub(super) struct Batch<'a> {
    pub(super) preset: ModelPreset,
    pub(super) height: usize,
    pub(super) width: usize,
    pub(super) device: &'a Device,
    pub(super) segs: &'a [Segment],
    pub(super) frontier: Option<&'a FrontierDists>,
    pub(super) cur: &'a [Row],
    pub(super) next: &'a [Row],
    pub(super) actions: &'a [u32],
    pub(super) actions_t: &'a Tensor,
    pub(super) old_logits: &'a Tensor,
    pub(super) advantages: &'a Tensor,
    pub(super) returns: &'a Tensor,
    /// Mask (n, 4) and weight (n,) of the progress loss, when it is on.
    pub(super) progress: Option<&'a (Tensor, Tensor)>,
    /// Entered cell (n,) and reveal label (n,) of the reward prediction,
    /// when it is on.
    pub(super) reveal: Option<&'a (Vec<u32>, Tensor)>,
    /// Steps to the next reveal (n,) and their weights (n,) of the reach
    /// prediction, when it is on.
    pub(super) reach: Option<&'a (Tensor, Tensor)>,
    pub(super) minibatch: usize,
}

impl Batch<'_> {
    pub(super) fn len(&self) -> usize {
        self.cur.len()
    }

    /// The network input of `rows`, built straight from the compact form.
    fn encode(&self, rows: &[Row], buf: &mut Vec<f32>) -> Result<Tensor, LearnerError> {
        encode_rows(
            self.preset,
            (self.height, self.width),
            self.segs,
            self.frontier,
            rows,
            buf,
            self.device,
        )
    }

    fn index(&self, chunk: &[usize]) -> candle_core::Result<Tensor> {
        Tensor::from_iter(chunk.iter().map(|&i| i as u32), self.device)
    }

    fn rows(rows: &[Row], chunk: &[usize]) -> Vec<Row> {
        chunk.iter().map(|&i| rows[i]).collect()
    }
}

/// Shuffled minibatches of the indices 0..n, one list per epoch.
fn shuffled(n: usize, minibatch: usize, epochs: usize, seed: u64) -> Vec<Vec<Vec<usize>>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut order: Vec<usize> = (0..n).collect();
    (0..epochs)
        .map(|_| {
            order.shuffle(&mut rng);
            order
                .chunks(minibatch.max(1))
                .map(<[usize]>::to_vec)
                .collect()
        })
        .collect()
}

/// What the minibatch-epoch loop of a phase gives back: the mean over the
/// optimizer steps taken of each of the phase's `N` logged values.
pub(super) struct EpochsOut<const N: usize> {
    pub(super) means: [f32; N],
    pub(super) steps: usize,
    pub(super) skipped: u64,
    pub(super) early_stopped: bool,
}

/// The loop every phase shares: `epochs` shuffled passes over the batch in
/// minibatches (fixed by `seed`); `step` gives a minibatch's loss and the
/// values to log, or `None` to stop the phase early. A loss that is not
/// finite, or an optimizer step that skips (a non-finite gradient), is
/// counted and left out of the means; nothing of it reaches the weights.
pub(super) fn minibatch_epochs<const N: usize>(
    b: &Batch<'_>,
    epochs: usize,
    seed: u64,
    opt: &mut Adam,
    max_grad_norm: f32,
    step: impl FnMut(&[usize]) -> Result<Option<(Tensor, [f32; N])>, LearnerError>,
) -> Result<EpochsOut<N>, LearnerError> {
    epochs_over(
        (b.len(), b.minibatch),
        epochs,
        seed,
        opt,
        max_grad_norm,
        step,
    )
}

/// [`minibatch_epochs`] over `n` samples in minibatches of `minibatch`.
pub(super) fn epochs_over<const N: usize>(
    (n, minibatch): (usize, usize),
    epochs: usize,
    seed: u64,
    opt: &mut Adam,
    max_grad_norm: f32,
    mut step: impl FnMut(&[usize]) -> Result<Option<(Tensor, [f32; N])>, LearnerError>,
) -> Result<EpochsOut<N>, LearnerError> {
    let mut sums = [0.0f32; N];
    let (mut steps, mut skipped, mut early_stopped) = (0usize, 0u64, false);
    'epochs: for epoch in shuffled(n, minibatch, epochs, seed) {
        for chunk in epoch {
            let Some((loss, logged)) = step(&chunk)? else {
                early_stopped = true;
                break 'epochs;
            };
            let l = loss.to_scalar::<f32>()?;
            if !l.is_finite() || opt.step(&loss.backward()?, max_grad_norm)?.skipped {
                skipped += 1;
                continue;
            }
            for (s, v) in sums.iter_mut().zip(logged) {
                *s += v;
            }
            steps += 1;
        }
    }
    let means = sums.map(|s| {
        if steps > 0 {
            s / steps as f32
        } else {
            f32::NAN
        }
    });
    Ok(EpochsOut {
        means,
        steps,
        skipped,
        early_stopped,
    })
}

pub(super) struct PolicyOut {
    pub(super) loss: f32,
    pub(super) entropy: f32,
    pub(super) progress: f32,
    pub(super) reveal: f32,
    pub(super) reach: f32,
    pub(super) kl: f32,
    pub(super) steps: usize,
    pub(super) early_stopped: bool,
    pub(super) skipped: u64,
}

/// E_pi epochs of minibatch Adam on the KL-penalty objective, stopping when a
/// minibatch's KL exceeds kl_stop x kl_target; then the batch's mean
/// KL(pi_old || pi_new) for the beta rule.
pub(super) fn policy_phase(
    b: &Batch<'_>,
    net: &cmappo_nn::nets::PolicyNet,
    opt: &mut Adam,
    beta: f32,
    cfg: &TrainConfig,
    seed: u64,
) -> Result<PolicyOut, LearnerError> {
    let mut buf = Vec::new();
    let p = &cfg.ppo;
    let out = minibatch_epochs(b, p.policy_epochs, seed, opt, p.max_grad_norm, |chunk| {
        let idx = b.index(chunk)?;
        let x = b.encode(&Batch::rows(b.cur, chunk), &mut buf)?;
        let (logits, path_value) = match (b.reach, net) {
            (Some(_), cmappo_nn::nets::PolicyNet::Path(pn)) => {
                let (l, v) = pn.forward_with_value(&x)?;
                (l, Some(v))
            }
            _ => (net.forward(&x)?, None),
        };
        let mut terms = policy_terms(
            &logits,
            &b.old_logits.index_select(&idx, 0)?,
            &b.actions_t.index_select(&idx, 0)?,
            &b.advantages.index_select(&idx, 0)?,
            beta,
            p.entropy,
            p.clip,
        )?;
        let progress = match b.progress {
            Some((mask, weight)) => {
                let l = progress_loss(
                    &logits,
                    &mask.index_select(&idx, 0)?,
                    &weight.index_select(&idx, 0)?,
                )?;
                terms.loss = (&terms.loss + (&l * p.progress_loss as f64)?)?;
                Some(l.to_scalar::<f32>()?)
            }
            None => None,
        };
        let reveal = match (b.reveal, net) {
            (Some((cells, labels)), cmappo_nn::nets::PolicyNet::Path(pn)) => {
                let hw = (b.height * b.width) as u32;
                let at: Vec<u32> = chunk
                    .iter()
                    .enumerate()
                    .map(|(j, &i)| j as u32 * hw + cells[i])
                    .collect();
                let at = Tensor::from_vec(at, chunk.len(), b.device)?;
                let u = pn.goal_logits(&x)?.flatten_all()?.index_select(&at, 0)?;
                let l = reveal_loss(&u, &labels.index_select(&idx, 0)?)?;
                terms.loss = (&terms.loss + (&l * p.reveal_loss as f64)?)?;
                Some(l.to_scalar::<f32>()?)
            }
            _ => None,
        };
        let reach = match (b.reach, path_value) {
            (Some((steps, weights)), Some(v)) => {
                let l = reach_loss(
                    &v,
                    &steps.index_select(&idx, 0)?,
                    &weights.index_select(&idx, 0)?,
                )?;
                terms.loss = (&terms.loss + (&l * p.reach_loss as f64)?)?;
                Some(l.to_scalar::<f32>()?)
            }
            _ => None,
        };
        if terms.kl.to_scalar::<f32>()? > p.kl_stop * p.kl_target {
            return Ok(None);
        }
        // Logged: the surrogate without the auxiliary terms, the entropy,
        // the progress loss, the reward and the reach predictions (NaN
        // when off).
        let loss = terms.loss.to_scalar::<f32>()?;
        let logged = [
            loss - progress.map_or(0.0, |v| p.progress_loss * v)
                - reveal.map_or(0.0, |v| p.reveal_loss * v)
                - reach.map_or(0.0, |v| p.reach_loss * v),
            terms.entropy.to_scalar::<f32>()?,
            progress.unwrap_or(f32::NAN),
            reveal.unwrap_or(f32::NAN),
            reach.unwrap_or(f32::NAN),
        ];
        Ok(Some((terms.loss, logged)))
    })?;
    let mut kl_sum = 0.0f64;
    for (ci, rows) in b.cur.chunks(512).enumerate() {
        let x = b.encode(rows, &mut buf)?;
        let old = b.old_logits.narrow(0, ci * 512, rows.len())?;
        let kl = super::losses::categorical_kl(&old, &net.forward(&x)?)?;
        kl_sum += kl.sum_all()?.to_scalar::<f32>()? as f64;
    }
    let [loss, entropy, progress, reveal, reach] = out.means;
    Ok(PolicyOut {
        loss,
        entropy,
        progress,
        reveal,
        reach,
        kl: (kl_sum / b.len().max(1) as f64) as f32,
        steps: out.steps,
        early_stopped: out.early_stopped,
        skipped: out.skipped,
    })
}

pub(super) struct ValueOut {
    pub(super) loss: f32,
    pub(super) skipped: u64,
}

/// E_V epochs of minibatch Adam on the squared error to the returns.
pub(super) fn value_phase(
    b: &Batch<'_>,
    net: &cmappo_nn::nets::ValueNet,
    opt: &mut Adam,
    cfg: &TrainConfig,
    seed: u64,
) -> Result<ValueOut, LearnerError> {
    let mut buf = Vec::new();
    let p = &cfg.ppo;
    let out = minibatch_epochs(b, p.value_epochs, seed, opt, p.max_grad_norm, |chunk| {
        let idx = b.index(chunk)?;
        let x = b.encode(&Batch::rows(b.cur, chunk), &mut buf)?;
        let loss = value_loss(&net.forward(&x)?, &b.returns.index_select(&idx, 0)?)?;
        let l = loss.to_scalar::<f32>()?;
        Ok(Some((loss, [l])))
    })?;
    Ok(ValueOut {
        loss: out.means[0],
        skipped: out.skipped,
    })
}

pub(super) struct IcmOut {
    pub(super) inverse: f32,
    pub(super) forward: f32,
    pub(super) skipped: u64,
}

/// The ICM update: (1 - beta_icm) L_I + beta_icm L_F over minibatches.
pub(super) fn icm_phase(
    b: &Batch<'_>,
    icm: &cmappo_nn::nets::Icm,
    opt: &mut Adam,
    cfg: &TrainConfig,
    seed: u64,
) -> Result<IcmOut, LearnerError> {
    let (mut buf_a, mut buf_b) = (Vec::new(), Vec::new());
    let w = cfg.icm.beta_icm as f64;
    let out = minibatch_epochs(
        b,
        cfg.icm.epochs,
        seed,
        opt,
        cfg.ppo.max_grad_norm,
        |chunk| {
            let a: Vec<u32> = chunk.iter().map(|&i| b.actions[i]).collect();
            let pa = icm
                .encoder
                .forward(&b.encode(&Batch::rows(b.cur, chunk), &mut buf_a)?)?;
            let pb = icm
                .encoder
                .forward(&b.encode(&Batch::rows(b.next, chunk), &mut buf_b)?)?;
            let at = Tensor::from_slice(&a, a.len(), b.device)?;
            let inv = inverse_loss(&icm.inverse(&pa, &pb)?, &at)?;
            let fwd = forward_error(&icm.forward_model(&pa, &one_hot(&a, b.device)?)?, &pb)?
                .mean_all()?;
            let loss = ((&inv * (1.0 - w))? + (&fwd * w)?)?;
            let logged = [inv.to_scalar::<f32>()?, fwd.to_scalar::<f32>()?];
            Ok(Some((loss, logged)))
        },
    )?;
    let [inverse, forward] = out.means;
    Ok(IcmOut {
        inverse,
        forward,
        skipped: out.skipped,
    })
}

pub(super) fn one_hot(actions: &[u32], device: &Device) -> candle_core::Result<Tensor> {
    let mut v = vec![0f32; actions.len() * Action::COUNT];
    for (i, &a) in actions.iter().enumerate() {
        v[i * Action::COUNT + (a as usize % Action::COUNT)] = 1.0;
    }
    Tensor::from_vec(v, (actions.len(), Action::COUNT), device)
}
