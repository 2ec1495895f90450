//! The shape arithmetic and memory layout of a convolution ([`Geom`],
//! [`Act`]), the unfolding of input runs into patch rows, and the f32 view
//! of a Candle storage that every op of this crate reads its inputs through.

use std::ops::Range;

use candle_core::{CpuStorage, Layout, Result, Shape, bail};

/// Memory layout of a 4-D activation tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    /// (batch, channels, height, width): what the observation encoder writes.
    Nchw,
    /// (batch, height, width, channels): what [`conv2d`] returns.
    Nhwc,
}

/// The shape arithmetic of one convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geom {
    pub batch: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub oh: usize,
    pub ow: usize,
    pub act: Act,
    /// The patch matrix has a last column of ones (the bias rides in the
    /// GEMM: no broadcast add forward, no row sum backward).
    pub ones: bool,
}

/// `for_each_run`'s source index for the constant 1 of the ones column.
const ONES: usize = usize::MAX;

impl Geom {
    pub fn new(act: Act, dims: &[usize], k: usize, stride: usize, pad: usize) -> Result<Self> {
        let &[batch, a, b, d] = dims else {
            bail!("conv2d: expected a 4-D input, got {dims:?}")
        };
        let (c, h, w) = match act {
            Act::Nchw => (a, b, d),
            Act::Nhwc => (d, a, b),
        };
        if k == 0 || stride == 0 || h + 2 * pad < k || w + 2 * pad < k {
            bail!("conv2d: kernel {k}, stride {stride}, padding {pad} do not fit a {h}x{w} input")
        }
        Ok(Self {
            batch,
            c,
            h,
            w,
            k,
            stride,
            pad,
            oh: (h + 2 * pad - k) / stride + 1,
            ow: (w + 2 * pad - k) / stride + 1,
            act,
            ones: false,
        })
    }

    /// Floats per patch row.
    pub fn patch(&self) -> usize {
        self.c * self.k * self.k
    }

    /// Columns of the patch matrix: the patch, plus the ones column.
    pub fn width(&self) -> usize {
        self.patch() + self.ones as usize
    }

    /// Patch rows (one per output position).
    pub fn rows(&self) -> usize {
        self.batch * self.oh * self.ow
    }

    pub(crate) fn input_len(&self) -> usize {
        self.batch * self.c * self.h * self.w
    }

    pub(crate) fn input_shape(&self) -> Shape {
        match self.act {
            Act::Nchw => (self.batch, self.c, self.h, self.w).into(),
            Act::Nhwc => (self.batch, self.h, self.w, self.c).into(),
        }
    }

    /// Visits every in-bounds tap of `rows` of the patch matrix in runs, in
    /// matrix order: `f(offset, input_offset, len)` pairs `len` consecutive
    /// floats of the block (offset 0 = the first of `rows`) with `len`
    /// consecutive floats of the input; the ones column comes as
    /// `f(offset, ONES, 1)` at the end of each row.
    #[inline(always)]
    pub(crate) fn for_each_run(&self, rows: Range<usize>, mut f: impl FnMut(usize, usize, usize)) {
        let (k, s, p) = (self.k, self.stride, self.pad as isize);
        let (patch, width) = (self.patch(), self.width());
        let per_sample = self.oh * self.ow;
        for r in rows.clone() {
            let (b, pos) = (r / per_sample, r % per_sample);
            let (oy, ox) = (pos / self.ow, pos % self.ow);
            let row = (r - rows.start) * width;
            let y0 = (oy * s) as isize - p;
            let x0 = (ox * s) as isize - p;
            // Columns of the patch that fall inside the input.
            let kx_lo = (-x0).max(0) as usize;
            let kx_hi = ((self.w as isize - x0).min(k as isize)).max(0) as usize;
            if kx_lo < kx_hi {
                let ix = (x0 + kx_lo as isize) as usize;
                // Runs come in increasing patch offset.
                match self.act {
                    // Patch order (c, ky, kx): runs along kx.
                    Act::Nchw => {
                        for c in 0..self.c {
                            for ky in 0..k {
                                let iy = y0 + ky as isize;
                                if iy < 0 || iy >= self.h as isize {
                                    continue;
                                }
                                let at = row + (c * k + ky) * k + kx_lo;
                                let src = ((b * self.c + c) * self.h + iy as usize) * self.w + ix;
                                f(at, src, kx_hi - kx_lo);
                            }
                        }
                    }
                    // Patch order (ky, kx, c): one run of (kx, c) per ky.
                    Act::Nhwc => {
                        for ky in 0..k {
                            let iy = y0 + ky as isize;
                            if iy < 0 || iy >= self.h as isize {
                                continue;
                            }
                            let at = row + (ky * k + kx_lo) * self.c;
                            let src = ((b * self.h + iy as usize) * self.w + ix) * self.c;
                            f(at, src, (kx_hi - kx_lo) * self.c);
                        }
                    }
                }
            }
            if self.ones {
                f(row + patch, ONES, 1);
            }
        }
    }

