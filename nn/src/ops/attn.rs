//! The goal network's two Transformer ops as one Candle node each, with
//! their backward: layer norm over the last dimension, and multi-head
//! self-attention over a batch of padded token sets.
//!
//! Written out in Candle's own ops these were a dozen graph nodes each
//! (broadcast means, a strided softmax, a batched matmul per head, the
//! transposes between them), and at the goal network's sizes (tens of
//! tokens of width 32) a node's fixed cost, not its arithmetic, set the
//! speed: a policy step at minibatch 256 took 140 ms. Here each is one node
//! over plain slices, and each backward is one op over its inputs where
//! they are: the norm's recomputes the row statistics, the attention's
//! reads the probabilities its forward kept (recomputing them cost a third
//! of its backward). The attention's products (per set and head: Q K^T,
//! P V, and in the backward dO V^T, P^T dO, dS K, dS^T Q) run on the GEMM
//! kernels ([`crate::ops::matmul`], AVX2/AVX-512 where the CPU has them)
//! over strided views of qkv, nothing copied out: hand-written loops in the
//! binaries' baseline SSE2 were 20-40% slower end to end. Checked against
//! the composed Candle ops, forward and gradients, in the tests below.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, bail};

use crate::ops::geom::f32_slice;
use crate::ops::matmul::{View, matmul, wrap};

/// Layer-norm epsilon (PyTorch's default).
pub const NORM_EPS: f32 = 1e-5;

/// The dot product of two equally long slices in eight independent lanes,
/// which the compiler keeps in one vector register (a plain `zip().sum()`
/// is one serial chain of additions).
#[inline(always)]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// y += a x, elementwise.
#[inline(always)]
pub(crate) fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

/// (x (n, d), weight (d), bias (d)) -> (n, d): per row
/// (x - mean) / sqrt(var + eps) * weight + bias, var the biased variance.
#[derive(Debug, Clone, Copy)]
pub struct LayerNorm {
    pub n: usize,
    pub d: usize,
}

/// A row's mean and 1 / sqrt(var + eps).
#[inline(always)]
fn stats(x: &[f32]) -> (f32, f32) {
    let d = x.len() as f32;
    let mean = lanes_sum(x, |v| v) / d;
    let var = lanes_sum(x, |v| (v - mean) * (v - mean)) / d;
    (mean, 1.0 / (var + NORM_EPS).sqrt())
}

/// The sum of `f` over a slice in eight independent lanes, then pairwise
/// over the lanes (a plain `iter().sum()` is one serial chain of additions,
/// which set the layer norm's speed at the goal network's width of 32).
#[inline(always)]
fn lanes_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let c = x.chunks_exact(8);
    let tail: f32 = c.remainder().iter().map(|&v| f(v)).sum();
    for ch in c {
        for l in 0..8 {
            acc[l] += f(ch[l]);
        }
    }
    ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7])) + tail
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "cmappo-layer-norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, d) = (self.n, self.d);
        let x = f32_slice(self.name(), xs, xl, n * d)?;
        let w = f32_slice(self.name(), ws, wl, d)?;
        let b = f32_slice(self.name(), bs, bl, d)?;
        let mut y = vec![0f32; n * d];
        layer_norm_rows(x, w, b, &mut y);
        Ok((CpuStorage::F32(y), (n, d).into()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, d) = (self.n, self.d);
        // One op over the gradient, x and the weight where they are (no
        // copies out), its three results packed in one tensor.
        let packed = grad
            .contiguous()?
            .apply_op3_no_bwd(x, w, &LayerNormGrad(*self))?;
        Ok((
            Some(packed.narrow(0, 0, n * d)?.reshape((n, d))?),
            Some(packed.narrow(0, n * d, d)?),
            Some(packed.narrow(0, n * d + d, d)?),
        ))
    }
}

/// The layer norm's backward: (dY (n, d), x (n, d), weight (d)) -> dx, dw
/// and db packed in one vector of `n d + 2 d`.
#[derive(Debug, Clone, Copy)]
struct LayerNormGrad(LayerNorm);

