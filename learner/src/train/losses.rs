//! The loss terms of PPO-KL (paper eq. 1), the value loss (eq. 2) and the
//! ICM losses, on Candle tensors.

use candle_core::{D, Result, Tensor};
use candle_nn::ops::log_softmax;

/// The policy objective's parts for one minibatch.
#[derive(Debug)]
pub struct PolicyTerms {
    /// -(ratio * A - beta * KL).mean() - c_ent * entropy.mean()
    pub loss: Tensor,
    /// Mean KL(pi_old || pi) over the minibatch.
    pub kl: Tensor,
    pub entropy: Tensor,
}

/// KL(p || q) per row for logits p and q of shape (B, 4).
pub fn categorical_kl(p_logits: &Tensor, q_logits: &Tensor) -> Result<Tensor> {
    let lp = log_softmax(p_logits, D::Minus1)?;
    let lq = log_softmax(q_logits, D::Minus1)?;
    (lp.exp()? * (lp - lq)?)?.sum(D::Minus1)
}

/// Entropy per row of logits (B, 4).
pub fn entropy(logits: &Tensor) -> Result<Tensor> {
    let l = log_softmax(logits, D::Minus1)?;
    (l.exp()? * l)?.sum(D::Minus1)?.neg()
}

/// The KL-penalty surrogate with entropy bonus; with `clip = Some(eps)` the
/// ratio term is PPO's clipped surrogate min(r A, clip(r, 1-eps, 1+eps) A).
pub fn policy_terms(
    logits: &Tensor,
    old_logits: &Tensor,
    actions: &Tensor,
    advantages: &Tensor,
    beta: f32,
    entropy_coef: f32,
    clip: Option<f32>,
) -> Result<PolicyTerms> {
    let logp = log_softmax(logits, D::Minus1)?;
    let old_logp = log_softmax(old_logits, D::Minus1)?;
    let idx = actions.unsqueeze(1)?;
    let logp_a = logp.gather(&idx, 1)?.squeeze(1)?;
    let old_a = old_logp.gather(&idx, 1)?.squeeze(1)?;
    let ratio = (logp_a - old_a)?.exp()?;
    let mut surrogate = (&ratio * advantages)?;
    if let Some(eps) = clip {
        let clipped = (ratio.clamp(1.0 - eps, 1.0 + eps)? * advantages)?;
        surrogate = surrogate.minimum(&clipped)?;
    }
    let kl = (old_logp.exp()? * (&old_logp - &logp)?)?.sum(D::Minus1)?;
    let ent = (logp.exp()? * &logp)?.sum(D::Minus1)?.neg()?;
    let objective = (surrogate - (&kl * beta as f64)?)?.mean_all()?;
    let ent_mean = ent.mean_all()?;
    let loss = (objective.neg()? - (&ent_mean * entropy_coef as f64)?)?;
    Ok(PolicyTerms {
        loss,
        kl: kl.mean_all()?,
        entropy: ent_mean,
    })
}

/// The auxiliary progress loss per minibatch: the mean over rows of
/// weight x -log sum_a mask_a pi(a), for logits and a 0/1 `mask` of shape
/// (B, 4) and `weight` (B,) (0 where no move is marked; such a row adds 0).
pub fn progress_loss(logits: &Tensor, mask: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let p = log_softmax(logits, D::Minus1)?.exp()?;
    let marked = (p * mask)?.sum(D::Minus1)?.clamp(1e-12, 1.0)?;
    (marked.log()?.neg()? * weight)?.mean_all()
}

/// Mean squared error of the value predictions (B, 1) to the returns (B,).
pub fn value_loss(pred: &Tensor, returns: &Tensor) -> Result<Tensor> {
    (pred.squeeze(1)? - returns)?.sqr()?.mean_all()
}

/// Per-sample forward-model error 0.5 * ||phi_hat - phi_next||^2 (B,).
pub fn forward_error(phi_hat: &Tensor, phi_next: &Tensor) -> Result<Tensor> {
    (phi_hat - phi_next)?.sqr()?.sum(D::Minus1)? * 0.5
}

