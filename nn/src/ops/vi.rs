//! Value iteration on the grid as one op: the recurrent convolution of a
//! value-iteration network (Tamar, Wu, Thomas, Levine and Abbeel 2016), with
//! its backward pass, plugged into Candle's autograd.
//!
//! Per sample, from a reward map `R` (H x W) and, for each of `A` channels
//! ("actions" in the paper), 3 x 3 weights on `R`, 3 x 3 weights on the
//! value map `V` and a bias:
//!
//! ```text
//! P_a     = conv(R, Wr_a) + b_a                  (once)
//! V_0     = max_a P_a
//! Q_k,a   = P_a + conv(V_(k-1), Wv_a)            k = 1 .. K
//! V_k     = max_a Q_k,a
//! output  = Q_K at one cell per sample, V_K at its four neighbours
//! ```
//!
//! with zero padding at the grid's edge ([`ValueIterationAt`]: the shapes
//! and per-sample loops are [`ValueIteration`]). Written as Candle ops this
//! is 3 K tensors and 3 K backward nodes per forward pass (K = 30: about 90 of
//! each, each a separate pass over memory); here it is one loop per sample
//! that keeps the two maps in cache. The backward pass runs the recurrence
//! again, keeping every `V_k` and the channel that won each cell's maximum,
//! then walks it back: the gradient of a maximum goes to the winning channel
//! (the first on ties, as in the forward pass), the gradient of a
//! convolution to its input and weights as usual.
//!
//! The weights come as one (A, 19) matrix: per channel the 9 weights on `R`
//! (row-major 3 x 3), the 9 on `V`, then the bias. Checked against the same
//! recurrence written with Candle's own `conv2d` and `max` (values and all
//! gradients) in the tests below. No `unsafe` here.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, bail};

use crate::ops::geom::{cell_positions, f32_slice};
use crate::ops::{kernels, par};

/// Columns of the weight matrix: 9 on the reward map, 9 on the value map,
/// the bias.
pub const WEIGHT_COLS: usize = 19;

/// Shapes of one value-iteration op.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ValueIteration {
    pub batch: usize,
    pub height: usize,
    pub width: usize,
    /// Channels `A` of the Q map.
    pub channels: usize,
    /// Recurrence steps `K` (at least 1).
    pub iterations: usize,
}

impl ValueIteration {
    fn cells(&self) -> usize {
        self.height * self.width
    }

    fn padded(&self) -> usize {
        (self.height + 2) * (self.width + 2)
    }

    /// Floating-point operations of one sample's forward pass.
    pub fn flops_per_sample(&self) -> usize {
        // P: 9 multiply-adds per channel and cell; each step 9 more and
        // the maximum.
        2 * self.cells() * self.channels * 9 * (1 + self.iterations)
    }

    // Every map is kept padded, (H+2) x (W+2) floats with a zero border,
    // and walked as one flat run from cell (1, 1) to cell (H, W): a 3 x 3
    // tap is then a fixed offset, and each pass runs over H (W+2) - 2
    // contiguous floats (vector loops) instead of H rows of W. The run
    // also covers the border columns between rows; what lands there is
    // zeroed ([`Self::clear_border`]) before a map is read again.

    /// First flat index and length of the run over the interior.
    #[inline(always)]
    fn run(&self) -> (usize, usize) {
        let pw = self.width + 2;
        (pw + 1, (self.height - 1) * pw + self.width)
    }

    /// Start of each tap's source run: `start + (i - 1) (W+2) + (j - 1)`,
    /// row-major over (i, j).
    #[inline(always)]
    fn taps(&self) -> [usize; 9] {
        let pw = self.width + 2;
        let (start, _) = self.run();
        std::array::from_fn(|t| start + (t / 3) * pw + t % 3 - pw - 1)
    }

    /// Copies `src` (H x W) into the interior of the padded `dst`.
    #[inline(always)]
    fn pad_into(&self, src: &[f32], dst: &mut [f32]) {
        let (w, pw) = (self.width, self.width + 2);
        for (y, row) in src.chunks_exact(w).enumerate() {
            dst[(y + 1) * pw + 1..(y + 1) * pw + 1 + w].copy_from_slice(row);
        }
    }

    /// Copies the interior of the padded `src` into `dst` (H x W).
    #[inline(always)]
    fn unpad_into(&self, src: &[f32], dst: &mut [f32]) {
        let (w, pw) = (self.width, self.width + 2);
        for (y, row) in dst.chunks_exact_mut(w).enumerate() {
            row.copy_from_slice(&src[(y + 1) * pw + 1..(y + 1) * pw + 1 + w]);
        }
    }

