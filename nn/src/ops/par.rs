//! One op's work split over a few threads: the fused convolution and fully
//! connected layers cut their rows into contiguous parts and run the parts
//! on a small rayon pool of this crate's own (Candle's global pool is kept
//! at one thread by the binaries, see `cmappo_actor::init_process`).
//!
//! The number of parts is a process-wide setting ([`set_op_threads`],
//! default 1): the learner already runs its policy phase beside its value
//! and ICM phases, and the actors step beside it, so by default every op
//! runs on the thread that calls it. The benchmark (`learner bench nets
//! --threads N`) and a learner given spare cores raise it. A part is never
//! smaller than the caller's minimum ([`MIN_PART_FLOPS`]: some tens of
//! microseconds of work),
//! so small ops (inference at batch 1) stay on the calling thread whatever
//! the setting.
//!
//! Results are the same floats for every thread count: ops split over
//! rows, samples or features compute each output element as on one thread,
//! and a sum that is split (a kernel gradient, over its rows or samples) is cut into
//! [`sum_parts`], fixed by the shapes alone, whose partial sums are added
//! in part order; the threads only decide which parts run where
//! ([`map_ranges`]). So `--op-threads` moves no number.

use std::cell::Cell;
use std::ops::Range;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

/// The most parts one op is cut into.
pub const MAX_THREADS: usize = 64;

/// The least work (floating-point operations) worth a thread of its own:
/// some tens of microseconds, against the few microseconds of handing a
/// part to the pool. (8 M left the `grid` network's inference at batch 64
/// on one thread.)
pub const MIN_PART_FLOPS: usize = 1 << 21;

/// Items (output rows, samples, features) per part of an op split over
/// threads, at `flops_per_item` each: a part is worth at least
/// [`MIN_PART_FLOPS`].
pub fn min_items(flops_per_item: usize) -> usize {
    MIN_PART_FLOPS.div_ceil(flops_per_item.max(1))
}

static THREADS: AtomicUsize = AtomicUsize::new(1);

thread_local! {
    /// [`with_op_threads`]'s setting for the ops this thread calls.
    static LOCAL: Cell<Option<usize>> = const { Cell::new(None) };
}

/// Threads an op called from this thread may use (at least 1).
pub fn op_threads() -> usize {
    LOCAL
        .with(Cell::get)
        .unwrap_or_else(|| THREADS.load(Ordering::Relaxed))
        .clamp(1, MAX_THREADS)
}

/// Sets the threads an op may use, process-wide (clamped to
/// 1..=[`MAX_THREADS`]).
pub fn set_op_threads(n: usize) {
    THREADS.store(n.clamp(1, MAX_THREADS), Ordering::Relaxed);
}

/// Runs `f` with the ops this thread calls on `n` threads, then restores
/// the thread's setting.
pub fn with_op_threads<R>(n: usize, f: impl FnOnce() -> R) -> R {
    let before = LOCAL.with(|l| l.replace(Some(n.clamp(1, MAX_THREADS))));
    struct Restore(Option<usize>);
    impl Drop for Restore {
        fn drop(&mut self) {
            LOCAL.with(|l| l.set(self.0));
        }
    }
    let _restore = Restore(before);
    f()
}

/// The pool, built on first use with as many workers as the machine has
/// cores (the parts of one op never outnumber them); `None` where the
/// system refused the threads, and every op then runs on its caller.
fn pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    POOL.get_or_init(|| {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        rayon::ThreadPoolBuilder::new()
            .num_threads(cores.clamp(2, MAX_THREADS))
            .thread_name(|i| format!("cmappo-op-{i}"))
            .build()
            .ok()
    })
    .as_ref()
}

/// `0..n` cut into at most `op_threads()` contiguous parts of at least
/// `min` items, every cut on a multiple of `align`: one part when the work
/// is too small to share.
pub fn parts(n: usize, align: usize, min: usize) -> Vec<Range<usize>> {
    split(n, align, min, op_threads())
}

/// The most parts a split sum is cut into ([`sum_parts`]).
pub const SUM_PARTS: usize = 8;

/// `0..n` cut into the parts of a sum split over threads: [`parts`] as if
/// for [`SUM_PARTS`] threads, whatever the setting, so that the partial
/// sums (and their total, added in part order) are the same floats on any
/// number of threads. Run them with [`map_ranges`].
pub fn sum_parts(n: usize, align: usize, min: usize) -> Vec<Range<usize>> {
    split(n, align, min, SUM_PARTS)
}

#[allow(clippy::single_range_in_vec_init)] // one part: the whole range
fn split(n: usize, align: usize, min: usize, most: usize) -> Vec<Range<usize>> {
    let align = align.max(1);
    let units = n.div_ceil(align);
    let min_units = min.div_ceil(align).max(1);
    let k = most.min(units / min_units).max(1);
    if k == 1 {
        return vec![0..n];
    }
    (0..k)
        .map(|i| ((units * i / k) * align).min(n)..((units * (i + 1) / k) * align).min(n))
        .collect()
}

