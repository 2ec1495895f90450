//! ONNX export of a policy network (`learner export --onnx`): the network of
//! any preset as an ONNX graph (opset [`OPSET`], IR version [`IR_VERSION`])
//! of standard operators, with the weights as initializers, and the real
//! observations and Candle logits that check an exported graph against the
//! network (`--check-batch`). No IO here: the command writes the bytes.
//!
//! The graph is the network alone. Input [`INPUT`], float32 (N, C, H, W):
//! exactly the tensor [`PolicyModel::logits`] takes (C =
//! [`ModelPreset::channels`], (H, W) = [`ModelPreset::input_hw`] of the
//! trained grid, N the symbolic dimension [`BATCH`]); output [`OUTPUT`],
//! float32 (N, 4), the logits of up, down, left, right. What the caller
//! computes from a team step before the graph, per preset (as
//! [`cmappo_common::preset::encode_input`] does):
//!
//! - every preset: the five 0/1 planes of [`cmappo_common::obs::Channel`]
//!   (self, other agents, known walls, unknown, known free) of the team map;
//! - `ego`, `ego-frontier`, `ego-voronoi`: those planes rolled on a torus so
//!   that the agent sits at (H/2, W/2) (a window of the trained size on a
//!   larger map);
//! - `ego-frontier`, `ego-voronoi`: the sixth plane, the frontier progress
//!   (a BFS through known free cells to the nearest frontier cell, or to the
//!   agent's own frontier cells for `ego-voronoi`);
//! - `paper`: the five planes upsampled to 84 x 84 by nearest neighbour;
//! - `grid`, `vin`, `vin-far`, `vin-pure`, `vin-path`: the planes in the map's own
//!   frame, nothing more. For the `vin` presets the whole network is in the
//!   graph: the value iteration unrolled (`K` recurrent steps), the readout
//!   at the agent's cell (the first maximum of the self plane), V at its
//!   four neighbours (0 beyond the edge; for `vin-path` the cell itself),
//!   the features there, and the move mask (a known wall, another agent or
//!   the grid's edge at a neighbour lowers that move's logit by
//!   [`MASKED_LOGIT`]).
//!
//! docs/export.md says the same for users, with an onnxruntime example.

use std::collections::HashMap;

use candle_core::Tensor;
use cmappo_common::obs::Channel;
use cmappo_common::preset::{ModelPreset, encode_input};
use cmappo_common::{Action, CommonError, Env, EnvConfig, MapKind};
use cmappo_nn::nets::{
    MASKED_LOGIT, PATH_CLAMP, PATH_MIN_COST, PolicyModel, PolicyNet, sample_action,
};
use cmappo_nn::ops::path::ABSENT as PATH_ABSENT;
use cmappo_proto::onnx::attribute_proto::AttributeType;
use cmappo_proto::onnx::tensor_proto::DataType;
use cmappo_proto::onnx::tensor_shape_proto::{Dimension, dimension};
use cmappo_proto::onnx::type_proto;
use cmappo_proto::onnx::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, StringStringEntryProto,
    TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

/// The ONNX operator set the graph imports (default domain).
pub const OPSET: i64 = 17;
/// The ONNX IR version of the file.
pub const IR_VERSION: i64 = 8;
/// Name of the graph's input.
pub const INPUT: &str = "planes";
/// Name of the graph's output.
pub const OUTPUT: &str = "logits";
/// The symbolic batch dimension of input and output.
pub const BATCH: &str = "batch";

/// Why a policy could not be exported.
#[derive(Debug, Error)]
pub enum OnnxError {
    #[error("policy tensor {0:?} is missing")]
    Missing(String),
    #[error("policy tensor {name:?} has shape {got:?}, the {preset} preset expects {want:?}")]
    Shape {
        name: String,
        preset: ModelPreset,
        got: Vec<usize>,
        want: Vec<usize>,
    },
    #[error("the {preset} network does not match its preset: {msg}")]
    Network { preset: ModelPreset, msg: String },
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    #[error(transparent)]
    Common(#[from] CommonError),
}

/// The ONNX model of `model`'s policy network, as [`policy_graph`] builds
/// it, serialized.
pub fn policy_onnx(model: &PolicyModel) -> Result<Vec<u8>, OnnxError> {
    Ok(policy_graph(model)?.encode_to_vec())
}

/// The ONNX model of `model`'s policy network (see the module docs for
/// the input, the output and what stays outside the graph). Initializers
/// keep the checkpoint's tensor names (`policy.c1.weight`, ...), except the
/// value iteration's, which are [`cmappo_nn::nets::VinNet::transition`]'s
/// effective weights split into `vi.reward_taps`, `vi.value_taps` and
/// `vi.bias`.
pub fn policy_graph(model: &PolicyModel) -> Result<ModelProto, OnnxError> {
    if let PolicyNet::Goal(net) = model.net() {
        return crate::onnx_goals::goal_graph(model, net);
    }
    let preset = model.preset;
    let (ih, iw) = preset.input_hw(model.height, model.width);
    let c = preset.channels();
    let mut g = Builder::new(model);
    match model.net() {
        PolicyNet::Conv(_) => conv_graph(&mut g, ih, iw)?,
        PolicyNet::Vin(net) => vin_graph(&mut g, ih, iw, &net.transition()?)?,
        PolicyNet::Path(_) => path_graph(&mut g, ih, iw)?,
        // Returned above.
        PolicyNet::Goal(_) => {}
    }
    let doc = format!(
        "cmappo {preset} policy on a {}x{} grid: input {INPUT} float32 ({BATCH}, {c}, {ih}, {iw}) \
         (the planes PolicyModel takes; see docs/export.md for what is computed outside the \
         graph), output {OUTPUT} float32 ({BATCH}, 4): up, down, left, right.",
        model.height, model.width
    );
    let graph = GraphProto {
        node: g.nodes,
        name: Some(format!("cmappo_{}_policy", preset.name().replace('-', "_"))),
        initializer: g.inits,
        doc_string: Some(doc.clone()),
        input: vec![value_info(INPUT, &[None, Some(c), Some(ih), Some(iw)])],
        output: vec![value_info(OUTPUT, &[None, Some(Action::COUNT)])],
        value_info: Vec::new(),
    };
    Ok(model_proto(
        graph,
        doc,
        &[
            ("preset", preset.name().into()),
            ("grid_height", model.height.to_string()),
            ("grid_width", model.width.to_string()),
        ],
    ))
}

/// A model of `graph` (opset [`OPSET`], IR [`IR_VERSION`], producer
/// cmappo) with `doc` and the metadata entries `meta`.
pub(crate) fn model_proto(graph: GraphProto, doc: String, meta: &[(&str, String)]) -> ModelProto {
    ModelProto {
        ir_version: Some(IR_VERSION),
        opset_import: vec![OperatorSetIdProto {
            domain: Some(String::new()),
            version: Some(OPSET),
        }],
        producer_name: Some("cmappo".into()),
        producer_version: Some(env!("CARGO_PKG_VERSION").into()),
        domain: None,
        model_version: None,
        doc_string: Some(doc),
        graph: Some(graph),
        metadata_props: meta
            .iter()
            .map(|(k, v)| StringStringEntryProto {
                key: Some((*k).into()),
                value: Some(v.clone()),
            })
            .collect(),
    }
}

/// The nodes and initializers of a graph under construction.
pub(crate) struct Builder {
    pub(crate) preset: ModelPreset,
    pub(crate) tensors: HashMap<String, Tensor>,
    pub(crate) nodes: Vec<NodeProto>,
    pub(crate) inits: Vec<TensorProto>,
    pub(crate) next: usize,
}

impl Builder {
    /// An empty graph over the tensors of `model`.
    pub(crate) fn new(model: &PolicyModel) -> Self {
        Self {
            preset: model.preset,
            tensors: model.tensors().into_iter().collect(),
            nodes: Vec::new(),
            inits: Vec::new(),
            next: 0,
        }
    }

