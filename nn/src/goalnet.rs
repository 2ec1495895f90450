//! The goal-level policy network ([`ModelPreset::Goals`], DESIGN.md section
//! 10): a pointer over an agent's candidate goals from a Transformer
//! encoder that attends across the candidates and the team's agents.
//!
//! Tokens: every candidate ([`GOAL_FEATURES`] features) and every agent
//! ([`AGENT_FEATURES`], the deciding agent first), each kind embedded by its
//! own dense layer with a ReLU; then `layers` pre-norm blocks (multi-head
//! self-attention over all tokens, a ReLU feed-forward, residuals); a final
//! norm; and a two-layer scorer on each candidate token, whose outputs are
//! the logits. Any number of candidates and agents: a batch is padded to
//! its largest decision, padding is masked out of the attention's keys and
//! its logits are [`GOAL_PAD_LOGIT`]. Dense layers, the norms and the
//! attention are the crate's fused ops ([`dense`], [`crate::ops::attn`]).
//!
//! `goals-patch` ([`GoalNetSpec::patch`]): a candidate's embedding also
//! takes its patch (the team map around its anchor,
//! [`cmappo_common::goals::Candidates::patches`]) through a dense layer
//! without bias, added before the ReLU. That layer starts at zero, so a
//! fresh or warm-started (`goals-alone`) network scores as it would
//! without the patch until training moves it.

use candle_core::{Device, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder, linear};
use cmappo_common::goals::{AGENT_FEATURES, GOAL_FEATURES, patch_len};
use cmappo_common::preset::{GoalNetSpec, ModelPreset};

use crate::ops::attn::{Attention, attention, axpy, layer_norm, layer_norm_rows};
use crate::ops::dense::dense;

/// The logit of a padding candidate: exp of it is 0 in f32, so it takes no
/// probability, no KL and no entropy.
pub const GOAL_PAD_LOGIT: f32 = -1e9;

/// Whether a decision with `agents` agent tokens is scored by the network
/// for a team of one ([`GoalNet::alone`]) where there is one: the agent has
/// no team-mates. The ONNX graph (`learner/src/onnx_goals.rs`) applies the
/// same rule to the count of real agent tokens.
pub fn decides_alone(agents: usize) -> bool {
    agents == 1
}

/// Layer norm over the last dimension with a learned scale and shift. Named
/// `norm*` so that [`crate::nets::Networks`] initializes it to (1, 0).
#[derive(Debug, Clone)]
pub struct Norm {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl Norm {
    fn new(d: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(d, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(d, "bias", Init::Const(0.0))?,
        })
    }

    /// (n, d) -> (n, d), one fused op ([`crate::ops::attn::layer_norm`]).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm(x, &self.weight, &self.bias)
    }
}

/// One pre-norm Transformer block.
#[derive(Debug, Clone)]
pub struct Block {
    pub norm1: Norm,
    pub qkv: Linear,
    pub out: Linear,
    pub norm2: Norm,
    pub ff1: Linear,
    pub ff2: Linear,
}

fn lin(x: &Tensor, l: &Linear, relu: bool) -> Result<Tensor> {
    dense(x, l.weight(), l.bias(), relu)
}

/// A batch of decisions as network input: candidates (B, C, GOAL_FEATURES)
/// and agents (B, A, AGENT_FEATURES), padded, with their masks as additive
/// biases (0 for a real token, [`GOAL_PAD_LOGIT`] for padding), and the
/// candidates' patches (B, C, P) where the network takes them.
#[derive(Debug, Clone)]
pub struct GoalInputs {
    pub cands: Tensor,
    /// (B, C, P), P = [`patch_len`] of the network's patch radius; `None`
    /// for a network without patches.
    pub patches: Option<Tensor>,
    pub cand_bias: Tensor,
    pub agents: Tensor,
    pub agent_bias: Tensor,
    /// Real candidates per decision.
    pub counts: Vec<usize>,
    /// Real agents per decision (1: the agent has no team-mates).
    pub agent_counts: Vec<usize>,
}