    /// `rows` of the patch matrix of input `x`, into `buf` (resized to
    /// `rows.len() x width`). The runs come in matrix order: they are
    /// appended, and only the gaps (padding taps) are zeroed.
    pub(crate) fn unfold(&self, x: &[f32], rows: Range<usize>, buf: &mut Vec<f32>) {
        crate::ops::kernels::fast(
            #[inline(always)]
            || self.unfold_body(x, rows, buf),
        )
    }

    #[inline(always)]
    pub(crate) fn unfold_body(&self, x: &[f32], rows: Range<usize>, buf: &mut Vec<f32>) {
        let len = rows.len() * self.width();
        buf.clear();
        self.for_each_run(
            rows,
            #[inline(always)]
            |at, src, n| {
                if buf.len() < at {
                    buf.resize(at, 0.0);
                }
                if src == ONES {
                    buf.push(1.0);
                } else {
                    push_run(buf, &x[src..src + n]);
                }
            },
        );
        buf.resize(len, 0.0);
    }

    /// The adjoint of [`Geom::unfold`]: adds `rows` of a patch-matrix
    /// gradient into the input gradient, summing overlapping taps. `dx`
    /// holds the input gradient from float `base` on (the samples of
    /// `rows`).
    pub(crate) fn fold_add(&self, cols: &[f32], rows: Range<usize>, dx: &mut [f32], base: usize) {
        crate::ops::kernels::fast(
            #[inline(always)]
            || self.fold_add_body(cols, rows, dx, base),
        )
    }

    #[inline(always)]
    pub(crate) fn fold_add_body(
        &self,
        cols: &[f32],
        rows: Range<usize>,
        dx: &mut [f32],
        base: usize,
    ) {
        self.for_each_run(
            rows,
            #[inline(always)]
            |at, dst, n| {
                if dst == ONES {
                    return;
                }
                let dst = dst - base;
                for (d, c) in dx[dst..dst + n].iter_mut().zip(&cols[at..at + n]) {
                    *d += c;
                }
            },
        );
    }

    /// `rows` of the output in blocks of at most `block`.
    pub(crate) fn blocks(rows: Range<usize>, block: usize) -> impl Iterator<Item = Range<usize>> {
        let block = block.max(1);
        rows.clone()
            .step_by(block)
            .map(move |start| start..(start + block).min(rows.end))
    }
}

pub(crate) fn f32_slice<'a>(
    op: &str,
    s: &'a CpuStorage,
    l: &Layout,
    want: usize,
) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{op}: expected f32 storage")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("{op}: expected a contiguous tensor")
    };
    if b - a != want {
        bail!("{op}: expected {want} elements, got {}", b - a)
    }
    Ok(&v[a..b])
}

/// One flat cell index per sample (u32, contiguous, `batch` of them), each
/// checked to lie inside a grid of `cells` cells: the positions input of the
/// value-iteration ops read out at one cell per sample.
pub(crate) fn cell_positions<'a>(
    op: &str,
    s: &'a CpuStorage,
    l: &Layout,
    batch: usize,
    cells: usize,
) -> Result<&'a [u32]> {
    let CpuStorage::U32(v) = s else {
        bail!("{op}: positions must be u32")
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("{op}: positions must be contiguous")
    };
    if b - a != batch {
        bail!("{op}: expected {batch} positions, got {}", b - a)
    }
    let pos = &v[a..b];
    if let Some(bad) = pos.iter().find(|&&p| p as usize >= cells) {
        bail!("{op}: position {bad} outside a grid of {cells} cells")
    }
    Ok(pos)
}

/// Appends a run of the input. Runs are short (2-3 floats for the `grid`
/// network's first layer, 40-128 for the `paper` network's): moved in
/// fixed-size pieces the compiler inlines as vector moves, not by a call to
/// `memcpy` each (which had been a fifth of a `paper` update).
#[inline(always)]
fn push_run(out: &mut Vec<f32>, run: &[f32]) {
    match *run {
        [a] => out.push(a),
        [a, b] => out.extend_from_slice(&[a, b]),
        [a, b, c] => out.extend_from_slice(&[a, b, c]),
        [a, b, c, d] => out.extend_from_slice(&[a, b, c, d]),
        _ => {
            let mut pieces = run.chunks_exact(16);
            for p in &mut pieces {
                if let Ok(p) = <&[f32; 16]>::try_from(p) {
                    out.extend_from_slice(p);
                }
            }
            let mut rest = pieces.remainder().chunks_exact(8);
            for p in &mut rest {
                if let Ok(p) = <&[f32; 8]>::try_from(p) {
                    out.extend_from_slice(p);
                }
            }
            for &v in rest.remainder() {
                out.push(v);
            }
        }
    }
}