    /// Zeroes the border columns that the flat run crosses.
    #[inline(always)]
    fn clear_border(&self, map: &mut [f32]) {
        let pw = self.width + 2;
        for y in 1..self.height {
            map[y * pw + self.width + 1] = 0.0;
            map[(y + 1) * pw] = 0.0;
        }
    }

    /// `dst[c] += sum_t k[t] src[c + offset_t]` over the run: the 3 x 3
    /// cross-correlation of a padded map (with `flip`, the kernel turned
    /// by 180 degrees: the transpose, as an input gradient needs).
    #[inline(always)]
    fn corr_add(&self, src: &[f32], k: &[f32], flip: bool, dst: &mut [f32]) {
        let (start, len) = self.run();
        let taps = self.taps();
        let k: [f32; 9] = std::array::from_fn(|t| if flip { k[8 - t] } else { k[t] });
        let s: [&[f32]; 9] = std::array::from_fn(|t| &src[taps[t]..taps[t] + len]);
        let d = &mut dst[start..start + len];
        for c in 0..len {
            d[c] += k[0] * s[0][c]
                + k[1] * s[1][c]
                + k[2] * s[2][c]
                + k[3] * s[3][c]
                + k[4] * s[4][c]
                + k[5] * s[5][c]
                + k[6] * s[6][c]
                + k[7] * s[7][c]
                + k[8] * s[8][c];
        }
    }

    /// `dk[t] += sum_c g[c] src[c + offset_t]` over the run (`g` zero on
    /// the border): the kernel gradient of [`Self::corr_add`].
    #[inline(always)]
    fn corr_grad_add(&self, g: &[f32], src: &[f32], dk: &mut [f32]) {
        let (start, len) = self.run();
        let taps = self.taps();
        let g = &g[start..start + len];
        for (t, d) in dk.iter_mut().enumerate().take(9) {
            *d += dot(g, &src[taps[t]..taps[t] + len]);
        }
    }

    /// `v = max_a q[a]` over the run and the winning channel (the first on
    /// ties); the border of `v` cleared.
    #[inline(always)]
    fn max_into(&self, q: &[f32], v: &mut [f32], mut arg: Option<&mut [u8]>) {
        let (start, len) = self.run();
        let np = self.padded();
        v[start..start + len].copy_from_slice(&q[start..start + len]);
        if let Some(arg) = arg.as_mut() {
            arg.fill(0);
        }
        for a in 1..self.channels {
            let qa = &q[a * np + start..a * np + start + len];
            let va = &mut v[start..start + len];
            // Branch-free, so that it compiles to vector compares and blends.
            match arg.as_mut() {
                Some(arg) => {
                    let ga = &mut arg[start..start + len];
                    for ((vc, ac), &x) in va.iter_mut().zip(ga.iter_mut()).zip(qa) {
                        let better = x > *vc;
                        *vc = if better { x } else { *vc };
                        *ac = if better { a as u8 } else { *ac };
                    }
                }
                None => {
                    for (vc, &x) in va.iter_mut().zip(qa) {
                        *vc = if x > *vc { x } else { *vc };
                    }
                }
            }
        }
        self.clear_border(v);
    }

    /// One sample's forward pass: Q_K, padded, into `q` (A maps). With
    /// `trace`, every V_k (k = 0 .. K-1, padded) and its winning channels
    /// are kept for the backward pass.
    #[inline(always)]
    fn forward_padded(
        &self,
        rpad: &[f32],
        wm: &[f32],
        p: &mut [f32],
        q: &mut [f32],
        v: &mut [f32],
        mut trace: Option<(&mut [f32], &mut [u8])>,
    ) {
        let np = self.padded();
        let mut arg = vec![0u8; if trace.is_some() { np } else { 0 }];
        let keep = trace.is_some();
        for (a, pa) in p.chunks_exact_mut(np).enumerate() {
            pa.fill(wm[a * WEIGHT_COLS + 18]);
            self.corr_add(rpad, &wm[a * WEIGHT_COLS..a * WEIGHT_COLS + 9], false, pa);
        }
        self.max_into(p, v, keep.then_some(&mut arg[..]));
        for k in 0..self.iterations {
            if let Some((vs, args)) = trace.as_mut() {
                vs[k * np..(k + 1) * np].copy_from_slice(v);
                args[k * np..(k + 1) * np].copy_from_slice(&arg);
            }
            q.copy_from_slice(p);
            for (a, qa) in q.chunks_exact_mut(np).enumerate() {
                let kv = &wm[a * WEIGHT_COLS + 9..a * WEIGHT_COLS + 18];
                self.corr_add(v, kv, false, qa);
            }
            if k + 1 < self.iterations {
                self.max_into(q, v, keep.then_some(&mut arg[..]));
            }
        }
    }

