//! ONNX export of the goal-level policy network (`goals` preset): the
//! pointer network of [`cmappo_nn::goalnet::GoalNet`] as a graph of
//! standard opset-17 operators, and a check batch of real decisions.
//!
//! Inputs (float32): [`CANDIDATES`] (N, C, 10), the candidates' features
//! ([`cmappo_common::goals::GOAL_FEATURES`]), [`AGENTS`] (N, A, 8), the agent
//! tokens ([`cmappo_common::goals::AGENT_FEATURES`], the deciding agent
//! first), and [`KEY_BIAS`] (N, C + A), 0 for a real token and -1e9 for
//! padding (candidates first, then agents); a `goals-patch` policy also
//! takes [`PATCHES`] (N, C, P), each candidate's team-map patch
//! (`cmappo_common::goals::Candidates::patches`, P =
//! `cmappo_common::goals::patch_len` of its `goals.patch`). Output
//! [`OUTPUT`] (N, C): one logit per candidate, exactly the key bias where it
//! is padding. N, C and A are symbolic. The candidates and their features
//! are computed outside the graph from the team map
//! (`cmappo_common::goals::candidates`, `agent_features`), as actors and
//! `learner eval` compute them.

use candle_core::Tensor;
use cmappo_common::goals::{AGENT_FEATURES, GOAL_FEATURES, patch_len, replay};
use cmappo_nn::nets::{GoalInputs, GoalNet, PolicyModel};
use cmappo_proto::onnx::tensor_proto::DataType;
use cmappo_proto::onnx::tensor_shape_proto::{Dimension, dimension};
use cmappo_proto::onnx::type_proto;
use cmappo_proto::onnx::{GraphProto, ModelProto, TensorShapeProto, TypeProto, ValueInfoProto};

use crate::onnx::{Builder, OUTPUT, OnnxError, attr_float, attr_int, attr_ints, model_proto};

/// Input names of the goal graph.
pub const CANDIDATES: &str = "candidates";
pub const AGENTS: &str = "agents";
pub const KEY_BIAS: &str = "key_bias";
/// The fourth input of a network that embeds candidate patches.
pub const PATCHES: &str = "patches";

/// The goal network's layers on the shared graph builder.
trait GoalLayers {
    fn linear(
        &mut self,
        x: &str,
        layer: &str,
        oi: (usize, usize),
        relu: bool,
    ) -> Result<String, OnnxError>;
    fn norm(&mut self, x: &str, layer: &str, d: usize) -> Result<String, OnnxError>;
    /// `x W^T` for a layer without a bias.
    fn matmul_t(&mut self, x: &str, layer: &str, oi: (usize, usize)) -> Result<String, OnnxError>;
}

impl GoalLayers for Builder {
    /// `x W^T + b` over the last axis of `x` for the checkpoint's
    /// `{layer}.weight` (o, i) (stored transposed as `{layer}.weight_t`)
    /// and `{layer}.bias`; through a ReLU when `relu`.
    fn linear(
        &mut self,
        x: &str,
        layer: &str,
        (o, i): (usize, usize),
        relu: bool,
    ) -> Result<String, OnnxError> {
        let y = self.matmul_t(x, layer, (o, i))?;
        let b = self.weight(&format!("{layer}.bias"), &[o])?;
        let y = self.node("Add", &[&y, &b], Vec::new());
        Ok(if relu {
            self.node("Relu", &[&y], Vec::new())
        } else {
            y
        })
    }

    /// `x W^T` for the checkpoint's `{layer}.weight` (o, i), stored
    /// transposed as `{layer}.weight_t`.
    fn matmul_t(
        &mut self,
        x: &str,
        layer: &str,
        (o, i): (usize, usize),
    ) -> Result<String, OnnxError> {
        let w = self.tensor(&format!("{layer}.weight"), &[o, i])?;
        let mut wt = vec![0f32; o * i];
        for r in 0..o {
            for c in 0..i {
                wt[c * o + r] = w[r * i + c];
            }
        }
        let wt = self.floats(&format!("{layer}.weight_t"), &[i, o], &wt);
        Ok(self.node("MatMul", &[x, &wt], Vec::new()))
    }

