//! The Candle networks (DESIGN.md section 4): the policy and value networks
//! of the `paper` and `grid` presets, and the Intrinsic Curiosity Module.
//!
//! One definition serves training (`VarBuilder::from_varmap`) and loading
//! (safetensors into the same `VarMap`), so learner and actor never drift.
//! Tensor names follow the module tree: `policy.c1.weight`, `value.f1.bias`,
//! `icm.enc.c1.weight`, `icm.inv.f1.weight`, ...

use std::fmt;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Linear, VarBuilder, VarMap, conv2d, linear};
use cmappo_common::bfs::Bfs;
use cmappo_common::goals::{DecisionView, GoalChooser, GoalConfig, GoalLevel};
use cmappo_common::obs::CompactObs;
use cmappo_common::policy::TeamPolicy;
use cmappo_common::preset::{ModelPreset, PathSpec, encode_input};
use cmappo_common::{Action, CommonError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use crate::goalnet::{GoalInputs, GoalNet, GoalWeights};
use crate::ops::dense::dense;
use crate::ops::geom::Act;
use cmappo_common::goals::{AGENT_FEATURES, GOAL_FEATURES};

/// A conv torso plus fully connected layers: the shape of the policy, value
/// and ICM-encoder networks.
#[derive(Debug, Clone)]
pub struct ConvNet {
    convs: Vec<Conv2d>,
    fcs: Vec<Linear>,
    head: Option<Linear>,
}

impl ConvNet {
    /// `out = Some(n)`: a head of n outputs after the hidden layers;
    /// `None`: the last hidden layer's activations are the output.
    pub fn new(
        preset: ModelPreset,
        h: usize,
        w: usize,
        out: Option<usize>,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (ih, iw) = preset.input_hw(h, w);
        let mut c = preset.channels();
        let mut convs = Vec::new();
        for (i, &(oc, k, s, p)) in preset.convs().iter().enumerate() {
            let cfg = Conv2dConfig {
                padding: p,
                stride: s,
                ..Conv2dConfig::default()
            };
            convs.push(conv2d(c, oc, k, cfg, vb.pp(format!("c{}", i + 1)))?);
            c = oc;
        }
        let (oh, ow) = preset.conv_out(ih, iw);
        let mut n = c * oh * ow;
        let mut fcs = Vec::new();
        for (i, &hdn) in preset.hidden().iter().enumerate() {
            fcs.push(linear(n, hdn, vb.pp(format!("f{}", i + 1)))?);
            n = hdn;
        }
        let head = match out {
            Some(o) => Some(linear(n, o, vb.pp("head"))?),
            None => None,
        };
        Ok(Self { convs, fcs, head })
    }

    /// Width of the output without a head.
    pub fn feature_dim(preset: ModelPreset) -> usize {
        preset.hidden().last().copied().unwrap_or(0)
    }
}

impl Module for ConvNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // Convolutions with the ReLU fused (crate::conv: direct loops or
        // blocked im2col + GEMM), channels-last between
        // layers; the last feature map goes back to (batch, C, h, w) so the
        // flattening order (and thus the weights) are PyTorch's.
        let mut x = x.clone();
        let mut act = Act::Nchw;
        for c in &self.convs {
            let cfg = c.config();
            x = crate::ops::conv::conv2d_relu(
                &x,
                act,
                c.weight(),
                c.bias(),
                cfg.stride,
                cfg.padding,
            )?;
            act = Act::Nhwc;
        }
        if act == Act::Nhwc {
            x = crate::ops::conv::to_nchw(&x)?;
        }
        let mut x = x.flatten_from(1)?;
        for f in &self.fcs {
            x = dense(&x, f.weight(), f.bias(), true)?;
        }
        match &self.head {
            Some(h) => dense(&x, h.weight(), h.bias(), false),
            None => Ok(x),
        }
    }
}

/// The policy of the `vin` preset ([`ModelPreset::Vin`]): two 3 x 3
/// convolutions over the five planes, a 1 x 1 convolution to a reward map,
/// [`crate::ops::vi`]'s value iteration, and a readout at the agent's cell
/// (the self plane, channel 0, used as a one-hot mask): Q there, V at the
/// four neighbours (up, down, left, right: the order of the actions) and the
/// convolution features there, then one hidden layer and the logits, from
/// which the moves the planes show are blocked (known wall, team-mate, edge)
/// are masked ([`MASKED_LOGIT`]). Every part is fully convolutional up to
/// the readout, so the same weights run on any grid size.
#[derive(Debug, Clone)]
pub struct VinNet {
    h1: Conv2d,
    h2: Conv2d,
    reward: Linear,
    vi_weight: Tensor,
    vi_bias: Tensor,
    /// `vin-far`: the per-channel discount logits `d_a` of the kernel on V.
    vi_discount: Option<Tensor>,
    /// `vin-pure`: the constant added to the softmax logits on V
    /// ([`cmappo_common::preset::MOVE_PRIOR`] at each channel's move tap).
    move_prior: Option<Tensor>,
    /// The readout holds the features at the agent's cell.
    local_features: bool,
    f1: Linear,
    head: Linear,
    iterations: usize,
}

/// The initial discount logit of `vin-far`: sigmoid(4) = 0.982, so a reward
/// keeps a third of its value after 60 cells before training shapes it.
const DISCOUNT_INIT: f64 = 4.0;

impl VinNet {
    pub fn new(preset: ModelPreset, vb: VarBuilder) -> Result<Self> {
        let Some(spec) = preset.vin() else {
            candle_core::bail!("the {preset} preset has no value-iteration policy")
        };
        let cfg = Conv2dConfig {
            padding: 1,
            ..Conv2dConfig::default()
        };
        let f = spec.features;
        let a = spec.channels;
        let vi = vb.pp("vi");
        Ok(Self {
            h1: conv2d(preset.channels(), f, 3, cfg, vb.pp("c1"))?,
            h2: conv2d(f, f, 3, cfg, vb.pp("c2"))?,
            reward: linear(f, 1, vb.pp("reward"))?,
            vi_weight: vi.get((a, 2, 3, 3), "weight")?,
            vi_bias: vi.get(a, "bias")?,
            vi_discount: if spec.discounted {
                Some(vi.get_with_hints(a, "discount", candle_nn::Init::Const(DISCOUNT_INIT))?)
            } else {
                None
            },
            move_prior: if spec.move_prior {
                // Cross-correlation taps (row-major 3 x 3): the cell above
                // is tap 1, below 7, left 3, right 5 (Action order).
                let mut prior = vec![0f32; a * 9];
                for (ch, tap) in [1usize, 7, 3, 5].into_iter().enumerate().take(a) {
                    prior[ch * 9 + tap] = cmappo_common::preset::MOVE_PRIOR;
                }
                Some(Tensor::from_vec(prior, (a, 9), vb.device())?)
            } else {
                None
            },
            local_features: spec.local_features,
            f1: linear(spec.readout(), spec.hidden, vb.pp("f1"))?,
            head: linear(spec.hidden, Action::COUNT, vb.pp("head"))?,
            iterations: spec.iterations,
        })
    }
}

impl VinNet {
    /// The value iteration's weights as [`crate::ops::vi`] takes them,
    /// (A, 19): nine taps on R, nine on V, the bias. For `vin-far` the taps
    /// on V are `sigmoid(d_a) * softmax(w_a)`; the taps on R stay free.
    pub fn transition(&self) -> Result<Tensor> {
        let a = self.vi_bias.dim(0)?;
        let w = self.vi_weight.reshape((a, 18))?;
        let w = match &self.vi_discount {
            None => w,
            Some(d) => {
                let gamma = (d.neg()?.exp()? + 1.0)?.recip()?.reshape((a, 1))?;
                let mut logits = w.narrow(1, 9, 9)?.contiguous()?;
                if let Some(p) = &self.move_prior {
                    logits = (logits + p)?;
                }
                let wv = candle_nn::ops::softmax_last_dim(&logits)?;
                Tensor::cat(&[w.narrow(1, 0, 9)?, wv.broadcast_mul(&gamma)?], 1)?
            }
        };
        Tensor::cat(&[w, self.vi_bias.reshape((a, 1))?], 1)
    }
}

impl Module for VinNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        let conv = |x: &Tensor, act, c: &Conv2d| {
            crate::ops::conv::conv2d_relu(x, act, c.weight(), c.bias(), 1, 1)
        };
        // (b, h, w, f), channels-last.
        let feat = conv(&conv(x, Act::Nchw, &self.h1)?, Act::Nhwc, &self.h2)?;
        let f = feat.dim(3)?;
        let r = dense(
            &feat.reshape((b * h * w, f))?,
            self.reward.weight(),
            self.reward.bias(),
            false,
        )?
        .reshape((b, h, w))?;
        let wm = self.transition()?;
        // The agent's cell: the first 1 of the self plane (channel 0).
        let pos = x.narrow(1, 0, 1)?.flatten_from(1)?.argmax(1)?;
        let vi = crate::ops::vi::value_iteration_at(&r, &wm, &pos, self.iterations)?;
        let cells = (h * w) as u32;
        let rows: Vec<u32> = pos
            .to_vec1::<u32>()?
            .iter()
            .enumerate()
            .map(|(i, &p)| i as u32 * cells + p)
            .collect();
        let rows = Tensor::new(rows.as_slice(), x.device())?;
        let feat_here = feat.reshape((b * h * w, f))?.index_select(&rows, 0)?;
        let z = if self.local_features {
            Tensor::cat(&[vi, feat_here], 1)?
        } else {
            vi
        };
        let z = dense(&z, self.f1.weight(), self.f1.bias(), true)?;
        let logits = dense(&z, self.head.weight(), self.head.bias(), false)?;
        logits.broadcast_add(&blocked_moves(x, &rows, h, w)?)
    }
}

