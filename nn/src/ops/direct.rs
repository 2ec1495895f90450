//! The forward pass and the kernel gradient of a convolution with 16 or 32
//! output channels as direct loops: no patch matrix, no GEMM call.
//!
//! With im2col, the `paper` network's first layer (8 x 8 / 4 over 5
//! channels, 16 outputs) copies 320 floats per output position into the
//! patch matrix and then runs a GEMM whose 16-wide side fills a single
//! AVX-512 register, so the product had 6 independent sums in flight
//! (`x1x6` in a profile) and spent most of its time waiting on them. Here
//! a tile of `P` output positions along a row keeps its `P x O` sums in
//! registers; for each tap of the kernel, one row of the (tap, O) kernel
//! matrix is loaded and multiplied into all `P` positions' sums, each
//! against its own input float read in place. Padding comes from a
//! zero-padded copy of the sample (only for padded layers).
//!
//! Two instruction sets, chosen at run time ([`Isa`]):
//! - AVX-512F: 16-float registers, 8 positions x 16 channels or 4 x 32
//!   (8 of the 32 registers hold sums);
//! - AVX2 with FMA (laptops, AMD servers): 8-float registers, 4 positions
//!   x 16 channels or 2 x 32 (8 of the 16 registers hold sums, as many
//!   as two FMA units with a latency of 4 keep busy; tiles of 6 x 16 and
//!   3 x 32, 12 sums, were 15-30% slower on an AMD EPYC).
//!
//! The loop is written once, generic over [`Simd`], and compiled into one
//! `#[target_feature]` entry per set, where everything it calls is inlined.
//! On other CPUs, and for other widths, [`crate::ops::conv`] keeps its im2col
//! path.
//!
//! The kernel gradient ([`grad_weight`], channels-last input) turns the
//! loop around: a block of `T` taps x O channels of sums stays in
//! registers while it runs over a sample's positions, each position
//! loading its O output gradients once and broadcasting one input float
//! per tap. (An earlier direct kernel gradient that loaded and stored its
//! sums for every multiply-add was 3-5x slower than im2col.) The input
//! gradient stays im2col + GEMM + fold.
//!
//! Checked against Candle's `conv2d` through [`crate::ops::conv`]'s tests, and
//! against the im2col path in the tests below.

// Off x86-64 only the entry points are left (they answer "not here").
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

use crate::ops::geom::{Act, Geom};
use crate::ops::par;
use crate::ops::relu::relu_in_place;

/// The vector instruction sets the direct loops are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
}

impl Isa {
    /// Whether this CPU has the instruction set.
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
                Isa::Avx2 => {
                    std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }
}

/// The best [`Isa`] this CPU has, if any.
pub fn isa() -> Option<Isa> {
    [Isa::Avx512, Isa::Avx2].into_iter().find(|i| i.supported())
}

/// Whether [`forward`] runs on this CPU for `o` output channels.
pub fn available(o: usize) -> bool {
    matches!(o, 16 | 32) && isa().is_some()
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
    isa().is_some_and(|isa| forward_on(isa, g, o, x, wm, relu, out))
}

