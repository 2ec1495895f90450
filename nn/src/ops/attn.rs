//! The goal network's two Transformer ops as one Candle node each, with
//! their backward: layer norm over the last dimension, and multi-head
//! self-attention over a batch of padded token sets.
//!
//! Written out in Candle's own ops these were a dozen graph nodes each
//! (broadcast means, a strided softmax, a batched matmul per head, the
//! transposes between them), and at the goal network's sizes (tens of
//! tokens of width 32) a node's fixed cost, not its arithmetic, set the
//! speed: a policy step at minibatch 256 took 140 ms. Here each is one pass
//! over plain slices; the backward recomputes what it needs (the norm's
//! statistics, the attention's probabilities) instead of storing it.
//! Checked against the composed Candle ops, forward and gradients, in the
//! tests below.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, bail};

use crate::ops::geom::f32_slice;

/// Layer-norm epsilon (PyTorch's default).
pub const NORM_EPS: f32 = 1e-5;

/// The dot product of two equally long slices in eight independent lanes,
/// which the compiler keeps in one vector register (a plain `zip().sum()`
/// is one serial chain of additions).
#[inline]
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
#[inline]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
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
fn stats(x: &[f32]) -> (f32, f32) {
    let d = x.len() as f32;
    let mean = x.iter().sum::<f32>() / d;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
    (mean, 1.0 / (var + NORM_EPS).sqrt())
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
        let xv = x.flatten_all()?.to_vec1::<f32>()?;
        let wv = w.to_vec1::<f32>()?;
        let g = grad.flatten_all()?.to_vec1::<f32>()?;
        let (mut dx, mut dw, mut db) = (vec![0f32; n * d], vec![0f32; d], vec![0f32; d]);
        let mut xhat = vec![0f32; d];
        let mut dxhat = vec![0f32; d];
        for r in 0..n {
            let xr = &xv[r * d..(r + 1) * d];
            let gr = &g[r * d..(r + 1) * d];
            let (mean, inv) = stats(xr);
            let (mut sum, mut dot) = (0.0f32, 0.0f32);
            for j in 0..d {
                xhat[j] = (xr[j] - mean) * inv;
                dxhat[j] = gr[j] * wv[j];
                dw[j] += gr[j] * xhat[j];
                db[j] += gr[j];
                sum += dxhat[j];
                dot += dxhat[j] * xhat[j];
            }
            let dr = &mut dx[r * d..(r + 1) * d];
            let k = d as f32;
            for j in 0..d {
                dr[j] = inv / k * (k * dxhat[j] - sum - xhat[j] * dot);
            }
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, (n, d), dev)?),
            Some(Tensor::from_vec(dw, d, dev)?),
            Some(Tensor::from_vec(db, d, dev)?),
        ))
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

    /// Row `i` of set `s`'s probabilities for `head` into `p` (length t).
    fn probs(&self, qkv: &[f32], bias: &[f32], s: usize, head: usize, i: usize, p: &mut [f32]) {
        let (t, d, dh) = (self.t, self.d, self.dh());
        let scale = 1.0 / (dh as f32).sqrt();
        let at = |tok: usize, part: usize| (s * t + tok) * 3 * d + part * d + head * dh;
        let q = &qkv[at(i, 0)..at(i, 0) + dh];
        let mut m = f32::NEG_INFINITY;
        for (u, pu) in p.iter_mut().enumerate() {
            let k = &qkv[at(u, 1)..at(u, 1) + dh];
            *pu = dot(q, k) * scale + bias[s * t + u];
            m = m.max(*pu);
        }
        let mut total = 0.0;
        for pu in p.iter_mut() {
            *pu = (*pu - m).exp();
            total += *pu;
        }
        for pu in p.iter_mut() {
            *pu /= total;
        }
    }
}