    fn norm(&mut self, x: &str, layer: &str, d: usize) -> Result<String, OnnxError> {
        let w = self.weight(&format!("{layer}.weight"), &[d])?;
        let b = self.weight(&format!("{layer}.bias"), &[d])?;
        Ok(self.node(
            "LayerNormalization",
            &[x, &w, &b],
            vec![
                attr_int("axis", -1),
                attr_float("epsilon", cmappo_nn::ops::attn::NORM_EPS),
            ],
        ))
    }
}

fn value_info(name: &str, dims: &[&str], fixed: Option<usize>) -> ValueInfoProto {
    let mut dim: Vec<Dimension> = dims
        .iter()
        .map(|d| Dimension {
            denotation: None,
            value: Some(dimension::Value::DimParam((*d).into())),
        })
        .collect();
    if let Some(n) = fixed {
        dim.push(Dimension {
            denotation: None,
            value: Some(dimension::Value::DimValue(n as i64)),
        });
    }
    ValueInfoProto {
        name: Some(name.into()),
        r#type: Some(TypeProto {
            denotation: None,
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: Some(DataType::Float as i32),
                shape: Some(TensorShapeProto { dim }),
            })),
        }),
        doc_string: None,
    }
}

/// The scores (N, C) of the pointer network whose tensors are `{p}.*`
/// (`policy`, or `policy.alone` for a team of one), before the padding's;
/// `c` is the candidate count (a 1-element int64 value) and `bias` the
/// key bias as (N, 1, 1, T), both computed once per graph.
fn pointer_scores(
    g: &mut Builder,
    p: &str,
    spec: cmappo_common::preset::GoalNetSpec,
    (c, bias): (&str, &str),
) -> Result<String, OnnxError> {
    let (d, heads, f) = (spec.width, spec.heads, spec.ffn);
    let dh = d / heads;
    let plen = patch_len(spec.patch);
    let ec = if plen == 0 {
        g.linear(CANDIDATES, &format!("{p}.cand"), (d, GOAL_FEATURES), true)?
    } else {
        // As `GoalNet::forward`: the features' layer and the patches' (no
        // bias) summed before the ReLU.
        let own = g.linear(CANDIDATES, &format!("{p}.cand"), (d, GOAL_FEATURES), false)?;
        let seen = g.matmul_t(
            PATCHES,
            &format!("{p}.{}", cmappo_nn::goalnet::PATCH_LAYER),
            (d, plen),
        )?;
        let sum = g.node("Add", &[&own, &seen], Vec::new());
        g.node("Relu", &[&sum], Vec::new())
    };
    let ea = g.linear(AGENTS, &format!("{p}.agent"), (d, AGENT_FEATURES), true)?;
    let mut x = g.node("Concat", &[&ec, &ea], vec![attr_int("axis", 1)]);
    let qkv_shape = g.ints("const.qkv_shape", &[0, 0, 3, heads as i64, dh as i64]);
    let tok_shape = g.ints("const.token_shape", &[0, 0, d as i64]);
    let scale = g.floats("const.attention_scale", &[], &[1.0 / (dh as f32).sqrt()]);
    for i in 0..spec.layers {
        let p = format!("{p}.b{i}");
        let h = g.norm(&x, &format!("{p}.norm1"), d)?;
        let qkv = g.linear(&h, &format!("{p}.qkv"), (3 * d, d), false)?;
        let qkv = g.node("Reshape", &[&qkv, &qkv_shape], Vec::new());
        // (N, T, 3, H, dh) -> (3, N, H, T, dh).
        let qkv = g.node(
            "Transpose",
            &[&qkv],
            vec![attr_ints("perm", &[2, 0, 3, 1, 4])],
        );
        let part = |g: &mut Builder, k: i64| {
            let idx = g.ints(&format!("const.index_{k}"), &[k]);
            let t = g.node("Gather", &[&qkv, &idx], vec![attr_int("axis", 0)]);
            let axis0 = g.ints("const.axes_0", &[0]);
            g.node("Squeeze", &[&t, &axis0], Vec::new())
        };
        let (q, k, v) = (part(g, 0), part(g, 1), part(g, 2));
        let kt = g.node("Transpose", &[&k], vec![attr_ints("perm", &[0, 1, 3, 2])]);
        let s = g.node("MatMul", &[&q, &kt], Vec::new());
        let s = g.node("Mul", &[&s, &scale], Vec::new());
        let s = g.node("Add", &[&s, bias], Vec::new());
        let pr = g.node("Softmax", &[&s], vec![attr_int("axis", -1)]);
        let o = g.node("MatMul", &[&pr, &v], Vec::new());
        let o = g.node("Transpose", &[&o], vec![attr_ints("perm", &[0, 2, 1, 3])]);
        let o = g.node("Reshape", &[&o, &tok_shape], Vec::new());
        let o = g.linear(&o, &format!("{p}.out"), (d, d), false)?;
        x = g.node("Add", &[&x, &o], Vec::new());
        let h = g.norm(&x, &format!("{p}.norm2"), d)?;
        let h = g.linear(&h, &format!("{p}.ff1"), (f, d), true)?;
        let h = g.linear(&h, &format!("{p}.ff2"), (d, f), false)?;
        x = g.node("Add", &[&x, &h], Vec::new());
    }
    // The candidate tokens: the first C of the T.
    let one = g.ints("const.index_1", &[1]);
    let two = g.ints("const.index_2", &[2]);
    let zero = g.ints("const.zero", &[0]);
    let x = g.node("Slice", &[&x, &zero, c, &one], Vec::new());
    let h = g.norm(&x, &format!("{p}.norm"), d)?;
    let h = g.linear(&h, &format!("{p}.score1"), (d, d), true)?;
    let s = g.linear(&h, &format!("{p}.score2"), (1, d), false)?;
    Ok(g.node("Squeeze", &[&s, &two], Vec::new()))
}

