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