impl CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "cmappo-layer-norm-grad"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, d) = (self.0.n, self.0.d);
        let g = f32_slice(self.name(), gs, gl, n * d)?;
        let xv = f32_slice(self.name(), xs, xl, n * d)?;
        let wv = f32_slice(self.name(), ws, wl, d)?;
        let mut out = vec![0f32; n * d + 2 * d];
        let (dx, dwb) = out.split_at_mut(n * d);
        let (dw, db) = dwb.split_at_mut(d);
        let mut xhat = vec![0f32; d];
        let mut dxhat = vec![0f32; d];
        for r in 0..n {
            let xr = &xv[r * d..(r + 1) * d];
            let gr = &g[r * d..(r + 1) * d];
            let (mean, inv) = stats(xr);
            for j in 0..d {
                xhat[j] = (xr[j] - mean) * inv;
                dxhat[j] = gr[j] * wv[j];
                dw[j] += gr[j] * xhat[j];
                db[j] += gr[j];
            }
            let (sum, dot) = (lanes_sum(&dxhat, |v| v), dot(&dxhat, &xhat));
            let dr = &mut dx[r * d..(r + 1) * d];
            let k = d as f32;
            for j in 0..d {
                dr[j] = inv / k * (k * dxhat[j] - sum - xhat[j] * dot);
            }
        }
        Ok((CpuStorage::F32(out), (n * d + 2 * d).into()))
    }
}

/// The layer norm of each row of `x` (rows of `w.len()`) into `y`.
pub fn layer_norm_rows(x: &[f32], w: &[f32], b: &[f32], y: &mut [f32]) {
    let d = w.len();
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let (mean, inv) = stats(xr);
        for j in 0..d {
            yr[j] = (xr[j] - mean) * inv * w[j] + b[j];
        }
    }
}

/// Layer norm of `x` (n, d) with `weight` and `bias` (d).
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (n, d) = x.dims2()?;
    if weight.dims() != [d] || bias.dims() != [d] {
        bail!(
            "layer norm of width {d} with weight {:?} and bias {:?}",
            weight.dims(),
            bias.dims()
        );
    }
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNorm { n, d },
    )
}

/// (qkv (b * t, 3 d), key bias (b, t)) -> (b * t, d): for each of the b
/// sets of t tokens and each of `heads` heads (width d / heads), softmax(q
/// k^T / sqrt(d / heads) + key bias) v. A token's q, k and v are its qkv
/// row's thirds, each split into heads in order. The key bias (0 for a
/// token, a large negative number for padding) gets no gradient.
#[derive(Debug, Clone, Copy)]
pub struct Attention {
    pub b: usize,
    pub t: usize,
    pub d: usize,
    pub heads: usize,
}

impl Attention {
    fn dh(&self) -> usize {
        self.d / self.heads
    }
}

/// Softmax of one row of scores in place (the maximum subtracted first).
#[inline(always)]
fn softmax_in_place(p: &mut [f32]) {
    let m = p.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    for pu in p.iter_mut() {
        *pu = exp_nonpositive(*pu - m);
    }
    let inv = 1.0 / lanes_sum(p, |v| v);
    for pu in p.iter_mut() {
        *pu *= inv;
    }
}

/// `e^x` for `x <= 0` (a score minus the row's maximum), as a loop body
/// the compiler vectorizes (`f32::exp` is a call per element). With
/// `x = k ln 2 + r` and `|r| <= ln 2 / 2`: Cephes' degree-6 polynomial for
/// `e^r` (within 3e-7 of `f32::exp`, relative; tested below), times `2^k`
/// put in the exponent bits; 0 below -87, where `e^x` leaves the normal
/// floats, so that a padding key's probability is exactly 0.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split in two so that k ln 2 is exact in the high part.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 x 2^23: adding and subtracting it rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.max(-87.0);
    let k = (xc * LOG2_E + ROUND) - ROUND;
    let r = (xc - k * LN2_HI) - k * LN2_LO;
    let poly = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2)
        * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let er = 1.0 + r + r * r * poly;
    let scale = f32::from_bits((((k as i32) + 127) as u32) << 23);
    if x < -87.0 { 0.0 } else { er * scale }
}

impl Attention {
    /// Every query's probabilities, set by set and head by head: row `i`
    /// of set `s`'s head `head` at `((s * heads + head) * t + i) * t`.
    /// Scores are `key bias + q . (k / sqrt(dh))`.
    pub fn probs_all(&self, qkv: &[f32], bias: &[f32]) -> Result<Vec<f32>> {
        let (b, t, d, dh, heads) = (self.b, self.t, self.d, self.dh(), self.heads);
        let scale = 1.0 / (dh as f32).sqrt();
        let mut all = vec![0f32; b * heads * t * t];
        for (sh, block) in all.chunks_exact_mut(t * t).enumerate() {
            let (s, head) = (sh / heads, sh % heads);
            let base = s * t * 3 * d + head * dh;
            // S = Q K^T on the GEMM kernels (strided views of qkv).
            matmul(
                block,
                t,
                self.tokens(&qkv[base..]),
                self.tokens(&qkv[base + d..]).t(),
                false,
            )
            .map_err(|e| wrap("cmappo-attention", e))?;
            let key_bias = &bias[s * t..(s + 1) * t];
            for p in block.chunks_exact_mut(t) {
                for (x, &kb) in p.iter_mut().zip(key_bias) {
                    *x = *x * scale + kb;
                }
                softmax_in_place(p);
            }
        }
        Ok(all)
    }