/// [`forward`] with the instruction set `isa` (`false` where the CPU does
/// not have it).
pub fn forward_on(
    isa: Isa,
    g: &Geom,
    o: usize,
    x: &[f32],
    wm: &[f32],
    relu: bool,
    out: &mut [f32],
) -> bool {
    if !matches!(o, 16 | 32) || !isa.supported() {
        return false;
    }
    let setup = Setup::new(g, o, wm);
    let sample_out = g.oh * g.ow * o;
    let min = par::min_items(2 * g.patch() * sample_out);
    par::map_parts_mut(out, sample_out, g.batch, 1, min, |samples, out| {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `isa.supported()`: the CPU has the instruction set each
        // entry is compiled for.
        #[allow(unsafe_code)]
        unsafe {
            match (isa, o) {
                (Isa::Avx512, 16) => samples_avx512::<1, 8>(g, x, samples, out, &setup),
                (Isa::Avx512, _) => samples_avx512::<2, 4>(g, x, samples, out, &setup),
                (Isa::Avx2, 16) => samples_avx2::<2, 4>(g, x, samples, out, &setup),
                (Isa::Avx2, _) => samples_avx2::<4, 2>(g, x, samples, out, &setup),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (isa, samples, &setup);
        if relu {
            relu_in_place(out);
        }
    });
    true
}

/// What every sample of one call shares: the kernel as (tap, O), one 16-
/// or 32-float row per tap, the bias, and where a position's kernel rows
/// start in the (padded) sample, relative to its top-left tap, with how
/// many floats each is: channels-last, one run of `k x c` per kernel row;
/// channels-first, one of `k` per channel and kernel row, in the patch
/// order.
struct Setup {
    wt: Vec<f32>,
    bias: Vec<f32>,
    offsets: Vec<usize>,
    run: usize,
}

impl Setup {
    fn new(g: &Geom, o: usize, wm: &[f32]) -> Self {
        let (patch, width) = (g.patch(), g.width());
        let mut wt = vec![0f32; patch * o];
        let mut bias = vec![0f32; o];
        for (j, row) in wm.chunks_exact(width).take(o).enumerate() {
            for (t, &v) in row[..patch].iter().enumerate() {
                wt[t * o + j] = v;
            }
            if g.ones {
                bias[j] = row[patch];
            }
        }
        let (offsets, run) = runs_of(g);
        Self {
            wt,
            bias,
            offsets,
            run,
        }
    }
}

/// Where a position's kernel rows start in the (padded) sample, relative
/// to its top-left tap, in the patch order, and how many floats each is.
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

/// The kernel gradient (O, width) of a channels-last convolution as a
/// direct loop, for output gradient `dy` (rows, O) and input `x`: for each
/// sample and each block of `T` consecutive taps of a kernel row, `T x O`
/// sums in registers run over the sample's positions (one load of the
/// position's `O` gradients, one broadcast input float per tap), then are
/// added to the sample's part. No patch matrix, no GEMM packing: the
/// `grid` network's updates 10-14% faster than im2col + GEMM on one thread,
/// the `paper` network's 8-13% (AMD EPYC, AVX2), where the sample (up to
/// 35,280 floats for the `paper` first layer, transposed to channels-last
/// first) and its output gradient are read once per block of taps from
/// the L1 and L2 caches. `None` where it does not apply (channels-first,
/// other widths, no [`Isa`]).
///
/// Parts of whole samples are fixed by the shape ([`par::sum_parts`]) and
/// added in order: the same floats on any thread count.
pub fn grad_weight(g: &Geom, o: usize, x: &[f32], dy: &[f32]) -> Option<Vec<f32>> {
    isa().and_then(|isa| grad_weight_on(isa, g, o, x, dy))
}

/// [`grad_weight`] with the instruction set `isa` (`None` where the CPU
/// does not have it).
pub fn grad_weight_on(isa: Isa, g: &Geom, o: usize, x: &[f32], dy: &[f32]) -> Option<Vec<f32>> {
    if g.act != Act::Nhwc || !matches!(o, 16 | 32) || !isa.supported() {
        return None;
    }
    let (patch, width) = (g.patch(), g.width());
    let (offsets, run) = runs_of(g);
    let sample_out = g.oh * g.ow * o;
    let min = par::min_items(2 * patch * sample_out);
    let parts = par::sum_parts(g.batch, 1, min);
    let partial = par::map_ranges(parts, |samples| {
        let mut dwt = vec![0f32; patch * o];
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `isa.supported()`: the CPU has the instruction set each
        // entry is compiled for.
        #[allow(unsafe_code)]
        unsafe {
            let a = (g, x, dy, samples, &offsets[..], run, &mut dwt[..]);
            match (isa, o) {
                (Isa::Avx512, 16) => grad_avx512::<1, 8>(a),
                (Isa::Avx512, _) => grad_avx512::<2, 4>(a),
                (Isa::Avx2, 16) => grad_avx2::<2, 4>(a),
                (Isa::Avx2, _) => grad_avx2::<4, 2>(a),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (samples, &offsets, run);
        dwt
    });
    let dwt = par::sum_in_order(partial, patch * o);
    // (tap, O) -> (O, width), the bias column the sum of each channel's
    // output gradient.
    let mut dw = vec![0f32; o * width];
    for (t, row) in dwt.chunks_exact(o).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            dw[j * width + t] = v;
        }
    }
    if g.ones {
        let mut db = vec![0f32; o];
        for row in dy.chunks_exact(o) {
            for (d, &v) in db.iter_mut().zip(row) {
                *d += v;
            }
        }
        for (j, d) in db.into_iter().enumerate() {
            dw[j * width + patch] = d;
        }
    }
    Some(dw)
}

/// The arguments of a kernel-gradient entry: geometry, input, output
/// gradient, its samples, the run offsets and length, the part's (tap, O)
/// sums.
type GradArgs<'a> = (
    &'a Geom,
    &'a [f32],
    &'a [f32],
    std::ops::Range<usize>,
    &'a [usize],
    usize,
    &'a mut [f32],
);

/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(unsafe_code)]
unsafe fn grad_avx512<const V: usize, const T: usize>(a: GradArgs<'_>) {
    // SAFETY: the caller's promise.
    let s = unsafe { x86::Avx512::new_unchecked() };
    grad_samples::<_, V, T>(s, a);
}