    /// The checkpoint's tensor `name`, checked to have shape `want`.
    pub(crate) fn tensor(&self, name: &str, want: &[usize]) -> Result<Vec<f32>, OnnxError> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| OnnxError::Missing(name.into()))?;
        if t.dims() != want {
            return Err(OnnxError::Shape {
                name: name.into(),
                preset: self.preset,
                got: t.dims().to_vec(),
                want: want.to_vec(),
            });
        }
        Ok(t.flatten_all()?.to_vec1::<f32>()?)
    }

    /// The checkpoint's tensor `name` as an initializer of the same name,
    /// checked to have shape `want`; returns its name.
    pub(crate) fn weight(&mut self, name: &str, want: &[usize]) -> Result<String, OnnxError> {
        let data = self.tensor(name, want)?;
        Ok(self.floats(name, want, &data))
    }

    /// A float32 initializer.
    pub(crate) fn floats(&mut self, name: &str, dims: &[usize], data: &[f32]) -> String {
        let raw = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.init(name, dims, DataType::Float, raw)
    }

    /// An int64 initializer.
    pub(crate) fn ints(&mut self, name: &str, data: &[i64]) -> String {
        let raw = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.init(name, &[data.len()], DataType::Int64, raw)
    }

    /// An initializer; a name given twice is one tensor (the constants'
    /// names say their values).
    pub(crate) fn init(
        &mut self,
        name: &str,
        dims: &[usize],
        ty: DataType,
        raw: Vec<u8>,
    ) -> String {
        if self.inits.iter().any(|t| t.name.as_deref() == Some(name)) {
            return name.into();
        }
        self.inits.push(TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: Some(ty as i32),
            name: Some(name.into()),
            raw_data: Some(raw),
            ..TensorProto::default()
        });
        name.into()
    }

    /// A node of one output, named after the operator and a counter.
    pub(crate) fn node(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        self.next += 1;
        let out = format!("{}_{}", op.to_ascii_lowercase(), self.next);
        self.node_to(op, inputs, attrs, &out)
    }

    /// A node whose one output is `out`.
    pub(crate) fn node_to(
        &mut self,
        op: &str,
        inputs: &[&str],
        attrs: Vec<AttributeProto>,
        out: &str,
    ) -> String {
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.into()],
            name: Some(format!("{op}_{}", self.nodes.len())),
            op_type: Some(op.into()),
            domain: None,
            attribute: attrs,
            doc_string: None,
        });
        out.into()
    }

    /// Conv of `x` with the checkpoint's `{layer}.weight` (O, C, k, k) and
    /// `{layer}.bias`, then the ReLU.
    fn conv_relu(
        &mut self,
        x: &str,
        layer: &str,
        (o, c, k): (usize, usize, usize),
        stride: usize,
        pad: usize,
    ) -> Result<String, OnnxError> {
        let w = self.weight(&format!("{layer}.weight"), &[o, c, k, k])?;
        let b = self.weight(&format!("{layer}.bias"), &[o])?;
        let y = self.node("Conv", &[x, &w, &b], conv_attrs(k, stride, pad));
        Ok(self.node("Relu", &[&y], Vec::new()))
    }

    /// Gemm of `x` (N, i) with the checkpoint's `{layer}.weight` (o, i)
    /// transposed and `{layer}.bias`, into `out` when given.
    fn gemm(
        &mut self,
        x: &str,
        layer: &str,
        (o, i): (usize, usize),
        out: Option<&str>,
    ) -> Result<String, OnnxError> {
        let w = self.weight(&format!("{layer}.weight"), &[o, i])?;
        let b = self.weight(&format!("{layer}.bias"), &[o])?;
        let attrs = vec![attr_int("transB", 1)];
        Ok(match out {
            Some(out) => self.node_to("Gemm", &[x, &w, &b], attrs, out),
            None => self.node("Gemm", &[x, &w, &b], attrs),
        })
    }

    /// `x[:, from..to]` along axis 1.
    fn channels(&mut self, x: &str, from: i64, to: i64) -> String {
        let s = self.ints(&format!("const.slice_start_{from}"), &[from]);
        let e = self.ints(&format!("const.slice_end_{to}"), &[to]);
        let a = self.ints("const.axis_1", &[1]);
        self.node("Slice", &[x, &s, &e, &a], Vec::new())
    }

    /// Reshape to `shape` (0 keeps that dimension: the batch).
    fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let name = format!(
            "const.shape_{}",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join("_")
                .replace('-', "m")
        );
        let s = self.ints(&name, shape);
        self.node("Reshape", &[x, &s], Vec::new())
    }
}