/// The ONNX model of a `goals` policy (see the module docs). A
/// `goals-alone` policy holds both of its networks: each row takes the
/// scores of the network for a team of one where its key bias has a single
/// real agent token, the team network's otherwise, as
/// [`GoalNet::forward`] chooses.
pub fn goal_graph(model: &PolicyModel, net: &GoalNet) -> Result<ModelProto, OnnxError> {
    let plen = net.patch_len();
    let mut g = Builder::new(model);
    let shape = g.node("Shape", &[CANDIDATES], Vec::new());
    let one = g.ints("const.index_1", &[1]);
    let two = g.ints("const.index_2", &[2]);
    let zero = g.ints("const.zero", &[0]);
    let c = g.node("Slice", &[&shape, &one, &two], Vec::new());
    let axes12 = g.ints("const.axes_1_2", &[1, 2]);
    let bias = g.node("Unsqueeze", &[KEY_BIAS, &axes12], Vec::new());
    let mut s = pointer_scores(&mut g, "policy", net.spec, (&c, &bias))?;
    if let Some(alone) = &net.alone {
        let sa = pointer_scores(&mut g, "policy.alone", alone.spec, (&c, &bias))?;
        let end = g.ints("const.int64_max", &[i64::MAX]);
        let abias = g.node("Slice", &[KEY_BIAS, &c, &end, &one], Vec::new());
        let real = g.floats("const.real_below", &[], &[-1.0]);
        let is_real = g.node("Greater", &[&abias, &real], Vec::new());
        let is_real = g.node(
            "Cast",
            &[&is_real],
            vec![attr_int("to", DataType::Float as i64)],
        );
        let agents = g.node(
            "ReduceSum",
            &[&is_real, &one],
            vec![attr_int("keepdims", 1)],
        );
        let below_two = g.floats("const.one_and_a_half", &[], &[1.5]);
        let solo = g.node("Less", &[&agents, &below_two], Vec::new());
        s = g.node("Where", &[&solo, &sa, &s], Vec::new());
    }
    let cbias = g.node("Slice", &[KEY_BIAS, &zero, &c, &one], Vec::new());
    let real = g.floats("const.real_below", &[], &[-1.0]);
    let pad = g.node("Less", &[&cbias, &real], Vec::new());
    g.node_to("Where", &[&pad, &cbias, &s], Vec::new(), OUTPUT);
    let patches = if plen > 0 {
        format!(
            ", {PATCHES} float32 (batch, candidates, {plen}) (goals.patch = {})",
            net.spec.patch
        )
    } else {
        String::new()
    };
    let doc = format!(
        "cmappo goals policy (a pointer over candidate goals): inputs {CANDIDATES} float32 \
         (batch, candidates, {GOAL_FEATURES}), {AGENTS} float32 (batch, agents, {AGENT_FEATURES}), \
         {KEY_BIAS} float32 (batch, candidates + agents), 0 or -1e9 for padding{patches}; output \
         {OUTPUT} float32 (batch, candidates). See docs/export.md."
    );
    let mut input = vec![
        value_info(CANDIDATES, &["batch", "candidates"], Some(GOAL_FEATURES)),
        value_info(AGENTS, &["batch", "agents"], Some(AGENT_FEATURES)),
        value_info(KEY_BIAS, &["batch", "tokens"], None),
    ];
    if plen > 0 {
        input.push(value_info(PATCHES, &["batch", "candidates"], Some(plen)));
    }
    let graph = GraphProto {
        node: g.nodes,
        name: Some("cmappo_goals_policy".into()),
        initializer: g.inits,
        doc_string: Some(doc.clone()),
        input,
        output: vec![value_info(OUTPUT, &["batch", "candidates"], None)],
        value_info: Vec::new(),
    };
    Ok(model_proto(
        graph,
        doc,
        &[("preset", model.preset.name().into())],
    ))
}

