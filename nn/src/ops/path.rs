//! Max-plus value iteration on the grid as one op: the recurrence of a
//! value-iteration network (Tamar et al. 2016) in the max-plus semiring,
//! with its transition fixed to the grid's four moves, and its backward
//! pass, plugged into Candle's autograd.
//!
//! Per sample, from a goal map `G` and a step-cost map `C` (both H x W,
//! computed by the network from the planes):
//!
//! ```text
//! V_0(s)  = G(s)
//! V_k(s)  = max( G(s), max over the 4 neighbours n of s of V_(k-1)(n) - C(s) )
//! output  = V_K at one cell per sample, then at its four neighbours
//! ```
//!
//! A sample's recurrence stops at the first step that changes no value (a
//! fixed point: V_K equals it for every larger K), so a large K costs only
//! the steps that the sample's values need to settle.
//!
//! With `C` = 1 on the cells a path may cross and large elsewhere, and `G`
//! = 0 on goal cells and very negative elsewhere, `V_K` is minus the path
//! length to the nearest goal (up to K cells away): a shortest path is one
//! of the functions the recurrence can represent, which the sum-product
//! recurrence of [`crate::ops::vi`] only approximates (its values of
//! distant cells shrink geometrically, and its kernels leak across walls).
//! Which cells are goals and what crossing a cell costs are learned; no
//! planner's output enters (DESIGN.md section 10).
//!
//! The gradient of a maximum goes to its winner (the goal term first on
//! ties, then up, down, left, right, as the forward pass picks), so the
//! backward pass needs the winners of every step only: one byte per cell
//! and step. Beyond the grid's edge a neighbour is absent (it never wins);
//! a neighbour read out beyond the edge is the cell itself. Checked against
//! the same recurrence in Candle ops (values and gradients) in the tests
//! below. No `unsafe` here.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};

use crate::ops::geom::{cell_positions, f32_slice};
use crate::ops::{kernels, par};

/// Values per sample of the readout: V at the cell, then at its four
/// neighbours (up, down, left, right: the order of the actions).
pub const READOUT: usize = 5;

/// The value of a padded border cell: below any value a grid reaches, and
/// far enough from the float range's end that subtracting a cost is exact
/// arithmetic on a huge number (it stays huge and finite).
pub const ABSENT: f32 = -1.0e30;

/// Shapes of one max-plus value-iteration op.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MaxPlusAt {
    pub batch: usize,
    pub height: usize,
    pub width: usize,
    /// Recurrence steps `K` (at least 1).
    pub iterations: usize,
}

impl MaxPlusAt {
    fn cells(&self) -> usize {
        self.height * self.width
    }

    fn padded(&self) -> usize {
        (self.height + 2) * (self.width + 2)
    }

    /// Floating-point operations of one sample's forward pass.
    pub fn flops_per_sample(&self) -> usize {
        6 * self.cells() * self.iterations
    }

    /// The padded index of interior cell `(y, x)`.
    #[inline(always)]
    fn at(&self, y: usize, x: usize) -> usize {
        (y + 1) * (self.width + 2) + x + 1
    }

    /// The padded index of flat `cell` and of its neighbours (`None` beyond
    /// the edge), up, down, left, right.
    fn around(&self, cell: usize) -> (usize, [Option<usize>; 4]) {
        let (y, x, pw) = (cell / self.width, cell % self.width, self.width + 2);
        let c = self.at(y, x);
        (
            c,
            [
                (y > 0).then(|| c - pw),
                (y + 1 < self.height).then_some(c + pw),
                (x > 0).then(|| c - 1),
                (x + 1 < self.width).then_some(c + 1),
            ],
        )
    }

    /// Offsets of the four neighbours in the padded layout, as winners
    /// 1..=4 number them.
    #[inline(always)]
    fn offsets(&self) -> [isize; 4] {
        let pw = (self.width + 2) as isize;
        [-pw, pw, -1, 1]
    }