impl GoalInputs {
    /// Pads `decisions` (each: candidate features, `GOAL_FEATURES` per
    /// candidate, at least one; agent features, `AGENT_FEATURES` per agent,
    /// at least one) to the batch's largest.
    pub fn new<'a>(
        decisions: impl IntoIterator<Item = (&'a [f32], &'a [f32])>,
        device: &Device,
    ) -> Result<Self> {
        Self::with_patches(
            decisions.into_iter().map(|(c, a)| (c, a, &[][..])),
            0,
            device,
        )
    }

    /// As [`GoalInputs::new`], each decision with its candidates' patches
    /// (`plen` features per candidate, [`patch_len`]); `plen` 0: none, and
    /// the patches given are ignored.
    pub fn with_patches<'a>(
        decisions: impl IntoIterator<Item = (&'a [f32], &'a [f32], &'a [f32])>,
        plen: usize,
        device: &Device,
    ) -> Result<Self> {
        let decisions: Vec<(&[f32], &[f32], &[f32])> = decisions.into_iter().collect();
        let b = decisions.len();
        let c = decisions
            .iter()
            .map(|d| d.0.len() / GOAL_FEATURES)
            .max()
            .unwrap_or(1)
            .max(1);
        let a = decisions
            .iter()
            .map(|d| d.1.len() / AGENT_FEATURES)
            .max()
            .unwrap_or(1)
            .max(1);
        let mut cands = vec![0f32; b * c * GOAL_FEATURES];
        let mut cand_bias = vec![GOAL_PAD_LOGIT; b * c];
        let mut agents = vec![0f32; b * a * AGENT_FEATURES];
        let mut agent_bias = vec![GOAL_PAD_LOGIT; b * a];
        let mut patches = vec![0f32; b * c * plen];
        let mut counts = Vec::with_capacity(b);
        let mut agent_counts = Vec::with_capacity(b);
        for (i, (cf, af, pf)) in decisions.iter().enumerate() {
            let (nc, na) = (cf.len() / GOAL_FEATURES, af.len() / AGENT_FEATURES);
            if nc == 0 || na == 0 {
                candle_core::bail!("goal decision {i} has {nc} candidates and {na} agents");
            }
            if plen > 0 {
                if pf.len() != nc * plen {
                    candle_core::bail!(
                        "goal decision {i} has {} patch features for {nc} candidates, expected {plen} each",
                        pf.len()
                    );
                }
                patches[i * c * plen..(i * c + nc) * plen].copy_from_slice(pf);
            }
            let at = i * c * GOAL_FEATURES;
            cands[at..at + nc * GOAL_FEATURES].copy_from_slice(&cf[..nc * GOAL_FEATURES]);
            cand_bias[i * c..i * c + nc].fill(0.0);
            let at = i * a * AGENT_FEATURES;
            agents[at..at + na * AGENT_FEATURES].copy_from_slice(&af[..na * AGENT_FEATURES]);
            agent_bias[i * a..i * a + na].fill(0.0);
            counts.push(nc);
            agent_counts.push(na);
        }
        let patches = if plen > 0 {
            Some(Tensor::from_vec(patches, (b, c, plen), device)?)
        } else {
            None
        };
        Ok(Self {
            cands: Tensor::from_vec(cands, (b, c, GOAL_FEATURES), device)?,
            patches,
            cand_bias: Tensor::from_vec(cand_bias, (b, c), device)?,
            agents: Tensor::from_vec(agents, (b, a, AGENT_FEATURES), device)?,
            agent_bias: Tensor::from_vec(agent_bias, (b, a), device)?,
            counts,
            agent_counts,
        })
    }

    /// The decisions `rows` of this batch, in that order, with this batch's
    /// padding (which changes no logit of a real candidate).
    pub fn select(&self, rows: &[usize]) -> Result<Self> {
        let idx: Vec<u32> = rows.iter().map(|&r| r as u32).collect();
        let idx = Tensor::new(idx.as_slice(), self.cands.device())?;
        Ok(Self {
            cands: self.cands.index_select(&idx, 0)?,
            patches: self
                .patches
                .as_ref()
                .map(|p| p.index_select(&idx, 0))
                .transpose()?,
            cand_bias: self.cand_bias.index_select(&idx, 0)?,
            agents: self.agents.index_select(&idx, 0)?,
            agent_bias: self.agent_bias.index_select(&idx, 0)?,
            counts: rows.iter().map(|&r| self.counts[r]).collect(),
            agent_counts: rows.iter().map(|&r| self.agent_counts[r]).collect(),
        })
    }

    /// Decisions in the batch.
    pub fn len(&self) -> usize {
        self.counts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.counts.is_empty()
    }

    /// Candidate slots per decision (the padded count).
    pub fn width(&self) -> usize {
        self.cand_bias.dims().get(1).copied().unwrap_or(0)
    }

    /// Pads `logits` (one list per decision, as many as its candidates) to
    /// this batch's (B, C) with [`GOAL_PAD_LOGIT`].
    pub fn pad_logits(&self, logits: &[&[f32]], device: &Device) -> Result<Tensor> {
        let c = self.width();
        let mut out = vec![GOAL_PAD_LOGIT; logits.len() * c];
        for (i, l) in logits.iter().enumerate() {
            let n = l.len().min(c);
            out[i * c..i * c + n].copy_from_slice(&l[..n]);
        }
        Tensor::from_vec(out, (logits.len(), c), device)
    }
}

