//! 2-D convolution on the CPU as blocked im2col plus matrix products, with
//! its backward pass, plugged into Candle's autograd.
//!
//! Candle 0.11's CPU `conv2d` backward goes through `conv_transpose2d` and a
//! direct convolution for the kernel gradient, both slow loops. Here one
//! custom op ([`Conv`]) takes the input and the (O, patch + 1) kernel matrix
//! (the bias is its last column, against a column of ones) and walks the
//! output positions in blocks: it unfolds a block of the input into a
//! (block rows, patch) matrix in a small buffer that stays in cache and
//! multiplies it by the kernel matrix ([`crate::ops::matmul`]). The backward
//! ([`ConvGradWeight`], [`ConvGradInput`]) rebuilds the same blocks: the
//! kernel gradient is the sum over blocks of dY^T x patches, the input
//! gradient the scatter-add of dY x kernel. For 16- and 32-channel layers
//! on CPUs with AVX2 or AVX-512, the forward pass and the kernel gradient
//! take [`crate::ops::direct`]'s loops instead (no patch matrix at all); the
//! input gradient always goes this way. The full patch matrix (131 MB
//! for the `paper` network's first layer at minibatch 256) never exists,
//! and neither does its gradient, which Candle's autograd would zero and
//! add into as a tensor of the same size. The output is channels-last
//! (batch, out_h, out_w, O), the layout the next convolution reads fastest
//! (a patch row is then `k` runs of `k x C` contiguous floats).
//!
//! Checked against Candle's own `conv2d` (values and all three gradients)
//! in the tests below.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, bail};

use crate::ops::geom::{Act, Geom, f32_slice};
use crate::ops::matmul::{View, matmul, wrap};
use crate::ops::par;
use crate::ops::relu::{relu_backward, relu_in_place};

/// Floats of the patch-matrix block built at once (128 KiB): small enough
/// to stay in a core's L2 cache between the unfolding and the product.
pub const BLOCK_FLOATS: usize = 32 << 10;

/// (input, kernel matrix (O, width)) -> output (rows, O); backward:
/// [`ConvGradInput`] and [`ConvGradWeight`].
#[derive(Debug, Clone, Copy)]
pub struct Conv {
    pub g: Geom,
    /// Output channels.
    pub o: usize,
    /// Patch rows per block.
    pub block: usize,
    /// The output goes through a ReLU (fused: one tensor and one pass
    /// fewer, forward and backward).
    pub relu: bool,
    /// The forward pass and the kernel gradient may take
    /// [`crate::ops::direct`]'s loops where they apply (otherwise always im2col;
    /// tests compare the two).
    pub direct: bool,
}

impl CustomOp2 for Conv {
    fn name(&self) -> &'static str {
        "cmappo-conv"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, o) = (&self.g, self.o);
        let x = f32_slice(self.name(), xs, xl, g.input_len())?;
        let wm = f32_slice(self.name(), ws, wl, o * g.width())?;
        let width = g.width();
        let kernel = View::rows(wm, o, width);
        let mut out = vec![0f32; g.rows() * o];
        if self.direct && crate::ops::direct::forward(g, o, x, wm, self.relu, &mut out) {
            return Ok((CpuStorage::F32(out), (g.rows(), o).into()));
        }
        let min = par::min_items(2 * width * o);
        // Parts of the output rows, each with its own block buffer.
        par::try_for_parts_mut(&mut out, o, g.rows(), 1, min, |part, dst| {
            let mut buf = Vec::with_capacity(self.block * width);
            for rows in Geom::blocks(part.clone(), self.block) {
                let (n, at) = (rows.len(), rows.start - part.start);
                g.unfold(x, rows, &mut buf);
                let cols = View::rows(&buf, n, width);
                matmul(&mut dst[at * o..(at + n) * o], o, cols, kernel.t(), false)
                    .map_err(|e| wrap(self.name(), e))?;
            }
            if self.relu {
                relu_in_place(dst);
            }
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), (g.rows(), o).into()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wm: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = relu_backward(grad, res, self.relu)?;
        let dw = dy.apply_op2_no_bwd(x, &ConvGradWeight(*self))?;
        // The network's input needs no gradient: skip the largest product.
        let dx = if x.track_op() {
            Some(dy.apply_op2_no_bwd(wm, &ConvGradInput(*self))?)
        } else {
            None
        };
        Ok((dx, Some(dw)))
    }
}