/// Real decisions of the model's own task and Candle's logits on them:
/// what `learner export --onnx --check-batch` writes for a `goals` policy.
#[derive(Debug, Clone)]
pub struct GoalCheckBatch {
    /// (N, C, 10), (N, A, 8), (N, C + A), (N, C).
    pub candidates: (Vec<usize>, Vec<f32>),
    pub agents: (Vec<usize>, Vec<f32>),
    pub key_bias: (Vec<usize>, Vec<f32>),
    pub logits: (Vec<usize>, Vec<f32>),
    /// (N, C, P) for a network that embeds candidate patches.
    pub patches: Option<(Vec<usize>, Vec<f32>)>,
}

/// `rows` decisions (at least 1) from the model playing its own run
/// configuration (`rollout`, a few environments), rebuilt as the learner
/// rebuilds them, padded to the batch's largest, with Candle's logits.
pub fn goal_check_batch(
    model: &PolicyModel,
    weights: &[u8],
    rollout: cmappo_actor::rollout::RolloutConfig,
    rows: usize,
) -> Result<GoalCheckBatch, OnnxError> {
    use cmappo_actor::rollout::RolloutWorker;
    let err = |e: String| OnnxError::Invalid(e);
    let (cfg, scan) = (rollout.goals, rollout.env.scan_range);
    let mut w = RolloutWorker::new(rollout, weights, 0, cmappo_common::Stage::FULL)
        .map_err(|e| err(e.to_string()))?;
    let (mut segs, mut ended) = (Vec::new(), Vec::new());
    let mut inputs = Vec::new();
    let mut steps = 0;
    while inputs.len() < rows {
        w.step(&mut segs, &mut ended)
            .map_err(|e| err(e.to_string()))?;
        steps += 1;
        if steps % 32 == 0 {
            w.flush(&mut segs);
        }
        for s in segs.drain(..) {
            for d in replay(&s, cfg, scan)?.into_iter().flatten() {
                inputs.push(d);
            }
        }
        if steps > 100_000 {
            return Err(err(format!(
                "only {} decisions in {steps} steps",
                inputs.len()
            )));
        }
    }
    // Every fourth, for variety, then the first ones to fill the batch.
    let mut picked: Vec<_> = inputs.iter().step_by(4).take(rows).collect();
    picked.extend(inputs.iter().take(rows - picked.len()));
    let net = model
        .net()
        .goal()
        .ok_or_else(|| err("not a goal network".into()))?;
    let x = GoalInputs::with_patches(
        picked
            .iter()
            .map(|d| (&d.candidates[..], &d.agents[..], &d.patches[..])),
        net.patch_len(),
        &candle_core::Device::Cpu,
    )?;
    let logits = net.forward(&x)?;
    let dims = |t: &Tensor| t.dims().to_vec();
    let flat = |t: &Tensor| t.flatten_all().and_then(|x| x.to_vec1::<f32>());
    let key_bias = Tensor::cat(&[&x.cand_bias, &x.agent_bias], 1)?;
    Ok(GoalCheckBatch {
        candidates: (dims(&x.cands), flat(&x.cands)?),
        agents: (dims(&x.agents), flat(&x.agents)?),
        key_bias: (dims(&key_bias), flat(&key_bias)?),
        logits: (dims(&logits), flat(&logits)?),
        patches: match &x.patches {
            Some(p) => Some((dims(p), flat(p)?)),
            None => None,
        },
    })
}