/// The ICM intrinsic reward per sample: eta * 0.5 * ||phi_hat - phi_next||^2.
pub fn intrinsic_reward(phi_hat: &Tensor, phi_next: &Tensor, eta: f32) -> Result<Tensor> {
    forward_error(phi_hat, phi_next)? * eta as f64
}

/// Cross-entropy of the inverse model's logits (B, 4) for the actions (B,).
pub fn inverse_loss(logits: &Tensor, actions: &Tensor) -> Result<Tensor> {
    let logp = log_softmax(logits, D::Minus1)?;
    logp.gather(&actions.unsqueeze(1)?, 1)?
        .squeeze(1)?
        .mean_all()?
        .neg()
}

/// The adaptive KL penalty (paper Algorithm 1, lines 22-27): beta grows by
/// alpha when the KL overshoots 1.5 x the target, shrinks by alpha when it
/// undershoots target / 1.5, and stays within [min, max].
pub fn adapt_beta(beta: f32, kl: f32, target: f32, alpha: f32, min: f32, max: f32) -> f32 {
    let b = if kl > 1.5 * target {
        beta * alpha
    } else if kl < target / 1.5 {
        beta / alpha
    } else {
        beta
    };
    b.clamp(min, max)
}

/// The reward prediction of `ppo.reveal_loss`: the mean binary
/// cross-entropy of logits `u` (n,) against labels `y` (n,) in {0, 1},
/// softplus(u) - y u ([`cmappo_nn::nets::softplus`], the stable form).
pub fn reveal_loss(u: &Tensor, y: &Tensor) -> Result<Tensor> {
    (cmappo_nn::nets::softplus(u)? - (u * y)?)?.mean_all()
}