/// The policy of the `vin-path` preset ([`ModelPreset::VinPath`]): two
/// 3 x 3 convolutions over the five planes, a 1 x 1 convolution to two maps
/// per cell, a goal value `G = -M (1 - sigmoid(u))` (M = 2 K: a cell that
/// is not a goal lies below every path's value) and a step cost `C =
/// softplus(u') + C_MIN`; [`crate::ops::path`]'s max-plus recurrence over
/// the four moves (K steps); then, with `d` the value at each of the
/// agent's four neighbours minus the value at its cell, divided by the
/// cell's cost (1 towards a neighbour on a shortest path; clamped to
/// +-[`PATH_CLAMP`]), the logits `alpha d + head(relu(f1(d)))` (`alpha` a
/// learned scalar), less the moves the planes show are blocked
/// ([`MASKED_LOGIT`]). With a goal map that marks the frontier and costs of
/// 1 on known free cells the recurrence gives minus the path length to the
/// nearest frontier cell, and `d` is largest along a shortest path: a
/// nearest-frontier planner is one point of the parameter space, reached
/// (or not) by training. The 1 x 1 maps start at zero weights (one goal
/// value and one cost everywhere: a uniform first policy), the goal logit
/// at [`PATH_GOAL_LOGIT_INIT`]. Fully convolutional up to the readout: any
/// grid.
#[derive(Debug, Clone)]
pub struct PathNet {
    torso: PathTorso,
    alpha: Tensor,
    f1: Linear,
    head: Linear,
}

/// What [`PathNet`] and [`PathValueNet`] share (each with its own
/// weights): the two convolutions, the 1 x 1 goal and cost maps and the
/// max-plus recurrence read out at the agent's cell.
#[derive(Debug, Clone)]
pub struct PathTorso {
    h1: Conv2d,
    h2: Conv2d,
    maps: Linear,
    /// Its sizes: the goal range 2 K, the recurrence's steps
    /// ([`PathSpec::steps`]), whether known walls block the values.
    spec: PathSpec,
}

/// What [`PathTorso::run`] gives per sample.
struct PathOut {
    /// (b, h, w, f): the convolution features, channels-last.
    feat: Tensor,
    /// (b, 5): V at the agent's cell, then at its four neighbours.
    v: Tensor,
    /// (b): flat index of each sample's cell in the batch's maps.
    rows: Tensor,
    /// (b, 1): the step cost C at each sample's cell.
    cost_here: Tensor,
}

/// The least step cost of [`PathNet`]: every move costs something, so that
/// values fall with distance and ties between paths are rare.
pub const PATH_MIN_COST: f64 = 0.05;

/// The bound on [`PathNet`]'s value differences before the readout (a move
/// into a wall may differ by the whole goal range).
pub const PATH_CLAMP: f64 = 4.0;

/// Where the goal logit of [`PathTorso`]'s maps starts (both maps' weights
/// start at zero): sigmoid(-4) = 0.018, so G starts 2.2 above its floor
/// everywhere, and the gradient of G in the logit is 120 x 0.018 = 2.1
/// instead of 30 at a logit of 0: a small change of the weights moves G by
/// less than a step's cost, so the value map does not fill with local
/// maxima that trap the agent before the goals are learned.
pub const PATH_GOAL_LOGIT_INIT: f32 = -4.0;

/// [`PathNet`]'s initial `alpha`: a move one unit of cost closer starts
/// e^2 = 7.4 times as likely as a move that is not.
const PATH_ALPHA_INIT: f64 = 2.0;

impl PathTorso {
    fn new(preset: ModelPreset, vb: &VarBuilder) -> Result<Self> {
        let Some(spec) = preset.path() else {
            candle_core::bail!("the {preset} preset has no max-plus value-iteration network")
        };
        let cfg = Conv2dConfig {
            padding: 1,
            ..Conv2dConfig::default()
        };
        let f = spec.features;
        Ok(Self {
            h1: conv2d(preset.channels(), f, 3, cfg, vb.pp("c1"))?,
            h2: conv2d(f, f, 3, cfg, vb.pp("c2"))?,
            // Zero (also in [`Networks::new`]'s init, [`constant_init`], which
            // starts the goal logit's bias at [`PATH_GOAL_LOGIT_INIT`]):
            // every cell starts with the same goal value and cost, so V = G
            // everywhere, the first policy is uniform over the open moves,
            // and the first gradients reach G at the neighbour each move
            // enters (from a random map they would reach only the few cells
            // whose values win the recurrence's maxima).
            maps: {
                let m = vb.pp("maps");
                let zero = candle_nn::Init::Const(0.0);
                Linear::new(
                    m.get_with_hints((2, f), "weight", zero)?,
                    Some(m.get_with_hints(2, "bias", zero)?),
                )
            },
            spec,
        })
    }

    /// The convolution features, (b, h, w, f) channels-last, and the goal
    /// and cost logits u and u', (b, h, w) each, of a batch of planes.
    fn logits(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, _, h, w) = x.dims4()?;
        let conv = |x: &Tensor, act, c: &Conv2d| {
            crate::ops::conv::conv2d_relu(x, act, c.weight(), c.bias(), 1, 1)
        };
        // With walls blocking (`vin-path-walls`, `vin-path-far`) the maps
        // read the map, not the agent: the self plane is left out of the
        // convolutions (it still says where V is read). Seen by them, a
        // goal a cell or two from the agent moved with it, an easy fit of
        // `ppo.reach_loss` that trapped the agent in dead ends
        // (docs/training.md, run 16).
        let blind;
        let x = if self.spec.walls {
            let mut keep = [1f32; cmappo_common::obs::CHANNELS];
            keep[cmappo_common::obs::Channel::SelfPosition as usize] = 0.0;
            let keep = Tensor::from_slice(&keep, (1, keep.len(), 1, 1), x.device())?;
            blind = x.broadcast_mul(&keep)?;
            &blind
        } else {
            x
        };
        let feat = conv(&conv(x, Act::Nchw, &self.h1)?, Act::Nhwc, &self.h2)?;
        let f = feat.dim(3)?;
        let u = dense(
            &feat.reshape((b * h * w, f))?,
            self.maps.weight(),
            self.maps.bias(),
            false,
        )?;
        let ug = u.narrow(1, 0, 1)?.reshape((b, h, w))?;
        let uc = u.narrow(1, 1, 1)?.reshape((b, h, w))?;
        Ok((feat, ug, uc))
    }

    /// The convolution features, (b, h, w, f) channels-last, and the goal
    /// and cost maps, (b, h, w) each, of a batch of planes.
    fn maps(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (feat, ug, uc) = self.logits(x)?;
        let floor = 2.0 * self.spec.iterations as f64;
        // G = -M (1 - sigmoid(u)) = -M sigmoid(-u).
        let mut far = candle_nn::ops::sigmoid(&ug.neg()?)?;
        let mut cost = if self.spec.bounded_cost {
            let span = cmappo_common::preset::PATH_MAX_COST as f64 - PATH_MIN_COST;
            ((candle_nn::ops::sigmoid(&uc)? * span)? + PATH_MIN_COST)?
        } else {
            (softplus(&uc)? + PATH_MIN_COST)?
        };
        if self.spec.walls {
            // Planes (0/1) read as the move mask reads them.
            let (b, _, h, w) = x.dims4()?;
            let plane =
                |c: cmappo_common::obs::Channel| x.narrow(1, c as usize, 1)?.reshape((b, h, w));
            let wall = plane(cmappo_common::obs::Channel::KnownWall)?;
            cost = (cost + (&wall * cmappo_common::preset::WALL_COST as f64)?)?;
            // Goals are cells to enter (DESIGN.md section 10 allows what
            // the move mask reads), so G is at its floor on a known wall,
            // which no move enters, and on the agent's own cell, which no
            // move enters either (there is no stay action). Without the
            // first, a wall beside unknown cells was a goal its free
            // neighbours reached for one step's cost (the recurrence
            // charges the cell left), a local maximum that trapped the
            // agent beside it; without the second, a goal under the agent
            // moved with it, an easy fit of `ppo.reach_loss` (minus the
            // typical steps to a reveal) that made the policy a random walk
            // wherever the frontier was farther (docs/training.md, run 16).
            let me = plane(cmappo_common::obs::Channel::SelfPosition)?;
            far = far.maximum(&wall)?.maximum(&me)?;
        }
        let goal = (far * -floor)?;
        Ok((feat, goal, cost))
    }

    fn run(&self, x: &Tensor) -> Result<PathOut> {
        let (_, _, h, w) = x.dims4()?;
        let (feat, goal, cost) = self.maps(x)?;
        // The agent's cell: the first 1 of the self plane (channel 0).
        let pos = x.narrow(1, 0, 1)?.flatten_from(1)?.argmax(1)?;
        let steps = self.spec.steps(h, w);
        let v = crate::ops::path::max_plus_at(&goal, &cost, &pos, steps)?;
        let cells = (h * w) as u32;
        let rows: Vec<u32> = pos
            .to_vec1::<u32>()?
            .iter()
            .enumerate()
            .map(|(i, &p)| i as u32 * cells + p)
            .collect();
        let rows = Tensor::new(rows.as_slice(), x.device())?;
        let cost_here = cost.flatten_all()?.index_select(&rows, 0)?.unsqueeze(1)?;
        Ok(PathOut {
            feat,
            v,
            rows,
            cost_here,
        })
    }

    /// (b, 4): V at each neighbour minus V at the cell, in units of the
    /// cell's own step cost (1 for a neighbour on a shortest path, whatever
    /// the costs' scale), clamped. Without the division a larger cost
    /// everywhere would both sharpen the policy and shorten how far goal
    /// values travel; trained that way (runs 5-10 in docs/training.md) the
    /// costs grew to 3-9 per step and the policy went local.
    fn differences(out: &PathOut) -> Result<Tensor> {
        out.v
            .narrow(1, 1, Action::COUNT)?
            .broadcast_sub(&out.v.narrow(1, 0, 1)?)?
            .broadcast_div(&out.cost_here)?
            .clamp(-PATH_CLAMP, PATH_CLAMP)
    }
}