fn conv_attrs(k: usize, stride: usize, pad: usize) -> Vec<AttributeProto> {
    let (k, s, p) = (k as i64, stride as i64, pad as i64);
    vec![
        attr_ints("kernel_shape", &[k, k]),
        attr_ints("strides", &[s, s]),
        attr_ints("pads", &[p, p, p, p]),
    ]
}

pub(crate) fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Int as i32),
        i: Some(v),
        ..AttributeProto::default()
    }
}

pub(crate) fn attr_float(name: &str, v: f32) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Float as i32),
        f: Some(v),
        ..AttributeProto::default()
    }
}

pub(crate) fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Ints as i32),
        ints: v.to_vec(),
        ..AttributeProto::default()
    }
}

/// A float32 tensor value's name and shape (`None`: the batch dimension).
fn value_info(name: &str, dims: &[Option<usize>]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            denotation: None,
            value: Some(match d {
                Some(n) => dimension::Value::DimValue(*n as i64),
                None => dimension::Value::DimParam(BATCH.into()),
            }),
        })
        .collect();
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

/// [`cmappo_nn::nets::ConvNet`]: convolutions with ReLU, the flattening in
/// (C, h, w) order, the hidden layers with ReLU, the head.
fn conv_graph(g: &mut Builder, ih: usize, iw: usize) -> Result<(), OnnxError> {
    let preset = g.preset;
    let mut x = INPUT.to_string();
    let mut c = preset.channels();
    for (i, &(o, k, s, p)) in preset.convs().iter().enumerate() {
        x = g.conv_relu(&x, &format!("policy.c{}", i + 1), (o, c, k), s, p)?;
        c = o;
    }
    let (oh, ow) = preset.conv_out(ih, iw);
    x = g.node("Flatten", &[&x], vec![attr_int("axis", 1)]);
    let mut n = c * oh * ow;
    for (i, &hdn) in preset.hidden().iter().enumerate() {
        let y = g.gemm(&x, &format!("policy.f{}", i + 1), (hdn, n), None)?;
        x = g.node("Relu", &[&y], Vec::new());
        n = hdn;
    }
    g.gemm(&x, "policy.head", (Action::COUNT, n), Some(OUTPUT))?;
    Ok(())
}

/// [`cmappo_nn::nets::VinNet`] on an `h` x `w` grid, with `wm` its (A, 19)
/// value-iteration weights ([`cmappo_nn::nets::VinNet::transition`]), as
/// [`cmappo_nn::ops::vi`] computes them:
///
/// ```text
/// P   = conv(R, Wr) + b;  V_0 = max_a P
/// Q_k = P + conv(V_(k-1), Wv)  (k = 1 .. K);  V_k = max_a Q_k  (k < K)
/// ```
///
/// then Q_K at the agent's cell, V_K = max_a Q_K at its four neighbours
/// (zero padding beyond the edge), the features there, FC + ReLU, head,
/// and the move mask.
fn vin_graph(g: &mut Builder, h: usize, w: usize, wm: &Tensor) -> Result<(), OnnxError> {
    let preset = g.preset;
    let Some(spec) = preset.vin() else {
        return Err(OnnxError::Network {
            preset,
            msg: "a value-iteration network for a preset without one".into(),
        });
    };
    let (f, a, k) = (spec.features, spec.channels, spec.iterations);
    let cols = cmappo_nn::ops::vi::WEIGHT_COLS;
    if wm.dims() != [a, cols] {
        return Err(OnnxError::Network {
            preset,
            msg: format!(
                "transition weights {:?}, expected {:?}",
                wm.dims(),
                [a, cols]
            ),
        });
    }
    let hw = (h * w) as i64;
    // The two 3 x 3 convolutions (padding 1): features (N, F, H, W).
    let h1 = g.conv_relu(INPUT, "policy.c1", (f, preset.channels(), 3), 1, 1)?;
    let feat = g.conv_relu(&h1, "policy.c2", (f, f, 3), 1, 1)?;
    // The 1 x 1 reward map (N, 1, H, W): the `reward` linear layer as a conv.
    let rw = g
        .tensors
        .get("policy.reward.weight")
        .ok_or_else(|| OnnxError::Missing("policy.reward.weight".into()))?
        .clone();
    if rw.dims() != [1, f] {
        return Err(OnnxError::Shape {
            name: "policy.reward.weight".into(),
            preset,
            got: rw.dims().to_vec(),
            want: vec![1, f],
        });
    }
    let rw = g.floats(
        "policy.reward.weight_1x1",
        &[1, f, 1, 1],
        &rw.flatten_all()?.to_vec1::<f32>()?,
    );
    let rb = g.weight("policy.reward.bias", &[1])?;
    let r = g.node("Conv", &[&feat, &rw, &rb], conv_attrs(1, 1, 0));
    // The value iteration's effective weights.
    let wm = wm.to_vec2::<f32>()?;
    let taps = |from: usize| -> Vec<f32> {
        wm.iter()
            .flat_map(|row| row[from..from + 9].iter().copied())
            .collect()
    };
    let wr = g.floats("vi.reward_taps", &[a, 1, 3, 3], &taps(0));
    let wv = g.floats("vi.value_taps", &[a, 1, 3, 3], &taps(9));
    let bias: Vec<f32> = wm.iter().map(|row| row[18]).collect();
    let b = g.floats("vi.bias", &[a], &bias);
    let p = g.node("Conv", &[&r, &wr, &b], conv_attrs(3, 1, 1));
    let vmax = |g: &mut Builder, q: &str| {
        g.node(
            "ReduceMax",
            &[q],
            vec![attr_ints("axes", &[1]), attr_int("keepdims", 1)],
        )
    };
    let mut v = vmax(g, &p);
    let mut q = p.clone();
    for step in 1..=k {
        let c = g.node("Conv", &[&v, &wv], conv_attrs(3, 1, 1));
        q = g.node("Add", &[&p, &c], Vec::new());
        if step < k {
            v = vmax(g, &q);
        }
    }
    let v_k = vmax(g, &q);
    let cell = CellIndex::new(g, h, w);
    let pos3 = g.reshape(&cell.pos, &[0, 1, 1]);
    let at_cell = |g: &mut Builder, x: &str, ch: usize| {
        let flat = g.reshape(x, &[0, ch as i64, hw]);
        let shape = g.ints(&format!("const.expand_1_{ch}_1"), &[1, ch as i64, 1]);
        let idx = g.node("Expand", &[&pos3, &shape], Vec::new());
        let got = g.node("GatherElements", &[&flat, &idx], vec![attr_int("axis", 2)]);
        g.reshape(&got, &[0, ch as i64])
    };
    let q_here = at_cell(g, &q, a);
    let feat_here = at_cell(g, &feat, f);
    let zero = g.floats("const.zero", &[], &[0.0]);
    let v_around = cell.neighbours(g, &v_k, &zero);
    let readout: Vec<&str> = if spec.local_features {
        vec![&q_here, &v_around, &feat_here]
    } else {
        vec![&q_here, &v_around]
    };
    let z = g.node("Concat", &readout, vec![attr_int("axis", 1)]);
    let z = g.gemm(&z, "policy.f1", (spec.hidden, spec.readout()), None)?;
    let z = g.node("Relu", &[&z], Vec::new());
    let raw = g.gemm(&z, "policy.head", (Action::COUNT, spec.hidden), None)?;
    cell.masked_output(g, &raw);
    Ok(())
}