/// The kernel gradient, (O, width) in `g`'s patch order: where `direct`
/// and [`crate::ops::direct::grad_weight`] applies, its loop; otherwise the
/// sum over blocks of dY_block^T x patches_block.
fn grad_weight(
    name: &str,
    g: &Geom,
    o: usize,
    block: usize,
    dy: &[f32],
    x: &[f32],
    direct: bool,
) -> Result<Vec<f32>> {
    if direct && let Some(dw) = crate::ops::direct::grad_weight(g, o, x, dy) {
        return Ok(dw);
    }
    let width = g.width();
    let min = par::min_items(2 * width * o);
    // Each part sums its rows' products; the parts' sums are added in
    // order. The parts are fixed by the shape, not by the threads: the
    // same floats on any number of threads.
    let parts = par::sum_parts(g.rows(), 1, min);
    let partial = par::map_ranges(parts, |part| -> Result<Vec<f32>> {
        let mut dw = vec![0f32; o * width];
        let mut buf = Vec::with_capacity(block * width);
        for (i, rows) in Geom::blocks(part, block).enumerate() {
            let n = rows.len();
            let dy_block = View::rows(&dy[rows.start * o..rows.end * o], n, o);
            g.unfold(x, rows, &mut buf);
            let cols = View::rows(&buf, n, width);
            matmul(&mut dw, width, dy_block.t(), cols, i > 0).map_err(|e| wrap(name, e))?;
        }
        Ok(dw)
    });
    let partial = partial.into_iter().collect::<Result<Vec<_>>>()?;
    Ok(par::sum_in_order(partial, o * width))
}

/// (dY (rows, O), input) -> dKernel (O, width) = dY^T x patches, through
/// [`grad_weight`].
#[derive(Debug, Clone, Copy)]
pub struct ConvGradWeight(pub Conv);

impl CustomOp2 for ConvGradWeight {
    fn name(&self) -> &'static str {
        "cmappo-conv-grad-weight"
    }

    fn cpu_fwd(
        &self,
        ds: &CpuStorage,
        dl: &Layout,
        xs: &CpuStorage,
        xl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let Conv {
            g,
            o,
            block,
            direct,
            ..
        } = self.0;
        let dy = f32_slice(self.name(), ds, dl, g.rows() * o)?;
        let x = f32_slice(self.name(), xs, xl, g.input_len())?;
        let width = g.width();
        let dw = if g.act == Act::Nchw && g.c > 1 && g.k > 1 {
            // A channels-first input (read in place by the direct forward)
            // is transposed here, where its patches are needed: their rows
            // are then k runs of k x C floats instead of C x k runs of k.
            let xt = transpose(x, [g.batch, g.c, g.h, g.w], true);
            let gt = Geom {
                act: Act::Nhwc,
                ..g
            };
            let dwt = grad_weight(self.name(), &gt, o, block, dy, &xt, direct)?;
            // Back from (ky, kx, c) to the kernel matrix's (c, ky, kx).
            let (c, kk) = (g.c, g.k * g.k);
            let mut dw = vec![0f32; o * width];
            for (row, rowt) in dw.chunks_exact_mut(width).zip(dwt.chunks_exact(width)) {
                for (t, &v) in rowt[..g.patch()].iter().enumerate() {
                    row[(t % c) * kk + t / c] = v;
                }
                row[g.patch()..].copy_from_slice(&rowt[g.patch()..]);
            }
            dw
        } else {
            grad_weight(self.name(), &g, o, block, dy, x, direct)?
        };
        Ok((CpuStorage::F32(dw), (o, width).into()))
    }
}

/// (dY (rows, O), kernel matrix (O, width)) -> dInput: dY x kernel, block
/// by block, folded back onto the input.
#[derive(Debug, Clone, Copy)]
pub struct ConvGradInput(pub Conv);