    /// One sample's recurrence: `v` (padded) ends as V_K. With `trace`, the
    /// winner of every cell at every step k = 1 .. K is written there
    /// (K padded maps: 0 the goal term, 1 + j neighbour j). Returns the
    /// steps it took: it stops after the first step that changes no value
    /// (V_k = V_(k-1): a fixed point, every later step would give the same
    /// values and the same winners), so V is exactly V_K with fewer steps,
    /// and the backward pass through the steps taken is V_K's gradient.
    #[inline(always)]
    fn forward_sample(
        &self,
        g: &[f32],
        c: &[f32],
        v: &mut Vec<f32>,
        next: &mut Vec<f32>,
        mut trace: Option<&mut [u8]>,
    ) -> usize {
        let (h, w, np, pw) = (self.height, self.width, self.padded(), self.width + 2);
        v.clear();
        v.resize(np, ABSENT);
        next.clear();
        next.resize(np, ABSENT);
        for y in 0..h {
            let row = self.at(y, 0);
            v[row..row + w].copy_from_slice(&g[y * w..(y + 1) * w]);
        }
        for k in 0..self.iterations {
            let mut changed = false;
            for y in 0..h {
                let row = self.at(y, 0);
                let (gy, cy) = (&g[y * w..(y + 1) * w], &c[y * w..(y + 1) * w]);
                let up = &v[row - pw..row - pw + w];
                let down = &v[row + pw..row + pw + w];
                let left = &v[row - 1..row - 1 + w];
                let right = &v[row + 1..row + 1 + w];
                let here = &v[row..row + w];
                let out = &mut next[row..row + w];
                match trace.as_mut() {
                    None => {
                        for x in 0..w {
                            let m = up[x].max(down[x]).max(left[x]).max(right[x]) - cy[x];
                            out[x] = if m > gy[x] { m } else { gy[x] };
                            changed |= out[x] != here[x];
                        }
                    }
                    Some(t) => {
                        let arg = &mut t[k * np + row..k * np + row + w];
                        for x in 0..w {
                            // The first of the largest, branch-free.
                            let (mut best, mut who) = (gy[x], 0u8);
                            for (j, nb) in
                                [up[x], down[x], left[x], right[x]].into_iter().enumerate()
                            {
                                let cand = nb - cy[x];
                                let better = cand > best;
                                best = if better { cand } else { best };
                                who = if better { j as u8 + 1 } else { who };
                            }
                            out[x] = best;
                            arg[x] = who;
                            changed |= best != here[x];
                        }
                    }
                }
            }
            std::mem::swap(v, next);
            if !changed {
                return k + 1;
            }
        }
        self.iterations
    }

    /// The readout of a padded V_K: (V at the cell, at up, down, left,
    /// right), a neighbour beyond the edge read as the cell.
    fn read(&self, v: &[f32], cell: usize, out: &mut [f32]) {
        let (c, around) = self.around(cell);
        out[0] = v[c];
        for (j, nb) in around.iter().enumerate() {
            out[1 + j] = v[nb.unwrap_or(c)];
        }
    }

    /// One sample's backward pass from the readout's gradient `gout`: dG
    /// and dC (H x W each) are written into `dg` and `dc`.
    #[allow(clippy::too_many_arguments)]
    fn backward_sample(
        &self,
        g: &[f32],
        c: &[f32],
        cell: usize,
        gout: &[f32],
        trace: &mut [u8],
        dg: &mut [f32],
        dc: &mut [f32],
    ) {
        let (h, w, np) = (self.height, self.width, self.padded());
        let mut v = Vec::new();
        let mut next = Vec::new();
        let steps = self.forward_sample(g, c, &mut v, &mut next, Some(trace));
        let mut dv = vec![0f32; np];
        let (centre, around) = self.around(cell);
        dv[centre] += gout[0];
        for (j, nb) in around.iter().enumerate() {
            dv[nb.unwrap_or(centre)] += gout[1 + j];
        }
        let off = self.offsets();
        let mut dprev = vec![0f32; np];
        dg.fill(0.0);
        dc.fill(0.0);
        for k in (0..steps).rev() {
            dprev.fill(0.0);
            let arg = &trace[k * np..(k + 1) * np];
            for y in 0..h {
                for x in 0..w {
                    let p = self.at(y, x);
                    let d = dv[p];
                    if d == 0.0 {
                        continue;
                    }
                    match arg[p] {
                        0 => dg[y * w + x] += d,
                        j => {
                            dc[y * w + x] -= d;
                            let q = (p as isize + off[j as usize - 1]) as usize;
                            dprev[q] += d;
                        }
                    }
                }
            }
            std::mem::swap(&mut dv, &mut dprev);
        }
        // V_0 = G.
        for y in 0..h {
            for x in 0..w {
                dg[y * w + x] += dv[self.at(y, x)];
            }
        }
    }

    fn check(&self, op: &str) -> Result<()> {
        if self.iterations == 0 || self.height == 0 || self.width == 0 {
            bail!("{op}: need 1 or more iterations and a non-empty grid, got {self:?}")
        }
        Ok(())
    }
}

