//! Adam (Kingma and Ba 2015, with PyTorch's bias correction) whose moments
//! are plain tensors, so they can be checkpointed, plus global gradient-norm
//! clipping and the non-finite guard.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

/// What one optimizer step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f32,
    /// The gradients were not finite: nothing was changed.
    pub skipped: bool,
}

#[derive(Debug)]
pub struct Adam {
    names: Vec<String>,
    vars: Vec<Var>,
    /// First and second moments, one flat vector per variable: plain data,
    /// updated in place in one fused pass per variable.
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    step: u64,
    pub lr: f64,
    /// Each variable's rate as a multiple of `lr` (1 unless
    /// [`Adam::scale_rate`] set it), so an anneal of `lr` moves all of them.
    scales: Vec<f32>,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    pub fn new(vars: Vec<(String, Var)>, lr: f64, eps: f64) -> Result<Self> {
        let mut names = Vec::new();
        let mut vs = Vec::new();
        let mut m = Vec::new();
        let mut v = Vec::new();
        for (n, var) in vars {
            let len = var.as_tensor().elem_count();
            m.push(vec![0f32; len]);
            v.push(vec![0f32; len]);
            names.push(n);
            vs.push(var);
        }
        Ok(Self {
            scales: vec![1.0; names.len()],
            names,
            vars: vs,
            m,
            v,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps,
        })
    }

    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Sets the rate of every variable whose name `matches` to `scale` x
    /// `lr` (a per-layer rate); returns how many matched.
    pub fn scale_rate(&mut self, matches: impl Fn(&str) -> bool, scale: f32) -> usize {
        let mut n = 0;
        for (name, s) in self.names.iter().zip(&mut self.scales) {
            if matches(name) {
                *s = scale;
                n += 1;
            }
        }
        n
    }

    /// One step on `grads`, clipping the global gradient norm to `max_norm`.
    ///
    /// The update is one loop over each variable's values (gradient scale,
    /// both moments, bias correction, the step), not a dozen tensor ops with
    /// a fresh buffer each.
    pub fn step(&mut self, grads: &GradStore, max_norm: f32) -> Result<StepOutcome> {
        let mut gs = Vec::with_capacity(self.vars.len());
        let mut sq = 0f64;
        for var in &self.vars {
            // Plain copies of the gradients: nothing of the autograd graph
            // that made them is kept (moments computed from attached
            // gradients once kept every earlier step's graph alive).
            let g: Vec<f32> = match grads.get(var.as_tensor()) {
                Some(g) => g.flatten_all()?.to_vec1()?,
                None => vec![0f32; var.as_tensor().elem_count()],
            };
            sq += cmappo_nn::ops::kernels::sum_sq(&g);
            gs.push(g);
        }
        let norm = sq.sqrt() as f32;
        if !norm.is_finite() {
            return Ok(StepOutcome {
                grad_norm: norm,
                skipped: true,
            });
        }
        let scale = if norm > max_norm {
            max_norm / (norm + 1e-6)
        } else {
            1.0
        };
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        let step_size = (self.lr / bc1) as f32;
        let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
        let (b1, b2, eps) = (self.beta1 as f32, self.beta2 as f32, self.eps as f32);
        for (i, var) in self.vars.iter().enumerate() {
            let w = var.as_tensor();
            let mut data: Vec<f32> = w.detach().flatten_all()?.to_vec1()?;
            let (m, v) = (&mut self.m[i], &mut self.v[i]);
            cmappo_nn::ops::kernels::adam_update(
                &mut data,
                &gs[i],
                m,
                v,
                scale,
                (b1, b2),
                step_size * self.scales[i],
                inv_sqrt_bc2,
                eps,
            );
            var.set(&Tensor::from_vec(data, w.shape(), w.device())?)?;
        }
        Ok(StepOutcome {
            grad_norm: norm,
            skipped: false,
        })
    }

    /// The moments as named tensors (`<prefix>m.<var>`, `<prefix>v.<var>`)
    /// plus the step count.
    pub fn state(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (i, n) in self.names.iter().enumerate() {
            let w = self.vars[i].as_tensor();
            for (kind, data) in [("m", &self.m[i]), ("v", &self.v[i])] {
                out.push((
                    format!("{prefix}{kind}.{n}"),
                    Tensor::from_slice(data, w.shape(), w.device())?,
                ));
            }
        }
        let device = self
            .vars
            .first()
            .map_or(&candle_core::Device::Cpu, |v| v.as_tensor().device());
        out.push((
            format!("{prefix}step"),
            Tensor::new(&[self.step as f32], device)?,
        ));
        Ok(out)
    }