/// The name of the patch layer under a goal network's prefix
/// (`GoalNet::cand_patch`).
pub const PATCH_LAYER: &str = "cand_patch";

/// Whether the variable `name` (a full path such as
/// `policy.alone.cand_patch.weight`) belongs to a patch layer: the layers
/// that start at zero, that a `goals-alone` -> `goals-patch` warm start
/// leaves at their start and that `ppo.patch_lr` scales. Every caller
/// asks here, so a rename of the layer cannot leave one behind.
pub fn is_patch_var(name: &str) -> bool {
    name.split('.').any(|part| part == PATCH_LAYER)
}

/// The pointer network of the `goals` preset.
#[derive(Debug, Clone)]
pub struct GoalNet {
    pub spec: GoalNetSpec,
    pub cand: Linear,
    /// With [`GoalNetSpec::patch`]: the candidates' patches into their
    /// embedding (no bias, zero at the start).
    pub cand_patch: Option<Linear>,
    pub agent: Linear,
    pub blocks: Vec<Block>,
    pub norm: Norm,
    pub score1: Linear,
    pub score2: Linear,
    /// With [`GoalNetSpec::alone`]: the network (tensors `alone.*`) that
    /// scores the decisions of an agent without team-mates.
    pub alone: Option<Box<GoalNet>>,
}

impl GoalNet {
    pub fn new(preset: ModelPreset, vb: VarBuilder) -> Result<Self> {
        let Some(spec) = preset.goal_net() else {
            candle_core::bail!("the {preset} preset has no goal network");
        };
        Self::of_spec(spec, vb)
    }

    fn of_spec(spec: GoalNetSpec, vb: VarBuilder) -> Result<Self> {
        let d = spec.width;
        if spec.heads == 0 || !d.is_multiple_of(spec.heads) {
            candle_core::bail!(
                "goal network width {d} is not a multiple of {} heads",
                spec.heads
            );
        }
        let mut blocks = Vec::with_capacity(spec.layers);
        for i in 0..spec.layers {
            let vb = vb.pp(format!("b{i}"));
            blocks.push(Block {
                norm1: Norm::new(d, vb.pp("norm1"))?,
                qkv: linear(d, 3 * d, vb.pp("qkv"))?,
                out: linear(d, d, vb.pp("out"))?,
                norm2: Norm::new(d, vb.pp("norm2"))?,
                ff1: linear(d, spec.ffn, vb.pp("ff1"))?,
                ff2: linear(spec.ffn, d, vb.pp("ff2"))?,
            });
        }
        let alone = if spec.alone {
            let one = GoalNetSpec {
                alone: false,
                ..spec
            };
            Some(Box::new(Self::of_spec(one, vb.pp("alone"))?))
        } else {
            None
        };
        let plen = patch_len(spec.patch);
        let cand_patch = if plen > 0 {
            let w = vb
                .pp(PATCH_LAYER)
                .get_with_hints((d, plen), "weight", Init::Const(0.0))?;
            Some(Linear::new(w, None))
        } else {
            None
        };
        Ok(Self {
            spec,
            cand: linear(GOAL_FEATURES, d, vb.pp("cand"))?,
            cand_patch,
            agent: linear(AGENT_FEATURES, d, vb.pp("agent"))?,
            blocks,
            norm: Norm::new(d, vb.pp("norm"))?,
            score1: linear(d, d, vb.pp("score1"))?,
            score2: linear(d, 1, vb.pp("score2"))?,
            alone,
        })
    }

    /// Patch features per candidate that this network takes (0: none).
    pub fn patch_len(&self) -> usize {
        patch_len(self.spec.patch)
    }

    /// Logits (B, C): padding candidates at [`GOAL_PAD_LOGIT`]. With a
    /// network for a team of one, the decisions with one agent token are
    /// scored by it and the others by this one (each on its own rows, put
    /// back in the batch's order).
    pub fn forward(&self, x: &GoalInputs) -> Result<Tensor> {
        let Some(alone) = &self.alone else {
            return self.forward_one(x);
        };
        let (solo, team): (Vec<usize>, Vec<usize>) =
            (0..x.len()).partition(|&i| decides_alone(x.agent_counts[i]));
        if team.is_empty() {
            return alone.forward_one(x);
        }
        if solo.is_empty() {
            return self.forward_one(x);
        }
        let ls = alone.forward_one(&x.select(&solo)?)?;
        let lt = self.forward_one(&x.select(&team)?)?;
        // Row r of the concatenation is solo[r], then team[r - solo.len()].
        let mut back = vec![0u32; x.len()];
        for (r, &i) in solo.iter().chain(&team).enumerate() {
            back[i] = r as u32;
        }
        let back = Tensor::new(back.as_slice(), x.cands.device())?;
        Tensor::cat(&[ls, lt], 0)?.index_select(&back, 0)
    }

