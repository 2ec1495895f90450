//! A fully connected layer (`x W^T + b`, optionally through a ReLU) as one
//! Candle custom op with its backward.
//!
//! Candle's `Linear` is a matmul (whose backward transposes and copies its
//! operands), a broadcast add (whose backward sums the rows into a fresh
//! tensor) and, for hidden layers, a separate ReLU: three graph nodes, each
//! with its own gradient zeroed and added into. [`Dense`] is one node over
//! the input, the weight and the bias as they are (no copy): the output
//! rows start at the bias and take one GEMM ([`crate::ops::matmul`]); the
//! backward masks dY once and runs one GEMM for the weight gradient, a
//! column sum for the bias and one GEMM for the input gradient, skipped
//! when the input needs no gradient. Checked against Candle's `Linear` in
//! the tests below.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, bail,
};

use crate::ops::geom::f32_slice;
use crate::ops::matmul::{View, matmul, wrap};
use crate::ops::par;
use crate::ops::relu::{relu_backward, relu_in_place};

/// Rows per part of a product split over threads, for rows of `a x b`
/// multiply-adds (see [`crate::ops::par`]).
fn min_rows(a: usize, b: usize) -> usize {
    par::min_items(2 * a * b)
}

/// (x (n, in), weight (out, in), bias (out)) -> (n, out).
#[derive(Debug, Clone, Copy)]
pub struct Dense {
    pub n: usize,
    pub inp: usize,
    pub out: usize,
    /// The output goes through a ReLU; its gradient passes where the
    /// output is positive.
    pub relu: bool,
}

impl CustomOp3 for Dense {
    fn name(&self) -> &'static str {
        "cmappo-dense"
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
        let (n, inp, out) = (self.n, self.inp, self.out);
        let x = f32_slice(self.name(), xs, xl, n * inp)?;
        let w = f32_slice(self.name(), ws, wl, out * inp)?;
        let b = f32_slice(self.name(), bs, bl, out)?;
        let mut y = Vec::with_capacity(n * out);
        for _ in 0..n {
            y.extend_from_slice(b);
        }
        let wt = View::rows(w, out, inp).t();
        // Parts of the rows, in parallel where the op is large enough.
        par::try_for_parts_mut(&mut y, out, n, 1, min_rows(inp, out), |rows, y| {
            let x = View::rows(&x[rows.start * inp..rows.end * inp], rows.len(), inp);
            matmul(y, out, x, wt, true).map_err(|e| wrap(self.name(), e))?;
            if self.relu {
                relu_in_place(y);
            }
            Ok(())
        })?;
        Ok((CpuStorage::F32(y), (n, out).into()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = relu_backward(grad, res, self.relu)?;
        let dw = dy.apply_op2_no_bwd(x, &DenseGradWeight(*self))?;
        let db = dy.apply_op1_no_bwd(&DenseGradBias(*self))?;
        let dx = if x.track_op() {
            Some(dy.apply_op2_no_bwd(w, &DenseGradInput(*self))?)
        } else {
            None
        };
        Ok((dx, Some(dw), Some(db)))
    }
}

/// dY (n, out) -> db (out): the column sums of dY, row after row (each
/// column's sum in row order, as a loop over the rows would; Candle's
/// `sum(0)` walks the columns with a stride and took a tenth of a goal
/// network update).
#[derive(Debug, Clone, Copy)]
pub struct DenseGradBias(pub Dense);

impl CustomOp1 for DenseGradBias {
    fn name(&self) -> &'static str {
        "cmappo-dense-grad-bias"
    }

    fn cpu_fwd(&self, ds: &CpuStorage, dl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, out) = (self.0.n, self.0.out);
        let dy = f32_slice(self.name(), ds, dl, n * out)?;
        let mut db = vec![0f32; out];
        for row in dy.chunks_exact(out) {
            for (a, &v) in db.iter_mut().zip(row) {
                *a += v;
            }
        }
        Ok((CpuStorage::F32(db), out.into()))
    }
}

/// (dY (n, out), x (n, in)) -> dW (out, in) = dY^T x.
#[derive(Debug, Clone, Copy)]
pub struct DenseGradWeight(pub Dense);

impl CustomOp2 for DenseGradWeight {
    fn name(&self) -> &'static str {
        "cmappo-dense-grad-weight"
    }

    fn cpu_fwd(
        &self,
        ds: &CpuStorage,
        dl: &Layout,
        xs: &CpuStorage,
        xl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = &self.0;
        let (n, inp, out) = (d.n, d.inp, d.out);
        let dy = f32_slice(self.name(), ds, dl, n * out)?;
        let x = f32_slice(self.name(), xs, xl, n * inp)?;
        let mut dw = vec![0f32; out * inp];
        let x = View::rows(x, n, inp);
        // Parts of the weight's rows (output features): dW[a..b] = dY[:, a..b]^T x.
        par::try_for_parts_mut(&mut dw, inp, out, 1, min_rows(inp, n), |feats, dw| {
            let dy_t = View {
                data: &dy[feats.start.min(dy.len())..],
                rows: feats.len(),
                cols: n,
                rs: 1,
                cs: out,
            };
            matmul(dw, inp, dy_t, x, false).map_err(|e| wrap(self.name(), e))
        })?;
        Ok((CpuStorage::F32(dw), (out, inp).into()))
    }
}

