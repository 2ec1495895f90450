//! The ReLU as one-pass custom ops: [`Relu`] and its gradient [`ReluGrad`],
//! and the in-place forms the fused convolution and dense ops apply to their
//! outputs.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, bail};

use crate::ops::geom::f32_slice;

/// `grad * (x >= 0).to_dtype()`: two zero tensors, a comparison, a cast and
/// a product, five passes over every activation of the network at every
/// backward step; [`ReluGrad`] is one.
#[derive(Debug, Clone, Copy)]
pub struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "cmappo-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(self.name(), s, l, l.shape().elem_count())?;
        // Not `max(0.0)`, which turns NaN into 0: a NaN must reach the
        // loss, where the non-finite guard skips the step.
        let out = x.iter().map(|&v| if v < 0.0 { 0.0 } else { v }).collect();
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            grad.contiguous()?
                .apply_op2_no_bwd(arg, &ReluGrad { at_zero: true })?,
        ))
    }
}

/// (grad, r) -> grad where r > 0 (or r >= 0 when `at_zero`), else 0: the
/// backward of a ReLU, against its input with Candle's convention at 0
/// ([`Relu`]: `at_zero`) or against its output where it is fused into the
/// op that made it ([`relu_backward`]).
#[derive(Debug, Clone, Copy)]
pub struct ReluGrad {
    pub at_zero: bool,
}

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "cmappo-relu-grad"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        rs: &CpuStorage,
        rl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let n = rl.shape().elem_count();
        if gl.shape() != rl.shape() {
            bail!(
                "{}: gradient {:?}, reference {:?}",
                self.name(),
                gl.shape(),
                rl.shape()
            )
        }
        let g = f32_slice(self.name(), gs, gl, n)?;
        let r = f32_slice(self.name(), rs, rl, n)?;
        let at_zero = self.at_zero;
        let out = g
            .iter()
            .zip(r)
            .map(|(&g, &r)| {
                if r > 0.0 || (at_zero && r == 0.0) {
                    g
                } else {
                    0.0
                }
            })
            .collect();
        Ok((CpuStorage::F32(out), rl.shape().clone()))
    }
}

/// A ReLU in place on an op's output: a select, not a branch (signs are
/// random, a branch mispredicts), and not `max(0.0)`, which turns NaN into
/// 0: a NaN must reach the loss, where the non-finite guard skips the step.
pub(crate) fn relu_in_place(y: &mut [f32]) {
    for v in y {
        *v = if *v < 0.0 { 0.0 } else { *v };
    }
}

/// The output gradient of an op with a fused ReLU (`relu`) on output
/// `res`: passed where the output is positive (PyTorch's convention).
pub(crate) fn relu_backward(grad: &Tensor, res: &Tensor, relu: bool) -> Result<Tensor> {
    let dy = grad.contiguous()?;
    if !relu {
        return Ok(dy);
    }
    dy.apply_op2_no_bwd(&res.contiguous()?, &ReluGrad { at_zero: false })
}

/// `x.relu()` with [`Relu`]'s one-pass backward (f32 only).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 {
        bail!("relu: f32 only, got {:?}", x.dtype())
    }
    x.contiguous()?.apply_op1(Relu)
}