    /// One head's q, k or v rows of one set: a (t, dh) view of `qkv` from
    /// the first token's entry on, rows 3 d apart.
    fn tokens<'a>(&self, from: &'a [f32]) -> View<'a> {
        View {
            data: from,
            rows: self.t,
            cols: self.dh(),
            rs: 3 * self.d,
            cs: 1,
        }
    }

    /// The output from the probabilities of [`Self::probs_all`]: `qkv`
    /// (b t, 3 d) into `out` (b t, d): per set and head O = P V on the
    /// GEMM kernels, written into that head's columns of the set's rows.
    pub fn forward_from(&self, qkv: &[f32], probs: &[f32], out: &mut [f32]) -> Result<()> {
        let (t, d, dh, heads) = (self.t, self.d, self.dh(), self.heads);
        for (sh, p) in probs.chunks_exact(t * t).enumerate() {
            let (s, head) = (sh / heads, sh % heads);
            let v = self.tokens(&qkv[s * t * 3 * d + 2 * d + head * dh..]);
            matmul(
                &mut out[s * t * d + head * dh..],
                d,
                View::rows(p, t, t),
                v,
                false,
            )
            .map_err(|e| wrap("cmappo-attention", e))?;
        }
        Ok(())
    }

    /// The forward pass on slices: `qkv` (b t, 3 d), `bias` (b t), into
    /// `out` (b t, d), which must start at zero.
    pub fn forward_slices(&self, qkv: &[f32], bias: &[f32], out: &mut [f32]) -> Result<()> {
        let probs = self.probs_all(qkv, bias)?;
        self.forward_from(qkv, &probs, out)
    }
}

/// The graph node of [`Attention`]: its forward keeps the probabilities,
/// which its backward reads instead of computing them again (a third of
/// the attention's backward was that recomputation).
#[derive(Debug, Clone)]
struct AttentionOp {
    shape: Attention,
    probs: Arc<Mutex<Vec<f32>>>,
}

impl CustomOp2 for AttentionOp {
    fn name(&self) -> &'static str {
        "cmappo-attention"
    }

    fn cpu_fwd(
        &self,
        qs: &CpuStorage,
        ql: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, t, d) = (self.shape.b, self.shape.t, self.shape.d);
        let qkv = f32_slice(self.name(), qs, ql, b * t * 3 * d)?;
        let bias = f32_slice(self.name(), bs, bl, b * t)?;
        let mut out = vec![0f32; b * t * d];
        let probs = self.shape.probs_all(qkv, bias)?;
        self.shape.forward_from(qkv, &probs, &mut out)?;
        if let Ok(mut saved) = self.probs.lock() {
            *saved = probs;
        }
        Ok((CpuStorage::F32(out), (b * t, d).into()))
    }

    fn bwd(
        &self,
        qkv: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dq = grad
            .contiguous()?
            .apply_op3_no_bwd(qkv, bias, &AttentionGrad(self.clone()))?;
        Ok((Some(dq), None))
    }
}

/// The attention's backward as an op of its own over the output's
/// gradient, `qkv` and the key bias, so that it reads all three where they
/// are instead of copying them out: (dO (b t, d), qkv, bias) -> dqkv. It
/// holds the forward's node, whose probabilities it takes.
#[derive(Debug, Clone)]
struct AttentionGrad(AttentionOp);

