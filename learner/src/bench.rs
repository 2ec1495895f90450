//! `learner bench env`: simulator throughput on one thread, raw stepping and
//! stepping plus the per-agent tensor encoding, with random actions.

use std::time::{Duration, Instant};

use cmappo_common::{Action, CommonError, Env, EnvConfig};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// One benchmark line.
#[derive(Debug, Clone, Serialize)]
pub struct BenchResult {
    pub name: String,
    pub agent_steps_per_s: f64,
    pub team_steps: u64,
    pub episodes: u64,
    pub seconds: f64,
}

/// Steps `cfg` envs with random actions for about `seconds`, resetting
/// (with a new map) whenever an episode ends; encodes every agent's
/// grid-native tensor after each step when `encode`.
pub fn env_throughput(
    cfg: &EnvConfig,
    seconds: f64,
    encode: bool,
) -> Result<BenchResult, CommonError> {
    let mut seed = 0u64;
    let mut env = Env::new(cfg.clone(), seed)?;
    let k = env.agents();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut actions = vec![Action::Up; k];
    let mut tensor = vec![0f32; k * env.observation().agent_len()];
    let (mut steps, mut episodes) = (0u64, 1u64);
    let mut bits = 0u64;
    let mut left = 0u32;
    let budget = Duration::from_secs_f64(seconds);
    let start = Instant::now();
    loop {
        for _ in 0..1024 {
            for a in actions.iter_mut() {
                if left == 0 {
                    bits = rng.next_u64();
                    left = 32;
                }
                *a = Action::from_index((bits & 3) as usize);
                bits >>= 2;
                left -= 1;
            }
            let info = env.step(&actions)?;
            if encode {
                env.observation().encode_team(&mut tensor);
            }
            steps += 1;
            if info.done() {
                seed += 1;
                episodes += 1;
                env = Env::new(cfg.clone(), seed)?;
            }
        }
        if start.elapsed() >= budget {
            break;
        }
    }
    std::hint::black_box(&tensor);
    let secs = start.elapsed().as_secs_f64();
    Ok(BenchResult {
        name: if encode { "step+encode" } else { "step" }.to_string(),
        agent_steps_per_s: (steps * k as u64) as f64 / secs,
        team_steps: steps,
        episodes,
        seconds: secs,
    })
}

/// One network benchmark line, in the form of shared/peers/torch_paper_net.py.
#[derive(Debug, Clone, Serialize)]
pub struct NetBench {
    pub preset: String,
    pub name: String,
    pub samples_per_s: f64,
}

fn rate(
    seconds: f64,
    batch: usize,
    mut f: impl FnMut() -> candle_core::Result<()>,
) -> candle_core::Result<f64> {
    for _ in 0..3 {
        f()?;
    }
    let start = Instant::now();
    let mut n = 0usize;
    while start.elapsed().as_secs_f64() < seconds {
        f()?;
        n += 1;
    }
    Ok((batch * n) as f64 / start.elapsed().as_secs_f64())
}

/// Policy inference (batch 1 and 64, with action sampling) and one PPO-KL
/// policy step and one value step at minibatch 256 (forward, backward,
/// gradient clipping at 0.5, Adam), on 30%-ones random input: the same work
/// as the PyTorch peer.
pub fn nets_throughput(
    preset: cmappo_common::preset::ModelPreset,
    height: usize,
    width: usize,
    seconds: f64,
) -> candle_core::Result<Vec<NetBench>> {
    use crate::train::adam::Adam;
    use crate::train::losses::{policy_terms, value_loss};
    use candle_core::{Device, Module, Tensor};
    use cmappo_nn::nets::{Networks, sample_action};
    use rand::Rng;

    if preset.goal_level() {
        return goal_nets_throughput(preset, height, width, seconds);
    }
    let dev = Device::Cpu;
    let nets = Networks::new(preset, height, width, 0, &dev)?;
    let (ih, iw) = preset.input_hw(height, width);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut input = |b: usize| -> candle_core::Result<Tensor> {
        let v: Vec<f32> = (0..b * 5 * ih * iw)
            .map(|_| (rng.random::<f32>() < 0.3) as u8 as f32)
            .collect();
        Tensor::from_vec(v, (b, 5, ih, iw), &dev)
    };
    let mut out = Vec::new();
    let mut push = |name: &str, v: f64| {
        out.push(NetBench {
            preset: preset.name().to_string(),
            name: name.to_string(),
            samples_per_s: v,
        })
    };
    let mut srng = ChaCha8Rng::seed_from_u64(1);
    for b in [1usize, 64] {
        let x = input(b)?;
        let r = rate(seconds, b, || {
            let logits = nets.policy.forward(&x)?.flatten_all()?.to_vec1::<f32>()?;
            for row in logits.chunks(Action::COUNT) {
                std::hint::black_box(sample_action(row, srng.random::<f32>()));
            }
            Ok(())
        })?;
        push(&format!("policy_inference_b{b}"), r);
    }
    let mb = 256;
    let x = input(mb)?;
    let acts: Vec<u32> = (0..mb).map(|i| (i % Action::COUNT) as u32).collect();
    let acts = Tensor::from_vec(acts, mb, &dev)?;
    let old = Tensor::randn(0f32, 1.0, (mb, Action::COUNT), &dev)?;
    let adv = Tensor::randn(0f32, 1.0, mb, &dev)?;
    let ret = Tensor::randn(0f32, 1.0, mb, &dev)?;
    let mut popt = Adam::new(nets.vars("policy."), 3e-4, 1e-8)?;
    let r = rate(seconds, mb, || {
        let t = policy_terms(
            &nets.policy.forward(&x)?,
            &old,
            &acts,
            &adv,
            1.0,
            0.001,
            None,
        )?;
        popt.step(&t.loss.backward()?, 0.5)?;
        Ok(())
    })?;
    push(&format!("policy_update_mb{mb}"), r);
    let mut vopt = Adam::new(nets.vars("value."), 3e-4, 1e-8)?;
    let r = rate(seconds, mb, || {
        let l = value_loss(&nets.value.forward(&x)?, &ret)?;
        vopt.step(&l.backward()?, 0.5)?;
        Ok(())
    })?;
    push(&format!("value_update_mb{mb}"), r);
    Ok(out)
}