/// The reach prediction of `ppo.reach_loss`: the Huber loss (delta 1) of
/// `v + t`, the path value at the agent's cell `v` (n,) against minus the
/// steps `t` (n,) until the agent's scan next revealed a cell, weighted by
/// `w` (n,) (1 where a reveal followed within the segment, 0 where none
/// did), summed over the weights: `sum w huber(v + t) / max(sum w, 1)`.
pub fn reach_loss(v: &Tensor, t: &Tensor, w: &Tensor) -> Result<Tensor> {
    let e = (v + t)?.abs()?;
    let m = e.clamp(0f32, 1f32)?;
    let huber = (((&m * &m)? * 0.5)? + (e - &m)?)?;
    let total = w.sum_all()?.to_scalar::<f32>()?.max(1.0);
    (huber * w)?.sum_all()? / total as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor, Var};

    /// v = (-3, -0.5, -10), t = (5, 1, 2), w = (1, 1, 0): errors 2, 0.5
    /// (and 8, weighted 0); Huber 2 - 0.5 = 1.5 and 0.5 x 0.25 = 0.125;
    /// (1.5 + 0.125) / 2 = 0.8125 (by hand). All weights 0: 0.
    #[test]
    fn reach_loss_is_the_weighted_huber_loss() {
        let f = |v: &[f32]| Tensor::from_slice(v, v.len(), &Device::Cpu).unwrap();
        let (v, t) = (f(&[-3.0, -0.5, -10.0]), f(&[5.0, 1.0, 2.0]));
        let l = reach_loss(&v, &t, &f(&[1.0, 1.0, 0.0]))
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - 0.8125).abs() < 1e-6, "{l}");
        let l = reach_loss(&v, &t, &f(&[0.0, 0.0, 0.0]))
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(l, 0.0);
    }

    /// u = (0, 2), y = (1, 0): (ln 2 + ln(1 + e^2)) / 2 = (0.693147 +
    /// 2.126928) / 2 = 1.410038 (by hand).
    #[test]
    fn reveal_loss_is_the_binary_cross_entropy() {
        let u = Tensor::from_slice(&[0f32, 2.0], 2, &Device::Cpu).unwrap();
        let y = Tensor::from_slice(&[1f32, 0.0], 2, &Device::Cpu).unwrap();
        let l = reveal_loss(&u, &y).unwrap().to_scalar::<f32>().unwrap();
        assert!((l - 1.410_038).abs() < 1e-5, "{l}");
        // Large logits stay finite.
        let u = Tensor::from_slice(&[-200f32, 200.0], 2, &Device::Cpu).unwrap();
        let l = reveal_loss(&u, &y).unwrap().to_scalar::<f32>().unwrap();
        assert!((l - 200.0).abs() < 1e-3, "{l}");
    }

    fn t(v: &[f32], shape: (usize, usize)) -> Tensor {
        Tensor::from_slice(v, shape, &Device::Cpu).unwrap()
    }

    /// Golden value from a plain-Python computation with math.exp / log:
    /// logits [0.5, -1, 2, 0] with moves 0 and 3 marked give
    /// -log((e^0.5 + 1) / (e^0.5 + e^-1 + e^2 + 1)) = 1.36827260; a second
    /// row of weight 0 (nothing marked) adds 0 to the sum of the mean over 2.
    #[test]
    fn progress_loss_matches_the_reference() {
        let logits = t(&[0.5, -1.0, 2.0, 0.0, 1.0, 0.0, 0.0, -1.0], (2, 4));
        let mask = t(&[1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0], (2, 4));
        let weight = Tensor::from_slice(&[1.0f32, 0.0], 2, &Device::Cpu).unwrap();
        let l = progress_loss(&logits, &mask, &weight)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - 0.684_136_3).abs() < 1e-6, "{l}");
        // Its gradient is finite on the weight-0 row too, and pulls the
        // marked logits up.
        let v = Var::from_tensor(&logits).unwrap();
        let g = progress_loss(v.as_tensor(), &mask, &weight)
            .unwrap()
            .backward()
            .unwrap();
        let g = g
            .get(&v)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(g.iter().all(|x| x.is_finite()), "{g:?}");
        assert!(g[0] < 0.0 && g[3] < 0.0 && g[2] > 0.0, "{g:?}");
        assert!(g[4..].iter().all(|&x| x == 0.0), "{g:?}");
    }

    /// Golden values from a plain-Python computation with math.exp / log:
    /// p = [0.5, -1, 2, 0], q = [0, 0.3, 1, -0.5] (logits):
    /// KL(p || q) = 0.18507619, H(q) = 1.23907211.
    #[test]
    fn kl_and_entropy_match_the_reference() {
        let p = t(&[0.5, -1.0, 2.0, 0.0], (1, 4));
        let q = t(&[0.0, 0.3, 1.0, -0.5], (1, 4));
        let kl = categorical_kl(&p, &q).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((kl - 0.185_076_19).abs() < 1e-6, "{kl}");
        let h = entropy(&q).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((h - 1.239_072_1).abs() < 1e-6, "{h}");
        let zero = categorical_kl(&p, &p).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!(zero.abs() < 1e-7);
    }

    /// At pi = pi_old the ratio is 1 and the KL 0, so the loss is
    /// -(mean A) - c H; with q as both logits, A = [1, -0.5]:
    /// loss = -0.25 - 0.01 * 1.23907211.
    #[test]
    fn objective_value_at_the_old_policy() {
        let q = t(&[0.0, 0.3, 1.0, -0.5, 0.0, 0.3, 1.0, -0.5], (2, 4));
        let acts = Tensor::new(&[2u32, 0], &Device::Cpu).unwrap();
        let adv = Tensor::new(&[1.0f32, -0.5], &Device::Cpu).unwrap();
        let terms = policy_terms(&q, &q, &acts, &adv, 1.0, 0.01, None).unwrap();
        let loss = terms.loss.to_scalar::<f32>().unwrap();
        assert!((loss - (-0.25 - 0.012_390_72)).abs() < 1e-6, "{loss}");
        assert!(terms.kl.to_scalar::<f32>().unwrap().abs() < 1e-7);
    }

    /// A positive advantage pushes the taken action's logit up (the loss
    /// gradient on it is negative), a negative one pushes it down; the KL
    /// term pulls a moved policy back toward the old one.
    #[test]
    fn gradient_signs() {
        let old = t(&[0.0, 0.0, 0.0, 0.0], (1, 4));
        let acts = Tensor::new(&[1u32], &Device::Cpu).unwrap();
        for (a, sign) in [(1.0f32, -1.0f32), (-1.0, 1.0)] {
            let logits = Var::from_tensor(&old).unwrap();
            let adv = Tensor::new(&[a], &Device::Cpu).unwrap();
            let terms =
                policy_terms(logits.as_tensor(), &old, &acts, &adv, 0.0, 0.0, None).unwrap();
            let g = terms.loss.backward().unwrap();
            let grad = g.get(logits.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
            assert!(grad[0][1] * sign > 0.0, "advantage {a}: grad {grad:?}");
        }
        // Moved policy, zero advantage, beta 1: the gradient on the inflated
        // logit is positive (descending it shrinks the KL).
        let logits = Var::from_tensor(&t(&[0.0, 2.0, 0.0, 0.0], (1, 4))).unwrap();
        let adv = Tensor::new(&[0.0f32], &Device::Cpu).unwrap();
        let terms = policy_terms(logits.as_tensor(), &old, &acts, &adv, 1.0, 0.0, None).unwrap();
        let g = terms.loss.backward().unwrap();
        let grad = g.get(logits.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        assert!(grad[0][1] > 0.0, "{grad:?}");
    }

    #[test]
    fn clipping_caps_the_ratio() {
        // Old uniform, new strongly prefers action 0: ratio ~ 3.9 > 1.2.
        let old = t(&[0.0; 4], (1, 4));
        let new = t(&[2.0, 0.0, 0.0, 0.0], (1, 4));
        let acts = Tensor::new(&[0u32], &Device::Cpu).unwrap();
        let adv = Tensor::new(&[1.0f32], &Device::Cpu).unwrap();
        let clipped = policy_terms(&new, &old, &acts, &adv, 0.0, 0.0, Some(0.2)).unwrap();
        assert!((clipped.loss.to_scalar::<f32>().unwrap() + 1.2).abs() < 1e-6);
    }

    #[test]
    fn beta_rule() {
        // target 0.01: above 0.015 doubles, below 0.00667 halves, else stays.
        assert_eq!(adapt_beta(1.0, 0.02, 0.01, 2.0, 1e-4, 1e3), 2.0);
        assert_eq!(adapt_beta(1.0, 0.005, 0.01, 2.0, 1e-4, 1e3), 0.5);
        assert_eq!(adapt_beta(1.0, 0.01, 0.01, 2.0, 1e-4, 1e3), 1.0);
        assert_eq!(
            adapt_beta(1.0, 0.015, 0.01, 2.0, 1e-4, 1e3),
            1.0,
            "the thresholds are strict"
        );
        assert_eq!(adapt_beta(800.0, 1.0, 0.01, 2.0, 1e-4, 1e3), 1e3);
    }

    /// 0.5 * ||phi_hat - phi||^2 per row, and the inverse cross-entropy:
    /// uniform logits give ln 4 = 1.3862944.
    #[test]
    fn icm_losses() {
        let a = t(&[1.0, 2.0, 0.0, 0.0], (2, 2));
        let b = t(&[0.0, 0.0, 0.0, 3.0], (2, 2));
        let e = forward_error(&a, &b).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(e, vec![2.5, 4.5]);
        let l = inverse_loss(
            &t(&[0.0; 8], (2, 4)),
            &Tensor::new(&[1u32, 3], &Device::Cpu).unwrap(),
        )
        .unwrap();
        assert!((l.to_scalar::<f32>().unwrap() - 4f32.ln()).abs() < 1e-6);
    }
}