/// The agent's cell in a graph over `h` x `w` planes and the padded flat
/// indices of its four neighbours: what the `vin` and `vin-path` readouts
/// and their move mask read.
struct CellIndex {
    /// (N, 1) int64: the first maximum of the flattened self plane.
    pos: String,
    /// (N, 4) int64: the padded flat index, (y + 1)(W + 2) + x + 1, of the
    /// cell's neighbours up, down, left, right.
    around: String,
    /// Cells of a map padded by one on each side.
    padded: i64,
}

impl CellIndex {
    fn new(g: &mut Builder, h: usize, w: usize) -> Self {
        let hw = (h * w) as i64;
        let me = g.channels(INPUT, Channel::SelfPosition as i64, 1);
        let me = g.reshape(&me, &[0, hw]);
        let pos = g.node(
            "ArgMax",
            &[&me],
            vec![
                attr_int("axis", 1),
                attr_int("keepdims", 1),
                attr_int("select_last_index", 0),
            ],
        );
        // (y + 1)(W + 2) + x + 1 = pos + 2 y + W + 3.
        let wc = g.ints("const.width", &[w as i64]);
        let y = g.node("Div", &[&pos, &wc], Vec::new());
        let two = g.ints("const.two", &[2]);
        let y2 = g.node("Mul", &[&y, &two], Vec::new());
        let c0 = g.node("Add", &[&pos, &y2], Vec::new());
        let off = g.ints("const.width_plus_3", &[w as i64 + 3]);
        let centre = g.node("Add", &[&c0, &off], Vec::new());
        let deltas: Vec<i64> = Action::ALL
            .iter()
            .map(|act| {
                let (dy, dx) = act.delta();
                dy as i64 * (w as i64 + 2) + dx as i64
            })
            .collect();
        let deltas = g.ints("const.neighbour_offsets", &deltas);
        let around = g.node("Add", &[&centre, &deltas], Vec::new());
        Self {
            pos,
            around,
            padded: ((h + 2) * (w + 2)) as i64,
        }
    }

    /// A map (N, 1, H, W) padded by one cell of `fill` on each side, flat,
    /// read at the four neighbours: (N, 4).
    fn neighbours(&self, g: &mut Builder, x: &str, fill: &str) -> String {
        let pads = g.ints("const.pads_hw_1", &[0, 0, 1, 1, 0, 0, 1, 1]);
        let padded = g.node("Pad", &[x, &pads, fill], Vec::new());
        let flat = g.reshape(&padded, &[0, self.padded]);
        g.node(
            "GatherElements",
            &[&flat, &self.around],
            vec![attr_int("axis", 1)],
        )
    }

    /// The move mask added to `raw` (N, 4) into the graph's output: another
    /// agent or a known wall (> 0.5) at a neighbour, or the edge (padding
    /// 1), lowers the logit by MASKED_LOGIT.
    fn masked_output(&self, g: &mut Builder, raw: &str) {
        let half = g.floats("const.half", &[], &[0.5]);
        let others = g.channels(
            INPUT,
            Channel::OtherAgents as i64,
            Channel::OtherAgents as i64 + 1,
        );
        let walls = g.channels(
            INPUT,
            Channel::KnownWall as i64,
            Channel::KnownWall as i64 + 1,
        );
        let others = g.node("Greater", &[&others, &half], Vec::new());
        let walls = g.node("Greater", &[&walls, &half], Vec::new());
        let blocked = g.node("Or", &[&others, &walls], Vec::new());
        let blocked = g.node(
            "Cast",
            &[&blocked],
            vec![attr_int("to", DataType::Float as i64)],
        );
        let one = g.floats("const.one", &[], &[1.0]);
        let blocked = self.neighbours(g, &blocked, &one);
        let lower = g.floats("const.masked_logit", &[], &[-MASKED_LOGIT]);
        let mask = g.node("Mul", &[&blocked, &lower], Vec::new());
        g.node_to("Add", &[raw, &mask], Vec::new(), OUTPUT);
    }
}

