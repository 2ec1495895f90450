//! The forward pass of a channels-last convolution with 16 or 32 output
//! channels as a direct loop: no patch matrix, no GEMM call.
//!
//! With im2col, the `paper` network's first layer (8 x 8 / 4 over 5
//! channels, 16 outputs) copies 320 floats per output position into the
//! patch matrix and then runs a GEMM whose 16-wide side fills a single
//! AVX-512 register, so the product had 6 independent sums in flight
//! (`x1x6` in a profile) and spent most of its time waiting on them. Here
//! a tile of `P` output positions along a row keeps its `P x O` sums in
//! registers (8 positions x 16 channels, or 4 x 32: eight 16-float
//! registers either way); for each tap of the kernel, one row of the
//! (tap, O) kernel matrix is loaded and multiplied into all `P` positions'
//! sums, each against its own input float read in place. Padding comes
//! from a zero-padded copy of the sample (only for padded layers).
//!
//! Only where the CPU has AVX-512F ([`available`]); elsewhere, and for
//! other widths, [`crate::conv`] keeps its im2col path. The backward pass
//! always goes through im2col (a direct kernel gradient does a load and a
//! store per multiply-add; it was 3-5x slower). Checked against Candle's
//! `conv2d` through [`crate::conv`]'s tests, and against the im2col path
//! in the tests below.

use crate::conv::{Act, Geom, MIN_PART_FLOPS, relu_in_place};
use crate::par;

/// Whether [`forward`] runs on this CPU for `o` output channels.
pub fn available(o: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        matches!(o, 16 | 32) && std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = o;
        false
    }
}

/// Kernel rows of at least this many floats make a channels-first input
/// worth reading in place: the `paper` network's first layer (8 x 8 over 5
/// channels: inference at batch 64 1.4-1.6x, its updates 5-10% slower, the
/// transpose having moved to the backward). The `grid` network's 3 x 3
/// runs of 3 floats were 5-20% slower than transposing first.
pub const NCHW_MIN_RUN: usize = 8;

/// Whether the forward pass reads a channels-first input of `k x k`
/// kernels in place instead of after a transpose.
pub fn reads_nchw(o: usize, k: usize) -> bool {
    k >= NCHW_MIN_RUN && available(o)
}

/// `out` (rows, O) = the convolution of the input `x` (layout `g.act`)
/// with the kernel matrix `wm` (O, width: taps in the patch order of
/// `g.act`, (ky, kx, c) or (c, ky, kx), then the bias column when
/// `g.ones`), through a ReLU when `relu`. `false` (and nothing written)
/// where [`available`] says no.
pub fn forward(g: &Geom, o: usize, x: &[f32], wm: &[f32], relu: bool, out: &mut [f32]) -> bool {
    if !available(o) {
        return false;
    }
    match o {
        16 => run::<1, 8>(g, x, wm, relu, out),
        32 => run::<2, 4>(g, x, wm, relu, out),
        _ => return false,
    }
    true
}

/// `V x 16` output channels in tiles of `P` positions.
fn run<const V: usize, const P: usize>(
    g: &Geom,
    x: &[f32],
    wm: &[f32],
    relu: bool,
    out: &mut [f32],
) {
    const { assert!(V * P <= 24, "the sums must fit in the 32 vector registers") };
    let o = 16 * V;
    let (patch, width) = (g.patch(), g.width());
    // The kernel as (tap, O): one 16- or 32-float row per tap.
    let mut wt = vec![0f32; patch * o];
    for (j, row) in wm.chunks_exact(width).take(o).enumerate() {
        for (t, &v) in row[..patch].iter().enumerate() {
            wt[t * o + j] = v;
        }
    }
    let mut bias = [[0f32; 16]; V];
    if g.ones {
        for j in 0..o {
            bias[j / 16][j % 16] = wm[j * width + patch];
        }
    }
    let sample_out = g.oh * g.ow * o;
    let min = MIN_PART_FLOPS.div_ceil((2 * patch * sample_out).max(1));
    par::map_parts_mut(out, sample_out, g.batch, 1, min, |samples, out| {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `forward` runs only where `available` found AVX-512F.
        #[allow(unsafe_code)]
        unsafe {
            samples_avx512::<V, P>(g, x, samples, out, &wt, &bias);
        }
        if relu {
            relu_in_place(out);
        }
    });
}