impl PathNet {
    pub fn new(preset: ModelPreset, vb: VarBuilder) -> Result<Self> {
        let Some(spec) = preset.path() else {
            candle_core::bail!("the {preset} preset has no max-plus value-iteration policy")
        };
        Ok(Self {
            torso: PathTorso::new(preset, &vb)?,
            alpha: vb.get_with_hints(1, "alpha", candle_nn::Init::Const(PATH_ALPHA_INIT))?,
            f1: linear(Action::COUNT, spec.hidden, vb.pp("f1"))?,
            head: linear(spec.hidden, Action::COUNT, vb.pp("head"))?,
        })
    }

    /// The goal and cost maps, (b, h, w) each, of a batch of planes.
    pub fn maps(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let (_, goal, cost) = self.torso.maps(x)?;
        Ok((goal, cost))
    }

    /// The goal logits u (G = -2K sigmoid(-u)), (b, h, w), of a batch of
    /// planes: what `ppo.reveal_loss` trains.
    pub fn goal_logits(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.torso.logits(x)?.1)
    }
}

impl PathNet {
    /// For a diagnosis (`learner maps`): the goal map G, the step-cost map
    /// C and the path value V of every cell (row-major, h x w each) of one
    /// sample of planes, (1, c, h, w); V as the recurrence computes it at
    /// the agent's cell, here at every cell.
    pub fn value_maps(&self, x: &Tensor) -> Result<[Vec<f32>; 3]> {
        let (b, _, h, w) = x.dims4()?;
        if b != 1 {
            candle_core::bail!("value_maps: one sample at a time, got {b}")
        }
        let (_, goal, cost) = self.torso.maps(x)?;
        let n = h * w;
        let every = |t: &Tensor| t.broadcast_as((n, h, w))?.contiguous();
        let cells = Tensor::arange(0u32, n as u32, x.device())?;
        let v = crate::ops::path::max_plus_at(
            &every(&goal)?,
            &every(&cost)?,
            &cells,
            self.torso.spec.steps(h, w),
        )?;
        Ok([
            goal.flatten_all()?.to_vec1()?,
            cost.flatten_all()?.to_vec1()?,
            v.narrow(1, 0, 1)?.flatten_all()?.to_vec1()?,
        ])
    }

    /// The logits, (b, 4), and the path value V at each sample's cell,
    /// (b,), from one pass: what `ppo.reach_loss` trains beside the policy.
    pub fn forward_with_value(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let (_, _, h, w) = x.dims4()?;
        let out = self.torso.run(x)?;
        let d = PathTorso::differences(&out)?;
        let z = dense(&d, self.f1.weight(), self.f1.bias(), true)?;
        let logits = (dense(&z, self.head.weight(), self.head.bias(), false)?
            + d.broadcast_mul(&self.alpha)?)?;
        let logits = logits.broadcast_add(&blocked_moves(x, &out.rows, h, w)?)?;
        Ok((logits, out.v.narrow(1, 0, 1)?.flatten_all()?))
    }
}

impl Module for PathNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_with_value(x)?.0)
    }
}

/// The critic of the `vin-path-critic` preset: its own [`PathTorso`], then
/// V at the agent's cell (divided by the goal floor 2K, so that it lies in
/// [-1, 0]), the four clamped value differences and the mean of the
/// convolution features over the grid (how much of the map is still
/// unknown, where the path value cannot say), one hidden layer and one
/// output. It can express "the return falls with the path length to the
/// nearest goal", which a strided CNN must learn from its flattened
/// features.
#[derive(Debug, Clone)]
pub struct PathValueNet {
    torso: PathTorso,
    f1: Linear,
    head: Linear,
}

/// Width of [`PathValueNet`]'s hidden layer.
const PATH_VALUE_HIDDEN: usize = 64;

impl PathValueNet {
    pub fn new(preset: ModelPreset, vb: VarBuilder) -> Result<Self> {
        let Some(spec) = preset.path() else {
            candle_core::bail!("the {preset} preset has no max-plus value-iteration critic")
        };
        Ok(Self {
            torso: PathTorso::new(preset, &vb)?,
            f1: linear(
                1 + Action::COUNT + spec.features,
                PATH_VALUE_HIDDEN,
                vb.pp("f1"),
            )?,
            head: linear(PATH_VALUE_HIDDEN, 1, vb.pp("head"))?,
        })
    }
}

impl Module for PathValueNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let out = self.torso.run(x)?;
        let here = (out.v.narrow(1, 0, 1)? / (2.0 * self.torso.spec.iterations as f64))?;
        let d = PathTorso::differences(&out)?;
        let pooled = out.feat.mean((1, 2))?;
        let z = Tensor::cat(&[here, d, pooled], 1)?;
        let z = dense(&z, self.f1.weight(), self.f1.bias(), true)?;
        dense(&z, self.head.weight(), self.head.bias(), false)
    }
}

/// The value network of a preset: the conv network of its `convs` and
/// `hidden`, or for `vin-path-critic` a [`PathValueNet`].
#[derive(Debug, Clone)]
pub enum ValueNet {
    Conv(ConvNet),
    Path(PathValueNet),
}

impl ValueNet {
    pub fn new(preset: ModelPreset, h: usize, w: usize, vb: VarBuilder) -> Result<Self> {
        Ok(if preset.path().is_some_and(|p| p.critic) {
            Self::Path(PathValueNet::new(preset, vb)?)
        } else {
            Self::Conv(ConvNet::new(preset, h, w, Some(1), vb)?)
        })
    }
}

impl Module for ValueNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Conv(n) => n.forward(x),
            Self::Path(n) => n.forward(x),
        }
    }
}

/// The constant a parameter starts at, for those whose constructor sets
/// one ([`Networks::new`] draws every other weight): `vin-far`'s and
/// `vin-pure`'s discount logits ([`DISCOUNT_INIT`]), `vin-path`'s `alpha`,
/// its 1 x 1 maps and its readout's head (zero: the first policy is uniform
/// over the open moves).
fn constant_init(preset: ModelPreset, name: &str) -> Option<f32> {
    if name.ends_with(".vi.discount") {
        Some(DISCOUNT_INIT as f32)
    } else if crate::goalnet::is_patch_var(name) {
        // `goals-patch`: the patches start without effect on the scores.
        Some(0.0)
    } else if preset.path().is_none() {
        None
    } else if name == "policy.alpha" {
        Some(PATH_ALPHA_INIT as f32)
    } else if name.starts_with("policy.maps.")
        || name.starts_with("policy.head.")
        || name.starts_with("value.maps.")
    {
        Some(0.0)
    } else {
        None
    }
}

/// What a masked move's logit is lowered by: its probability becomes about
/// e^-30 of an open move's (finite, so that every KL and entropy stays a
/// number; when all four are blocked the four stay equal).
pub const MASKED_LOGIT: f32 = 30.0;

/// (batch, 4): -[`MASKED_LOGIT`] for every move of the agent at flat cell
/// `rows[i] - i H W` of sample i that the planes show is blocked (a known
/// wall, a team-mate, or the grid's edge), 0 for the others. Read from the
/// planes alone (channels 1 and 2: other agents, known walls): the move mask
/// that DESIGN.md section 10 allows a learned policy.
fn blocked_moves(x: &Tensor, rows: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    use cmappo_common::obs::Channel;
    let b = x.dim(0)?;
    let cells = h * w;
    let others = x
        .narrow(1, Channel::OtherAgents as usize, 1)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let walls = x
        .narrow(1, Channel::KnownWall as usize, 1)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let rows = rows.to_vec1::<u32>()?;
    let mut mask = vec![0f32; b * Action::COUNT];
    for (i, &r) in rows.iter().enumerate() {
        let c = r as usize - i * cells;
        let (y, xx) = (c / w, c % w);
        for (j, a) in Action::ALL.iter().enumerate() {
            let (dy, dx) = a.delta();
            let (ny, nx) = (y as isize + dy, xx as isize + dx);
            let blocked = ny < 0 || nx < 0 || ny as usize >= h || nx as usize >= w || {
                let n = i * cells + ny as usize * w + nx as usize;
                others[n] > 0.5 || walls[n] > 0.5
            };
            if blocked {
                mask[i * Action::COUNT + j] = -MASKED_LOGIT;
            }
        }
    }
    Tensor::from_vec(mask, (b, Action::COUNT), x.device())
}

/// The policy network of a preset: the conv network, for `vin` the
/// value-iteration network, for `goals` the goal pointer network.
#[derive(Debug, Clone)]
pub enum PolicyNet {
    Conv(ConvNet),
    Vin(VinNet),
    Path(PathNet),
    Goal(GoalNet),
}

impl PolicyNet {
    pub fn new(preset: ModelPreset, h: usize, w: usize, vb: VarBuilder) -> Result<Self> {
        Ok(if preset.goal_level() {
            Self::Goal(GoalNet::new(preset, vb)?)
        } else if preset.vin().is_some() {
            Self::Vin(VinNet::new(preset, vb)?)
        } else if preset.path().is_some() {
            Self::Path(PathNet::new(preset, vb)?)
        } else {
            Self::Conv(ConvNet::new(preset, h, w, Some(Action::COUNT), vb)?)
        })
    }

    /// The goal network, for the `goals` preset.
    pub fn goal(&self) -> Option<&GoalNet> {
        match self {
            Self::Goal(n) => Some(n),
            _ => None,
        }
    }
}

/// Move logits from planes; a goal network scores [`GoalInputs`] instead
/// ([`GoalNet::forward`]) and refuses planes.
impl Module for PolicyNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Conv(n) => n.forward(x),
            Self::Vin(n) => n.forward(x),
            Self::Path(n) => n.forward(x),
            Self::Goal(_) => {
                candle_core::bail!("the goal-level policy scores candidate goals, not planes")
            }
        }
    }
}