    /// The logits of this network alone, whatever the team sizes.
    fn forward_one(&self, x: &GoalInputs) -> Result<Tensor> {
        let (b, c, _) = x.cands.dims3()?;
        let a = x.agents.dim(1)?;
        let (t, d, heads) = (c + a, self.spec.width, self.spec.heads);
        let cands = x.cands.reshape((b * c, GOAL_FEATURES))?;
        let ec = match &self.cand_patch {
            None => lin(&cands, &self.cand, true)?,
            Some(wp) => {
                let plen = self.patch_len();
                let Some(p) = x.patches.as_ref().filter(|p| p.dim(2).ok() == Some(plen)) else {
                    candle_core::bail!(
                        "the goal network embeds candidate patches of {plen} features (goals.patch = {}); the decisions carry none of that size",
                        self.spec.patch
                    );
                };
                let own = lin(&cands, &self.cand, false)?;
                let seen = dense(&p.reshape((b * c, plen))?, wp.weight(), None, false)?;
                (own + seen)?.relu()?
            }
        };
        let ea = lin(
            &x.agents.reshape((b * a, AGENT_FEATURES))?,
            &self.agent,
            true,
        )?;
        let mut h = Tensor::cat(&[ec.reshape((b, c, d))?, ea.reshape((b, a, d))?], 1)?
            .reshape((b * t, d))?;
        // Keys that are padding get the pad bias before the softmax.
        let key_bias = Tensor::cat(&[&x.cand_bias, &x.agent_bias], 1)?;
        for blk in &self.blocks {
            let qkv = lin(&blk.norm1.forward(&h)?, &blk.qkv, false)?;
            let att = attention(&qkv, &key_bias, heads)?;
            h = (h + lin(&att, &blk.out, false)?)?;
            let ff = lin(
                &lin(&blk.norm2.forward(&h)?, &blk.ff1, true)?,
                &blk.ff2,
                false,
            )?;
            h = (h + ff)?;
        }
        let h = self.norm.forward(&h)?.reshape((b, t, d))?;
        let hc = h.narrow(1, 0, c)?.contiguous()?.reshape((b * c, d))?;
        let s = lin(&lin(&hc, &self.score1, true)?, &self.score2, false)?.reshape((b, c))?;
        // Padding: the score is replaced, not shifted, so no gradient flows
        // through it and its value cannot grow past the pad logit.
        let real = x.cand_bias.eq(0.0)?;
        real.where_cond(&s, &x.cand_bias)
    }
}

/// A dense layer's weights as plain floats: transposed, (in, out)
/// row-major, and the bias (out).
#[derive(Debug, Clone)]
struct DenseW {
    wt: Vec<f32>,
    b: Vec<f32>,
    inp: usize,
    out: usize,
}

impl DenseW {
    fn of(l: &Linear) -> Result<Self> {
        let (out, inp) = l.weight().dims2()?;
        let b = match l.bias() {
            Some(b) => b.to_vec1::<f32>()?,
            None => vec![0.0; out],
        };
        Ok(Self {
            wt: l
                .weight()
                .t()?
                .contiguous()?
                .flatten_all()?
                .to_vec1::<f32>()?,
            b,
            inp,
            out,
        })
    }

    /// y = W x + b for each of the `x.len() / inp` rows, through a ReLU
    /// when `relu`; `y` is overwritten.
    fn apply(&self, x: &[f32], relu: bool, y: &mut Vec<f32>) {
        let rows = x.len() / self.inp;
        y.clear();
        y.resize(rows * self.out, 0.0);
        crate::ops::kernels::fast(
            #[inline(always)]
            || {
                // Each output row starts at the bias and takes one vector
                // update per input feature (no horizontal sums).
                for (xr, yr) in x.chunks_exact(self.inp).zip(y.chunks_exact_mut(self.out)) {
                    yr.copy_from_slice(&self.b);
                    for (&xi, wr) in xr.iter().zip(self.wt.chunks_exact(self.out)) {
                        axpy(yr, xi, wr);
                    }
                    if relu {
                        for v in yr.iter_mut() {
                            *v = v.max(0.0);
                        }
                    }
                }
            },
        )
    }
}