    /// One sample's backward pass: `grad_q` fills the gradient of Q_K
    /// (padded, zero on the border) from Q_K (padded); dR goes into `dr`
    /// (H x W), the weight gradient is added into `dw` (A x 19).
    #[inline(always)]
    fn backward_sample(
        &self,
        r: &[f32],
        wm: &[f32],
        grad_q: impl FnOnce(&[f32], &mut [f32]),
        dr: &mut [f32],
        dw: &mut [f32],
    ) {
        let (np, kk, ch) = (self.padded(), self.iterations, self.channels);
        let mut rpad = vec![0f32; np];
        self.pad_into(r, &mut rpad);
        let mut p = vec![0f32; ch * np];
        let mut q = vec![0f32; ch * np];
        let mut v = vec![0f32; np];
        let mut vs = vec![0f32; kk * np];
        let mut args = vec![0u8; kk * np];
        self.forward_padded(
            &rpad,
            wm,
            &mut p,
            &mut q,
            &mut v,
            Some((&mut vs, &mut args)),
        );
        // g: the gradient of the current Q_k, padded, zero on the border.
        let mut g = vec![0f32; ch * np];
        grad_q(&q, &mut g);
        let mut dp = g.clone();
        let mut dv = vec![0f32; np];
        for k in (0..kk).rev() {
            // Q_(k+1) = P + conv(V_k): into the V weights and V_k.
            let vk = &vs[k * np..(k + 1) * np];
            dv.fill(0.0);
            for (a, ga) in g.chunks_exact(np).enumerate() {
                let row = a * WEIGHT_COLS + 9;
                self.corr_grad_add(ga, vk, &mut dw[row..row + 9]);
                self.corr_add(ga, &wm[row..row + 9], true, &mut dv);
            }
            // V_k = max_a Q_k (Q_0 = P): to the winning channel.
            g.fill(0.0);
            let arg = &args[k * np..(k + 1) * np];
            let (start, len) = self.run();
            for c in start..start + len {
                g[arg[c] as usize * np + c] = dv[c];
            }
            for ga in g.chunks_exact_mut(np) {
                self.clear_border(ga);
            }
            for (d, s) in dp.iter_mut().zip(&g) {
                *d += s;
            }
        }
        // P = conv(R, Wr) + b.
        let mut drpad = vec![0f32; np];
        for (a, dpa) in dp.chunks_exact(np).enumerate() {
            let row = a * WEIGHT_COLS;
            self.corr_grad_add(dpa, &rpad, &mut dw[row..row + 9]);
            dw[row + 18] += dpa.iter().sum::<f32>();
            self.corr_add(dpa, &wm[row..row + 9], true, &mut drpad);
        }
        self.unpad_into(&drpad, dr);
    }

    fn check(&self, op: &str) -> Result<()> {
        if self.iterations == 0 || self.channels == 0 || self.channels > u8::MAX as usize {
            bail!("{op}: need 1 or more iterations and 1 to 255 channels, got {self:?}")
        }
        Ok(())
    }
}

/// The dot product of two equally long runs, in 8 partial sums (one vector
/// register: a sequential sum would not vectorise).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// [`ValueIteration`] read out at one cell per sample: Q_K at the cell
/// (A values), then V_K = max_a Q_K at its four neighbours (up, down, left,
/// right; 0 beyond the grid's edge): (batch, A + 4). The cell comes as a
/// flat index `y W + x` per sample (u32). The same numbers as gathering
/// from [`value_iteration`]'s output, without the (batch, A, H, W) tensor
/// and the Candle ops over it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ValueIterationAt(pub ValueIteration);

/// Readout values per sample beyond the A channels: V at the 4 neighbours.
pub const NEIGHBOURS: usize = 4;