/// The Intrinsic Curiosity Module (Pathak et al. 2017): encoder phi, inverse
/// model (phi(s), phi(s')) -> action logits, forward model
/// (phi(s), one-hot a) -> phi_hat(s').
#[derive(Debug, Clone)]
pub struct Icm {
    pub encoder: ConvNet,
    inv1: Linear,
    inv2: Linear,
    fwd1: Linear,
    fwd2: Linear,
}

/// Hidden width of the inverse and forward models.
const ICM_HIDDEN: usize = 128;

impl Icm {
    pub fn new(preset: ModelPreset, h: usize, w: usize, vb: VarBuilder) -> Result<Self> {
        let f = ConvNet::feature_dim(preset);
        Ok(Self {
            encoder: ConvNet::new(preset, h, w, None, vb.pp("enc"))?,
            inv1: linear(2 * f, ICM_HIDDEN, vb.pp("inv").pp("f1"))?,
            inv2: linear(ICM_HIDDEN, Action::COUNT, vb.pp("inv").pp("head"))?,
            fwd1: linear(f + Action::COUNT, ICM_HIDDEN, vb.pp("fwd").pp("f1"))?,
            fwd2: linear(ICM_HIDDEN, f, vb.pp("fwd").pp("head"))?,
        })
    }

    /// Inverse-model logits from the two encodings.
    pub fn inverse(&self, phi: &Tensor, phi_next: &Tensor) -> Result<Tensor> {
        let x = Tensor::cat(&[phi, phi_next], 1)?;
        let h = dense(&x, self.inv1.weight(), self.inv1.bias(), true)?;
        dense(&h, self.inv2.weight(), self.inv2.bias(), false)
    }

    /// Forward-model prediction of phi(s') from phi(s) and the one-hot action.
    pub fn forward_model(&self, phi: &Tensor, action_one_hot: &Tensor) -> Result<Tensor> {
        let x = Tensor::cat(&[phi, action_one_hot], 1)?;
        let h = dense(&x, self.fwd1.weight(), self.fwd1.bias(), true)?;
        dense(&h, self.fwd2.weight(), self.fwd2.bias(), false)
    }
}

/// All networks of a run, in one `VarMap` with the prefixes `policy.`,
/// `value.` and `icm.`.
pub struct Networks {
    pub preset: ModelPreset,
    pub height: usize,
    pub width: usize,
    pub varmap: VarMap,
    pub policy: PolicyNet,
    pub value: ValueNet,
    pub icm: Icm,
}

impl fmt::Debug for Networks {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Networks")
            .field("preset", &self.preset)
            .field("height", &self.height)
            .field("width", &self.width)
            .finish_non_exhaustive()
    }
}

impl Networks {
    /// Fresh networks, initialized from `seed` like PyTorch's defaults
    /// (uniform in +-1/sqrt(fan_in) for weights and biases).
    pub fn new(
        preset: ModelPreset,
        height: usize,
        width: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let policy = PolicyNet::new(preset, height, width, vb.pp("policy"))?;
        let value = ValueNet::new(preset, height, width, vb.pp("value"))?;
        let icm = Icm::new(preset, height, width, vb.pp("icm"))?;
        let nets = Self {
            preset,
            height,
            width,
            varmap,
            policy,
            value,
            icm,
        };
        nets.init(seed)?;
        Ok(nets)
    }

    fn init(&self, seed: u64) -> Result<()> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let var = &data[name];
            let dims = var.dims().to_vec();
            // Layer norms start as the identity (PyTorch's defaults); the
            // parameters whose constructors give them a constant start keep
            // it ([`constant_init`]).
            let fixed = if name.contains(".norm") {
                Some(if name.ends_with(".weight") { 1.0 } else { 0.0 })
            } else {
                constant_init(self.preset, name)
            };
            if let Some(v) = fixed {
                var.set(&Tensor::full(v, dims.as_slice(), var.device())?)?;
                if self.preset.path().is_some() && name.ends_with(".maps.bias") {
                    // The goal logit starts at PATH_GOAL_LOGIT_INIT, the cost
                    // logit at zero.
                    let b = Tensor::new(&[PATH_GOAL_LOGIT_INIT, 0.0], var.device())?;
                    var.set(&b)?;
                }
                continue;
            }
            // fan_in: in_features for linear (out, in); in * k * k for conv.
            // A bias takes the fan_in of its layer's weight.
            let fan_in = if name.ends_with(".bias") {
                let wname = format!("{}.weight", name.trim_end_matches(".bias"));
                data.get(&wname)
                    .map_or(1, |w| w.dims()[1..].iter().product())
            } else {
                dims[1..].iter().product()
            };
            let bound = 1.0 / (fan_in.max(1) as f32).sqrt();
            let n: usize = dims.iter().product();
            let values: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
            var.set(&Tensor::from_vec(values, dims.as_slice(), var.device())?)?;
        }
        Ok(())
    }

    /// Variables whose names start with `prefix` (`policy.`, `value.`, `icm.`),
    /// sorted by name.
    pub fn vars(&self, prefix: &str) -> Vec<(String, candle_core::Var)> {
        let Ok(data) = self.varmap.data().lock() else {
            return Vec::new();
        };
        let mut v: Vec<(String, candle_core::Var)> = data
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Every tensor of the networks with a name starting with `prefix`.
    pub fn tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        self.vars(prefix)
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect()
    }

    /// Sets every variable from `tensors`, checking that each exists with
    /// the same shape; names absent from `tensors` are an error only when
    /// they start with one of `required` prefixes.
    pub fn load(
        &self,
        tensors: &std::collections::HashMap<String, Tensor>,
        required: &[&str],
    ) -> std::result::Result<(), CommonError> {
        load_checked(
            &self.varmap,
            tensors,
            required,
            (self.preset, self.height, self.width),
        )
    }
}

/// Sets the variables of `varmap` from `tensors` after checking all of them
/// first: every tensor must name a variable of the same shape and hold only
/// finite values, and every variable under one of the `required` prefixes
/// must be present. Nothing changes unless everything passes.
fn load_checked(
    varmap: &VarMap,
    tensors: &std::collections::HashMap<String, Tensor>,
    required: &[&str],
    (preset, height, width): (ModelPreset, usize, usize),
) -> std::result::Result<(), CommonError> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| CommonError::Weights("varmap lock poisoned".into()))?;
    let mut converted = Vec::with_capacity(tensors.len());
    // Sorted, so that the first problem reported is the same every time.
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        let t = &tensors[name];
        let Some(var) = data.get(name) else {
            return Err(CommonError::Weights(format!(
                "unexpected tensor {name:?} for the {preset} preset"
            )));
        };
        if var.dims() != t.dims() {
            return Err(CommonError::Weights(format!(
                "tensor {name:?} has shape {:?}, the {preset} preset on {height}x{width} expects {:?}",
                t.dims(),
                var.dims()
            )));
        }
        let t = t
            .to_dtype(DType::F32)
            .map_err(|e| CommonError::Weights(format!("{name}: {e}")))?;
        let values = t
            .flatten_all()
            .and_then(|x| x.to_vec1::<f32>())
            .map_err(|e| CommonError::Weights(format!("{name}: {e}")))?;
        if values.iter().any(|x| !x.is_finite()) {
            return Err(CommonError::Weights(format!(
                "tensor {name:?} has non-finite values"
            )));
        }
        converted.push((var, t));
    }
    let mut vars: Vec<&String> = data.keys().collect();
    vars.sort();
    for name in vars {
        if required.iter().any(|p| name.starts_with(p)) && !tensors.contains_key(name) {
            return Err(CommonError::Weights(format!("tensor {name:?} is missing")));
        }
    }
    for (var, t) in converted {
        var.set(&t)
            .map_err(|e| CommonError::Weights(e.to_string()))?;
    }
    Ok(())
}

/// Serializes named tensors as safetensors bytes.
pub fn to_safetensors(tensors: &[(String, Tensor)]) -> std::result::Result<Vec<u8>, CommonError> {
    safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None)
        .map_err(|e| CommonError::Weights(format!("serializing: {e}")))
}

/// Parses safetensors bytes (a clear error for truncated or corrupt data).
pub fn from_safetensors(
    bytes: &[u8],
    device: &Device,
) -> std::result::Result<std::collections::HashMap<String, Tensor>, CommonError> {
    candle_core::safetensors::load_buffer(bytes, device)
        .map_err(|e| CommonError::Weights(format!("not a valid safetensors file: {e}")))
}

impl Networks {
    /// The policy network's weights as safetensors bytes (`policy.*`): what
    /// the learner broadcasts and `learner eval` loads.
    pub fn policy_bytes(&self) -> std::result::Result<Vec<u8>, CommonError> {
        to_safetensors(&self.tensors("policy."))
    }
}

/// The policy network alone, as an actor or an evaluation holds it.
pub struct PolicyModel {
    pub preset: ModelPreset,
    pub height: usize,
    pub width: usize,
    varmap: VarMap,
    net: PolicyNet,
    device: Device,
    /// For a goal network: its weights as plain floats, rebuilt by every
    /// [`PolicyModel::load_bytes`].
    goal_weights: std::sync::RwLock<Option<std::sync::Arc<GoalWeights>>>,
}

impl fmt::Debug for PolicyModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PolicyModel")
            .field("preset", &self.preset)
            .field("height", &self.height)
            .field("width", &self.width)
            .finish_non_exhaustive()
    }
}

impl PolicyModel {
    pub fn new(preset: ModelPreset, height: usize, width: usize, device: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let net = PolicyNet::new(preset, height, width, vb.pp("policy"))?;
        Ok(Self {
            preset,
            height,
            width,
            varmap,
            net,
            device: device.clone(),
            goal_weights: std::sync::RwLock::new(None),
        })
    }