/// [`cmappo_nn::nets::PathNet`] on an `h` x `w` grid, as
/// [`cmappo_nn::ops::path`] computes it: the two convolutions, the 1 x 1
/// maps, G = -2K sigmoid(-u), C = softplus(u') + PATH_MIN_COST (`vin-path-far`:
/// PATH_MIN_COST + (PATH_MAX_COST - PATH_MIN_COST) sigmoid(u')), K steps of
/// V = max(G, max over the four neighbours of V - C) (Pad with the op's
/// border value, four Slices, Max), the readout d = V at the neighbours
/// (the cell beyond the edge) - V at the cell, divided by C at the cell,
/// clamped, alpha d +
/// head(relu(f1(d))), and the move mask.
fn path_graph(g: &mut Builder, h: usize, w: usize) -> Result<(), OnnxError> {
    let preset = g.preset;
    let Some(spec) = preset.path() else {
        return Err(OnnxError::Network {
            preset,
            msg: "a max-plus value-iteration network for a preset without one".into(),
        });
    };
    let (f, k) = (spec.features, spec.iterations);
    let hw = (h * w) as i64;
    // With walls blocking, the convolutions do not see the self plane
    // (nets.rs, `PathTorso::logits`).
    let planes = if spec.walls {
        let mut keep = vec![1f32; preset.channels()];
        keep[Channel::SelfPosition as usize] = 0.0;
        let keep = g.floats("const.keep_but_self", &[1, keep.len(), 1, 1], &keep);
        g.node("Mul", &[INPUT, &keep], Vec::new())
    } else {
        INPUT.to_string()
    };
    let h1 = g.conv_relu(&planes, "policy.c1", (f, preset.channels(), 3), 1, 1)?;
    let feat = g.conv_relu(&h1, "policy.c2", (f, f, 3), 1, 1)?;
    // The 1 x 1 maps (N, 2, H, W): the `maps` linear layer as a conv.
    let mw = g.tensor("policy.maps.weight", &[2, f])?;
    let mw = g.floats("policy.maps.weight_1x1", &[2, f, 1, 1], &mw);
    let mb = g.weight("policy.maps.bias", &[2])?;
    let u = g.node("Conv", &[&feat, &mw, &mb], conv_attrs(1, 1, 0));
    let ug = g.channels(&u, 0, 1);
    let uc = g.channels(&u, 1, 2);
    let neg = g.node("Neg", &[&ug], Vec::new());
    let sig = g.node("Sigmoid", &[&neg], Vec::new());
    let floor = g.floats("const.goal_floor", &[], &[-2.0 * k as f32]);
    let mut goal = g.node("Mul", &[&sig, &floor], Vec::new());
    let sp = if spec.bounded_cost {
        let sig = g.node("Sigmoid", &[&uc], Vec::new());
        let span = g.floats(
            "const.cost_span",
            &[],
            &[cmappo_common::preset::PATH_MAX_COST - PATH_MIN_COST as f32],
        );
        g.node("Mul", &[&sig, &span], Vec::new())
    } else {
        g.node("Softplus", &[&uc], Vec::new())
    };
    let least = g.floats("const.min_cost", &[], &[PATH_MIN_COST as f32]);
    let mut cost = g.node("Add", &[&sp, &least], Vec::new());
    if spec.walls {
        let wall = g.channels(
            INPUT,
            Channel::KnownWall as i64,
            Channel::KnownWall as i64 + 1,
        );
        let big = g.floats("const.wall_cost", &[], &[cmappo_common::preset::WALL_COST]);
        let extra = g.node("Mul", &[&wall, &big], Vec::new());
        cost = g.node("Add", &[&cost, &extra], Vec::new());
        // Goals are cells to enter: the floor on a known wall and on the
        // agent's own cell (nets.rs, `PathTorso::maps`).
        let me = g.channels(
            INPUT,
            Channel::SelfPosition as i64,
            Channel::SelfPosition as i64 + 1,
        );
        let far = g.node("Max", &[&sig, &wall, &me], Vec::new());
        goal = g.node("Mul", &[&far, &floor], Vec::new());
    }
    // The recurrence, unrolled.
    let absent = g.floats("const.absent", &[], &[PATH_ABSENT]);
    let pads = g.ints("const.pads_hw_1", &[0, 0, 1, 1, 0, 0, 1, 1]);
    let axes = g.ints("const.axes_2_3", &[2, 3]);
    let (hi, wi) = (h as i64, w as i64);
    let windows: Vec<(String, String)> = [(0, 1), (2, 1), (1, 0), (1, 2)]
        .iter()
        .map(|&(dy, dx)| {
            (
                g.ints(&format!("const.window_start_{dy}_{dx}"), &[dy, dx]),
                g.ints(
                    &format!("const.window_end_{dy}_{dx}_{hi}_{wi}"),
                    &[dy + hi, dx + wi],
                ),
            )
        })
        .collect();
    // `vin-path-far`: as many steps as the grid has cells, the most a
    // value needs to settle (the op stops there; here the steps after it
    // change nothing).
    let mut v = goal.clone();
    for _ in 0..spec.steps(h, w) {
        let p = g.node("Pad", &[&v, &pads, &absent], Vec::new());
        let shifted: Vec<String> = windows
            .iter()
            .map(|(s, e)| g.node("Slice", &[&p, s, e, &axes], Vec::new()))
            .collect();
        let refs: Vec<&str> = shifted.iter().map(String::as_str).collect();
        let m = g.node("Max", &refs, Vec::new());
        let m = g.node("Sub", &[&m, &cost], Vec::new());
        v = g.node("Max", &[&goal, &m], Vec::new());
    }
    // The readout.
    let cell = CellIndex::new(g, h, w);
    let flat = g.reshape(&v, &[0, hw]);
    let here = g.node(
        "GatherElements",
        &[&flat, &cell.pos],
        vec![attr_int("axis", 1)],
    );
    let around = cell.neighbours(g, &v, &absent);
    let edge = g.floats("const.absent_half", &[], &[PATH_ABSENT / 2.0]);
    let beyond = g.node("Less", &[&around, &edge], Vec::new());
    let around = g.node("Where", &[&beyond, &here, &around], Vec::new());
    let d = g.node("Sub", &[&around, &here], Vec::new());
    let cost_flat = g.reshape(&cost, &[0, hw]);
    let cost_here = g.node(
        "GatherElements",
        &[&cost_flat, &cell.pos],
        vec![attr_int("axis", 1)],
    );
    let d = g.node("Div", &[&d, &cost_here], Vec::new());
    let lo = g.floats("const.path_clamp_lo", &[], &[-PATH_CLAMP as f32]);
    let hi = g.floats("const.path_clamp_hi", &[], &[PATH_CLAMP as f32]);
    let d = g.node("Clip", &[&d, &lo, &hi], Vec::new());
    let z = g.gemm(&d, "policy.f1", (spec.hidden, Action::COUNT), None)?;
    let z = g.node("Relu", &[&z], Vec::new());
    let raw = g.gemm(&z, "policy.head", (Action::COUNT, spec.hidden), None)?;
    let alpha = g.weight("policy.alpha", &[1])?;
    let direct = g.node("Mul", &[&d, &alpha], Vec::new());
    let raw = g.node("Add", &[&raw, &direct], Vec::new());
    cell.masked_output(g, &raw);
    Ok(())
}