impl ValueIterationAt {
    /// The padded index of `cell` and of its neighbours (`None` beyond the
    /// edge), up, down, left, right.
    fn cells(&self, cell: usize) -> (usize, [Option<usize>; NEIGHBOURS]) {
        let vi = &self.0;
        let (y, x, pw) = (cell / vi.width, cell % vi.width, vi.width + 2);
        let c = (y + 1) * pw + x + 1;
        (
            c,
            [
                (y > 0).then(|| c - pw),
                (y + 1 < vi.height).then_some(c + pw),
                (x > 0).then(|| c - 1),
                (x + 1 < vi.width).then_some(c + 1),
            ],
        )
    }

    /// The winning channel of padded Q maps at padded cell `c`.
    #[inline(always)]
    fn winner(&self, q: &[f32], c: usize) -> usize {
        let np = self.0.padded();
        let mut best = 0;
        for a in 1..self.0.channels {
            if q[a * np + c] > q[best * np + c] {
                best = a;
            }
        }
        best
    }
}

impl CustomOp3 for ValueIterationAt {
    fn name(&self) -> &'static str {
        "cmappo-value-iteration-at"
    }

    fn cpu_fwd(
        &self,
        rs: &CpuStorage,
        rl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let vi = &self.0;
        vi.check(self.name())?;
        let (n, np, ch) = (vi.cells(), vi.padded(), vi.channels);
        let r = f32_slice(self.name(), rs, rl, vi.batch * n)?;
        let wm = f32_slice(self.name(), ws, wl, ch * WEIGHT_COLS)?;
        let pos = cell_positions(self.name(), ps, pl, self.0.batch, self.0.cells())?;
        let per = ch + NEIGHBOURS;
        let mut out = vec![0f32; vi.batch * per];
        let min = par::min_items(vi.flops_per_sample());
        par::try_for_parts_mut(&mut out, per, vi.batch, 1, min, |part, dst| {
            let mut rpad = vec![0f32; np];
            let mut p = vec![0f32; ch * np];
            let mut q = vec![0f32; ch * np];
            let mut v = vec![0f32; np];
            kernels::fast(|| {
                for (b, o) in part.zip(dst.chunks_exact_mut(per)) {
                    vi.pad_into(&r[b * n..(b + 1) * n], &mut rpad);
                    vi.forward_padded(&rpad, wm, &mut p, &mut q, &mut v, None);
                    let (c, around) = self.cells(pos[b] as usize);
                    for a in 0..ch {
                        o[a] = q[a * np + c];
                    }
                    for (j, nb) in around.iter().enumerate() {
                        o[ch + j] = nb.map_or(0.0, |m| q[self.winner(&q, m) * np + m]);
                    }
                }
            });
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), (vi.batch, per).into()))
    }

    fn bwd(
        &self,
        r: &Tensor,
        wm: &Tensor,
        pos: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let vi = &self.0;
        let (n, np, ch) = (vi.cells(), vi.padded(), vi.channels);
        let per = ch + NEIGHBOURS;
        let rv = r.flatten_all()?.to_vec1::<f32>()?;
        let wv = wm.flatten_all()?.to_vec1::<f32>()?;
        let gv = grad.flatten_all()?.to_vec1::<f32>()?;
        let pv = pos.flatten_all()?.to_vec1::<u32>()?;
        if rv.len() != vi.batch * n || gv.len() != vi.batch * per || pv.len() != vi.batch {
            bail!("{}: backward got tensors of the wrong size", self.name())
        }
        let min = par::min_items(3 * vi.flops_per_sample());
        let parts = par::sum_parts(vi.batch, 1, min);
        let results = par::map_ranges(parts, |part| {
            kernels::fast(|| {
                let mut dr = vec![0f32; part.len() * n];
                let mut dw = vec![0f32; ch * WEIGHT_COLS];
                for (b, drb) in part.zip(dr.chunks_exact_mut(n)) {
                    let gb = &gv[b * per..(b + 1) * per];
                    let (c, around) = self.cells(pv[b] as usize);
                    let sparse = |q: &[f32], g: &mut [f32]| {
                        for a in 0..ch {
                            g[a * np + c] += gb[a];
                        }
                        for (j, nb) in around.iter().enumerate() {
                            if let Some(m) = *nb {
                                g[self.winner(q, m) * np + m] += gb[ch + j];
                            }
                        }
                    };
                    vi.backward_sample(&rv[b * n..(b + 1) * n], &wv, sparse, drb, &mut dw);
                }
                (dr, dw)
            })
        });
        let mut dr = Vec::with_capacity(vi.batch * n);
        let mut dws = Vec::with_capacity(results.len());
        for (d, w) in results {
            dr.extend(d);
            dws.push(w);
        }
        let dw = par::sum_in_order(dws, ch * WEIGHT_COLS);
        let dr = Tensor::from_vec(dr, r.shape(), r.device())?;
        let dw = Tensor::from_vec(dw, wm.shape(), wm.device())?;
        Ok((Some(dr), Some(dw), None))
    }
}