impl CustomOp3 for MaxPlusAt {
    fn name(&self) -> &'static str {
        "cmappo-max-plus-at"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        cs: &CpuStorage,
        cl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.check(self.name())?;
        let n = self.cells();
        let g = f32_slice(self.name(), gs, gl, self.batch * n)?;
        let c = f32_slice(self.name(), cs, cl, self.batch * n)?;
        let pos = cell_positions(self.name(), ps, pl, self.batch, self.cells())?;
        let mut out = vec![0f32; self.batch * READOUT];
        let min = par::min_items(self.flops_per_sample());
        par::try_for_parts_mut(&mut out, READOUT, self.batch, 1, min, |part, dst| {
            let (mut v, mut next) = (Vec::new(), Vec::new());
            kernels::fast(|| {
                for (b, o) in part.zip(dst.chunks_exact_mut(READOUT)) {
                    let (gb, cb) = (&g[b * n..(b + 1) * n], &c[b * n..(b + 1) * n]);
                    self.forward_sample(gb, cb, &mut v, &mut next, None);
                    self.read(&v, pos[b] as usize, o);
                }
            });
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), (self.batch, READOUT).into()))
    }

    fn bwd(
        &self,
        g: &Tensor,
        c: &Tensor,
        pos: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let n = self.cells();
        let gv = g.flatten_all()?.to_vec1::<f32>()?;
        let cv = c.flatten_all()?.to_vec1::<f32>()?;
        let dv = grad.flatten_all()?.to_vec1::<f32>()?;
        let pv = pos.flatten_all()?.to_vec1::<u32>()?;
        if gv.len() != self.batch * n
            || cv.len() != self.batch * n
            || dv.len() != self.batch * READOUT
            || pv.len() != self.batch
        {
            bail!("{}: backward got tensors of the wrong size", self.name())
        }
        let mut grads = vec![0f32; 2 * self.batch * n];
        let min = par::min_items(3 * self.flops_per_sample());
        par::try_for_parts_mut(&mut grads, 2 * n, self.batch, 1, min, |part, dst| {
            let mut trace = vec![0u8; self.iterations * self.padded()];
            kernels::fast(|| {
                for (b, d) in part.zip(dst.chunks_exact_mut(2 * n)) {
                    let (dg, dc) = d.split_at_mut(n);
                    self.backward_sample(
                        &gv[b * n..(b + 1) * n],
                        &cv[b * n..(b + 1) * n],
                        pv[b] as usize,
                        &dv[b * READOUT..(b + 1) * READOUT],
                        &mut trace,
                        dg,
                        dc,
                    );
                }
            });
            Ok(())
        })?;
        let (mut dg, mut dc) = (
            Vec::with_capacity(self.batch * n),
            Vec::with_capacity(self.batch * n),
        );
        for d in grads.chunks_exact(2 * n) {
            dg.extend_from_slice(&d[..n]);
            dc.extend_from_slice(&d[n..]);
        }
        let dg = Tensor::from_vec(dg, g.shape(), g.device())?;
        let dc = Tensor::from_vec(dc, c.shape(), c.device())?;
        Ok((Some(dg), Some(dc), None))
    }
}

