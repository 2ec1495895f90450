//! A bounds-checked matrix product on slices, over the `gemm` crate (the
//! kernel Candle's own CPU matmul calls; its AVX-512 kernels are on, see the
//! workspace manifest). The fused convolution of [`crate::ops::conv`] multiplies
//! blocks of a patch matrix it builds in a small buffer, which Candle's
//! tensor-level `matmul` cannot do without a tensor per block.

/// A read-only strided matrix: element (i, j) is `data[i * rs + j * cs]`.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    /// Row stride.
    pub rs: usize,
    /// Column stride.
    pub cs: usize,
}

impl<'a> View<'a> {
    /// A row-major (rows, cols) matrix.
    pub fn rows(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose (no copy).
    pub fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    /// Whether every element lies inside `data`, and both strides fit in
    /// an `isize` (what the GEMM takes). Checked arithmetic: strides whose
    /// products overflow are refused, never wrapped into a small index.
    fn fits(&self) -> bool {
        let strides_ok = isize::try_from(self.rs).is_ok() && isize::try_from(self.cs).is_ok();
        if self.rows == 0 || self.cols == 0 {
            return strides_ok;
        }
        let last = (self.rows - 1).checked_mul(self.rs).and_then(|r| {
            (self.cols - 1)
                .checked_mul(self.cs)
                .and_then(|c| r.checked_add(c))
        });
        strides_ok && last.is_some_and(|l| l < self.data.len())
    }
}

/// Why a product was refused (a caller's shape bug, never data-dependent).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("matmul: {0}")]
pub struct MatmulError(String);

/// `dst` (row-major, `lhs.rows` x `rhs.cols`, row stride `dst_rs`) =
/// `lhs` x `rhs`, or `dst + lhs x rhs` when `accumulate`. One thread.
pub fn matmul(
    dst: &mut [f32],
    dst_rs: usize,
    lhs: View<'_>,
    rhs: View<'_>,
    accumulate: bool,
) -> Result<(), MatmulError> {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    if rhs.rows != k {
        return Err(MatmulError(format!(
            "({m} x {k}) times ({} x {n})",
            rhs.rows
        )));
    }
    if !lhs.fits() || !rhs.fits() {
        return Err(MatmulError(format!(
            "an operand's strides run past its data ({m} x {k} times {k} x {n})"
        )));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    let dst_end = (m - 1).checked_mul(dst_rs).and_then(|r| r.checked_add(n));
    if dst_rs < n || isize::try_from(dst_rs).is_err() || dst_end.is_none_or(|e| e > dst.len()) {
        return Err(MatmulError(format!(
            "destination of {} floats, row stride {dst_rs}, for {m} x {n}",
            dst.len()
        )));
    }
    if k == 0 {
        if !accumulate {
            for row in dst.chunks_mut(dst_rs).take(m) {
                row[..n].fill(0.0);
            }
        }
        return Ok(());
    }
    // SAFETY: every index the product reads or writes was checked above,
    // with checked arithmetic, to lie inside its slice (`fits`, and the
    // destination's extent); every stride was checked to fit in an isize;
    // the destination is a unique borrow, so it aliases neither operand.
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    Ok(())
}

/// A GEMM error as Candle's, named by the op that called it.
pub(crate) fn wrap(op: &str, e: MatmulError) -> candle_core::Error {
    candle_core::Error::Msg(format!("{op}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Strides whose offsets overflow `usize` are refused, not wrapped: 2 x
    /// 2^63 wraps to 0, which an unchecked `(rows - 1) * rs` would have let
    /// through to the GEMM in a release build.
    #[test]
    fn overflowing_strides_are_refused() {
        let data = [0f32; 4];
        let mut dst = [0f32; 4];
        let huge = View {
            data: &data,
            rows: 3,
            cols: 1,
            rs: 1 << 63,
            cs: 1,
        };
        let ok = View::rows(&data, 1, 1);
        assert!(matmul(&mut dst, 1, huge, ok, false).is_err());
        // 4 x 2^62 = 2^64 wraps to 0 (the stride itself fits an isize).
        let wraps = View {
            rows: 5,
            rs: 1 << 62,
            ..huge
        };
        assert!(matmul(&mut dst, 1, wraps, ok, false).is_err());
        let wide = View {
            data: &data,
            rows: 1,
            cols: 2,
            rs: 1,
            cs: usize::MAX,
        };
        assert!(matmul(&mut dst, 2, ok.t(), wide, false).is_err());
        // A destination stride that overflows.
        let a = View::rows(&data, 2, 1);
        let b = View::rows(&data, 1, 1);
        assert!(matmul(&mut dst, usize::MAX, a, b, false).is_err());
        // A stride past isize on a single row (never multiplied) is refused too.
        let one_row = View {
            data: &data,
            rows: 1,
            cols: 1,
            rs: usize::MAX,
            cs: 1,
        };
        assert!(matmul(&mut dst, 1, one_row, b, false).is_err());
        assert!(matmul(&mut dst, 1, b, b, false).is_ok());
    }

    /// Against the textbook triple loop (the independent reference).
    #[test]
    fn matches_the_triple_loop_for_every_stride_pattern() {
        let (m, k, n) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.91).cos()).collect();
        let naive = |a: View, b: View| -> Vec<f32> {
            let mut c = vec![0f32; m * n];
            for i in 0..m {
                for j in 0..n {
                    c[i * n + j] = (0..k)
                        .map(|p| a.data[i * a.rs + p * a.cs] * b.data[p * b.rs + j * b.cs])
                        .sum();
                }
            }
            c
        };
        // a as (m, k) row-major, or its transpose stored (k, m).
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        let lhs = [View::rows(&a, m, k), View::rows(&at, k, m).t()];
        let rhs = [View::rows(&b, k, n), View::rows(&bt, n, k).t()];
        let want = naive(lhs[0], rhs[0]);
        for l in lhs {
            for r in rhs {
                assert_eq!(naive(l, r), want);
                let mut c = vec![1f32; m * n];
                matmul(&mut c, n, l, r, false).unwrap();
                for (x, y) in c.iter().zip(&want) {
                    assert!((x - y).abs() < 1e-5, "{x} vs {y}");
                }
                matmul(&mut c, n, l, r, true).unwrap();
                for (x, y) in c.iter().zip(&want) {
                    assert!((x - 2.0 * y).abs() < 1e-5, "accumulated {x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn wrong_shapes_are_refused() {
        let a = [0f32; 6];
        let mut c = [0f32; 4];
        let err = matmul(&mut c, 2, View::rows(&a, 2, 3), View::rows(&a, 2, 3), false);
        assert!(err.is_err(), "inner dimensions differ");
        let err = matmul(&mut c, 2, View::rows(&a, 2, 4), View::rows(&a, 4, 2), false);
        assert!(err.is_err(), "lhs runs past its data");
        let err = matmul(
            &mut c[..3],
            2,
            View::rows(&a, 2, 3),
            View::rows(&a, 3, 2),
            false,
        );
        assert!(err.is_err(), "destination too short");
    }
}