    /// Restores moments and step count saved by [`Adam::state`].
    pub fn load_state(
        &mut self,
        prefix: &str,
        tensors: &std::collections::HashMap<String, Tensor>,
    ) -> std::result::Result<(), String> {
        for (i, n) in self.names.iter().enumerate() {
            let want = self.vars[i].as_tensor().dims().to_vec();
            for (slot, kind) in [(&mut self.m[i], "m"), (&mut self.v[i], "v")] {
                let key = format!("{prefix}{kind}.{n}");
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| format!("optimizer state {key:?} is missing"))?;
                if t.dims() != want.as_slice() {
                    return Err(format!(
                        "optimizer state {key:?} has shape {:?}, expected {want:?}",
                        t.dims(),
                    ));
                }
                *slot = t
                    .flatten_all()
                    .and_then(|t| t.to_dtype(candle_core::DType::F32))
                    .and_then(|t| t.to_vec1())
                    .map_err(|e| format!("optimizer state {key:?}: {e}"))?;
            }
        }
        let key = format!("{prefix}step");
        let step = tensors
            .get(&key)
            .and_then(|t| t.flatten_all().ok())
            .and_then(|t| t.to_vec1::<f32>().ok())
            .and_then(|v| v.first().copied())
            .ok_or_else(|| format!("optimizer state {key:?} is missing"))?;
        self.step = step as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// A variable whose rate is scaled steps as an optimizer of that rate
    /// would: with lr 0.01 and x's rate scaled by 10, x follows
    /// `two_steps_match_torch`'s golden values (lr 0.1), and y, unscaled,
    /// moves a tenth as far on its first step (Adam's first step is lr x
    /// sign(g): 2 - 0.01).
    #[test]
    fn a_scaled_rate_steps_as_that_rate() {
        let x = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0], &Device::Cpu).unwrap()).unwrap();
        let y = Var::from_tensor(&Tensor::new(&[2.0f32], &Device::Cpu).unwrap()).unwrap();
        let mut opt = Adam::new(
            vec![("a.x".into(), x.clone()), ("b.y".into(), y.clone())],
            0.01,
            1e-8,
        )
        .unwrap();
        assert_eq!(opt.scale_rate(|n| n.starts_with("a."), 10.0), 1);
        for (i, expected) in [[0.9f32, -1.9], [0.800412, -1.800166]]
            .into_iter()
            .enumerate()
        {
            let loss = (x.as_tensor().sqr().unwrap().sum_all().unwrap()
                + y.as_tensor().sqr().unwrap().sum_all().unwrap())
            .unwrap();
            let grads = loss.backward().unwrap();
            opt.step(&grads, 1e9).unwrap();
            let got = x.as_tensor().to_vec1::<f32>().unwrap();
            for (g, e) in got.iter().zip(expected) {
                assert!((g - e).abs() < 1e-5, "{got:?} vs {expected:?}");
            }
            if i == 0 {
                let y1 = y.as_tensor().to_vec1::<f32>().unwrap()[0];
                assert!((y1 - 1.99).abs() < 1e-6, "y {y1}");
            }
        }
    }

    /// Two Adam steps on f(x) = sum(x^2) from x = [1, -2], lr 0.1, eps 1e-8.
    /// Golden values from a plain-Python loop of torch.optim.Adam's update
    /// (m, v, bias corrections 1 - b^t, denom sqrt(v)/sqrt(bc2) + eps):
    /// step 1 x = [0.9, -1.9], step 2 x = [0.800412, -1.800166].
    #[test]
    fn two_steps_match_torch() {
        let x = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0], &Device::Cpu).unwrap()).unwrap();
        let mut opt = Adam::new(vec![("x".into(), x.clone())], 0.1, 1e-8).unwrap();
        for expected in [[0.9f32, -1.9], [0.800412, -1.800166]] {
            let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            let out = opt.step(&grads, 1e9).unwrap();
            assert!(!out.skipped);
            let got = x.as_tensor().to_vec1::<f32>().unwrap();
            for (g, e) in got.iter().zip(expected) {
                assert!((g - e).abs() < 2e-6, "{got:?} vs {expected:?}");
            }
        }
        assert_eq!(opt.steps(), 2);
    }

    /// Regression: moments computed from attached gradients kept every earlier
    /// step's autograd graph alive (a 20x20 run grew to 24 GB and was killed).
    #[test]
    fn moments_do_not_keep_the_autograd_graph_alive() {
        let x = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0], &Device::Cpu).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::new(&[0.5f32, 0.5], &Device::Cpu).unwrap()).unwrap();
        let mut opt = Adam::new(vec![("x".into(), x.clone())], 0.1, 1e-8).unwrap();
        for _ in 0..3 {
            // The gradient of sum(x * w * x) depends on the variable w.
            let loss = (x.as_tensor() * w.as_tensor())
                .unwrap()
                .mul(x.as_tensor())
                .unwrap()
                .sum_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            assert!(
                grads.get(x.as_tensor()).unwrap().track_op(),
                "the premise: gradients are attached"
            );
            opt.step(&grads, 1e9).unwrap();
        }
        assert!(opt.state("p.").unwrap().iter().all(|(_, t)| !t.track_op()));
    }

    #[test]
    fn clipping_and_non_finite_gradients() {
        let x = Var::from_tensor(&Tensor::new(&[3.0f32, 4.0], &Device::Cpu).unwrap()).unwrap();
        let mut opt = Adam::new(vec![("x".into(), x.clone())], 0.1, 1e-8).unwrap();
        // Gradient of sum(x^2) is 2x = [6, 8], norm 10.
        let grads = x
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let out = opt.step(&grads, 1.0).unwrap();
        assert!((out.grad_norm - 10.0).abs() < 1e-4);
        // A NaN loss: the step is skipped and x is untouched.
        let before = x.as_tensor().to_vec1::<f32>().unwrap();
        let nan = Tensor::new(&[f32::NAN, 1.0], &Device::Cpu).unwrap();
        let grads = (x.as_tensor() * nan)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let out = opt.step(&grads, 1.0).unwrap();
        assert!(out.skipped);
        assert_eq!(x.as_tensor().to_vec1::<f32>().unwrap(), before);
        assert_eq!(opt.steps(), 1);
        // State round trip.
        let state: std::collections::HashMap<String, Tensor> =
            opt.state("p.").unwrap().into_iter().collect();
        let y = Var::zeros(2, DType::F32, &Device::Cpu).unwrap();
        let mut other = Adam::new(vec![("x".into(), y)], 0.1, 1e-8).unwrap();
        other.load_state("p.", &state).unwrap();
        assert_eq!(other.steps(), 1);
        assert!(
            other
                .load_state("q.", &state)
                .unwrap_err()
                .contains("missing")
        );
    }
}