/// Real observations of a policy's own task and Candle's logits on them:
/// what `learner export --check-batch` writes for comparing an exported
/// graph with the network.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckBatch {
    /// (rows, C, H, W) of the network input.
    pub shape: [usize; 4],
    /// The planes, row after row, as the policy's preset encodes them.
    pub planes: Vec<f32>,
    /// Candle's logits on `planes`, (rows, 4).
    pub logits: Vec<f32>,
}

/// `rows` observations (`rows` >= 1) from episodes of `env` (its size set
/// to the model's grid, whole map, `agents` agents, map kinds in turn from
/// `maps`) played by the model itself (sampled actions, seeded by `seed`),
/// encoded as evaluation encodes them ([`encode_input`]): the team step of
/// every fourth step, each agent a row; then Candle's logits on all rows
/// in one batch.
pub fn check_batch(
    model: &PolicyModel,
    env: &EnvConfig,
    maps: &[MapKind],
    agents: usize,
    rows: usize,
    seed: u64,
) -> Result<CheckBatch, OnnxError> {
    const STRIDE: u32 = 4;
    if rows == 0 || agents == 0 {
        return Err(OnnxError::Invalid(format!(
            "a check batch needs rows and agents, got {rows} rows of {agents} agents"
        )));
    }
    let preset = model.preset;
    let per = preset.input_len(model.height, model.width);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut planes = Vec::with_capacity(rows * per);
    let mut step_input = Vec::new();
    let mut episode = 0u64;
    while planes.len() < rows * per {
        let cfg = EnvConfig {
            height: model.height,
            width: model.width,
            agents,
            map_kind: maps
                .get(episode as usize % maps.len().max(1))
                .copied()
                .unwrap_or(env.map_kind),
            stage: cmappo_common::Stage::FULL,
            ..env.clone()
        };
        let mut e = Env::new(cfg, seed.wrapping_add(episode))?;
        episode += 1;
        let mut actions = vec![Action::Up; agents];
        while !e.is_done() && planes.len() < rows * per {
            let obs = e.observation();
            step_input.resize(agents * per, 0.0);
            encode_input(preset, &obs, &mut step_input);
            let logits = model.logits(&step_input, agents)?;
            if e.steps() % STRIDE == 0 {
                let room = rows * per - planes.len();
                planes.extend_from_slice(&step_input[..room.min(step_input.len())]);
            }
            for (a, l) in actions.iter_mut().zip(logits.chunks_exact(Action::COUNT)) {
                *a = Action::from_index(sample_action(l, rng.random::<f32>()));
            }
            e.step(&actions)?;
        }
    }
    let logits = model.logits(&planes, rows)?;
    let (ih, iw) = preset.input_hw(model.height, model.width);
    Ok(CheckBatch {
        shape: [rows, preset.channels(), ih, iw],
        planes,
        logits,
    })
}

/// The rows of `real` with the agent moved to the edge of the input: its
/// self plane cleared and a 1 put on each corner and each side's middle
/// cell in turn (8 rows, taken from the real rows in turn). Not states of
/// the task (its maps have an outer wall ring, so the agent never stands
/// on the edge), but inputs on which the readout and the move mask of
/// `vin` meet the grid's edge; then Candle's logits on them.
pub fn edge_batch(model: &PolicyModel, real: &CheckBatch) -> Result<CheckBatch, OnnxError> {
    let [n, c, h, w] = real.shape;
    let per = c * h * w;
    let cells = [
        (0, 0),
        (0, w - 1),
        (h - 1, 0),
        (h - 1, w - 1),
        (0, w / 2),
        (h - 1, w / 2),
        (h / 2, 0),
        (h / 2, w - 1),
    ];
    let mut planes = Vec::with_capacity(cells.len() * per);
    for (i, &(y, x)) in cells.iter().enumerate() {
        let src = &real.planes[(i % n.max(1)) * per..(i % n.max(1) + 1) * per];
        let start = planes.len();
        planes.extend_from_slice(src);
        let row = &mut planes[start..start + per];
        row[..h * w].fill(0.0);
        row[y * w + x] = 1.0;
    }
    let logits = model.logits(&planes, cells.len())?;
    Ok(CheckBatch {
        shape: [cells.len(), c, h, w],
        planes,
        logits,
    })
}

