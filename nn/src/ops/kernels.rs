//! Hot loops compiled a second and a third time, with AVX-512 and with
//! AVX2, chosen at run time.
//!
//! The binaries target baseline x86-64 (SSE2), so they run on any x86-64
//! machine; the convolution's unfolding and the optimizer's update are then
//! 4 floats wide. [`fast`] runs a closure inside a function compiled with
//! AVX-512F when the CPU has it (16 floats wide), else with AVX2 and FMA
//! when it has those (8 wide; most laptops and AMD servers), where the
//! closure's body is inlined; elsewhere it runs the closure as is. The
//! numbers are the same either way: only the width of the vector
//! instructions changes (the loops write no `mul_add`, so enabling FMA
//! fuses nothing).

/// Runs `f` with AVX-512F, or else AVX2 and FMA, enabled when this CPU has
/// them.
#[inline(always)]
pub fn fast<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: `avx512` only needs the CPU to support AVX-512F,
            // which was just checked.
            #[allow(unsafe_code)]
            return unsafe { avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: `avx2` only needs AVX2 and FMA, just checked.
            #[allow(unsafe_code)]
            return unsafe { avx2(f) };
        }
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// One Adam step over one variable's values, in place (PyTorch's update
/// with bias correction): `g` scaled by `scale` (gradient clipping), the
/// moments `m`, `v` updated, `x -= step_size * m / (sqrt(v) * inv_sqrt_bc2 +
/// eps)`. All four slices have the same length.
#[allow(clippy::too_many_arguments)]
pub fn adam_update(
    x: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    scale: f32,
    (b1, b2): (f32, f32),
    step_size: f32,
    inv_sqrt_bc2: f32,
    eps: f32,
) {
    fast(
        #[inline(always)]
        || {
            for (((x, &g), m), v) in x.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                let g = g * scale;
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *x -= step_size * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
            }
        },
    )
}

/// Sum of squares, in f64 (a gradient of 1e20 squares to 1e40, not to
/// infinity): 16 independent partial sums, so the loop vectorizes (one f64
/// accumulator would be a chain of dependent adds).
pub fn sum_sq(g: &[f32]) -> f64 {
    fast(
        #[inline(always)]
        || {
            let mut lanes = [0f64; 16];
            let mut it = g.chunks_exact(16);
            for c in &mut it {
                for (l, &x) in lanes.iter_mut().zip(c) {
                    *l += x as f64 * x as f64;
                }
            }
            let tail: f64 = it.remainder().iter().map(|&x| x as f64 * x as f64).sum();
            lanes.iter().sum::<f64>() + tail
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sum_sq_matches_a_plain_f64_sum() {
        for n in [0, 1, 15, 16, 17, 1023, 1024, 1025, 5000] {
            let g: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.7).sin() * 3.0).collect();
            let want: f64 = g.iter().map(|&x| x as f64 * x as f64).sum();
            let got = sum_sq(&g);
            assert!(
                (got - want).abs() <= 1e-5 * want.max(1.0),
                "{n}: {got} vs {want}"
            );
        }
    }
}