impl Attention {
    /// The forward pass on slices: `qkv` (b t, 3 d), `bias` (b t), into
    /// `out` (b t, d), which must start at zero.
    pub fn forward_slices(&self, qkv: &[f32], bias: &[f32], out: &mut [f32]) {
        let (b, t, d, dh) = (self.b, self.t, self.d, self.dh());
        let mut p = vec![0f32; t];
        for s in 0..b {
            for head in 0..self.heads {
                for i in 0..t {
                    self.probs(qkv, bias, s, head, i, &mut p);
                    let o = &mut out[(s * t + i) * d + head * dh..][..dh];
                    for (u, &pu) in p.iter().enumerate() {
                        axpy(o, pu, &qkv[(s * t + u) * 3 * d + 2 * d + head * dh..][..dh]);
                    }
                }
            }
        }
    }
}

impl CustomOp2 for Attention {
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
        let (b, t, d) = (self.b, self.t, self.d);
        let qkv = f32_slice(self.name(), qs, ql, b * t * 3 * d)?;
        let bias = f32_slice(self.name(), bs, bl, b * t)?;
        let mut out = vec![0f32; b * t * d];
        self.forward_slices(qkv, bias, &mut out);
        Ok((CpuStorage::F32(out), (b * t, d).into()))
    }

    fn bwd(
        &self,
        qkv: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, t, d, dh) = (self.b, self.t, self.d, self.dh());
        let scale = 1.0 / (dh as f32).sqrt();
        let q = qkv.flatten_all()?.to_vec1::<f32>()?;
        let bv = bias.flatten_all()?.to_vec1::<f32>()?;
        let g = grad.flatten_all()?.to_vec1::<f32>()?;
        let mut dq = vec![0f32; b * t * 3 * d];
        let mut p = vec![0f32; t];
        let mut dp = vec![0f32; t];
        for s in 0..b {
            let at =
                |tok: usize, part: usize, head: usize| (s * t + tok) * 3 * d + part * d + head * dh;
            for head in 0..self.heads {
                for i in 0..t {
                    self.probs(&q, &bv, s, head, i, &mut p);
                    let go = &g[(s * t + i) * d + head * dh..][..dh];
                    // dV_u += p_u dO_i; dP_u = dO_i . V_u.
                    let mut row = 0.0f32;
                    for u in 0..t {
                        let vu = at(u, 2, head);
                        axpy(&mut dq[vu..vu + dh], p[u], go);
                        dp[u] = dot(go, &q[vu..vu + dh]);
                        row += p[u] * dp[u];
                    }
                    // dS_u = p_u (dP_u - sum_u' p_u' dP_u'); dQ_i += scale
                    // dS_u K_u; dK_u += scale dS_u Q_i.
                    let qi = at(i, 0, head);
                    for u in 0..t {
                        let ds = p[u] * (dp[u] - row) * scale;
                        if ds == 0.0 {
                            continue;
                        }
                        let ku = at(u, 1, head);
                        let (lo, hi) = dq.split_at_mut(qi.max(ku));
                        let (dqi, dku) = if qi < ku {
                            (&mut lo[qi..qi + dh], &mut hi[..dh])
                        } else {
                            (&mut hi[..dh], &mut lo[ku..ku + dh])
                        };
                        axpy(dqi, ds, &q[ku..ku + dh]);
                        axpy(dku, ds, &q[qi..qi + dh]);
                    }
                }
            }
        }
        Ok((
            Some(Tensor::from_vec(dq, (b * t, 3 * d), qkv.device())?),
            None,
        ))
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
        Attention {
            b,
            t,
            d: d3 / 3,
            heads,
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

    /// The same for attention, with padded keys in one of the sets.
    #[test]
    fn attention_matches_candle() {
        let dev = Device::Cpu;
        let (b, t, d, heads) = (3, 5, 8, 2);
        let qkv = Var::from_vec(rand(b * t * 3 * d, 0.7), (b * t, 3 * d), &dev).unwrap();
        let mut bias = vec![0f32; b * t];
        bias[t + 3] = -1e9;
        bias[t + 4] = -1e9;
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