/// `samples` of the input `x` into their outputs `out`. Compiled with
/// AVX-512F (and the FMA it implies), with everything it calls inlined.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn samples_avx512<const V: usize, const P: usize>(
    g: &Geom,
    x: &[f32],
    samples: std::ops::Range<usize>,
    out: &mut [f32],
    wt: &[f32],
    bias: &[[f32; 16]; V],
) {
    let (sample_in, sample_out) = (g.c * g.h * g.w, g.oh * g.ow * 16 * V);
    let mut padded = Vec::new();
    for (b, out) in samples.zip(out.chunks_exact_mut(sample_out)) {
        let xs = &x[b * sample_in..(b + 1) * sample_in];
        let src = if g.pad == 0 {
            xs
        } else {
            pad_sample(g, xs, &mut padded);
            &padded[..]
        };
        sample::<V, P>(g, src, wt, bias, out);
    }
}

/// The sample `xs` ((h, w, c) or (c, h, w)) inside a zero border of
/// `g.pad`, into `buf`.
#[inline(always)]
fn pad_sample(g: &Geom, xs: &[f32], buf: &mut Vec<f32>) {
    let (p, c) = (g.pad, g.c);
    let (hp, wp) = (g.h + 2 * p, g.w + 2 * p);
    buf.clear();
    buf.resize(hp * wp * c, 0.0);
    match g.act {
        Act::Nhwc => {
            for (y, row) in xs.chunks_exact(g.w * c).enumerate() {
                let at = ((y + p) * wp + p) * c;
                buf[at..at + row.len()].copy_from_slice(row);
            }
        }
        Act::Nchw => {
            // Rows of every plane, plane after plane.
            for (i, row) in xs.chunks_exact(g.w).enumerate() {
                let (ch, y) = (i / g.h, i % g.h);
                let at = (ch * hp + y + p) * wp + p;
                buf[at..at + row.len()].copy_from_slice(row);
            }
        }
    }
}

/// Where a position's kernel rows start in the (padded) sample, relative
/// to its top-left tap, and how many floats each is: channels-last, one
/// run of `k x c` per kernel row; channels-first, one of `k` per channel
/// and kernel row, in the patch order.
fn runs_of(g: &Geom) -> (Vec<usize>, usize) {
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    match g.act {
        Act::Nhwc => ((0..g.k).map(|ky| ky * wp * g.c).collect(), g.k * g.c),
        Act::Nchw => (
            (0..g.c)
                .flat_map(|ch| (0..g.k).map(move |ky| (ch * hp + ky) * wp))
                .collect(),
            g.k,
        ),
    }
}

/// One sample: `src` is its (padded) input, `out` its (oh, ow, O) output.
/// Its positions go in tiles of `P` consecutive ones (a tile may wrap to
/// the next output row); the last tile ends at the last position and may
/// overlap the one before (those positions are computed twice, to the same
/// values), so every tile is full.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn sample<const V: usize, const P: usize>(
    g: &Geom,
    src: &[f32],
    wt: &[f32],
    bias: &[[f32; 16]; V],
    out: &mut [f32],
) {
    let (s, ow, o) = (g.stride, g.ow, 16 * V);
    // Input floats per image row, and between horizontal neighbours.
    let (row, px) = match g.act {
        Act::Nhwc => ((g.w + 2 * g.pad) * g.c, g.c),
        Act::Nchw => (g.w + 2 * g.pad, 1),
    };
    let (offsets, run) = runs_of(g);
    let positions = g.oh * ow;
    let start = |pos: usize| (pos / ow) * s * row + (pos % ow) * s * px;
    if positions < P {
        for pos in 0..positions {
            tile::<V, 1>(
                src,
                wt,
                bias,
                &mut out[pos * o..(pos + 1) * o],
                [start(pos)],
                &offsets,
                run,
            );
        }
        return;
    }
    let mut first = 0;
    while first < positions {
        let first_full = first.min(positions - P);
        let mut starts = [0usize; P];
        for (p, st) in starts.iter_mut().enumerate() {
            *st = start(first_full + p);
        }
        let dst = &mut out[first_full * o..(first_full + P) * o];
        tile::<V, P>(src, wt, bias, dst, starts, &offsets, run);
        first += P;
    }
}