/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
unsafe fn grad_avx2<const V: usize, const T: usize>(a: GradArgs<'_>) {
    // SAFETY: the caller's promise.
    let s = unsafe { x86::Avx2::new_unchecked() };
    grad_samples::<_, V, T>(s, a);
}

#[inline(always)]
fn grad_samples<S: Simd, const V: usize, const T: usize>(s: S, a: GradArgs<'_>) {
    const {
        assert!(
            fits(S::REGS, V, T),
            "the sums must fit in the vector registers"
        )
    };
    let (g, x, dy, samples, offsets, run, dwt) = a;
    let o = S::LANES * V;
    let positions = g.oh * g.ow;
    let starts: Vec<usize> = (0..positions).map(|pos| position_start(g, pos)).collect();
    let mut padded = Vec::new();
    for b in samples {
        let src = sample_input(g, x, b, &mut padded);
        let dys = &dy[b * positions * o..(b + 1) * positions * o];
        for (ky, &off) in offsets.iter().enumerate() {
            // Blocks of T taps along the run, then of 4, 2, 1 for the rest.
            let mut r0 = 0;
            macro_rules! block {
                ($n:expr) => {{
                    let out = &mut dwt[(ky * run + r0) * o..];
                    grad_block::<S, V, { $n }>(s, src, dys, &starts, off + r0, out);
                }};
            }
            while run - r0 >= T {
                block!(T);
                r0 += T;
            }
            if T > 4 && run - r0 >= 4 {
                block!(4);
                r0 += 4;
            }
            if T > 2 && run - r0 >= 2 {
                block!(2);
                r0 += 2;
            }
            if T > 1 && run - r0 >= 1 {
                block!(1);
            }
        }
    }
}