impl CustomOp2 for ConvGradInput {
    fn name(&self) -> &'static str {
        "cmappo-conv-grad-input"
    }

    fn cpu_fwd(
        &self,
        ds: &CpuStorage,
        dl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let Conv { g, o, block, .. } = self.0;
        let dy = f32_slice(self.name(), ds, dl, g.rows() * o)?;
        let width = g.width();
        let wm = View::rows(f32_slice(self.name(), ws, wl, o * width)?, o, width);
        let mut dx = vec![0f32; g.input_len()];
        // Parts of whole samples: their input gradients are disjoint.
        let per_sample = g.oh * g.ow;
        let sample_len = g.c * g.h * g.w;
        let min = par::min_items(2 * width * o * per_sample);
        par::try_for_parts_mut(&mut dx, sample_len, g.batch, 1, min, |samples, dx| {
            let mut buf = vec![0f32; block.max(1) * width];
            let part = samples.start * per_sample..samples.end * per_sample;
            for rows in Geom::blocks(part, block) {
                let n = rows.len();
                let dy_block = View::rows(&dy[rows.start * o..rows.end * o], n, o);
                matmul(&mut buf[..n * width], width, dy_block, wm, false)
                    .map_err(|e| wrap(self.name(), e))?;
                g.fold_add(&buf, rows, dx, samples.start * sample_len);
            }
            Ok(())
        })?;
        Ok((CpuStorage::F32(dx), g.input_shape()))
    }
}

/// `x` (layout `act`) convolved with `weight` (O, C, k, k) (PyTorch's and
/// Candle's layout) plus `bias` (O): channels-last (batch, out_h, out_w, O).
pub fn conv2d(
    x: &Tensor,
    act: Act,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    conv2d_blocked(x, act, weight, bias, stride, pad, BLOCK_FLOATS, false)
}

/// `relu(conv2d(..))` in one op. Its gradient passes where the output is
/// positive (PyTorch's convention; [`relu`] follows Candle's, which also
/// passes at exactly 0).
pub fn conv2d_relu(
    x: &Tensor,
    act: Act,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
) -> Result<Tensor> {
    conv2d_blocked(x, act, weight, bias, stride, pad, BLOCK_FLOATS, true)
}

/// [`conv2d`] (or [`conv2d_relu`] when `relu`) with an explicit patch-block
/// size in floats.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_blocked(
    x: &Tensor,
    act: Act,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    pad: usize,
    block_floats: usize,
    relu: bool,
) -> Result<Tensor> {
    let (o, wc, k, k2) = weight.dims4()?;
    if k != k2 {
        bail!("conv2d: square kernels only, got {k}x{k2}")
    }
    if x.dtype() != DType::F32 {
        bail!("conv2d: f32 only, got {:?}", x.dtype())
    }
    let mut g = Geom::new(act, x.dims(), k, stride, pad)?;
    if g.c != wc {
        bail!("conv2d: input has {} channels, the kernel {wc}", g.c)
    }
    if act == Act::Nchw && g.c > 1 && g.k > 1 && !crate::ops::direct::reads_nchw(o, g.k) {
        // A channels-first patch row is C x k runs of at most k floats (15
        // runs of 3 for the grid network's first layer; im2col was a sixth
        // of an update); channels-last it is k runs of k x C. One transpose
        // of the input costs less than the short runs.
        // (Candle's strided copy for the permute costs more than it saves.)
        // Where the kernel rows are long (the `paper` network's 8 x 8), the
        // direct forward reads a channels-first input in place instead,
        // and the kernel gradient transposes it where it is needed
        // ([`ConvGradWeight`]): inference never pays for the transpose.
        let x = to_nhwc(x)?;
        return conv2d_blocked(&x, Act::Nhwc, weight, bias, stride, pad, block_floats, relu);
    }
    g.ones = bias.is_some();
    let mut wm = match act {
        Act::Nchw => weight.reshape((o, g.patch()))?,
        Act::Nhwc => to_nhwc(weight)?.reshape((o, g.patch()))?,
    };
    if let Some(b) = bias {
        // The bias is the kernel matrix's last column, against the ones.
        wm = Tensor::cat(&[&wm, &b.reshape((o, 1))?], 1)?;
    }
    let op = Conv {
        g,
        o,
        block: (block_floats / g.width()).clamp(1, g.rows().max(1)),
        relu,
        direct: true,
    };
    x.contiguous()?
        .apply_op2(&wm.contiguous()?, op)?
        .reshape((g.batch, g.oh, g.ow, o))
}