/// (dY (n, out), W (out, in)) -> dX (n, in) = dY W.
#[derive(Debug, Clone, Copy)]
pub struct DenseGradInput(pub Dense);

impl CustomOp2 for DenseGradInput {
    fn name(&self) -> &'static str {
        "cmappo-dense-grad-input"
    }

    fn cpu_fwd(
        &self,
        ds: &CpuStorage,
        dl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = &self.0;
        let (n, inp, out) = (d.n, d.inp, d.out);
        let dy = f32_slice(self.name(), ds, dl, n * out)?;
        let w = f32_slice(self.name(), ws, wl, out * inp)?;
        let mut dx = vec![0f32; n * inp];
        let w = View::rows(w, out, inp);
        par::try_for_parts_mut(&mut dx, inp, n, 1, min_rows(inp, out), |rows, dx| {
            let dy = View::rows(&dy[rows.start * out..rows.end * out], rows.len(), out);
            matmul(dx, inp, dy, w, false).map_err(|e| wrap(self.name(), e))
        })?;
        Ok((CpuStorage::F32(dx), (n, inp).into()))
    }
}

/// `x (n, in) W^T + b` for `weight` (out, in) and `bias` (out), through a
/// ReLU when `relu`.
pub fn dense(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, relu: bool) -> Result<Tensor> {
    let (n, inp) = x.dims2()?;
    let (out, win) = weight.dims2()?;
    if win != inp {
        bail!("dense: input has {inp} features, the weight {win}")
    }
    if x.dtype() != DType::F32 || weight.dtype() != DType::F32 {
        bail!("dense: f32 only")
    }
    let b = match bias {
        Some(b) => b.clone(),
        None => Tensor::zeros(out, DType::F32, weight.device())?,
    };
    if b.dims() != [out] {
        bail!("dense: bias of shape {:?} for {out} outputs", b.dims())
    }
    let op = Dense { n, inp, out, relu };
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &b.contiguous()?, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{max_rel, rand_tensor};
    use candle_core::{Device, Module, Var};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn rand_var(rng: &mut ChaCha8Rng, shape: &[usize]) -> Var {
        Var::from_tensor(&rand_tensor(rng, shape)).unwrap()
    }

    /// Against Candle's `Linear` (+ `relu`), the independent reference:
    /// values and the gradients of sum(y * r) for input, weight and bias,
    /// with and without the ReLU, on the grid network's sizes and odd ones,
    /// on one thread and split over three (the 128 x 800 -> 128 layer is
    /// cut in three parts of rows and of weight rows).
    #[test]
    fn matches_candle_linear() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        assert_eq!(
            par::with_op_threads(3, || par::parts(128, 1, min_rows(800, 128)).len()),
            3
        );
        let shapes = [(128, 800, 128), (7, 128, 4), (1, 3, 2), (33, 17, 9)];
        for (threads, (n, inp, out)) in [1, 3].into_iter().flat_map(|t| shapes.map(|s| (t, s))) {
            for relu in [false, true] {
                let x = rand_var(&mut rng, &[n, inp]);
                let w = rand_var(&mut rng, &[out, inp]);
                let b = rand_var(&mut rng, &[out]);
                let lin =
                    candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
                let mut theirs = lin.forward(x.as_tensor()).unwrap();
                if relu {
                    theirs = theirs.relu().unwrap();
                }
                let ours = par::with_op_threads(threads, || {
                    dense(x.as_tensor(), w.as_tensor(), Some(b.as_tensor()), relu)
                })
                .unwrap();
                let what = format!("{n}x{inp} -> {out}, relu {relu}, {threads} threads");
                assert!(max_rel(&ours, &theirs) < 1e-5, "{what}: values");
                let r = rand_var(&mut rng, &[n, out]).as_tensor().clone();
                let grads = |t: &Tensor| {
                    let g = par::with_op_threads(threads, || {
                        (t * &r).unwrap().sum_all().unwrap().backward()
                    })
                    .unwrap();
                    [x.as_tensor(), w.as_tensor(), b.as_tensor()].map(|v| g.get(v).unwrap().clone())
                };
                for (name, (a, c)) in ["input", "weight", "bias"]
                    .iter()
                    .zip(grads(&ours).iter().zip(&grads(&theirs)))
                {
                    assert!(max_rel(a, c) < 1e-4, "{what}: {name} gradient");
                }
            }
        }
    }

    #[test]
    fn bad_shapes_are_errors() {
        let x = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::zeros((4, 5), DType::F32, &Device::Cpu).unwrap();
        assert!(dense(&x, &w, None, false).is_err());
        let x3 = Tensor::zeros((2, 3, 1), DType::F32, &Device::Cpu).unwrap();
        assert!(dense(&x3, &w, None, false).is_err());
    }
}