    /// Loads `policy.*` weights from safetensors bytes (other tensors, such
    /// as a checkpoint's value and ICM networks, are ignored). Shapes and
    /// finiteness are checked before anything is changed.
    pub fn load_bytes(&self, bytes: &[u8]) -> std::result::Result<(), CommonError> {
        let policy: std::collections::HashMap<String, Tensor> =
            from_safetensors(bytes, &self.device)?
                .into_iter()
                .filter(|(n, _)| n.starts_with("policy."))
                .collect();
        load_checked(
            &self.varmap,
            &policy,
            &["policy."],
            (self.preset, self.height, self.width),
        )?;
        if let Some(net) = self.net.goal() {
            let w = GoalWeights::of(net).map_err(|e| CommonError::Weights(e.to_string()))?;
            let mut slot = self
                .goal_weights
                .write()
                .map_err(|_| CommonError::Weights("goal weights lock poisoned".into()))?;
            *slot = Some(std::sync::Arc::new(w));
        }
        Ok(())
    }

    /// The network the weights are loaded into (for an export, which reads
    /// it layer by layer).
    pub fn net(&self) -> &PolicyNet {
        &self.net
    }

    /// The policy's tensors (`policy.*`), sorted by name.
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        let Ok(data) = self.varmap.data().lock() else {
            return Vec::new();
        };
        let mut v: Vec<(String, Tensor)> = data
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Logits over the candidates of one decision (candidate features,
    /// `GOAL_FEATURES` each; their patches, `patch_len` each where the
    /// preset takes them, else ignored; agent features, `AGENT_FEATURES`
    /// each), for the goal presets.
    pub fn goal_logits(&self, cands: &[f32], patches: &[f32], agents: &[f32]) -> Result<Vec<f32>> {
        let Some(net) = self.net.goal() else {
            candle_core::bail!("the {} preset does not choose goals", self.preset);
        };
        if cands.len() < GOAL_FEATURES || agents.len() < AGENT_FEATURES {
            candle_core::bail!(
                "a goal decision needs a candidate and an agent ({} and {} features)",
                cands.len(),
                agents.len()
            );
        }
        let cached = self
            .goal_weights
            .read()
            .map_err(|_| candle_core::Error::Msg("goal weights lock poisoned".into()))?
            .clone();
        match cached {
            Some(w) => w.logits(cands, patches, agents),
            // Weights never loaded (a fresh model): the graph.
            None => {
                let x = GoalInputs::with_patches(
                    [(cands, agents, patches)],
                    net.patch_len(),
                    &self.device,
                )?;
                net.forward(&x)?.flatten_all()?.to_vec1::<f32>()
            }
        }
    }

    /// Logits (rows x 4) for `rows` inputs laid out one after the other.
    pub fn logits(&self, input: &[f32], rows: usize) -> Result<Vec<f32>> {
        let (ih, iw) = self.preset.input_hw(self.height, self.width);
        let c = self.preset.channels();
        let x = Tensor::from_slice(input, (rows, c, ih, iw), &self.device)?;
        self.net.forward(&x)?.flatten_all()?.to_vec1::<f32>()
    }
}

/// softplus(u) = log(1 + e^u) elementwise, as relu(u) + log(1 + e^-|u|):
/// stable for large |u| (no overflow, no cancellation).
pub fn softplus(u: &Tensor) -> Result<Tensor> {
    u.relu()? + (u.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Samples an action from 4 logits with a uniform number `u` in [0, 1).
pub fn sample_action(logits: &[f32], u: f32) -> usize {
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = logits.iter().map(|l| (l - m).exp()).collect();
    let total: f32 = e.iter().sum();
    let mut acc = 0.0;
    for (i, x) in e.iter().enumerate() {
        acc += x / total;
        if u < acc {
            return i;
        }
    }
    e.len() - 1
}

/// The action with the largest logit (the first on ties).
pub fn greedy_action(logits: &[f32]) -> usize {
    let mut best = 0;
    for (i, &l) in logits.iter().enumerate() {
        if l > logits[best] {
            best = i;
        }
    }
    best
}

/// A goal network as a [`GoalChooser`]: one forward pass per decision,
/// greedy or sampled (at a temperature); [`GoalChooser::last_logits`] are
/// the network's own (temperature 1).
pub struct NetChooser {
    model: std::sync::Arc<PolicyModel>,
    greedy: bool,
    temperature: f32,
    rng: ChaCha8Rng,
    logits: Vec<f32>,
}

impl fmt::Debug for NetChooser {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("NetChooser")
            .field("greedy", &self.greedy)
            .field("temperature", &self.temperature)
            .finish_non_exhaustive()
    }
}

impl NetChooser {
    pub fn new(model: std::sync::Arc<PolicyModel>, greedy: bool, seed: u64) -> Self {
        Self {
            model,
            greedy,
            temperature: 1.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            logits: Vec::new(),
        }
    }

    /// Samples from softmax(logits / `t`); greedy ignores it.
    pub fn with_temperature(mut self, t: f32) -> Self {
        self.temperature = t;
        self
    }

    /// Replaces the weights' source (an actor's new policy version).
    pub fn set_model(&mut self, model: std::sync::Arc<PolicyModel>) {
        self.model = model;
    }
}

impl GoalChooser for NetChooser {
    fn choose(&mut self, v: &DecisionView<'_>) -> usize {
        let n = v.cands.len();
        // A forward pass cannot fail for well-formed features; if it ever
        // does, the decision is uniform rather than an aborted episode.
        self.logits = self
            .model
            .goal_logits(&v.cands.features, &v.cands.patches, v.agents)
            .ok()
            .filter(|l| l.len() == n && l.iter().all(|x| x.is_finite()))
            .unwrap_or_else(|| vec![0.0; n]);
        if self.greedy {
            return greedy_action(&self.logits);
        }
        let u = self.rng.random::<f32>();
        if self.temperature == 1.0 {
            sample_action(&self.logits, u)
        } else {
            let t = self.temperature;
            let scaled: Vec<f32> = self.logits.iter().map(|l| l / t).collect();
            sample_action(&scaled, u)
        }
    }

    fn last_logits(&self) -> &[f32] {
        &self.logits
    }
}

/// A learned goal-level policy as a [`TeamPolicy`]: the goal network's
/// decisions executed by [`GoalLevel`].
pub fn goal_policy(
    model: std::sync::Arc<PolicyModel>,
    cfg: GoalConfig,
    greedy: bool,
    temperature: f32,
    seed: u64,
) -> GoalLevel<NetChooser> {
    GoalLevel::new(goal_chooser(&model, greedy, temperature, seed), cfg, seed)
}

/// The chooser of [`goal_policy`] for an episode of seed `seed`.
pub fn goal_chooser(
    model: &std::sync::Arc<PolicyModel>,
    greedy: bool,
    temperature: f32,
    seed: u64,
) -> NetChooser {
    NetChooser::new(model.clone(), greedy, seed ^ 0x60a1).with_temperature(temperature)
}

/// A learned policy as a [`TeamPolicy`]: every agent of
/// the team in one forward pass, greedy or sampled actions.
pub struct NetPolicy {
    model: std::sync::Arc<PolicyModel>,
    greedy: bool,
    temperature: f32,
    rng: ChaCha8Rng,
    input: Vec<f32>,
    bfs: Bfs,
    fields: Vec<u32>,
}

impl fmt::Debug for NetPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("NetPolicy")
            .field("greedy", &self.greedy)
            .field("temperature", &self.temperature)
            .finish_non_exhaustive()
    }
}

impl NetPolicy {
    pub fn new(model: std::sync::Arc<PolicyModel>, greedy: bool, seed: u64) -> Self {
        Self {
            model,
            greedy,
            temperature: 1.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            input: Vec::new(),
            bfs: Bfs::default(),
            fields: Vec::new(),
        }
    }
}

impl NetPolicy {
    /// Samples from softmax(logits / `t`) instead of softmax(logits)
    /// (`t` > 0; below 1 sharper, above 1 flatter). Greedy ignores it.
    pub fn with_temperature(mut self, t: f32) -> Self {
        self.temperature = t;
        self
    }

    /// The team's logits, agent after agent (`agents x 4`), with the
    /// features the model's preset needs computed from `obs` (the centred
    /// window, the frontier-progress plane).
    pub fn logits(&mut self, obs: CompactObs<'_>) -> Result<Vec<f32>> {
        let k = obs.agents();
        let m = &self.model;
        let per = m.preset.input_len(m.height, m.width);
        self.input.resize(k * per, 0.0);
        if m.preset.centred() && (obs.height, obs.width) != (m.height, m.width) {
            // A map larger than the training size, seen through a window of
            // the trained size around each agent (the frontier distances
            // are computed on the whole map).
            let field = m.preset.frontier_field();
            if let Some(f) = field {
                f.compute(&obs, &mut self.bfs, &mut self.fields);
            }
            let n = obs.height * obs.width;
            for (a, chunk) in self.input.chunks_exact_mut(per).enumerate() {
                match field {
                    Some(f) => {
                        let dist = f.of(&self.fields, a, n);
                        obs.encode_agent_window_field(a, m.height, m.width, dist, chunk);
                    }
                    None => obs.encode_agent_window(a, m.height, m.width, chunk),
                }
            }
        } else {
            encode_input(m.preset, &obs, &mut self.input);
        }
        self.model.logits(&self.input, k)
    }
}