/// A little-endian float32 array in NumPy's `.npy` format (version 1.0):
/// the magic, the header dict padded with spaces to a multiple of 64
/// bytes, then the values in C order.
pub fn npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let dims = match shape {
        [d] => format!("({d},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {dims}, }}");
    // magic (6) + version (2) + length (2) + header + '\n'.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + 4 * data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for x in data {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use cmappo_common::preset::PRESETS;
    use cmappo_nn::nets::Networks;
    use std::collections::HashSet;

    /// Every operator the graphs use: all in the default domain at opset 17.
    const OPS: &[&str] = &[
        "Conv",
        "Relu",
        "Flatten",
        "Gemm",
        "ReduceMax",
        "Add",
        "Mul",
        "Div",
        "Slice",
        "Reshape",
        "ArgMax",
        "Expand",
        "GatherElements",
        "Pad",
        "Concat",
        "Greater",
        "Or",
        "Cast",
        // The goal network's.
        "MatMul",
        "LayerNormalization",
        "Transpose",
        "Gather",
        "Squeeze",
        "Unsqueeze",
        "Softmax",
        "Shape",
        "Less",
        "Where",
        // `goals-alone`'s choice of network: the count of agent tokens.
        "ReduceSum",
        // The max-plus value iteration's.
        "Neg",
        "Sigmoid",
        "Softplus",
        "Max",
        "Sub",
        "Clip",
    ];

    fn model(preset: ModelPreset, h: usize, w: usize) -> PolicyModel {
        let dev = Device::Cpu;
        let nets = Networks::new(preset, h, w, 3, &dev).unwrap();
        let m = PolicyModel::new(preset, h, w, &dev).unwrap();
        m.load_bytes(&nets.policy_bytes().unwrap()).unwrap();
        m
    }

    fn dims(v: &ValueInfoProto) -> Vec<dimension::Value> {
        let Some(type_proto::Value::TensorType(t)) = v.r#type.as_ref().unwrap().value.as_ref()
        else {
            panic!("not a tensor: {v:?}")
        };
        assert_eq!(t.elem_type, Some(DataType::Float as i32));
        let shape = t.shape.as_ref().unwrap();
        shape.dim.iter().map(|d| d.value.clone().unwrap()).collect()
    }

    #[test]
    fn every_preset_exports_a_well_formed_graph() {
        use dimension::Value::{DimParam, DimValue};
        for spec in &PRESETS {
            let preset = spec.preset;
            let (h, w) = (10, 12);
            let m = model(preset, h, w);
            let bytes = policy_onnx(&m).unwrap();
            let decoded = ModelProto::decode(bytes.as_slice()).unwrap();
            assert_eq!(decoded, policy_graph(&m).unwrap());
            assert_eq!(decoded.ir_version, Some(IR_VERSION));
            assert_eq!(decoded.opset_import.len(), 1);
            assert_eq!(decoded.opset_import[0].version, Some(OPSET));
            let g = decoded.graph.unwrap();
            if preset.goal_level() {
                // Three inputs and the per-candidate logits, every size
                // symbolic but the feature widths.
                let names: Vec<_> = g.input.iter().map(|i| i.name.clone().unwrap()).collect();
                let plen = m.net().goal().unwrap().patch_len();
                if plen == 0 {
                    assert_eq!(names, ["candidates", "agents", "key_bias"]);
                } else {
                    // `goals-patch`: the candidates' patches as a fourth.
                    assert_eq!(names, ["candidates", "agents", "key_bias", "patches"]);
                    assert_eq!(
                        dims(&g.input[3]),
                        vec![
                            DimParam("batch".into()),
                            DimParam("candidates".into()),
                            DimValue(plen as i64)
                        ]
                    );
                }
                assert_eq!(
                    dims(&g.input[0]),
                    vec![
                        DimParam("batch".into()),
                        DimParam("candidates".into()),
                        DimValue(cmappo_common::goals::GOAL_FEATURES as i64)
                    ]
                );
                assert_eq!(
                    dims(&g.output[0]),
                    vec![DimParam("batch".into()), DimParam("candidates".into())]
                );
            } else {
                let (ih, iw) = preset.input_hw(h, w);
                assert_eq!(g.input.len(), 1);
                assert_eq!(g.input[0].name.as_deref(), Some(INPUT));
                assert_eq!(
                    dims(&g.input[0]),
                    vec![
                        DimParam(BATCH.into()),
                        DimValue(preset.channels() as i64),
                        DimValue(ih as i64),
                        DimValue(iw as i64)
                    ],
                    "{preset}"
                );
                assert_eq!(g.output.len(), 1);
                assert_eq!(g.output[0].name.as_deref(), Some(OUTPUT));
                assert_eq!(
                    dims(&g.output[0]),
                    vec![DimParam(BATCH.into()), DimValue(4)]
                );
            }
            // Initializers: unique names, data of their shape.
            let mut known: HashSet<String> = HashSet::new();
            for t in &g.initializer {
                let name = t.name.clone().unwrap();
                assert!(known.insert(name.clone()), "{preset}: {name} twice");
                let n: i64 = t.dims.iter().product();
                let size = match t.data_type {
                    Some(x) if x == DataType::Float as i32 => 4,
                    Some(x) if x == DataType::Int64 as i32 => 8,
                    other => panic!("{name}: type {other:?}"),
                };
                assert_eq!(t.raw_data.as_ref().unwrap().len(), size * n as usize);
            }
            // Every policy tensor but the value iteration's raw ones is an
            // initializer under its own name.
            for (name, _) in m.tensors() {
                if !name.starts_with("policy.vi.")
                    && name != "policy.reward.weight"
                    && name != "policy.maps.weight"
                {
                    // The goal network's dense weights go in transposed.
                    let t = format!("{name}_t");
                    assert!(
                        known.contains(&name) || known.contains(&t),
                        "{preset}: {name} not exported"
                    );
                }
            }
            // Nodes in topological order: every input is the graph input, an
            // initializer or an earlier node's output; every value is
            // produced once; the last node writes the output.
            let mut used = HashSet::new();
            for i in &g.input {
                known.insert(i.name.clone().unwrap());
            }
            for node in &g.node {
                let op = node.op_type.as_deref().unwrap();
                assert!(OPS.contains(&op), "{preset}: operator {op}");
                for i in &node.input {
                    assert!(known.contains(i), "{preset}: {op} reads unknown {i}");
                    used.insert(i.clone());
                }
                for o in &node.output {
                    assert!(known.insert(o.clone()), "{preset}: {o} written twice");
                }
            }
            assert_eq!(
                g.node.last().unwrap().output,
                vec![OUTPUT.to_string()],
                "{preset}"
            );
            for t in &g.initializer {
                let name = t.name.as_ref().unwrap();
                assert!(used.contains(name), "{preset}: initializer {name} unused");
            }
            // vin: the recurrence unrolled, K + 1 maxima and K + 1 convs on R
            // and V.
            if let Some(v) = preset.vin() {
                let count = |op: &str| {
                    g.node
                        .iter()
                        .filter(|n| n.op_type.as_deref() == Some(op))
                        .count()
                };
                assert_eq!(count("ReduceMax"), v.iterations + 1, "{preset}");
                // c1, c2, the reward map, P, and K steps.
                assert_eq!(count("Conv"), 4 + v.iterations, "{preset}");
            }
        }
    }

    #[test]
    fn vin_far_exports_the_effective_value_taps() {
        let m = model(ModelPreset::VinFar, 8, 8);
        let g = policy_graph(&m).unwrap().graph.unwrap();
        let taps = g
            .initializer
            .iter()
            .find(|t| t.name.as_deref() == Some("vi.value_taps"))
            .unwrap();
        assert_eq!(taps.dims, vec![4, 1, 3, 3]);
        let v: Vec<f32> = taps
            .raw_data
            .as_ref()
            .unwrap()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        // VinNet::transition's columns 9..18: sigmoid(d) * softmax(w),
        // positive, each channel's nine summing to its discount, below 1.
        let PolicyNet::Vin(net) = m.net() else {
            panic!("vin-far is a value-iteration network")
        };
        let wm = net.transition().unwrap().to_vec2::<f32>().unwrap();
        for (ch, row) in v.chunks_exact(9).zip(&wm) {
            assert_eq!(ch, &row[9..18]);
            assert!(ch.iter().all(|&t| t > 0.0), "{ch:?}");
            let s: f32 = ch.iter().sum();
            assert!(s > 0.0 && s < 1.0, "{s}");
        }
    }

    #[test]
    fn a_wrong_shape_is_refused_by_name() {
        // A grid model of 10 x 10 holds f1 for 10 x 10: exporting it as if
        // it were 16 x 16 must fail on policy.f1.weight.
        let dev = Device::Cpu;
        let nets = Networks::new(ModelPreset::Grid, 10, 10, 1, &dev).unwrap();
        let m = PolicyModel::new(ModelPreset::Grid, 10, 10, &dev).unwrap();
        m.load_bytes(&nets.policy_bytes().unwrap()).unwrap();
        let mut g = Builder {
            preset: ModelPreset::Grid,
            tensors: m.tensors().into_iter().collect(),
            nodes: Vec::new(),
            inits: Vec::new(),
            next: 0,
        };
        let e = conv_graph(&mut g, 16, 16).unwrap_err().to_string();
        assert!(e.contains("policy.f1.weight"), "{e}");
    }

    #[test]
    fn check_batches_are_real_rows_and_candle_logits() {
        let m = model(ModelPreset::Vin, 8, 8);
        let env = EnvConfig::default();
        let b = check_batch(&m, &env, &[MapKind::Office, MapKind::Maze], 3, 10, 5).unwrap();
        assert_eq!(b.shape, [10, 5, 8, 8]);
        assert_eq!(b.planes.len(), 10 * 5 * 64);
        assert_eq!(b.logits, m.logits(&b.planes, 10).unwrap());
        for row in b.planes.chunks_exact(5 * 64) {
            // One self cell; the map planes partition the cells.
            assert_eq!(row[..64].iter().sum::<f32>(), 1.0);
            for c in 0..64 {
                let s = row[128 + c] + row[192 + c] + row[256 + c];
                assert_eq!(s, 1.0);
            }
        }
        let e = edge_batch(&m, &b).unwrap();
        assert_eq!(e.shape, [8, 5, 8, 8]);
        assert_eq!(e.planes[0], 1.0);
        // The corner agent's up and left moves are masked.
        assert!(e.logits[0] < e.logits[1] - 20.0 || e.logits[0] < e.logits[3] - 20.0);
    }

    #[test]
    fn npy_header_is_aligned_and_parsable() {
        let b = npy_f32(&[2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let len = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + len) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + len]).unwrap();
        assert!(header.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"));
        assert!(header.ends_with('\n'));
        assert_eq!(b.len(), 10 + len + 24);
        assert_eq!(&b[10 + len..10 + len + 4], &1f32.to_le_bytes());
        let one = npy_f32(&[4], &[0.0; 4]);
        let len = u16::from_le_bytes([one[8], one[9]]) as usize;
        let header = std::str::from_utf8(&one[10..10 + len]).unwrap();
        assert!(header.contains("'shape': (4,)"), "{header}");
    }
}