/// `P` output positions of `V x 16` channels: `starts` are the input
/// offsets of their top-left taps; each position reads a run of `run`
/// contiguous input floats at every one of `offsets` from its start, in
/// the kernel matrix's tap order. The `P x V` sums are vector registers: for
/// each tap, `V` registers of kernel and one broadcast input float per
/// position.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn tile<const V: usize, const P: usize>(
    src: &[f32],
    wt: &[f32],
    bias: &[[f32; 16]; V],
    out: &mut [f32],
    starts: [usize; P],
    offsets: &[usize],
    run: usize,
) {
    use std::arch::x86_64::{
        __m512, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps, _mm512_storeu_ps,
    };
    let o = 16 * V;
    // SAFETY (every load and store below): each pointer is that of a
    // `[f32; 16]`, 16 floats of which are read or written, as the
    // unaligned intrinsics require.
    #[allow(unsafe_code)]
    let load = |v: &[f32; 16]| -> __m512 { unsafe { _mm512_loadu_ps(v.as_ptr()) } };
    let mut acc: [[__m512; V]; P] = [bias.map(|b| load(&b)); P];
    for (&off, w_ky) in offsets.iter().zip(wt.chunks_exact(run * o)) {
        let mut runs: [&[f32]; P] = [&[]; P];
        for (run_p, &start) in runs.iter_mut().zip(&starts) {
            let at = start + off;
            *run_p = &src[at..at + run];
        }
        // `r < run`, the length of every `runs[p]`: no bounds check in the
        // loop over positions.
        for r in 0..run {
            let w = &w_ky[r * o..(r + 1) * o];
            let mut wv = [acc[0][0]; V];
            for (v, w16) in wv.iter_mut().zip(w.chunks_exact(16)) {
                if let Ok(w16) = <&[f32; 16]>::try_from(w16) {
                    *v = load(w16);
                }
            }
            for (a, run) in acc.iter_mut().zip(&runs) {
                let x = _mm512_set1_ps(run[r]);
                for (a, &w) in a.iter_mut().zip(&wv) {
                    *a = _mm512_fmadd_ps(x, w, *a);
                }
            }
        }
    }
    for (dst, a) in out.chunks_exact_mut(o).zip(&acc) {
        for (dst, &a) in dst.chunks_exact_mut(16).zip(a) {
            let mut lanes = [0f32; 16];
            #[allow(unsafe_code)]
            unsafe {
                _mm512_storeu_ps(lanes.as_mut_ptr(), a)
            };
            dst.copy_from_slice(&lanes);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::{Act, Conv};
    use crate::test_util::{max_rel, rand_tensor};
    use candle_core::Tensor;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// The direct forward against the im2col path of the same op (itself
    /// checked against Candle's conv2d in conv.rs), on the presets' 16-
    /// and 32-channel layers, padded ones, rows that do not fill a tile,
    /// no bias, with and without the ReLU, channels-last and channels-first,
    /// on one thread and on three.
    #[test]
    fn matches_the_im2col_path() {
        if !available(16) {
            eprintln!("skipped: this CPU has no AVX-512F, the direct forward is not used");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        // (batch, h, w, c), (o, k, stride, pad), bias
        for ([b, h, w, c], [o, k, s, p], bias) in [
            ([2, 84, 84, 5], [16, 8, 4, 0], true),
            ([3, 20, 20, 16], [32, 4, 2, 0], true),
            ([3, 20, 20, 5], [16, 3, 2, 1], true),
            ([2, 10, 10, 16], [32, 3, 2, 1], true),
            ([2, 7, 11, 3], [16, 3, 1, 2], false),
            ([1, 5, 5, 2], [32, 5, 1, 0], true),
            ([40, 20, 20, 5], [16, 3, 2, 1], true),
        ] {
            for (act, relu, threads) in [
                (Act::Nhwc, false, 1),
                (Act::Nhwc, true, 1),
                (Act::Nhwc, true, 3),
                (Act::Nchw, false, 1),
                (Act::Nchw, true, 3),
            ] {
                let dims = match act {
                    Act::Nhwc => [b, h, w, c],
                    Act::Nchw => [b, c, h, w],
                };
                let x = rand_tensor(&mut rng, &dims);
                let mut g = Geom::new(act, x.dims(), k, s, p).unwrap();
                g.ones = bias;
                let wm = rand_tensor(&mut rng, &[o, g.width()]);
                let op = |direct| Conv {
                    g,
                    o,
                    block: 64,
                    relu,
                    direct,
                };
                let [want, got] = [false, true].map(|direct| {
                    par::with_op_threads(threads, || x.apply_op2_no_bwd(&wm, &op(direct))).unwrap()
                });
                let what = format!(
                    "{act:?} {:?} o{o} k{k} s{s} p{p} relu {relu} threads {threads}",
                    x.dims()
                );
                assert!(max_rel(&got, &want) < 1e-5, "{what}");
                // And the direct forward itself said yes.
                let mut out = vec![0f32; g.rows() * o];
                let xv: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
                let wv: Vec<f32> = wm.flatten_all().unwrap().to_vec1().unwrap();
                assert!(forward(&g, o, &xv, &wv, relu, &mut out), "{what}");
                let direct = Tensor::from_vec(out, (g.rows(), o), x.device()).unwrap();
                assert_eq!(max_rel(&direct, &got), 0.0, "{what}");
            }
        }
    }
}