impl TeamPolicy for NetPolicy {
    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        // A forward pass cannot fail for inputs of the model's own shape; if
        // it ever does, the team falls back to random moves rather than
        // aborting an evaluation.
        let mut logits = self.logits(obs).unwrap_or_default();
        if !self.greedy && self.temperature != 1.0 {
            logits.iter_mut().for_each(|l| *l /= self.temperature);
        }
        for (i, a) in actions.iter_mut().enumerate() {
            let l = logits.get(i * Action::COUNT..(i + 1) * Action::COUNT);
            let idx = match l {
                Some(l) if self.greedy => greedy_action(l),
                Some(l) => sample_action(l, self.rng.random::<f32>()),
                None => self.rng.random_range(0..Action::COUNT),
            };
            *a = Action::from_index(idx);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cmappo_common::obs::CHANNELS;

    /// Golden values: log1p(exp(x)) in Python's math module (float64):
    /// x = -30, 0, 2, 30 give 9.357623e-14, 0.6931472, 2.126928, 30.0.
    #[test]
    fn softplus_is_stable_at_both_ends() {
        let u = Tensor::new(&[-30f32, 0.0, 2.0, 30.0], &Device::Cpu).unwrap();
        let got: Vec<f32> = softplus(&u).unwrap().to_vec1().unwrap();
        let want = [9.357623e-14f32, std::f32::consts::LN_2, 2.126_928, 30.0];
        for (g, w) in got.iter().zip(want) {
            // Within 1e-6, relative above 1 (f32: at -30 the log term
            // rounds to 0, which is what the stable form allows).
            assert!((g - w).abs() <= 1e-6 * w.max(1.0), "{got:?}");
        }
    }

    #[test]
    fn shapes_flops_and_team_size_independence() {
        let dev = Device::Cpu;
        for preset in [
            ModelPreset::Grid,
            ModelPreset::Ego,
            ModelPreset::EgoFrontier,
            ModelPreset::EgoVoronoi,
            ModelPreset::Paper,
        ] {
            let nets = Networks::new(preset, 20, 20, 1, &dev).unwrap();
            let len = preset.input_len(20, 20);
            let (ih, iw) = preset.input_hw(20, 20);
            let c = preset.channels();
            let planes = match preset {
                ModelPreset::EgoFrontier | ModelPreset::EgoVoronoi => 6,
                _ => 5,
            };
            assert_eq!(c, planes);
            assert_eq!(preset.name().parse::<ModelPreset>().unwrap(), preset);
            for k in [1usize, 3, 8] {
                let x = Tensor::zeros((k, c, ih, iw), DType::F32, &dev).unwrap();
                assert_eq!(nets.policy.forward(&x).unwrap().dims(), &[k, 4]);
                assert_eq!(nets.value.forward(&x).unwrap().dims(), &[k, 1]);
                let phi = nets.icm.encoder.forward(&x).unwrap();
                assert_eq!(phi.dims(), &[k, ConvNet::feature_dim(preset)]);
            }
            assert_eq!(len, c * ih * iw);
        }
        // The paper network: 84 -> 20 -> 9 -> 3, FC 288 -> 256 -> 256 -> 4.
        let paper = Networks::new(ModelPreset::Paper, 20, 20, 1, &dev).unwrap();
        let dims: Vec<(String, Vec<usize>)> = paper
            .tensors("policy.")
            .into_iter()
            .map(|(n, t)| (n, t.dims().to_vec()))
            .collect();
        let get = |n: &str| {
            dims.iter()
                .find(|(m, _)| m == n)
                .map(|(_, d)| d.clone())
                .unwrap()
        };
        assert_eq!(get("policy.c1.weight"), vec![16, 5, 8, 8]);
        assert_eq!(get("policy.c2.weight"), vec![32, 16, 4, 4]);
        assert_eq!(get("policy.c3.weight"), vec![32, 32, 4, 4]);
        assert_eq!(get("policy.f1.weight"), vec![256, 288]);
        assert_eq!(get("policy.f2.weight"), vec![256, 256]);
        assert_eq!(get("policy.head.weight"), vec![4, 256]);
        // Hand count for the paper preset: conv1 20*20*16*5*64*2 = 4,096,000,
        // conv2 9*9*32*16*16*2 = 1,327,104, conv3 3*3*32*32*16*2 = 294,912,
        // fc 288*256*2 + 256*256*2 + 256*4*2 = 280,576.
        assert_eq!(
            ModelPreset::Paper.flops_per_sample(20, 20),
            4_096_000 + 1_327_104 + 294_912 + 280_576
        );
        // grid on 20 x 20: conv1 2*10*10*16*5*9 = 144,000, conv2
        // 2*5*5*32*16*9 = 230,400, fc 2*800*128 = 204,800, head 2*128*4 =
        // 1,024; ego-frontier's conv1 sees 6 planes: 2*10*10*16*6*9 = 172,800.
        assert_eq!(
            ModelPreset::Grid.flops_per_sample(20, 20),
            144_000 + 230_400 + 204_800 + 1_024
        );
        assert_eq!(
            ModelPreset::EgoFrontier.flops_per_sample(20, 20),
            172_800 + 230_400 + 204_800 + 1_024
        );
    }

    /// A near-zero temperature samples the greedy action; temperature 1
    /// is the plain sampler; a high one spreads the choices.
    #[test]
    fn temperature_sharpens_or_flattens_sampling() {
        use cmappo_common::env::{Action, Env, EnvConfig};
        let dev = Device::Cpu;
        let cfg = EnvConfig {
            height: 10,
            width: 10,
            agents: 2,
            ..EnvConfig::default()
        };
        let env = Env::new(cfg, 3).unwrap();
        let nets = Networks::new(ModelPreset::EgoVoronoi, 10, 10, 5, &dev).unwrap();
        let model = PolicyModel::new(ModelPreset::EgoVoronoi, 10, 10, &dev).unwrap();
        model.load_bytes(&nets.policy_bytes().unwrap()).unwrap();
        let model = std::sync::Arc::new(model);
        let obs = env.observation();
        let run = |greedy: bool, t: f32| -> Vec<Action> {
            let mut p = NetPolicy::new(model.clone(), greedy, 9).with_temperature(t);
            let mut out = Vec::new();
            for _ in 0..200 {
                let mut acts = [Action::Up; 2];
                p.act(obs, &mut acts);
                out.extend(acts);
            }
            out
        };
        let greedy = run(true, 1.0);
        assert_eq!(run(false, 1e-4), greedy);
        assert_eq!(run(true, 0.3), greedy, "greedy ignores the temperature");
        let distinct = |v: &[Action]| {
            let mut seen = [false; 4];
            for &a in v {
                seen[a as usize] = true;
            }
            seen.iter().filter(|&&x| x).count()
        };
        // A fresh network's logits are close together: sampling at 1 and
        // above visits every action.
        assert_eq!(distinct(&run(false, 1.0)), 4);
        assert_eq!(distinct(&run(false, 10.0)), 4);
        assert_ne!(run(false, 1.0), run(false, 10.0));
    }

    #[test]
    fn the_vin_policy_masks_moves_into_walls_and_team_mates() {
        for preset in [ModelPreset::Vin, ModelPreset::VinPath] {
            vin_masks(preset);
        }
    }

    fn vin_masks(preset: ModelPreset) {
        let dev = Device::Cpu;
        let (h, w) = (6, 7);
        let nets = Networks::new(preset, h, w, 3, &dev).unwrap();
        let at = |c: usize, y: usize, xx: usize| c * h * w + y * w + xx;
        // Logits for the planes with `set` cells at 1 (channel, row, col).
        let logits = |set: &[(usize, usize, usize)]| {
            let mut x = vec![0f32; 5 * h * w];
            for &(c, y, xx) in set {
                x[at(c, y, xx)] = 1.0;
            }
            let x = Tensor::from_vec(x, (1, 5, h, w), &dev).unwrap();
            let l = nets.policy.forward(&x).unwrap();
            l.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        // Up and left masked: more than 25 below either open move.
        let masked_up_left = |l: &[f32]| {
            let open = l[Action::Down as usize].min(l[Action::Right as usize]);
            l[Action::Up as usize] < open - 25.0 && l[Action::Left as usize] < open - 25.0
        };
        // Agent at (2, 3); a known wall above it, a team-mate to its left,
        // free cells below and to the right.
        let l = logits(&[(0, 2, 3), (2, 1, 3), (1, 2, 2), (4, 3, 3), (4, 2, 4)]);
        assert!(masked_up_left(&l), "{l:?}");
        // An agent in a corner of the grid: the two moves off the grid.
        let l = logits(&[(0, 0, 0)]);
        assert!(masked_up_left(&l), "{l:?}");
    }

    #[test]
    fn constant_starts_survive_the_seeded_init() {
        let dev = Device::Cpu;
        let nets = Networks::new(ModelPreset::VinPath, 6, 7, 3, &dev).unwrap();
        let t: std::collections::HashMap<String, Tensor> =
            nets.tensors("policy.").into_iter().collect();
        let values = |n: &str| t[n].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(values("policy.alpha"), vec![2.0]);
        assert!(values("policy.maps.weight").iter().all(|&v| v == 0.0));
        assert_eq!(values("policy.maps.bias"), vec![PATH_GOAL_LOGIT_INIT, 0.0]);
        assert!(values("policy.head.weight").iter().all(|&v| v == 0.0));
        // The convolutions are drawn (PyTorch's bound 1/sqrt(5 x 9) = 0.149).
        let c1 = values("policy.c1.weight");
        assert!(c1.iter().any(|&v| v != 0.0) && c1.iter().all(|v| v.abs() <= 0.15));
        // vin-path-critic: the critic's maps start at zero too, and it reads
        // any grid: one value per row, finite, with gradients into its maps.
        let nets = Networks::new(ModelPreset::VinPathCritic, 6, 7, 3, &dev).unwrap();
        assert!(matches!(nets.value, ValueNet::Path(_)));
        let t: std::collections::HashMap<String, Tensor> =
            nets.tensors("value.").into_iter().collect();
        assert!(
            t["value.maps.weight"]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .all(|&v| v == 0.0)
        );
        for (h, w) in [(6, 7), (9, 5)] {
            let mut x = vec![0f32; 3 * 5 * h * w];
            for (i, v) in x.iter_mut().enumerate() {
                *v = ((i * 7) % 3 == 0) as u8 as f32;
            }
            for r in 0..3 {
                let me = &mut x[r * 5 * h * w..r * 5 * h * w + h * w];
                me.fill(0.0);
                me[r * 4 + 1] = 1.0;
            }
            let x = Tensor::from_vec(x, (3, 5, h, w), &dev).unwrap();
            let v = nets.value.forward(&x).unwrap();
            assert_eq!(v.dims(), &[3, 1]);
            let grads = v.sum_all().unwrap().backward().unwrap();
            let g = grads
                .get(t["value.maps.bias"].as_ref())
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert!(g.iter().all(|x| x.is_finite()), "{g:?}");
        }
        assert!(matches!(
            Networks::new(ModelPreset::VinPath, 6, 7, 3, &dev)
                .unwrap()
                .value,
            ValueNet::Conv(_)
        ));
        for preset in [ModelPreset::VinFar, ModelPreset::VinPure] {
            let nets = Networks::new(preset, 6, 7, 3, &dev).unwrap();
            let t: std::collections::HashMap<String, Tensor> =
                nets.tensors("policy.").into_iter().collect();
            let d = t["policy.vi.discount"].to_vec1::<f32>().unwrap();
            assert_eq!(d, vec![4.0; 4], "{preset}");
        }
    }

    #[test]
    fn vin_path_goes_up_the_path_value_to_its_goals() {
        use cmappo_common::obs::Channel;
        // Weights set by hand so that the goals are the unknown cells: one
        // feature copies the unknown plane through both convolutions, the
        // goal logit is 20 x it - 10, the cost logit 0, the readout's MLP
        // zero; so G = -120 sigmoid(10 - 20 unknown) and C = ln 2 + 0.05 =
        // 0.743147 everywhere (by hand).
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let net = PathNet::new(ModelPreset::VinPath, vb).unwrap();
        let data = vm.data().lock().unwrap();
        for (name, var) in data.iter() {
            var.set(&var.as_tensor().zeros_like().unwrap()).unwrap();
            if name == "alpha" {
                var.set(&Tensor::new(&[2f32], &dev).unwrap()).unwrap();
            }
        }
        let set = |name: &str, idx: &[usize], v: f32| {
            let t = data[name].as_tensor();
            let mut all = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let dims = t.dims();
            let mut flat = 0;
            for (i, d) in idx.iter().zip(dims) {
                flat = flat * d + i;
            }
            all[flat] = v;
            data[name]
                .set(&Tensor::from_vec(all, dims, &dev).unwrap())
                .unwrap();
        };
        set("c1.weight", &[0, Channel::Unknown as usize, 1, 1], 1.0);
        set("c2.weight", &[0, 0, 1, 1], 1.0);
        set("maps.weight", &[0, 0], 20.0);
        set("maps.bias", &[0], -10.0);
        drop(data);
        // A 5 x 7 room known but for its right-hand column; the agent at
        // (2, 1), five moves from it. Right is one move closer (V up by
        // C), left one farther (down by C), up and down as far (the column
        // is as near from rows 1 and 3).
        let (h, w) = (5, 7);
        let mut x = vec![0f32; 5 * h * w];
        x[2 * w + 1] = 1.0;
        for y in 0..h {
            for xx in 0..w {
                let c = if xx == w - 1 {
                    Channel::Unknown
                } else {
                    Channel::KnownFree
                };
                x[c as usize * h * w + y * w + xx] = 1.0;
            }
        }
        let x = Tensor::from_vec(x, (1, 5, h, w), &dev).unwrap();
        let l = net
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // In units of the cell's cost: d = +-1, logits +-2.
        for (got, want) in l.iter().zip([0.0, 0.0, -2.0, 2.0]) {
            assert!((got - want).abs() < 1e-3, "{l:?}");
        }
        // The gradient reaches the goal and cost maps' weights.
        let loss = net.forward(&x).unwrap().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        let gm = grads
            .get(data["maps.bias"].as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(gm.iter().all(|v| v.is_finite()) && gm[1] != 0.0, "{gm:?}");
    }

    /// The logits of a `vin-path*` `preset` on the planes `x` (1, 5, h, w)
    /// with hand-set weights: everything zero but alpha (2) and the goal
    /// logit, 20 x the unknown plane - 10 (one convolution channel passes
    /// the unknown plane through both layers); the cost logit stays 0.
    fn hand_set_path_logits(preset: ModelPreset, x: &Tensor) -> Vec<f32> {
        use cmappo_common::obs::Channel;
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let net = PathNet::new(preset, vb).unwrap();
        let data = vm.data().lock().unwrap();
        for (name, var) in data.iter() {
            var.set(&var.as_tensor().zeros_like().unwrap()).unwrap();
            if name == "alpha" {
                var.set(&Tensor::new(&[2f32], &dev).unwrap()).unwrap();
            }
        }
        let one_hot = |name: &str, idx: usize, n: usize, v: f32| {
            let mut all = vec![0f32; n];
            all[idx] = v;
            let dims = data[name].as_tensor().dims().to_vec();
            data[name]
                .set(&Tensor::from_vec(all, dims, &dev).unwrap())
                .unwrap();
        };
        one_hot(
            "c1.weight",
            Channel::Unknown as usize * 9 + 4,
            16 * 5 * 9,
            1.0,
        );
        one_hot("c2.weight", 4, 16 * 16 * 9, 1.0);
        let mut mw = vec![0f32; 32];
        mw[0] = 20.0;
        data["maps.weight"]
            .set(&Tensor::from_vec(mw, (2, 16), &dev).unwrap())
            .unwrap();
        data["maps.bias"]
            .set(&Tensor::new(&[-10f32, 0.0], &dev).unwrap())
            .unwrap();
        drop(data);
        net.forward(x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    }

    /// `vin-path-walls`: the known-wall plane blocks the values. All-zero
    /// maps (one goal value, the same cost 0.743 everywhere) but for the
    /// goal logit, 20 x the unknown plane - 10, as in the test above; a
    /// 5 x 7 room known but for its right-hand column, walls at column 3
    /// (rows 0 to 3) and row 3 (columns 1 to 3), the agent at (2, 1).
    /// Through the walls the unknown column is 5 moves right; around them
    /// (left, down to row 4, along it) 9, and from the left neighbour 8,
    /// from the right and upper ones 10 (by hand). `vin-path` heads right
    /// (the values cross the wall), `vin-path-walls` left, with logits 2
    /// there and -2 right and up (down, into a wall, is masked).
    #[test]
    fn vin_path_walls_keeps_values_out_of_known_walls() {
        use cmappo_common::obs::Channel;
        let dev = Device::Cpu;
        let (h, w) = (5, 7);
        let mut x = vec![0f32; 5 * h * w];
        x[2 * w + 1] = 1.0;
        for y in 0..h {
            for xx in 0..w {
                let c = if xx == w - 1 {
                    Channel::Unknown
                } else if (xx == 3 && y < 4) || (y == 3 && (1..=3).contains(&xx)) {
                    Channel::KnownWall
                } else {
                    Channel::KnownFree
                };
                x[c as usize * h * w + y * w + xx] = 1.0;
            }
        }
        let x = Tensor::from_vec(x, (1, 5, h, w), &dev).unwrap();
        let logits = |preset| hand_set_path_logits(preset, &x);
        let best = |l: &[f32]| (0..4).max_by(|&a, &b| l[a].total_cmp(&l[b])).unwrap();
        let plain = logits(ModelPreset::VinPath);
        assert_eq!(best(&plain), Action::Right as usize, "{plain:?}");
        let walled = logits(ModelPreset::VinPathWalls);
        assert_eq!(best(&walled), Action::Left as usize, "{walled:?}");
        for (a, want) in [
            (Action::Left, 2.0),
            (Action::Right, -2.0),
            (Action::Up, -2.0),
        ] {
            assert!((walled[a as usize] - want).abs() < 1e-3, "{walled:?}");
        }
    }

    /// Goals are cells to enter: with every weight 0 and the goal logit's
    /// bias 10, G = -2K sigmoid(-10) = -2K x 4.5398899e-5 everywhere (by
    /// hand), except, with known walls blocking (`vin-path-walls`, K = 60,
    /// and `vin-path-far`, K = 200), on a known wall and on the agent's own
    /// cell, where it is the floor -2K; `vin-path` has no such mask.
    #[test]
    fn path_goals_are_never_on_a_known_wall_or_under_the_agent() {
        use cmappo_common::obs::Channel;
        let dev = Device::Cpu;
        let (h, w) = (3, 4);
        let mut x = vec![0f32; 5 * h * w];
        let (me, wall) = (w + 1, 2);
        x[Channel::SelfPosition as usize * h * w + me] = 1.0;
        for cell in 0..h * w {
            let c = if cell == wall {
                Channel::KnownWall
            } else if cell == h * w - 1 {
                Channel::Unknown
            } else {
                Channel::KnownFree
            };
            x[c as usize * h * w + cell] = 1.0;
        }
        let x = Tensor::from_vec(x, (1, 5, h, w), &dev).unwrap();
        for (preset, k, masked) in [
            (ModelPreset::VinPath, 60.0, false),
            (ModelPreset::VinPathWalls, 60.0, true),
            (ModelPreset::VinPathFar, 200.0, true),
        ] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let net = PathNet::new(preset, vb).unwrap();
            for (name, var) in vm.data().lock().unwrap().iter() {
                let t = var.as_tensor();
                var.set(&if name == "maps.bias" {
                    Tensor::new(&[10f32, 0.0], &dev).unwrap()
                } else {
                    t.zeros_like().unwrap()
                })
                .unwrap();
            }
            let (goal, _) = net.maps(&x).unwrap();
            let goal = goal.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (cell, g) in goal.iter().enumerate() {
                let want = if masked && (cell == me || cell == wall) {
                    -2.0 * k
                } else {
                    -2.0 * k * 4.5398899e-5
                };
                assert!(
                    (g - want).abs() < 1e-4,
                    "{preset} cell {cell}: {g} vs {want}"
                );
            }
        }
    }

    /// The maps read the map, not the agent: with random weights, two
    /// inputs that differ only in where the agent is give `vin-path-far`
    /// the same cost map everywhere and the same goal map away from the
    /// two agent cells (floored there), where `vin-path` sees the move.
    #[test]
    fn path_maps_with_walls_do_not_see_the_agent() {
        use cmappo_common::obs::Channel;
        let dev = Device::Cpu;
        let (h, w) = (6, 6);
        let planes = |me: usize| {
            let mut x = vec![0f32; 5 * h * w];
            x[Channel::SelfPosition as usize * h * w + me] = 1.0;
            for cell in 0..h * w {
                let c = if cell % 7 == 0 {
                    Channel::Unknown
                } else {
                    Channel::KnownFree
                };
                x[c as usize * h * w + cell] = 1.0;
            }
            Tensor::from_vec(x, (1, 5, h, w), &dev).unwrap()
        };
        let (a, b) = (8, 15);
        for (preset, blind) in [
            (ModelPreset::VinPath, false),
            (ModelPreset::VinPathFar, true),
        ] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
            let net = PathNet::new(preset, vb).unwrap();
            for (name, var) in vm.data().lock().unwrap().iter() {
                if name.starts_with("maps") {
                    let t = var.as_tensor();
                    var.set(&(t.randn_like(0.0, 1.0).unwrap())).unwrap();
                }
            }
            let maps = |x: &Tensor| {
                let (g, c) = net.maps(x).unwrap();
                let v = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (v(g), v(c))
            };
            let ((ga, ca), (gb, cb)) = (maps(&planes(a)), maps(&planes(b)));
            let differ = (0..h * w)
                .filter(|&i| i != a && i != b)
                .any(|i| (ga[i] - gb[i]).abs() > 1e-6 || (ca[i] - cb[i]).abs() > 1e-6);
            assert_eq!(differ, !blind, "{preset}");
            if blind {
                assert_eq!(ca, cb, "{preset}");
            }
        }
    }

    /// `vin-path-far`: a goal 85 moves away still gives the policy a way
    /// to go. A 7 x 21 serpentine (known free rows 0, 2, 4, 6, joined at
    /// the right end between rows 0 and 2 and 4 and 6, at the left end
    /// between 2 and 4), one unknown cell at (6, 0), the agent at (0, 0)
    /// where only the move right is open (up and left: the edge, down: a
    /// wall): the path runs 20 + 2 + 20 + 2 + 20 + 2 + 20 = 86 moves, 85 to
    /// the cell beside the goal (by hand). With the weights of the test
    /// above, `vin-path-walls` (60 steps) leaves V at the floor around the
    /// agent, so the move right gets a logit near 0, as would any move;
    /// `vin-path-far` settles, and right, one move closer, gets alpha x 1 =
    /// 2.
    #[test]
    fn vin_path_far_reaches_a_goal_beyond_sixty_moves() {
        use cmappo_common::obs::Channel;
        let (h, w) = (7, 21);
        let mut x = vec![0f32; 5 * h * w];
        x[0] = 1.0;
        for y in 0..h {
            for xx in 0..w {
                let open = y % 2 == 0
                    || (y == 1 && xx == w - 1)
                    || (y == 3 && xx == 0)
                    || (y == 5 && xx == w - 1);
                let c = if (y, xx) == (6, 0) {
                    Channel::Unknown
                } else if open {
                    Channel::KnownFree
                } else {
                    Channel::KnownWall
                };
                x[c as usize * h * w + y * w + xx] = 1.0;
            }
        }
        let x = Tensor::from_vec(x, (1, 5, h, w), &Device::Cpu).unwrap();
        let near = hand_set_path_logits(ModelPreset::VinPathWalls, &x);
        let far = hand_set_path_logits(ModelPreset::VinPathFar, &x);
        // Near: the floor, but for the agent's own cell, at -2K exactly,
        // 120 sigmoid(-10) = 0.0054 below its neighbours (their goal logit
        // is -10), so right gets 2 x 0.0054 / 0.743 = 0.015 (C = softplus(0)
        // + 0.05 = 0.743), next to nothing beside the 2 of `vin-path-far`.
        assert!(near[Action::Right as usize].abs() < 0.02, "{near:?}");
        assert!((far[Action::Right as usize] - 2.0).abs() < 1e-3, "{far:?}");
        for a in [Action::Up, Action::Down, Action::Left] {
            let masked = -MASKED_LOGIT / 2.0;
            assert!(
                near[a as usize] < masked && far[a as usize] < masked,
                "{near:?} {far:?}"
            );
        }
    }

    #[test]
    fn vin_far_keeps_value_with_a_learned_discount() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let net = VinNet::new(ModelPreset::VinFar, vb).unwrap();
        let wm = net.transition().unwrap().to_vec2::<f32>().unwrap();
        // Each channel's taps on V: positive, summing to sigmoid(4) =
        // 1 / (1 + e^-4) = 0.98201379 (by hand) at initialisation.
        for row in &wm {
            assert!(row[9..18].iter().all(|&t| t > 0.0), "{row:?}");
            let sum: f32 = row[9..18].iter().sum();
            assert!((sum - 0.982_013_8).abs() < 1e-5, "{sum}");
        }
        // The discount learns: a loss on the logits reaches it once V is not
        // zero everywhere (the value-iteration weights start at zero, so the
        // first update moves the taps on R; here they are set by hand).
        let taps: Vec<f32> = (0..4 * 18)
            .map(|i| ((i * 7) % 5) as f32 * 0.1 - 0.2)
            .collect();
        let data = vm.data().lock().unwrap();
        data["vi.weight"]
            .set(&Tensor::from_vec(taps, (4, 2, 3, 3), &dev).unwrap())
            .unwrap();
        drop(data);
        let mut x = vec![0f32; 5 * 8 * 8];
        x[3 * 8 + 4] = 1.0;
        for (i, v) in x.iter_mut().enumerate().skip(64 * 3).take(64) {
            *v = (i % 3 == 0) as u8 as f32;
        }
        let x = Tensor::from_vec(x, (1, 5, 8, 8), &dev).unwrap();
        let loss = net.forward(&x).unwrap().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let d = net.vi_discount.as_ref().unwrap();
        let g = grads.get(d).unwrap().to_vec1::<f32>().unwrap();
        assert!(
            g.iter().all(|v| v.is_finite()) && g.iter().any(|&v| v != 0.0),
            "{g:?}"
        );
        // `vin-pure`: each channel's kernel starts as its move: tap 1 (up),
        // 7 (down), 3 (left), 5 (right) holds e^4 / (e^4 + 8) = 0.872 of
        // the discount 0.982 (by hand: 0.8722 x 0.9820 = 0.8565).
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let pure = VinNet::new(ModelPreset::VinPure, vb).unwrap();
        let wm = pure.transition().unwrap().to_vec2::<f32>().unwrap();
        for (row, tap) in wm.iter().zip([1, 7, 3, 5]) {
            assert!((row[9 + tap] - 0.8565).abs() < 1e-3, "{row:?}");
        }
        assert!(!pure.local_features);
        let l = pure.forward(&x).unwrap();
        assert_eq!(l.dims(), &[1, 4]);
        // `vin` keeps free taps.
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let plain = VinNet::new(ModelPreset::Vin, vb).unwrap();
        assert!(plain.vi_discount.is_none());
        // Its taps are the raw weights (zero at initialisation).
        let raw = plain
            .transition()
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap();
        assert_eq!(raw.to_scalar::<f32>().unwrap(), 0.0);
    }

    #[test]
    fn init_is_seeded_and_weights_round_trip_through_bytes() {
        let dev = Device::Cpu;
        let a = Networks::new(ModelPreset::Grid, 12, 12, 7, &dev).unwrap();
        let b = Networks::new(ModelPreset::Grid, 12, 12, 7, &dev).unwrap();
        let c = Networks::new(ModelPreset::Grid, 12, 12, 8, &dev).unwrap();
        assert_eq!(a.policy_bytes().unwrap(), b.policy_bytes().unwrap());
        assert_ne!(a.policy_bytes().unwrap(), c.policy_bytes().unwrap());
        let m = PolicyModel::new(ModelPreset::Grid, 12, 12, &dev).unwrap();
        m.load_bytes(&a.policy_bytes().unwrap()).unwrap();
        let x = vec![0.5f32; 2 * ModelPreset::Grid.input_len(12, 12)];
        let t = Tensor::from_slice(&x, (2, CHANNELS, 12, 12), &dev).unwrap();
        let want = a
            .policy
            .forward(&t)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(m.logits(&x, 2).unwrap(), want);
    }

    #[test]
    fn bad_weights_are_refused_with_a_reason() {
        let dev = Device::Cpu;
        let m = PolicyModel::new(ModelPreset::Grid, 12, 12, &dev).unwrap();
        let other = Networks::new(ModelPreset::Grid, 16, 16, 1, &dev).unwrap();
        let e = m
            .load_bytes(&other.policy_bytes().unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("shape"), "{e}");
        let paper = Networks::new(ModelPreset::Paper, 12, 12, 1, &dev).unwrap();
        let e = m
            .load_bytes(&paper.policy_bytes().unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing") || e.contains("shape"), "{e}");
        let good = Networks::new(ModelPreset::Grid, 12, 12, 1, &dev)
            .unwrap()
            .policy_bytes()
            .unwrap();
        let e = m
            .load_bytes(&good[..good.len() / 2])
            .unwrap_err()
            .to_string();
        assert!(e.contains("safetensors"), "{e}");
        let e = m.load_bytes(b"garbage").unwrap_err().to_string();
        assert!(e.contains("safetensors"), "{e}");
    }

    #[test]
    fn sampling_follows_the_softmax() {
        // logits [0, ln 3, 0, 0]: probabilities [1/6, 1/2, 1/6, 1/6].
        let l = [0.0, 3f32.ln(), 0.0, 0.0];
        assert_eq!(sample_action(&l, 0.1), 0);
        assert_eq!(sample_action(&l, 0.2), 1);
        assert_eq!(sample_action(&l, 0.66), 1);
        assert_eq!(sample_action(&l, 0.67), 2);
        assert_eq!(sample_action(&l, 0.999_999), 3);
        assert_eq!(greedy_action(&l), 1);
    }
}