/// `N` consecutive taps (input floats `at..at + N` from each position's
/// start) of one sample: their `N x O` sums over the sample's positions,
/// added to the first `N x O` floats of `out`.
#[inline(always)]
fn grad_block<S: Simd, const V: usize, const N: usize>(
    s: S,
    src: &[f32],
    dys: &[f32],
    starts: &[usize],
    at: usize,
    out: &mut [f32],
) {
    let (lanes, o) = (S::LANES, S::LANES * V);
    let zero = s.splat(0.0);
    let mut acc = [[zero; V]; N];
    for (&st, d) in starts.iter().zip(dys.chunks_exact(o)) {
        let mut dv = [zero; V];
        for (v, c) in dv.iter_mut().zip(d.chunks_exact(lanes)) {
            *v = s.load(c);
        }
        let xs = &src[st + at..st + at + N];
        for (a, &xv) in acc.iter_mut().zip(xs) {
            let xb = s.splat(xv);
            for (a, &d) in a.iter_mut().zip(&dv) {
                *a = s.fmadd(xb, d, *a);
            }
        }
    }
    let mut lanes_buf = [0f32; 16];
    for (a, dst) in acc.iter().zip(out.chunks_exact_mut(o)) {
        for (&r, dst) in a.iter().zip(dst.chunks_exact_mut(lanes)) {
            s.store(r, &mut lanes_buf);
            for (d, &l) in dst.iter_mut().zip(&lanes_buf) {
                *d += l;
            }
        }
    }
}

/// Whether `n x v` sums, a row of `v` vectors and a broadcast fit in
/// `regs` vector registers.
const fn fits(regs: usize, v: usize, n: usize) -> bool {
    n * v + v < regs
}

/// The input of sample `b` of `x`: as it is, or zero-padded into `buf`.
#[inline(always)]
fn sample_input<'a>(g: &Geom, x: &'a [f32], b: usize, buf: &'a mut Vec<f32>) -> &'a [f32] {
    let len = g.c * g.h * g.w;
    let xs = &x[b * len..(b + 1) * len];
    if g.pad == 0 {
        xs
    } else {
        pad_sample(g, xs, buf);
        &buf[..]
    }
}

/// Where output position `pos` of a sample reads its top-left tap in the
/// (padded) input.
#[inline(always)]
fn position_start(g: &Geom, pos: usize) -> usize {
    let (row, px) = match g.act {
        Act::Nhwc => ((g.w + 2 * g.pad) * g.c, g.c),
        Act::Nchw => (g.w + 2 * g.pad, 1),
    };
    (pos / g.ow) * g.stride * row + (pos % g.ow) * g.stride * px
}

/// One vector register of `LANES` floats and the four operations the loops
/// need. A value of an implementing type is proof that the CPU has its
/// instructions (made only inside the `#[target_feature]` entries, which
/// are entered after [`Isa::supported`]), so the methods are safe to call.
trait Simd: Copy {
    const LANES: usize;
    /// Vector registers: a tile's sums, one row of `V` vectors (kernel or
    /// output gradient) and one broadcast input float must fit
    /// ([`fits`]).
    const REGS: usize;
    type R: Copy;
    /// The first `LANES` floats of `v` (which must hold as many).
    fn load(self, v: &[f32]) -> Self::R;
    fn splat(self, x: f32) -> Self::R;
    /// `a * b + c`, fused.
    fn fmadd(self, a: Self::R, b: Self::R, c: Self::R) -> Self::R;
    /// `r` into the first `LANES` floats of `dst` (which must hold as many).
    fn store(self, r: Self::R, dst: &mut [f32]);
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::{
        __m256, __m512, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm256_storeu_ps,
        _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps, _mm512_storeu_ps,
    };

    /// AVX-512F: made only where the CPU has it.
    #[derive(Clone, Copy)]
    pub(super) struct Avx512(());

    /// AVX2 and FMA: made only where the CPU has both.
    #[derive(Clone, Copy)]
    pub(super) struct Avx2(());

    impl Avx512 {
        /// # Safety
        /// The CPU must support AVX-512F.
        #[allow(unsafe_code)]
        #[inline(always)]
        pub(super) unsafe fn new_unchecked() -> Self {
            Self(())
        }
    }