/// [`MaxPlusAt`]: (batch, 5) from goal maps `goal` and cost maps `cost`
/// (batch, H, W each) and cells `pos` (batch, u32 flat indices).
pub fn max_plus_at(
    goal: &Tensor,
    cost: &Tensor,
    pos: &Tensor,
    iterations: usize,
) -> Result<Tensor> {
    let (batch, height, width) = goal.dims3()?;
    if cost.dims() != goal.dims() {
        bail!(
            "max_plus_at: the goal map {:?} and the cost map {:?} differ in shape",
            goal.dims(),
            cost.dims()
        )
    }
    let op = MaxPlusAt {
        batch,
        height,
        width,
        iterations,
    };
    op.check("max_plus_at")?;
    goal.contiguous()?
        .apply_op3(&cost.contiguous()?, &pos.contiguous()?, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};

    /// The same recurrence with Candle's own ops (padding, narrow, maximum):
    /// the independent computation the op is checked against; V_K read
    /// out with one-hot masks.
    fn reference(g: &Tensor, c: &Tensor, k: usize, cells: &[u32]) -> Tensor {
        let (b, h, w) = g.dims3().unwrap();
        let absent = |t: &Tensor| -> Tensor {
            // Pad with ABSENT: pad with zeros, then add ABSENT on the border.
            let ones = Tensor::ones((b, h, w), candle_core::DType::F32, &Device::Cpu).unwrap();
            let inside = ones
                .pad_with_zeros(1, 1, 1)
                .unwrap()
                .pad_with_zeros(2, 1, 1)
                .unwrap();
            let border = ((inside - 1.0).unwrap() * (-(ABSENT as f64))).unwrap();
            (t.pad_with_zeros(1, 1, 1)
                .unwrap()
                .pad_with_zeros(2, 1, 1)
                .unwrap()
                + border)
                .unwrap()
        };
        let sh = |p: &Tensor, dy, dx| p.narrow(1, dy, h).unwrap().narrow(2, dx, w).unwrap();
        let mut v = g.clone();
        for _ in 0..k {
            let p = absent(&v);
            let m = sh(&p, 0, 1)
                .maximum(&sh(&p, 2, 1))
                .unwrap()
                .maximum(&sh(&p, 1, 0))
                .unwrap()
                .maximum(&sh(&p, 1, 2))
                .unwrap();
            v = g.maximum(&(m - c).unwrap()).unwrap();
        }
        let mut rows = Vec::new();
        for (i, &cell) in cells.iter().enumerate() {
            let (y, x) = (cell as usize / w, cell as usize % w);
            let at = |yy: usize, xx: usize| v.get(i).unwrap().get(yy).unwrap().get(xx).unwrap();
            let here = at(y, x);
            let nb = |ok: bool, yy: usize, xx: usize| if ok { at(yy, xx) } else { here.clone() };
            rows.push(
                Tensor::stack(
                    &[
                        here.clone(),
                        nb(y > 0, y.saturating_sub(1), x),
                        nb(y + 1 < h, y + 1, x),
                        nb(x > 0, y, x.saturating_sub(1)),
                        nb(x + 1 < w, y, x + 1),
                    ],
                    0,
                )
                .unwrap(),
            );
        }
        Tensor::stack(&rows, 0).unwrap()
    }

    fn inputs(seed: u64, b: usize, h: usize, w: usize) -> (Var, Var) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dev = Device::Cpu;
        // Distinct values, so that no maximum is a tie (a tie's gradient is
        // a choice, which the two computations may make differently).
        let gv: Vec<f32> = (0..b * h * w)
            .map(|_| rng.random_range(-8.0..0.0))
            .collect();
        let cv: Vec<f32> = (0..b * h * w).map(|_| rng.random_range(0.1..3.0)).collect();
        (
            Var::from_vec(gv, (b, h, w), &dev).unwrap(),
            Var::from_vec(cv, (b, h, w), &dev).unwrap(),
        )
    }

    fn max_diff(x: &Tensor, y: &Tensor) -> f32 {
        (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(D::Minus1)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn matches_candle_ops_forward_and_backward() {
        // Corners, edges and inner cells; one step too.
        for (b, h, w, k, cells) in [
            (4, 5, 6, 7, vec![0u32, 5, 29, 14]),
            (3, 5, 7, 12, vec![34, 17, 7]),
            (2, 4, 4, 1, vec![15, 6]),
            (1, 6, 3, 2, vec![9]),
        ] {
            let (g, c) = inputs(b as u64 + 10 * k as u64, b, h, w);
            let pos = Tensor::new(cells.as_slice(), &Device::Cpu).unwrap();
            let ours = max_plus_at(g.as_tensor(), c.as_tensor(), &pos, k).unwrap();
            let theirs = reference(g.as_tensor(), c.as_tensor(), k, &cells);
            assert_eq!(ours.dims(), &[b, READOUT]);
            assert!(max_diff(&ours, &theirs) < 1e-5, "forward {b} {h} {w} {k}");
            let proj = Tensor::arange(0f32, (b * READOUT) as f32, &Device::Cpu)
                .unwrap()
                .reshape((b, READOUT))
                .unwrap()
                .cos()
                .unwrap();
            let g1 = (&ours * &proj)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g2 = (&theirs * &proj)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for var in [&g, &c] {
                let (x, y) = (g1.get(var).unwrap(), g2.get(var).unwrap());
                assert!(max_diff(x, y) < 1e-4, "gradient {b} {h} {w} {k}");
            }
        }
        let (g, c) = inputs(21, 4, 5, 6);
        let bad = Tensor::new(&[0u32, 0, 0, 30], &Device::Cpu).unwrap();
        assert!(max_plus_at(g.as_tensor(), c.as_tensor(), &bad, 7).is_err());
        let pos = Tensor::new(&[0u32, 0, 0, 0], &Device::Cpu).unwrap();
        assert!(max_plus_at(g.as_tensor(), c.as_tensor(), &pos, 0).is_err());
        let short = c.as_tensor().narrow(2, 0, 5).unwrap();
        assert!(max_plus_at(g.as_tensor(), &short, &pos, 3).is_err());
    }

    #[test]
    fn stops_at_the_fixed_point_with_the_same_values_and_gradients() {
        // Costs of 0.1 to 3 on a 6 x 7 grid: every value has settled long
        // before 200 steps, so 200 and 2000 steps must give the same floats,
        // the Candle-ops recurrence run for all 200 steps the same values
        // and gradients, and the op must have stopped early.
        let (b, h, w) = (3, 6, 7);
        let (g, c) = inputs(77, b, h, w);
        let cells = [0u32, 20, 41];
        let pos = Tensor::new(cells.as_slice(), &Device::Cpu).unwrap();
        let op = MaxPlusAt {
            batch: b,
            height: h,
            width: w,
            iterations: 2000,
        };
        let (gv, cv) = (
            g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            c.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        let (mut v, mut next) = (Vec::new(), Vec::new());
        let steps = op.forward_sample(&gv[..h * w], &cv[..h * w], &mut v, &mut next, None);
        assert!(steps < 200, "{steps} steps");
        let grads = |k: usize| {
            let out = max_plus_at(g.as_tensor(), c.as_tensor(), &pos, k).unwrap();
            let gr = out.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (
                flat(&out),
                flat(gr.get(&g).unwrap()),
                flat(gr.get(&c).unwrap()),
            )
        };
        assert_eq!(grads(200), grads(2000));
        let theirs = reference(g.as_tensor(), c.as_tensor(), 200, &cells);
        let ours = max_plus_at(g.as_tensor(), c.as_tensor(), &pos, 200).unwrap();
        assert!(max_diff(&ours, &theirs) < 1e-5);
        let gr = theirs.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let (_, dg, dc) = grads(200);
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (x, y) in flat(gr.get(&g).unwrap()).iter().zip(&dg) {
            assert!((x - y).abs() < 1e-3, "dG {x} {y}");
        }
        for (x, y) in flat(gr.get(&c).unwrap()).iter().zip(&dc) {
            assert!((x - y).abs() < 1e-3, "dC {x} {y}");
        }
    }

    #[test]
    fn computes_path_lengths_around_a_wall() {
        // A 5 x 5 room, worked by hand: one goal at (0, 4) (G = 0, elsewhere
        // -100), a wall across column 2 from row 0 to row 3 (cost 50), cost
        // 1 elsewhere. From (0, 0) the shortest path goes down to row 4,
        // across and up: 4 + 4 + 4 = 12 moves; V = -(12 steps' costs).
        let dev = Device::Cpu;
        let mut g = vec![-100f32; 25];
        g[4] = 0.0;
        let mut c = vec![1f32; 25];
        for y in 0..4 {
            c[y * 5 + 2] = 50.0;
        }
        let g = Tensor::from_vec(g, (1, 5, 5), &dev).unwrap();
        let c = Tensor::from_vec(c, (1, 5, 5), &dev).unwrap();
        let pos = Tensor::new(&[0u32], &dev).unwrap();
        let out = max_plus_at(&g, &c, &pos, 30)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // The cell, up (beyond the edge: the cell), down and right (both
        // one move closer: 11), left (beyond the edge).
        assert_eq!(out, vec![-12.0, -12.0, -11.0, -12.0, -11.0]);
        // Ten steps do not reach that far round: the path across the wall
        // (four moves, costs 1 + 1 + 50 + 1) is the best they find.
        let short = max_plus_at(&g, &c, &pos, 10)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(short[0][0], -53.0);
    }

    #[test]
    fn same_floats_on_any_number_of_threads() {
        let (g, c) = inputs(3, 64, 8, 8);
        let cells: Vec<u32> = (0..64).collect();
        let pos = Tensor::new(cells.as_slice(), &Device::Cpu).unwrap();
        let run = |t| {
            par::with_op_threads(t, || {
                let q = max_plus_at(g.as_tensor(), c.as_tensor(), &pos, 9).unwrap();
                let gr = q.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                (
                    q.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    gr.get(&c)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                )
            })
        };
        assert_eq!(run(1), run(3));
    }
}