impl CustomOp3 for AttentionGrad {
    fn name(&self) -> &'static str {
        "cmappo-attention-grad"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        qs: &CpuStorage,
        ql: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.0.shape;
        let (b, t, d, dh, heads) = (op.b, op.t, op.d, op.dh(), op.heads);
        let g = f32_slice(self.name(), gs, gl, b * t * d)?;
        let q = f32_slice(self.name(), qs, ql, b * t * 3 * d)?;
        let bv = f32_slice(self.name(), bs, bl, b * t)?;
        let scale = 1.0 / (dh as f32).sqrt();
        let mut dq = vec![0f32; b * t * 3 * d];
        // The forward's probabilities, taken (a second backward through the
        // same node, or a poisoned lock, computes them again).
        let saved = self
            .0
            .probs
            .lock()
            .map(|mut p| std::mem::take(&mut *p))
            .unwrap_or_default();
        let probs = if saved.len() == b * heads * t * t {
            saved
        } else {
            op.probs_all(q, bv)?
        };
        // Per set and head, four small products on the GEMM kernels
        // (strided views of qkv, dO and dq: nothing copied out):
        // dP = dO V^T; dS = P (dP - rowsum(P dP)) / sqrt(dh), in place;
        // dV = P^T dO, dQ = dS K, dK = dS^T Q, each written into its third
        // of dq (the sets and heads own disjoint blocks of it).
        let name = self.name();
        let mut dp = vec![0f32; t * t];
        let strided = |data, rs| View {
            data,
            rows: t,
            cols: dh,
            rs,
            cs: 1,
        };
        for s in 0..b {
            for head in 0..heads {
                let p = &probs[(s * heads + head) * t * t..][..t * t];
                let base = s * t * 3 * d + head * dh;
                let go = strided(&g[s * t * d + head * dh..], d);
                let (qv, kv, vv) = (
                    strided(&q[base..], 3 * d),
                    strided(&q[base + d..], 3 * d),
                    strided(&q[base + 2 * d..], 3 * d),
                );
                matmul(&mut dp, t, go, vv.t(), false).map_err(|e| wrap(name, e))?;
                for (pr, dr) in p.chunks_exact(t).zip(dp.chunks_exact_mut(t)) {
                    let row = dot(pr, dr);
                    for (x, &pu) in dr.iter_mut().zip(pr) {
                        *x = pu * (*x - row) * scale;
                    }
                }
                let (pm, ds) = (View::rows(p, t, t), View::rows(&dp, t, t));
                matmul(&mut dq[base + 2 * d..], 3 * d, pm.t(), go, false)
                    .map_err(|e| wrap(name, e))?;
                matmul(&mut dq[base..], 3 * d, ds, kv, false).map_err(|e| wrap(name, e))?;
                matmul(&mut dq[base + d..], 3 * d, ds.t(), qv, false).map_err(|e| wrap(name, e))?;
            }
        }
        Ok((CpuStorage::F32(dq), (b * t, 3 * d).into()))
    }
}