/// (batch, C, H, W) <-> (batch, H, W, C), `dims` = [batch, C, H, W]
/// either way; the backward is the opposite transpose.
#[derive(Debug, Clone, Copy)]
pub struct Transpose {
    pub to_nhwc: bool,
    pub dims: [usize; 4],
}

impl CustomOp1 for Transpose {
    fn name(&self) -> &'static str {
        "cmappo-nchw-nhwc"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [b, c, h, w] = self.dims;
        let x = f32_slice(self.name(), s, l, b * c * h * w)?;
        let out = transpose(x, self.dims, self.to_nhwc);
        let shape: Shape = if self.to_nhwc {
            (b, h, w, c).into()
        } else {
            (b, c, h, w).into()
        };
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let back = Transpose {
            to_nhwc: !self.to_nhwc,
            dims: self.dims,
        };
        let g = grad.contiguous()?.apply_op1_no_bwd(&back)?;
        Ok(Some(g))
    }
}

/// `x` (batch, C, H, W) to (batch, H, W, C) when `to_nhwc`, else back;
/// `dims` = [batch, C, H, W] either way.
fn transpose(x: &[f32], dims: [usize; 4], to_nhwc: bool) -> Vec<f32> {
    let [_, c, h, w] = dims;
    let hw = h * w;
    // One pixel at a time, its C values from (to NHWC) or to (back) C
    // planes; the five or six planes of an observation (36 MB of
    // `paper` input at minibatch 256) without a bounds check or a loop
    // over C.
    let mut out = vec![0f32; x.len()];
    let n = (c * hw).max(1);
    for (src, dst) in x.chunks_exact(n).zip(out.chunks_exact_mut(n)) {
        match (to_nhwc, c) {
            (true, 5) => {
                let (a, rest) = src.split_at(hw);
                let (b, rest) = rest.split_at(hw);
                let (cc, rest) = rest.split_at(hw);
                let (d, e) = rest.split_at(hw);
                let planes = a.iter().zip(b).zip(cc).zip(d).zip(e);
                for (px, ((((a, b), c), d), e)) in dst.chunks_exact_mut(5).zip(planes) {
                    px.copy_from_slice(&[*a, *b, *c, *d, *e]);
                }
            }
            (true, 6) => {
                let (a, rest) = src.split_at(hw);
                let (b, rest) = rest.split_at(hw);
                let (cc, rest) = rest.split_at(hw);
                let (d, rest) = rest.split_at(hw);
                let (e, f) = rest.split_at(hw);
                let planes = a.iter().zip(b).zip(cc).zip(d).zip(e).zip(f);
                for (px, (((((a, b), c), d), e), f)) in dst.chunks_exact_mut(6).zip(planes) {
                    px.copy_from_slice(&[*a, *b, *c, *d, *e, *f]);
                }
            }
            (true, _) => {
                for (p, px) in dst.chunks_exact_mut(c).enumerate() {
                    for (ch, d) in px.iter_mut().enumerate() {
                        *d = src[ch * hw + p];
                    }
                }
            }
            (false, _) => {
                for (p, px) in src.chunks_exact(c).enumerate() {
                    for (ch, &v) in px.iter().enumerate() {
                        dst[ch * hw + p] = v;
                    }
                }
            }
        }
    }
    out
}

/// (batch, C, H, W) -> (batch, H, W, C) with [`Transpose`].
pub fn to_nhwc(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    x.contiguous()?.apply_op1(Transpose {
        to_nhwc: true,
        dims: [b, c, h, w],
    })
}

/// (batch, H, W, C) -> (batch, C, H, W) with [`Transpose`].
pub fn to_nchw(x: &Tensor) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    x.contiguous()?.apply_op1(Transpose {
        to_nhwc: false,
        dims: [b, c, h, w],
    })
}