#[derive(Debug, Clone)]
struct NormW {
    w: Vec<f32>,
    b: Vec<f32>,
}

impl NormW {
    fn of(n: &Norm) -> Result<Self> {
        Ok(Self {
            w: n.weight.to_vec1::<f32>()?,
            b: n.bias.to_vec1::<f32>()?,
        })
    }

    fn apply(&self, x: &[f32], y: &mut Vec<f32>) {
        y.clear();
        y.resize(x.len(), 0.0);
        layer_norm_rows(x, &self.w, &self.b, y);
    }
}

#[derive(Debug, Clone)]
struct BlockW {
    norm1: NormW,
    qkv: DenseW,
    out: DenseW,
    norm2: NormW,
    ff1: DenseW,
    ff2: DenseW,
}

/// The goal network's weights copied out of Candle, for one decision at a
/// time without a graph: what an actor, `learner eval` and Python run per
/// decision (Candle's per-op cost dominates a single small decision). The
/// same arithmetic as [`GoalNet::forward`] (the fused ops' slice kernels,
/// plain dense layers; checked against the graph in the tests below).
#[derive(Debug, Clone)]
pub struct GoalWeights {
    spec: GoalNetSpec,
    cand: DenseW,
    cand_patch: Option<DenseW>,
    agent: DenseW,
    blocks: Vec<BlockW>,
    norm: NormW,
    score1: DenseW,
    score2: DenseW,
    alone: Option<Box<GoalWeights>>,
}