    impl Avx2 {
        /// # Safety
        /// The CPU must support AVX2 and FMA.
        #[allow(unsafe_code)]
        #[inline(always)]
        pub(super) unsafe fn new_unchecked() -> Self {
            Self(())
        }
    }

    // SAFETY (every intrinsic below): a value of `Self` exists only where
    // the CPU has the instruction set; each load and store first checks
    // that its slice holds the 16 (8) floats it touches.
    #[allow(unsafe_code)]
    impl super::Simd for Avx512 {
        const LANES: usize = 16;
        const REGS: usize = 32;
        type R = __m512;
        #[inline(always)]
        fn load(self, v: &[f32]) -> __m512 {
            assert!(v.len() >= 16);
            // SAFETY: AVX-512F is there (a `Self` exists); 16 floats checked above.
            unsafe { _mm512_loadu_ps(v.as_ptr()) }
        }
        #[inline(always)]
        fn splat(self, x: f32) -> __m512 {
            // SAFETY: AVX-512F is there (a `Self` exists); no memory access.
            unsafe { _mm512_set1_ps(x) }
        }
        #[inline(always)]
        fn fmadd(self, a: __m512, b: __m512, c: __m512) -> __m512 {
            // SAFETY: AVX-512F is there (a `Self` exists); no memory access.
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn store(self, r: __m512, dst: &mut [f32]) {
            assert!(dst.len() >= 16);
            // SAFETY: AVX-512F is there (a `Self` exists); 16 floats checked above.
            unsafe { _mm512_storeu_ps(dst.as_mut_ptr(), r) }
        }
    }