/// [`ValueIterationAt`]: (batch, A + 4) from reward maps `r` (batch, H, W),
/// weights `wm` (A, 19) and cells `pos` (batch, u32 flat indices).
pub fn value_iteration_at(
    r: &Tensor,
    wm: &Tensor,
    pos: &Tensor,
    iterations: usize,
) -> Result<Tensor> {
    let (batch, height, width) = r.dims3()?;
    let (channels, cols) = wm.dims2()?;
    if cols != WEIGHT_COLS {
        bail!(
            "value_iteration_at: weights must be (A, {WEIGHT_COLS}), got {:?}",
            wm.dims()
        )
    }
    let op = ValueIterationAt(ValueIteration {
        batch,
        height,
        width,
        channels,
        iterations,
    });
    op.0.check("value_iteration_at")?;
    r.contiguous()?
        .apply_op3(&wm.contiguous()?, &pos.contiguous()?, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{D, Device, Var};

    /// The same recurrence with Candle's own ops (conv2d with padding 1,
    /// max over channels): the independent computation the op is checked
    /// against.
    fn reference(r: &Tensor, wm: &Tensor, k: usize) -> Result<Tensor> {
        let (b, h, w) = r.dims3()?;
        let a = wm.dim(0)?;
        let wr = wm.narrow(1, 0, 9)?.reshape((a, 1, 3, 3))?;
        let wv = wm.narrow(1, 9, 9)?.reshape((a, 1, 3, 3))?;
        let bias = wm.narrow(1, 18, 1)?.reshape((1, a, 1, 1))?;
        let r4 = r.reshape((b, 1, h, w))?;
        let p = r4.conv2d(&wr, 1, 1, 1, 1)?.broadcast_add(&bias)?;
        let mut v = p.max_keepdim(1)?;
        let mut q = p.clone();
        for i in 0..k {
            q = (&p + v.conv2d(&wv, 1, 1, 1, 1)?)?;
            if i + 1 < k {
                v = q.max_keepdim(1)?;
            }
        }
        Ok(q)
    }

    fn inputs(seed: u64, b: usize, h: usize, w: usize, a: usize) -> (Var, Var) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let dev = Device::Cpu;
        let rv: Vec<f32> = (0..b * h * w)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        // V weights kept small so 6 steps stay bounded.
        let wv: Vec<f32> = (0..a * WEIGHT_COLS)
            .map(|i| {
                let c = i % WEIGHT_COLS;
                let x: f32 = rng.random_range(-1.0..1.0);
                if (9..18).contains(&c) { 0.3 * x } else { x }
            })
            .collect();
        (
            Var::from_vec(rv, (b, h, w), &dev).unwrap(),
            Var::from_vec(wv, (a, WEIGHT_COLS), &dev).unwrap(),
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

    /// [`reference`]'s Q read out as [`ValueIterationAt`] does, with Candle
    /// ops: Q at each sample's cell, V = max_a Q at its four neighbours.
    fn reference_at(r: &Tensor, wm: &Tensor, k: usize, cells: &[u32]) -> Tensor {
        let (b, h, w) = r.dims3().unwrap();
        let q = reference(r, wm, k).unwrap();
        let mut onehot = vec![0f32; b * h * w];
        for (i, &c) in cells.iter().enumerate() {
            onehot[i * h * w + c as usize] = 1.0;
        }
        let me = Tensor::from_vec(onehot, (b, 1, h, w), &Device::Cpu).unwrap();
        let here = q.broadcast_mul(&me).unwrap().sum((2, 3)).unwrap();
        let v = q.max_keepdim(1).unwrap();
        let v = v
            .pad_with_zeros(2, 1, 1)
            .unwrap()
            .pad_with_zeros(3, 1, 1)
            .unwrap();
        let sh = |dy, dx| v.narrow(2, dy, h).unwrap().narrow(3, dx, w).unwrap();
        let around = Tensor::cat(&[sh(0, 1), sh(2, 1), sh(1, 0), sh(1, 2)], 1)
            .unwrap()
            .broadcast_mul(&me)
            .unwrap()
            .sum((2, 3))
            .unwrap();
        Tensor::cat(&[here, around], 1).unwrap()
    }

    #[test]
    fn matches_candle_ops_forward_and_backward() {
        // Corners, edges and inner cells; one channel and one step too.
        for (b, h, w, a, k, cells) in [
            (4, 5, 6, 3, 7, vec![0u32, 5, 29, 14]),
            (3, 5, 7, 4, 6, vec![34, 17, 7]),
            (2, 4, 4, 1, 1, vec![15, 6]),
            (1, 6, 3, 3, 2, vec![9]),
        ] {
            let (r, wm) = inputs(b as u64 + 10 * k as u64, b, h, w, a);
            let pos = Tensor::new(cells.as_slice(), &Device::Cpu).unwrap();
            let ours = value_iteration_at(r.as_tensor(), wm.as_tensor(), &pos, k).unwrap();
            let theirs = reference_at(r.as_tensor(), wm.as_tensor(), k, &cells);
            assert_eq!(ours.dims(), &[b, a + NEIGHBOURS]);
            assert!(
                max_diff(&ours, &theirs) < 1e-5,
                "forward {b} {h} {w} {a} {k}"
            );
            // A fixed projection of the output as the loss, so that every
            // output element gets a different gradient.
            let proj = Tensor::arange(0f32, (b * (a + 4)) as f32, &Device::Cpu)
                .unwrap()
                .reshape((b, a + 4))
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
            for var in [&r, &wm] {
                let (x, y) = (g1.get(var).unwrap(), g2.get(var).unwrap());
                assert!(max_diff(x, y) < 1e-4, "gradient {b} {h} {w} {a} {k}");
            }
        }
        let (r, wm) = inputs(21, 4, 5, 6, 3);
        let bad = Tensor::new(&[0u32, 0, 0, 30], &Device::Cpu).unwrap();
        assert!(value_iteration_at(r.as_tensor(), wm.as_tensor(), &bad, 7).is_err());
    }

    #[test]
    fn same_floats_on_any_number_of_threads() {
        let (r, wm) = inputs(3, 64, 8, 8, 4);
        let cells: Vec<u32> = (0..64).collect();
        let pos = Tensor::new(cells.as_slice(), &Device::Cpu).unwrap();
        let run = |t| {
            par::with_op_threads(t, || {
                let q = value_iteration_at(r.as_tensor(), wm.as_tensor(), &pos, 5).unwrap();
                let g = q.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                (
                    q.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    g.get(&wm)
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

    #[test]
    fn propagates_a_reward_along_a_corridor() {
        // Hand-built weights: channel 0 is R (centre weight 1) plus 0.9 x
        // the value of the right-hand neighbour; channel 1 is the constant
        // -5 and never wins. One reward at the end of a 1 x 6 row: after
        // K >= 5 steps V(x) = 0.9^(5 - x) (worked by hand).
        let dev = Device::Cpu;
        let mut wm = vec![0f32; 2 * WEIGHT_COLS];
        wm[4] = 1.0;
        wm[9 + 5] = 0.9;
        wm[WEIGHT_COLS + 18] = -5.0;
        let wm = Tensor::from_vec(wm, (2, WEIGHT_COLS), &dev).unwrap();
        let row = [0f32, 0.0, 0.0, 0.0, 0.0, 1.0];
        let r = Tensor::from_vec(row.repeat(6), (6, 1, 6), &dev).unwrap();
        // Sample x reads cell x: V(x) is the larger of its two Q values.
        let pos = Tensor::new(&[0u32, 1, 2, 3, 4, 5], &dev).unwrap();
        let v = |k: usize| -> Vec<f32> {
            let out = value_iteration_at(&r, &wm, &pos, k).unwrap();
            out.narrow(1, 0, 2)
                .unwrap()
                .max(1)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        for (x, got) in v(8).iter().enumerate() {
            let want = 0.9f32.powi(5 - x as i32);
            assert!((got - want).abs() < 1e-5, "x={x}: {got} vs {want}");
        }
        // Three steps reach three cells back only.
        let v = v(3);
        assert_eq!(v[0], 0.0);
        assert_eq!(v[1], 0.0);
        assert!((v[2] - 0.729).abs() < 1e-5);
    }
}