/// ReLU with a one-pass backward. Candle's own `relu` differentiates as
#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::relu::relu;
    use crate::test_util::{max_rel, rand_tensor};
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Our conv against Candle's conv2d (the independent reference): the
    /// output, and the gradients of sum(out * r) for a random r with
    /// respect to input, kernel and bias.
    /// `input` = (batch, C, H, W), `conv` = (out channels, kernel, stride, padding).
    fn check(input: [usize; 4], conv: [usize; 4]) {
        let [batch, c, h, w] = input;
        let [o, k, s, p] = conv;
        let mut rng = ChaCha8Rng::seed_from_u64((batch * 131 + c * 17 + h * 7 + k * 3 + s) as u64);
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[batch, c, h, w])).unwrap();
        let wt = Var::from_tensor(&rand_tensor(&mut rng, &[o, c, k, k])).unwrap();
        let bias = Var::from_tensor(&rand_tensor(&mut rng, &[o])).unwrap();
        let reference = x
            .as_tensor()
            .conv2d(wt.as_tensor(), p, s, 1, 1)
            .unwrap()
            .broadcast_add(&bias.as_tensor().reshape((1, o, 1, 1)).unwrap())
            .unwrap();
        let (oh, ow) = (reference.dim(2).unwrap(), reference.dim(3).unwrap());
        let r = rand_tensor(&mut rng, &[batch, o, oh, ow]);
        let ours_nchw = conv2d(
            x.as_tensor(),
            Act::Nchw,
            wt.as_tensor(),
            Some(bias.as_tensor()),
            s,
            p,
        )
        .unwrap()
        .permute((0, 3, 1, 2))
        .unwrap();
        let what = format!("b{batch} c{c} {h}x{w} o{o} k{k} s{s} p{p}");
        assert!(max_rel(&ours_nchw, &reference) < 1e-5, "{what}: values");
        let grads = |t: &Tensor| {
            let g = (t * &r).unwrap().sum_all().unwrap().backward().unwrap();
            [x.as_tensor(), wt.as_tensor(), bias.as_tensor()].map(|v| g.get(v).unwrap().clone())
        };
        let want = grads(&reference);
        let got = grads(&ours_nchw);
        for (name, (a, b)) in ["input", "kernel", "bias"]
            .iter()
            .zip(got.iter().zip(&want))
        {
            let e = max_rel(a, b);
            assert!(e < 1e-4, "{what}: {name} gradient, relative error {e}");
        }
        // The channels-last path gives the same numbers.
        let x_nhwc = Var::from_tensor(
            &x.as_tensor()
                .permute((0, 2, 3, 1))
                .unwrap()
                .contiguous()
                .unwrap(),
        )
        .unwrap();
        let ours = conv2d(
            x_nhwc.as_tensor(),
            Act::Nhwc,
            wt.as_tensor(),
            Some(bias.as_tensor()),
            s,
            p,
        )
        .unwrap()
        .permute((0, 3, 1, 2))
        .unwrap();
        assert!(max_rel(&ours, &reference) < 1e-5, "{what}: NHWC values");
        let g = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gx = g
            .get(x_nhwc.as_tensor())
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap();
        assert!(max_rel(&gx, &want[0]) < 1e-4, "{what}: NHWC input gradient");
        assert!(
            max_rel(g.get(wt.as_tensor()).unwrap(), &want[1]) < 1e-4,
            "{what}: NHWC kernel gradient"
        );
    }

    /// The transpose against Candle's permute, both ways, and its gradient
    /// (the opposite transpose) against the permute's.
    #[test]
    fn transpose_matches_permute_for_observation_planes() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        // 5 and 6 planes (the unrolled paths) and 7 (the general one).
        for dims in [[2, 5, 20, 20], [3, 6, 9, 7], [1, 7, 9, 7], [2, 5, 3, 3]] {
            let x = rand_tensor(&mut rng, &dims);
            let ours = to_nhwc(&x).unwrap();
            let theirs = x.permute((0, 2, 3, 1)).unwrap();
            assert_eq!(max_rel(&ours, &theirs), 0.0, "{dims:?}");
            assert_eq!(max_rel(&to_nchw(&ours).unwrap(), &x), 0.0, "{dims:?} back");
        }
    }

    #[test]
    fn transpose_matches_permute() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[2, 3, 4, 5])).unwrap();
        let op = Transpose {
            to_nhwc: true,
            dims: [2, 3, 4, 5],
        };
        let ours = x.as_tensor().apply_op1(op).unwrap();
        let theirs = x.as_tensor().permute((0, 2, 3, 1)).unwrap();
        assert_eq!(ours.dims(), &[2, 4, 5, 3]);
        assert_eq!(max_rel(&ours, &theirs), 0.0);
        let back = ours
            .apply_op1(Transpose {
                to_nhwc: false,
                ..op
            })
            .unwrap();
        assert_eq!(max_rel(&back, x.as_tensor()), 0.0);
        let r = rand_tensor(&mut rng, &[2, 4, 5, 3]);
        let grad = |t: &Tensor| {
            let g = (t * &r).unwrap().sum_all().unwrap().backward().unwrap();
            g.get(x.as_tensor()).unwrap().clone()
        };
        assert_eq!(max_rel(&grad(&ours), &grad(&theirs)), 0.0);
    }

    /// Our ReLU against Candle's (values and the gradient of sum(relu(x) * r)),
    /// zeros included: both pass the gradient at exactly 0.
    #[test]
    fn relu_matches_candle() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut v: Vec<f32> = (0..600).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        v[..20].fill(0.0);
        let x = Var::from_vec(v, (4, 150), &Device::Cpu).unwrap();
        let r = rand_tensor(&mut rng, &[4, 150]);
        let ours = relu(x.as_tensor()).unwrap();
        let theirs = x.as_tensor().relu().unwrap();
        assert_eq!(max_rel(&ours, &theirs), 0.0);
        let grad = |t: &Tensor| {
            let g = (t * &r).unwrap().sum_all().unwrap().backward().unwrap();
            g.get(x.as_tensor()).unwrap().clone()
        };
        assert_eq!(max_rel(&grad(&ours), &grad(&theirs)), 0.0);
        // A transposed (non-contiguous) input works too.
        let t = relu(&x.as_tensor().t().unwrap()).unwrap();
        assert_eq!(max_rel(&t, &theirs.t().unwrap()), 0.0);
        assert!(relu(&x.as_tensor().to_dtype(DType::F64).unwrap()).is_err());
        // NaN passes through (Candle's relu makes it 0, hiding it from the
        // non-finite guard).
        let nan = Tensor::new(&[f32::NAN, -1.0, 2.0], &Device::Cpu).unwrap();
        let out: Vec<f32> = relu(&nan).unwrap().to_vec1().unwrap();
        assert!(out[0].is_nan() && out[1..] == [0.0, 2.0]);
    }

    #[test]
    fn paper_preset_shapes_match_candle() {
        // 5x84x84 -> 16@8/4 -> 32@4/2 -> 32@4/2 (DESIGN.md section 4).
        check([2, 5, 84, 84], [16, 8, 4, 0]);
        check([3, 16, 20, 20], [32, 4, 2, 0]);
        check([3, 32, 9, 9], [32, 4, 2, 0]);
    }

    #[test]
    fn grid_preset_shapes_match_candle() {
        // 5x20x20 -> 16@3/2 -> 32@3/2.
        check([4, 5, 20, 20], [16, 3, 2, 0]);
        check([4, 16, 9, 9], [32, 3, 2, 0]);
    }

    /// Split over threads (two or three parts of at least
    /// [`par::MIN_PART_FLOPS`] each), the op still matches Candle's conv2d.
    #[test]
    fn split_over_threads_matches_candle() {
        // 8 samples of 400 rows of 2 x 321 x 16 flops (4.1 M per sample):
        // the im2col forward, the direct forward and the input gradient
        // all in 3 parts on 3 threads (the kernel gradient in
        // `par::sum_parts`, whatever the threads).
        let per_sample = 400 * 2 * 321 * 16;
        par::with_op_threads(3, || {
            assert_eq!(par::parts(3200, 1, par::min_items(2 * 321 * 16)).len(), 3);
            assert_eq!(par::parts(8, 1, par::min_items(per_sample)).len(), 3);
        });
        par::with_op_threads(3, || {
            check([8, 5, 84, 84], [16, 8, 4, 0]);
            check([9, 16, 20, 20], [32, 4, 2, 1]);
        });
        par::with_op_threads(2, || check([64, 5, 20, 20], [16, 3, 2, 1]));
    }

    /// The values and the three gradients are the same floats on 1, 2 and 3
    /// threads: the kernel gradient's sum is cut by the shape alone
    /// (`par::sum_parts`), so `--op-threads` moves no number.
    #[test]
    fn every_thread_count_gives_the_same_floats() {
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        // (shape, conv): 16 and 32 channels take the direct kernel gradient
        // where the CPU has AVX2 or AVX-512 (its parts are whole samples),
        // 8 channels always im2col (parts of rows).
        for ([b, c, h, w], [o, k, s, p]) in [
            ([64, 5, 20, 20], [16, 3, 2, 0]),
            ([8, 5, 84, 84], [16, 8, 4, 0]),
            ([64, 16, 9, 9], [32, 3, 2, 1]),
            ([256, 5, 20, 20], [8, 3, 2, 0]),
        ] {
            let g = Geom::new(Act::Nchw, &[b, c, h, w], k, s, p).unwrap();
            let sums = if crate::ops::direct::available(o) {
                par::sum_parts(b, 1, par::min_items(2 * g.patch() * g.oh * g.ow * o))
            } else {
                par::sum_parts(g.rows(), 1, par::min_items(2 * (g.patch() + 1) * o))
            };
            assert!(
                sums.len() > 1,
                "b{b} o{o}: the kernel gradient's sum is split"
            );
            let x = Var::from_tensor(&rand_tensor(&mut rng, &[b, c, h, w])).unwrap();
            let wt = Var::from_tensor(&rand_tensor(&mut rng, &[o, c, k, k])).unwrap();
            let bias = Var::from_tensor(&rand_tensor(&mut rng, &[o])).unwrap();
            let run = |threads: usize| {
                par::with_op_threads(threads, || {
                    let y = conv2d_relu(
                        x.as_tensor(),
                        Act::Nchw,
                        wt.as_tensor(),
                        Some(bias.as_tensor()),
                        s,
                        p,
                    )
                    .unwrap();
                    let g = (&y * &y).unwrap().sum_all().unwrap().backward().unwrap();
                    let flat =
                        |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
                    [
                        flat(&y),
                        flat(g.get(x.as_tensor()).unwrap()),
                        flat(g.get(wt.as_tensor()).unwrap()),
                        flat(g.get(bias.as_tensor()).unwrap()),
                    ]
                })
            };
            let one = run(1);
            for threads in [2, 3] {
                assert!(
                    run(threads) == one,
                    "b{b} c{c} {h}x{w} o{o} k{k}: {threads} threads"
                );
            }
        }
    }

    #[test]
    fn odd_shapes_match_candle() {
        check([1, 1, 6, 7], [1, 3, 1, 0]); // batch 1, one channel
        check([2, 3, 8, 8], [4, 3, 1, 1]); // stride 1, padding 1
        check([1, 2, 9, 11], [3, 2, 2, 1]); // even kernel with padding
        check([2, 4, 12, 12], [2, 5, 4, 2]); // stride 4, padding 2
        check([1, 3, 5, 5], [2, 1, 1, 0]); // 1x1 kernel
    }

    #[test]
    fn the_block_size_changes_nothing() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[7, 3, 10, 10])).unwrap();
        let w = Var::from_tensor(&rand_tensor(&mut rng, &[4, 3, 3, 3])).unwrap();
        let b = Var::from_tensor(&rand_tensor(&mut rng, &[4])).unwrap();
        let run = |limit: usize| {
            let y = conv2d_blocked(
                x.as_tensor(),
                Act::Nchw,
                w.as_tensor(),
                Some(b.as_tensor()),
                2,
                1,
                limit,
                false,
            )
            .unwrap();
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let grads =
                [x.as_tensor(), w.as_tensor(), b.as_tensor()].map(|v| g.get(v).unwrap().clone());
            (y, grads)
        };
        let (whole, gw) = run(usize::MAX);
        // 28 columns per patch row: blocks of 1 row, 3 rows (not a divisor
        // of 25 positions per sample: blocks straddle samples) and 3 samples.
        for rows in [1, 3, 75] {
            let (blocked, gs) = run(28 * rows);
            assert!(max_rel(&blocked, &whole) < 1e-6, "{rows} rows: values");
            for (a, b) in gs.iter().zip(&gw) {
                assert!(max_rel(a, b) < 1e-5, "{rows} rows: gradients");
            }
        }
    }

    /// Without a bias (no ones column): values and both gradients.
    #[test]
    fn no_bias_matches_candle() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[2, 3, 7, 7])).unwrap();
        let w = Var::from_tensor(&rand_tensor(&mut rng, &[4, 3, 3, 3])).unwrap();
        let theirs = x.as_tensor().conv2d(w.as_tensor(), 1, 2, 1, 1).unwrap();
        let ours = conv2d(x.as_tensor(), Act::Nchw, w.as_tensor(), None, 2, 1)
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap();
        assert!(max_rel(&ours, &theirs) < 1e-5);
        let r = rand_tensor(&mut rng, theirs.dims());
        let grads = |t: &Tensor| {
            let g = (t * &r).unwrap().sum_all().unwrap().backward().unwrap();
            [x.as_tensor(), w.as_tensor()].map(|v| g.get(v).unwrap().clone())
        };
        for (a, b) in grads(&ours).iter().zip(&grads(&theirs)) {
            assert!(max_rel(a, b) < 1e-4);
        }
    }

    /// The fused ReLU against Candle's conv2d + bias + relu, on the grid
    /// network's layers: values and all three gradients (no output is
    /// exactly 0 with random input, where the two conventions differ).
    #[test]
    fn fused_relu_matches_candle() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for (input, [o, k, s, p]) in [
            ([3, 5, 20, 20], [16, 3, 2, 1]),
            ([3, 16, 10, 10], [32, 3, 2, 1]),
        ] {
            let x = Var::from_tensor(&rand_tensor(&mut rng, &input)).unwrap();
            let w = Var::from_tensor(&rand_tensor(&mut rng, &[o, input[1], k, k])).unwrap();
            let b = Var::from_tensor(&rand_tensor(&mut rng, &[o])).unwrap();
            let theirs = x
                .as_tensor()
                .conv2d(w.as_tensor(), p, s, 1, 1)
                .unwrap()
                .broadcast_add(&b.as_tensor().reshape((1, o, 1, 1)).unwrap())
                .unwrap()
                .relu()
                .unwrap();
            let ours = conv2d_relu(
                x.as_tensor(),
                Act::Nchw,
                w.as_tensor(),
                Some(b.as_tensor()),
                s,
                p,
            )
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap();
            assert!(max_rel(&ours, &theirs) < 1e-5, "{input:?}: values");
            let r = rand_tensor(&mut rng, theirs.dims());
            let grads = |t: &Tensor| {
                let g = (t * &r).unwrap().sum_all().unwrap().backward().unwrap();
                [x.as_tensor(), w.as_tensor(), b.as_tensor()].map(|v| g.get(v).unwrap().clone())
            };
            for (a, c) in grads(&ours).iter().zip(&grads(&theirs)) {
                assert!(max_rel(a, c) < 1e-4, "{input:?}: gradients");
            }
        }
    }

    #[test]
    fn bad_shapes_are_errors() {
        let x = Tensor::zeros((1, 3, 4, 4), DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::zeros((2, 2, 3, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(
            conv2d(&x, Act::Nchw, &w, None, 1, 0).is_err(),
            "channel mismatch"
        );
        let w = Tensor::zeros((2, 3, 5, 5), DType::F32, &Device::Cpu).unwrap();
        assert!(
            conv2d(&x, Act::Nchw, &w, None, 1, 0).is_err(),
            "kernel larger than input"
        );
    }
}