/// Multi-head self-attention of `heads` heads over `b` sets of `t` tokens:
/// `qkv` (b * t, 3 d), `key_bias` (b, t).
pub fn attention(qkv: &Tensor, key_bias: &Tensor, heads: usize) -> Result<Tensor> {
    let (bt, d3) = qkv.dims2()?;
    let (b, t) = key_bias.dims2()?;
    if bt != b * t || d3 % 3 != 0 || heads == 0 || (d3 / 3) % heads != 0 {
        bail!(
            "attention over qkv {:?} with key bias {:?} and {heads} heads",
            qkv.dims(),
            key_bias.dims()
        );
    }
    qkv.contiguous()?.apply_op2(
        &key_bias.contiguous()?,
        AttentionOp {
            shape: Attention {
                b,
                t,
                d: d3 / 3,
                heads,
            },
            probs: Arc::default(),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};

    fn rand(n: usize, seed: f32) -> Vec<f32> {
        (0..n)
            .map(|i| (i as f32 * 0.713 + seed).sin() * 1.3)
            .collect()
    }

    /// The reference: Candle's own ops, as the goal network first had them.
    fn norm_ref(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        let mean = x.mean_keepdim(D::Minus1).unwrap();
        let c = x.broadcast_sub(&mean).unwrap();
        let var = c.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let y = c
            .broadcast_div(&(var + NORM_EPS as f64).unwrap().sqrt().unwrap())
            .unwrap();
        y.broadcast_mul(w).unwrap().broadcast_add(b).unwrap()
    }

    fn attn_ref(qkv: &Tensor, bias: &Tensor, heads: usize) -> Tensor {
        let (b, t) = bias.dims2().unwrap();
        let d = qkv.dim(1).unwrap() / 3;
        let dh = d / heads;
        let x = qkv.reshape((b, t, 3, heads, dh)).unwrap();
        let part = |i: usize| {
            x.narrow(2, i, 1)
                .unwrap()
                .squeeze(2)
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let (q, k, v) = (part(0), part(1), part(2));
        let s = (q.matmul(&k.t().unwrap().contiguous().unwrap()).unwrap()
            * (1.0 / (dh as f64).sqrt()))
        .unwrap()
        .broadcast_add(&bias.reshape((b, 1, 1, t)).unwrap())
        .unwrap();
        let p = candle_nn::ops::softmax(&s, D::Minus1).unwrap();
        p.matmul(&v)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .contiguous()
            .unwrap()
            .reshape((b * t, d))
            .unwrap()
    }

    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < tol, "{x} vs {y}");
        }
    }

    /// Forward and every gradient (through a weighted sum of the outputs)
    /// agree with the composed Candle ops.
    #[test]
    fn layer_norm_matches_candle() {
        let dev = Device::Cpu;
        let (n, d) = (7, 12);
        let x = Var::from_vec(rand(n * d, 0.3), (n, d), &dev).unwrap();
        let w = Var::from_vec(rand(d, 1.1), d, &dev).unwrap();
        let b = Var::from_vec(rand(d, 2.2), d, &dev).unwrap();
        let mix = Tensor::from_vec(rand(n * d, 4.0), (n, d), &dev).unwrap();
        let ours = layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor()).unwrap();
        let theirs = norm_ref(x.as_tensor(), w.as_tensor(), b.as_tensor());
        close(&ours, &theirs, 1e-5);
        let g1 = (ours * &mix)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g2 = (theirs * &mix)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [&x, &w, &b] {
            close(
                g1.get(v.as_tensor()).unwrap(),
                g2.get(v.as_tensor()).unwrap(),
                1e-4,
            );
        }
    }

    /// The vectorizable exponential against `f32::exp` over the range the
    /// softmax uses, and 0 where a padding key's score lands.
    #[test]
    fn exp_nonpositive_matches_the_library() {
        let mut worst = 0f32;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let (ours, want) = (exp_nonpositive(x), x.exp());
            worst = worst.max((ours - want).abs() / want);
        }
        assert!(worst < 3e-7, "largest relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-1e9), 0.0);
        assert_eq!(exp_nonpositive(-88.0), 0.0);
    }

    /// The same for attention, with padded keys in one of the sets, at a
    /// small odd size and at the goal network's (20 tokens, width 32, two
    /// heads).
    #[test]
    fn attention_matches_candle() {
        let dev = Device::Cpu;
        for (b, t, d, heads) in [(3, 5, 8, 2), (4, 20, 32, 2)] {
            let qkv = Var::from_vec(rand(b * t * 3 * d, 0.7), (b * t, 3 * d), &dev).unwrap();
            let mut bias = vec![0f32; b * t];
            bias[2 * t - 2] = -1e9;
            bias[2 * t - 1] = -1e9;
            let bias = Tensor::from_vec(bias, (b, t), &dev).unwrap();
            let mix = Tensor::from_vec(rand(b * t * d, 3.0), (b * t, d), &dev).unwrap();
            let ours = attention(qkv.as_tensor(), &bias, heads).unwrap();
            let theirs = attn_ref(qkv.as_tensor(), &bias, heads);
            close(&ours, &theirs, 1e-5);
            let g1 = (ours * &mix)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g2 = (theirs * &mix)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            close(
                g1.get(qkv.as_tensor()).unwrap(),
                g2.get(qkv.as_tensor()).unwrap(),
                1e-4,
            );
            assert!(attention(qkv.as_tensor(), &bias, 3).is_err());
        }
    }

    /// The backward reads the probabilities the forward kept; a second
    /// backward through the same graph finds them taken and computes them
    /// again, with the same gradient.
    #[test]
    fn a_second_backward_recomputes_the_probabilities() {
        let dev = Device::Cpu;
        let (b, t, d, heads) = (2, 4, 8, 2);
        let qkv = Var::from_vec(rand(b * t * 3 * d, 1.9), (b * t, 3 * d), &dev).unwrap();
        let mut bias = vec![0f32; b * t];
        bias[t + 3] = -1e9;
        let bias = Tensor::from_vec(bias, (b, t), &dev).unwrap();
        let mix = Tensor::from_vec(rand(b * t * d, 0.4), (b * t, d), &dev).unwrap();
        let loss = (attention(qkv.as_tensor(), &bias, heads).unwrap() * &mix)
            .unwrap()
            .sum_all()
            .unwrap();
        let first = loss.backward().unwrap();
        let second = loss.backward().unwrap();
        let (g1, g2) = (
            first.get(qkv.as_tensor()).unwrap(),
            second.get(qkv.as_tensor()).unwrap(),
        );
        assert_eq!(
            g1.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            g2.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
    }
}