/// The element-wise sum of the partial sums `parts` (each `len` floats),
/// added in their order; zeros when there are none.
pub fn sum_in_order(parts: Vec<Vec<f32>>, len: usize) -> Vec<f32> {
    let mut parts = parts.into_iter();
    let mut total = parts.next().unwrap_or_else(|| vec![0f32; len]);
    for p in parts {
        for (a, b) in total.iter_mut().zip(p) {
            *a += b;
        }
    }
    total
}

/// `f` on each of `ranges` (from [`sum_parts`]), on at most
/// `op_threads()` threads: contiguous groups of ranges, each group on one
/// thread; the results in range order.
pub fn map_ranges<R: Send>(
    ranges: Vec<Range<usize>>,
    f: impl Fn(Range<usize>) -> R + Sync,
) -> Vec<R> {
    let groups = parts(ranges.len(), 1, 1);
    match pool() {
        Some(p) if groups.len() > 1 => {
            let run = |g: Range<usize>| ranges[g].iter().cloned().map(&f).collect::<Vec<R>>();
            let per_group: Vec<Vec<R>> = p.install(|| groups.into_par_iter().map(run).collect());
            per_group.into_iter().flatten().collect()
        }
        _ => ranges.into_iter().map(f).collect(),
    }
}

/// `f` on each of [`parts`]`(n, align, min)`, in parallel when there are
/// several, over the items of `out` (`per_item` elements each, `n` items):
/// each part also gets its own items of `out` to write; the results in part
/// order.
pub fn map_parts_mut<T: Send, R: Send>(
    out: &mut [T],
    per_item: usize,
    n: usize,
    align: usize,
    min: usize,
    f: impl Fn(Range<usize>, &mut [T]) -> R + Sync,
) -> Vec<R> {
    let ranges = parts(n, align, min);
    let mut pieces = Vec::with_capacity(ranges.len());
    let mut rest = out;
    for r in &ranges {
        let len = (r.len() * per_item).min(rest.len());
        let (piece, tail) = rest.split_at_mut(len);
        pieces.push((r.clone(), piece));
        rest = tail;
    }
    match pool() {
        Some(p) if pieces.len() > 1 => p.install(|| {
            pieces
                .into_par_iter()
                .map(|(r, piece)| f(r, piece))
                .collect()
        }),
        _ => pieces.into_iter().map(|(r, piece)| f(r, piece)).collect(),
    }
}

/// [`map_parts_mut`] for a fallible `f`: every part runs, then the first
/// error in part order is returned.
pub fn try_for_parts_mut<T: Send>(
    out: &mut [T],
    per_item: usize,
    n: usize,
    align: usize,
    min: usize,
    f: impl Fn(Range<usize>, &mut [T]) -> candle_core::Result<()> + Sync,
) -> candle_core::Result<()> {
    map_parts_mut(out, per_item, n, align, min, f)
        .into_iter()
        .collect()
}

#[cfg(test)]
#[allow(clippy::single_range_in_vec_init)]
mod tests {
    use super::*;

    fn check(parts: &[Range<usize>], n: usize, align: usize) {
        assert_eq!(parts.first().map(|r| r.start), Some(0));
        assert_eq!(parts.last().map(|r| r.end), Some(n));
        for w in parts.windows(2) {
            assert_eq!(w[0].end, w[1].start);
            assert_eq!(w[0].end % align, 0);
            assert!(!w[0].is_empty());
        }
    }

    #[test]
    fn parts_cover_the_range_on_aligned_cuts() {
        with_op_threads(3, || {
            for (n, align, min) in [(100, 1, 1), (100, 7, 1), (10, 1, 4), (0, 1, 1), (5, 10, 1)] {
                let p = parts(n, align, min);
                check(&p, n, align);
                assert!(p.len() <= 3);
            }
            assert_eq!(parts(100, 1, 1).len(), 3);
            // Too little work to share: one part.
            assert_eq!(parts(10, 1, 6), vec![0..10]);
            assert_eq!(parts(10, 1, 5).len(), 2);
        });
        assert_eq!(parts(100, 1, 1), vec![0..100]);
    }

    #[test]
    fn sum_parts_ignore_the_setting_and_map_ranges_keeps_their_order() {
        let want = sum_parts(1000, 4, 10);
        assert_eq!(want.len(), SUM_PARTS);
        check(&want, 1000, 4);
        for threads in [1, 2, 3, 8] {
            with_op_threads(threads, || {
                assert_eq!(sum_parts(1000, 4, 10), want);
                let got = map_ranges(want.clone(), |r| r.start);
                assert_eq!(got, want.iter().map(|r| r.start).collect::<Vec<_>>());
            });
        }
        assert_eq!(sum_parts(10, 1, 6), vec![0..10]);
    }

    #[test]
    fn map_parts_mut_hands_out_disjoint_pieces_in_order() {
        let mut out = vec![0usize; 3 * 50];
        let starts = with_op_threads(2, || {
            map_parts_mut(&mut out, 3, 50, 5, 1, |r, piece| {
                assert_eq!(piece.len(), r.len() * 3);
                for (i, v) in piece.iter_mut().enumerate() {
                    *v = r.start * 3 + i;
                }
                r.start
            })
        });
        assert_eq!(starts, vec![0, 25]);
        assert!(out.iter().enumerate().all(|(i, &v)| i == v));
    }
}