/// The goal network's benchmark (the `goals` preset): decision inference at
/// batch 1 and 64 (with sampling), one PPO-KL policy step at minibatch 256
/// decisions (forward, backward, clipping at 0.5, Adam), and the critic's
/// value step at minibatch 256 as for the other presets. Every decision has
/// 16 candidates and 4 agents of uniform random features, the size
/// `bench/torch_goal_net.py` uses.
pub fn goal_nets_throughput(
    preset: cmappo_common::preset::ModelPreset,
    height: usize,
    width: usize,
    seconds: f64,
) -> candle_core::Result<Vec<NetBench>> {
    use crate::train::adam::Adam;
    use crate::train::losses::{policy_terms, value_loss};
    use candle_core::{Device, Module, Tensor};
    use cmappo_common::goals::{AGENT_FEATURES, GOAL_FEATURES};
    use cmappo_nn::nets::{GoalInputs, Networks, sample_action};
    use rand::Rng;

    const CANDS: usize = 16;
    const AGENTS: usize = 4;
    let dev = Device::Cpu;
    let nets = Networks::new(preset, height, width, 0, &dev)?;
    let Some(net) = nets.policy.goal() else {
        candle_core::bail!("the {preset} preset has no goal network");
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    // `goals-patch`: each candidate's patch, cells free or wall at random.
    let plen = net.patch_len();
    let mut decisions = |b: usize| -> Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        (0..b)
            .map(|_| {
                let c = (0..CANDS * GOAL_FEATURES)
                    .map(|_| rng.random::<f32>())
                    .collect();
                let p = (0..CANDS * plen)
                    .map(|_| f32::from(u8::from(rng.random::<bool>())))
                    .collect();
                let a = (0..AGENTS * AGENT_FEATURES)
                    .map(|_| rng.random::<f32>())
                    .collect();
                (c, p, a)
            })
            .collect()
    };
    let inputs = |d: &[(Vec<f32>, Vec<f32>, Vec<f32>)]| {
        GoalInputs::with_patches(
            d.iter().map(|(c, p, a)| (&c[..], &a[..], &p[..])),
            plen,
            &dev,
        )
    };
    let mut out = Vec::new();
    let mut push = |name: &str, v: f64| {
        out.push(NetBench {
            preset: preset.name().to_string(),
            name: name.to_string(),
            samples_per_s: v,
        })
    };
    let mut srng = ChaCha8Rng::seed_from_u64(1);
    for b in [1usize, 64] {
        let d = decisions(b);
        let r = rate(seconds, b, || {
            let x = inputs(&d)?;
            let logits = net.forward(&x)?.flatten_all()?.to_vec1::<f32>()?;
            for row in logits.chunks(CANDS) {
                std::hint::black_box(sample_action(row, srng.random::<f32>()));
            }
            Ok(())
        })?;
        push(&format!("policy_inference_b{b}"), r);
    }
    // One decision at a time on the plain weights, as actors, eval and
    // Python run it (no graph).
    let plain = cmappo_nn::nets::GoalWeights::of(net)?;
    let d = decisions(64);
    let mut i = 0;
    let r = rate(seconds, 1, || {
        let (c, p, a) = &d[i % d.len()];
        i += 1;
        let logits = plain.logits(c, p, a)?;
        std::hint::black_box(sample_action(&logits, srng.random::<f32>()));
        Ok(())
    })?;
    push("policy_decision_plain", r);
    let mb = 256;
    let d = decisions(mb);
    let acts: Vec<u32> = (0..mb).map(|i| (i % CANDS) as u32).collect();
    let acts = Tensor::from_vec(acts, mb, &dev)?;
    let old = Tensor::randn(0f32, 1.0, (mb, CANDS), &dev)?;
    let adv = Tensor::randn(0f32, 1.0, mb, &dev)?;
    let ret = Tensor::randn(0f32, 1.0, mb, &dev)?;
    let mut popt = Adam::new(nets.vars("policy."), 3e-4, 1e-8)?;
    let r = rate(seconds, mb, || {
        let x = inputs(&d)?;
        let t = policy_terms(&net.forward(&x)?, &old, &acts, &adv, 1.0, 0.001, None)?;
        popt.step(&t.loss.backward()?, 0.5)?;
        Ok(())
    })?;
    push(&format!("policy_update_mb{mb}"), r);
    let c = preset.channels();
    let planes: Vec<f32> = (0..mb * c * height * width)
        .map(|_| (rng.random::<f32>() < 0.3) as u8 as f32)
        .collect();
    let x = Tensor::from_vec(planes, (mb, c, height, width), &dev)?;
    let mut vopt = Adam::new(nets.vars("value."), 3e-4, 1e-8)?;
    let r = rate(seconds, mb, || {
        let l = value_loss(&nets.value.forward(&x)?, &ret)?;
        vopt.step(&l.backward()?, 0.5)?;
        Ok(())
    })?;
    push(&format!("value_update_mb{mb}"), r);
    Ok(out)
}