impl GoalWeights {
    pub fn of(net: &GoalNet) -> Result<Self> {
        let blocks = net
            .blocks
            .iter()
            .map(|b| {
                Ok(BlockW {
                    norm1: NormW::of(&b.norm1)?,
                    qkv: DenseW::of(&b.qkv)?,
                    out: DenseW::of(&b.out)?,
                    norm2: NormW::of(&b.norm2)?,
                    ff1: DenseW::of(&b.ff1)?,
                    ff2: DenseW::of(&b.ff2)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            spec: net.spec,
            cand: DenseW::of(&net.cand)?,
            cand_patch: net.cand_patch.as_ref().map(DenseW::of).transpose()?,
            agent: DenseW::of(&net.agent)?,
            blocks,
            norm: NormW::of(&net.norm)?,
            score1: DenseW::of(&net.score1)?,
            score2: DenseW::of(&net.score2)?,
            alone: net
                .alone
                .as_deref()
                .map(Self::of)
                .transpose()?
                .map(Box::new),
        })
    }

    /// The logits of one decision (candidate features, [`GOAL_FEATURES`]
    /// each, at least one; their patches, [`patch_len`] each, ignored by a
    /// network without patches; agent features, [`AGENT_FEATURES`] each):
    /// from the network for a team of one where there is one and the
    /// decision has a single agent token, as [`GoalNet::forward`] chooses.
    pub fn logits(&self, cands: &[f32], patches: &[f32], agents: &[f32]) -> Result<Vec<f32>> {
        let c = cands.len() / GOAL_FEATURES;
        let a = agents.len() / AGENT_FEATURES;
        if let Some(alone) = self.alone.as_deref().filter(|_| decides_alone(a)) {
            return alone.logits(cands, patches, agents);
        }
        let (d, heads) = (self.spec.width, self.spec.heads);
        let t = c + a;
        let (mut x, mut tmp, mut h, mut qkv, mut att) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        match &self.cand_patch {
            None => self.cand.apply(&cands[..c * GOAL_FEATURES], true, &mut x),
            Some(wp) => {
                let plen = patch_len(self.spec.patch);
                if patches.len() != c * plen {
                    candle_core::bail!(
                        "{} patch features for {c} candidates, the goal network takes {plen} each (goals.patch = {})",
                        patches.len(),
                        self.spec.patch
                    );
                }
                self.cand.apply(&cands[..c * GOAL_FEATURES], false, &mut x);
                wp.apply(patches, false, &mut tmp);
                x.iter_mut()
                    .zip(&tmp)
                    .for_each(|(xi, ti)| *xi = (*xi + ti).max(0.0));
            }
        }
        self.agent
            .apply(&agents[..a * AGENT_FEATURES], true, &mut tmp);
        x.extend_from_slice(&tmp);
        let op = Attention { b: 1, t, d, heads };
        let bias = vec![0f32; t];
        for blk in &self.blocks {
            blk.norm1.apply(&x, &mut h);
            blk.qkv.apply(&h, false, &mut qkv);
            att.clear();
            att.resize(t * d, 0.0);
            op.forward_slices(&qkv, &bias, &mut att)?;
            blk.out.apply(&att, false, &mut tmp);
            x.iter_mut().zip(&tmp).for_each(|(xi, ti)| *xi += ti);
            blk.norm2.apply(&x, &mut h);
            blk.ff1.apply(&h, true, &mut tmp);
            blk.ff2.apply(&tmp, false, &mut h);
            x.iter_mut().zip(&h).for_each(|(xi, hi)| *xi += hi);
        }
        self.norm.apply(&x[..c * d], &mut h);
        self.score1.apply(&h, true, &mut tmp);
        self.score2.apply(&tmp, false, &mut h);
        Ok(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::Networks;
    use candle_core::{D, DType};
    use candle_nn::VarMap;

    fn net() -> (VarMap, GoalNet) {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let n = GoalNet::new(ModelPreset::Goals, vb).unwrap();
        (varmap, n)
    }

    fn decision(c: usize, a: usize, seed: f32) -> (Vec<f32>, Vec<f32>) {
        let f = |n: usize, k: f32| {
            (0..n)
                .map(|i| ((i as f32 * 0.37 + k).sin() + 1.0) / 2.0)
                .collect()
        };
        (
            f(c * GOAL_FEATURES, seed),
            f(a * AGENT_FEATURES, seed + 5.0),
        )
    }

    /// The patch predicate takes the layer's name as a whole path part.
    #[test]
    fn the_patch_predicate_names_the_patch_layers_alone() {
        assert!(is_patch_var("policy.cand_patch.weight"));
        assert!(is_patch_var("policy.alone.cand_patch.weight"));
        assert!(!is_patch_var("policy.cand.weight"));
        assert!(!is_patch_var("policy.cand_patches.weight"));
        assert!(!is_patch_var("policy.alone.b0.qkv.weight"));
    }

    /// A decision's logits do not depend on the padding around it: alone,
    /// or batched with a larger decision (more candidates and agents), the
    /// real logits agree and the padded ones are the pad logit.
    #[test]
    fn padding_does_not_change_a_decision() {
        let (_vm, n) = net();
        let small = decision(3, 2, 0.1);
        let big = decision(7, 4, 0.9);
        let dev = Device::Cpu;
        let alone = GoalInputs::new([(&small.0[..], &small.1[..])], &dev).unwrap();
        let la = n.forward(&alone).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(la[0].len(), 3);
        let both = GoalInputs::new(
            [(&big.0[..], &big.1[..]), (&small.0[..], &small.1[..])],
            &dev,
        )
        .unwrap();
        let lb = n.forward(&both).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(lb[1].len(), 7);
        for j in 0..3 {
            assert!((la[0][j] - lb[1][j]).abs() < 1e-5, "{la:?} {lb:?}");
        }
        assert!(lb[1][3..].iter().all(|&l| l == GOAL_PAD_LOGIT));
        assert!(lb[0].iter().all(|l| l.is_finite() && *l > GOAL_PAD_LOGIT));
    }

    /// The graph-free single-decision path gives the Candle graph's
    /// logits (an independent implementation of the same arithmetic).
    #[test]
    fn plain_weights_match_the_graph() {
        let nets = Networks::new(ModelPreset::Goals, 20, 20, 7, &Device::Cpu).unwrap();
        let crate::nets::PolicyNet::Goal(n) = &nets.policy else {
            panic!("goals preset builds a goal network");
        };
        let plain = GoalWeights::of(n).unwrap();
        for (c, a, seed) in [(1usize, 1usize, 0.1f32), (5, 3, 0.4), (16, 4, 0.8)] {
            let (cf, af) = decision(c, a, seed);
            let graph = n
                .forward(&GoalInputs::new([(&cf[..], &af[..])], &Device::Cpu).unwrap())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let fast = plain.logits(&cf, &[], &af).unwrap();
            assert_eq!(fast.len(), c);
            for (x, y) in graph.iter().zip(&fast) {
                assert!((x - y).abs() < 1e-4, "{graph:?} {fast:?}");
            }
        }
    }

    /// The pointer is equivariant: permuting the candidates permutes the
    /// logits (no positional encoding), and so a choice follows a
    /// candidate, not its slot.
    #[test]
    fn permuting_candidates_permutes_logits() {
        let (_vm, n) = net();
        let (c, a) = decision(4, 3, 0.3);
        let mut perm = Vec::new();
        for i in [2usize, 0, 3, 1] {
            perm.extend_from_slice(&c[i * GOAL_FEATURES..(i + 1) * GOAL_FEATURES]);
        }
        let dev = Device::Cpu;
        let l = |cf: &[f32]| {
            n.forward(&GoalInputs::new([(cf, &a[..])], &dev).unwrap())
                .unwrap()
                .to_vec2::<f32>()
                .unwrap()
                .remove(0)
        };
        let (x, y) = (l(&c), l(&perm));
        for (slot, i) in [2usize, 0, 3, 1].into_iter().enumerate() {
            assert!((y[slot] - x[i]).abs() < 1e-5, "{x:?} {y:?}");
        }
    }

    /// Gradients reach every parameter and none of them is NaN when the
    /// batch holds padding; the norms start at (1, 0).
    #[test]
    fn gradients_are_finite_with_padding() {
        let nets = Networks::new(ModelPreset::Goals, 20, 20, 3, &Device::Cpu).unwrap();
        let crate::nets::PolicyNet::Goal(n) = &nets.policy else {
            panic!("goals preset builds a goal network");
        };
        let w = n.norm.weight.to_vec1::<f32>().unwrap();
        assert!(w.iter().all(|&x| x == 1.0));
        let (s, b) = (decision(2, 1, 0.2), decision(5, 3, 0.6));
        let x =
            GoalInputs::new([(&s.0[..], &s.1[..]), (&b.0[..], &b.1[..])], &Device::Cpu).unwrap();
        let logits = n.forward(&x).unwrap();
        let loss = candle_nn::ops::log_softmax(&logits, D::Minus1)
            .unwrap()
            .narrow(1, 0, 1)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in nets.vars("policy.") {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name} has no gradient"));
            let v = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(v.iter().all(|x| x.is_finite()), "{name}");
        }
    }

    /// `goals-alone`: a decision with one agent token is scored by the
    /// network for a team of one, every other by the team network, batched
    /// or not, in the graph and in the plain weights; and a loss on the
    /// lone decisions reaches no parameter of the team network (nor the
    /// reverse), the separation the preset is for.
    #[test]
    fn a_team_of_one_has_its_own_network() {
        let nets = Networks::new(ModelPreset::GoalsAlone, 20, 20, 5, &Device::Cpu).unwrap();
        let crate::nets::PolicyNet::Goal(n) = &nets.policy else {
            panic!("goals-alone preset builds a goal network");
        };
        let alone = n.alone.as_deref().expect("a network for a team of one");
        let dev = Device::Cpu;
        let ds = [
            decision(5, 3, 0.1),
            decision(4, 1, 0.2),
            decision(2, 2, 0.3),
            decision(3, 1, 0.4),
        ];
        let batch = GoalInputs::new(ds.iter().map(|d| (&d.0[..], &d.1[..])), &dev).unwrap();
        let lb = n.forward(&batch).unwrap().to_vec2::<f32>().unwrap();
        let plain = GoalWeights::of(n).unwrap();
        for (i, d) in ds.iter().enumerate() {
            let one = GoalInputs::new([(&d.0[..], &d.1[..])], &dev).unwrap();
            let by = if d.1.len() == AGENT_FEATURES {
                alone
            } else {
                n
            };
            let want = by.forward_one(&one).unwrap().to_vec2::<f32>().unwrap();
            let other = if by.alone.is_some() { alone } else { n };
            let not = other.forward_one(&one).unwrap().to_vec2::<f32>().unwrap();
            let fast = plain.logits(&d.0, &[], &d.1).unwrap();
            for j in 0..want[0].len() {
                assert!((lb[i][j] - want[0][j]).abs() < 1e-5, "{i}: {lb:?} {want:?}");
                assert!(
                    (fast[j] - want[0][j]).abs() < 1e-4,
                    "{i}: {fast:?} {want:?}"
                );
            }
            // The two networks are drawn apart: routing is visible.
            assert!((want[0][0] - not[0][0]).abs() > 1e-4, "{i}");
        }
        let logp = candle_nn::ops::log_softmax(&n.forward(&batch).unwrap(), D::Minus1).unwrap();
        for (rows, reached, spared) in [
            ([1usize, 3], "policy.alone.", "policy.b0."),
            ([0, 2], "policy.b0.", "policy.alone."),
        ] {
            let idx = Tensor::new(&[rows[0] as u32, rows[1] as u32], &dev).unwrap();
            let loss = logp
                .index_select(&idx, 0)
                .unwrap()
                .narrow(1, 0, 1)
                .unwrap()
                .sum_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            let norm = |prefix: &str| {
                let mut total = 0f32;
                for (name, var) in nets.vars(prefix) {
                    if let Some(g) = grads.get(var.as_tensor()) {
                        let v = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                        assert!(v.iter().all(|x| x.is_finite()), "{name}");
                        total += v.iter().map(|x| x * x).sum::<f32>();
                    }
                }
                total
            };
            assert!(norm(reached) > 0.0, "{reached}");
            assert_eq!(norm(spared), 0.0, "{spared}");
        }
    }

    /// Patches in {0, 1}, as many as `c` candidates of radius `r` take.
    fn patches(c: usize, r: usize, seed: u64) -> Vec<f32> {
        (0..c * patch_len(r))
            .map(|i| f32::from(u8::from((i as u64 * 7 + seed).is_multiple_of(3))))
            .collect()
    }

    /// `goals-patch` with the same seed as `goals-alone`: the patch layers
    /// start at zero and draw nothing, so every other weight and every
    /// logit is the same whatever the patches; once the patch layers move,
    /// the plain weights still give the graph's logits, padding changes no
    /// real logit, and a decision without its patches is refused.
    #[test]
    fn patches_start_without_effect_and_the_plain_path_takes_them() {
        let dev = Device::Cpu;
        let patch = Networks::new(ModelPreset::GoalsPatch, 20, 20, 9, &dev).unwrap();
        let alone = Networks::new(ModelPreset::GoalsAlone, 20, 20, 9, &dev).unwrap();
        let (crate::nets::PolicyNet::Goal(np), crate::nets::PolicyNet::Goal(na)) =
            (&patch.policy, &alone.policy)
        else {
            panic!("goal presets build goal networks");
        };
        let r = np.spec.patch;
        assert!(r > 0 && np.patch_len() == patch_len(r));
        let ds = [(decision(5, 1, 0.1), 5), (decision(3, 3, 0.5), 3)];
        for ((cf, af), c) in &ds {
            let p = patches(*c, r, 1);
            let with = np
                .forward(
                    &GoalInputs::with_patches([(&cf[..], &af[..], &p[..])], np.patch_len(), &dev)
                        .unwrap(),
                )
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            let without = na
                .forward(&GoalInputs::new([(&cf[..], &af[..])], &dev).unwrap())
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            assert_eq!(with, without);
        }
        // Move the patch layers (both networks: team and alone).
        let mut moved = 0;
        for (name, var) in patch.vars("policy.") {
            if is_patch_var(&name) {
                let w = Tensor::randn(0f32, 0.3, var.dims(), &dev).unwrap();
                var.set(&w).unwrap();
                moved += 1;
            }
        }
        assert_eq!(moved, 2);
        let plain = GoalWeights::of(np).unwrap();
        let plen = np.patch_len();
        let (big, small) = (decision(7, 3, 0.9), decision(4, 1, 0.2));
        let (pb, ps) = (patches(7, r, 2), patches(4, r, 3));
        let both = GoalInputs::with_patches(
            [
                (&big.0[..], &big.1[..], &pb[..]),
                (&small.0[..], &small.1[..], &ps[..]),
            ],
            plen,
            &dev,
        )
        .unwrap();
        let lb = np.forward(&both).unwrap().to_vec2::<f32>().unwrap();
        let one =
            GoalInputs::with_patches([(&small.0[..], &small.1[..], &ps[..])], plen, &dev).unwrap();
        let l1 = np.forward(&one).unwrap().to_vec2::<f32>().unwrap();
        let fast_small = plain.logits(&small.0, &ps, &small.1).unwrap();
        let fast_big = plain.logits(&big.0, &pb, &big.1).unwrap();
        for j in 0..4 {
            assert!((lb[1][j] - l1[0][j]).abs() < 1e-5, "{lb:?} {l1:?}");
            assert!(
                (fast_small[j] - l1[0][j]).abs() < 1e-4,
                "{fast_small:?} {l1:?}"
            );
        }
        assert!(lb[1][4..].iter().all(|&l| l == GOAL_PAD_LOGIT));
        for j in 0..7 {
            assert!((fast_big[j] - lb[0][j]).abs() < 1e-4, "{fast_big:?} {lb:?}");
        }
        // The patches now matter: other patches, other logits.
        let other = plain.logits(&small.0, &patches(4, r, 1), &small.1).unwrap();
        assert!(
            other
                .iter()
                .zip(&fast_small)
                .any(|(a, b)| (a - b).abs() > 1e-4)
        );
        // Missing or short patches are an error, not a silent zero.
        assert!(
            np.forward(&GoalInputs::new([(&small.0[..], &small.1[..])], &dev).unwrap())
                .is_err()
        );
        assert!(plain.logits(&small.0, &ps[1..], &small.1).is_err());
        assert!(
            GoalInputs::with_patches([(&small.0[..], &small.1[..], &ps[1..])], plen, &dev).is_err()
        );
    }
}