    #[allow(unsafe_code)]
    impl super::Simd for Avx2 {
        const LANES: usize = 8;
        const REGS: usize = 16;
        type R = __m256;
        #[inline(always)]
        fn load(self, v: &[f32]) -> __m256 {
            assert!(v.len() >= 8);
            // SAFETY: AVX2 is there (a `Self` exists); 8 floats checked above.
            unsafe { _mm256_loadu_ps(v.as_ptr()) }
        }
        #[inline(always)]
        fn splat(self, x: f32) -> __m256 {
            // SAFETY: AVX2 is there (a `Self` exists); no memory access.
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        fn fmadd(self, a: __m256, b: __m256, c: __m256) -> __m256 {
            // SAFETY: AVX2 and FMA are there (a `Self` exists); no memory access.
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        fn store(self, r: __m256, dst: &mut [f32]) {
            assert!(dst.len() >= 8);
            // SAFETY: AVX2 is there (a `Self` exists); 8 floats checked above.
            unsafe { _mm256_storeu_ps(dst.as_mut_ptr(), r) }
        }
    }
}

/// `samples` of the input `x` into their outputs `out`, `V` 16-float
/// vectors per position, compiled with AVX-512F (and everything it calls
/// inlined).
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(unsafe_code)]
unsafe fn samples_avx512<const V: usize, const P: usize>(
    g: &Geom,
    x: &[f32],
    samples: std::ops::Range<usize>,
    out: &mut [f32],
    setup: &Setup,
) {
    // SAFETY: the caller's promise.
    let s = unsafe { x86::Avx512::new_unchecked() };
    samples_in::<_, V, P>(s, g, x, samples, out, setup);
}

/// [`samples_avx512`] with `V` 8-float vectors per position, compiled with
/// AVX2 and FMA.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(unsafe_code)]
unsafe fn samples_avx2<const V: usize, const P: usize>(
    g: &Geom,
    x: &[f32],
    samples: std::ops::Range<usize>,
    out: &mut [f32],
    setup: &Setup,
) {
    // SAFETY: the caller's promise.
    let s = unsafe { x86::Avx2::new_unchecked() };
    samples_in::<_, V, P>(s, g, x, samples, out, setup);
}

#[inline(always)]
fn samples_in<S: Simd, const V: usize, const P: usize>(
    s: S,
    g: &Geom,
    x: &[f32],
    samples: std::ops::Range<usize>,
    out: &mut [f32],
    setup: &Setup,
) {
    let sample_out = g.oh * g.ow * S::LANES * V;
    let mut padded = Vec::new();
    for (b, out) in samples.zip(out.chunks_exact_mut(sample_out)) {
        let src = sample_input(g, x, b, &mut padded);
        sample::<S, V, P>(s, g, src, setup, out);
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

/// One sample: `src` is its (padded) input, `out` its (oh, ow, O) output.
/// Its positions go in tiles of `P` consecutive ones (a tile may wrap to
/// the next output row); the last tile ends at the last position and may
/// overlap the one before (those positions are computed twice, to the same
/// values), so every tile is full.
#[inline(always)]
fn sample<S: Simd, const V: usize, const P: usize>(
    s: S,
    g: &Geom,
    src: &[f32],
    setup: &Setup,
    out: &mut [f32],
) {
    let o = S::LANES * V;
    let positions = g.oh * g.ow;
    let start = |pos: usize| position_start(g, pos);
    if positions < P {
        for pos in 0..positions {
            let dst = &mut out[pos * o..(pos + 1) * o];
            tile::<S, V, 1>(s, src, setup, dst, [start(pos)]);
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
        tile::<S, V, P>(s, src, setup, dst, starts);
        first += P;
    }
}

/// `P` output positions of `V x LANES` channels: `starts` are the input
/// offsets of their top-left taps; each position reads a run of
/// `setup.run` contiguous input floats at every one of `setup.offsets`
/// from its start, in the kernel matrix's tap order. The `P x V` sums are
/// vector registers: for each tap, `V` registers of kernel and one
/// broadcast input float per position.
#[inline(always)]
fn tile<S: Simd, const V: usize, const P: usize>(
    s: S,
    src: &[f32],
    setup: &Setup,
    out: &mut [f32],
    starts: [usize; P],
) {
    const {
        assert!(
            fits(S::REGS, V, P),
            "the sums must fit in the vector registers"
        )
    };
    let (lanes, run) = (S::LANES, setup.run);
    let o = lanes * V;
    let mut bias = [s.splat(0.0); V];
    for (b, chunk) in bias.iter_mut().zip(setup.bias.chunks_exact(lanes)) {
        *b = s.load(chunk);
    }
    let mut acc = [bias; P];
    for (&off, w_ky) in setup.offsets.iter().zip(setup.wt.chunks_exact(run * o)) {
        let mut runs: [&[f32]; P] = [&[]; P];
        for (run_p, &start) in runs.iter_mut().zip(&starts) {
            let at = start + off;
            *run_p = &src[at..at + run];
        }
        // `r < run`, the length of every `runs[p]`: no bounds check in the
        // loop over positions.
        for r in 0..run {
            let w = &w_ky[r * o..(r + 1) * o];
            let mut wv = bias;
            for (v, chunk) in wv.iter_mut().zip(w.chunks_exact(lanes)) {
                *v = s.load(chunk);
            }
            for (a, run) in acc.iter_mut().zip(&runs) {
                let x = s.splat(run[r]);
                for (a, &w) in a.iter_mut().zip(&wv) {
                    *a = s.fmadd(x, w, *a);
                }
            }
        }
    }
    for (dst, a) in out.chunks_exact_mut(o).zip(&acc) {
        for (dst, &a) in dst.chunks_exact_mut(lanes).zip(a) {
            s.store(a, dst);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::conv::Conv;
    use crate::ops::geom::Act;
    use crate::test_util::{max_rel, rand_tensor};
    use candle_core::Tensor;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// The direct kernel gradient against the im2col one of the same op
    /// (itself checked against Candle's conv2d gradients in conv.rs): the
    /// `grid` network's layers, padded and odd shapes, runs that leave a
    /// tail of 1-7 taps for 16 channels and of 1-3 for 32, no bias, on 1 and
    /// 3 threads, on every instruction set this CPU has (the same floats on
    /// every thread count and instruction set).
    #[test]
    fn kernel_gradient_matches_the_im2col_path() {
        use crate::ops::conv::ConvGradWeight;
        let isas: Vec<Isa> = [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .filter(|i| i.supported())
            .collect();
        if isas.is_empty() {
            eprintln!("skipped: this CPU has neither AVX-512F nor AVX2");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        // (batch, h, w, c), (o, k, stride, pad), bias
        for ([b, h, w, c], [o, k, s, p], bias) in [
            ([64, 20, 20, 5], [16, 3, 2, 0], true),
            ([64, 9, 9, 16], [32, 3, 2, 0], true),
            ([3, 20, 20, 5], [16, 3, 2, 1], true),
            ([2, 7, 11, 3], [16, 3, 1, 2], false),
            ([2, 9, 9, 7], [32, 2, 1, 0], true),
            ([2, 9, 9, 5], [32, 3, 2, 0], true),
            ([2, 8, 8, 1], [32, 3, 1, 1], false),
            ([1, 5, 5, 2], [32, 5, 1, 0], true),
            ([2, 12, 12, 1], [16, 5, 3, 1], true),
        ] {
            let x = rand_tensor(&mut rng, &[b, h, w, c]);
            let mut g = Geom::new(Act::Nhwc, x.dims(), k, s, p).unwrap();
            g.ones = bias;
            let dy = rand_tensor(&mut rng, &[g.rows(), o]);
            let op = Conv {
                g,
                o,
                block: 64,
                relu: false,
                direct: false,
            };
            let want = dy.apply_op2_no_bwd(&x, &ConvGradWeight(op)).unwrap();
            let xv: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
            let dv: Vec<f32> = dy.flatten_all().unwrap().to_vec1().unwrap();
            let what = format!("{:?} o{o} k{k} s{s} p{p} bias {bias}", x.dims());
            let mut first: Option<Vec<f32>> = None;
            for &isa in &isas {
                let [one, three] = [1, 3].map(|t| {
                    par::with_op_threads(t, || grad_weight_on(isa, &g, o, &xv, &dv)).unwrap()
                });
                assert_eq!(one, three, "{what} {isa:?}: 1 and 3 threads");
                if let Some(f) = &first {
                    assert_eq!(f, &one, "{what} {isa:?}: another instruction set");
                }
                let got = Tensor::from_vec(one.clone(), (o, g.width()), x.device()).unwrap();
                let e = max_rel(&got, &want);
                assert!(e < 1e-5, "{what} {isa:?}: relative error {e}");
                first = Some(one);
            }
        }
    }

    /// The direct forward against the im2col path of the same op (itself
    /// checked against Candle's conv2d in conv.rs), on the presets' 16-
    /// and 32-channel layers, padded ones, rows that do not fill a tile,
    /// no bias, with and without the ReLU, channels-last and channels-first,
    /// on one thread and on three.
    #[test]
    fn matches_the_im2col_path() {
        let isas: Vec<Isa> = [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .filter(|i| i.supported())
            .collect();
        if isas.is_empty() {
            eprintln!(
                "skipped: this CPU has neither AVX-512F nor AVX2, the direct forward is not used"
            );
            return;
        }
        eprintln!("direct forward with {isas:?}");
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
                // Every instruction set this CPU has: the same sums in the
                // same order, so the same floats.
                for &isa in &isas {
                    let mut out = vec![0f32; g.rows() * o];
                    assert!(forward_on(isa, &g, o, &xv, &wv, relu, &mut out), "{what}");
                    let on = Tensor::from_vec(out, (g.rows(), o), x.device()).unwrap();
                    assert_eq!(max_rel(&on, &got), 0.0, "{what} {isa:?}");
                }
            }
        }
    }
}
