//! `actor`: steps many simulated teams. Today it runs them locally with a
//! built-in policy and reports throughput and episode statistics (a smoke
//! test of a deployment's actor machines); `--connect` to a learner comes
//! with the gRPC service.

use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use cmappo_actor::{EnvPool, PoolConfig};
use cmappo_common::frontier::{Baseline, TeamPolicy};
use cmappo_common::{EnvConfig, MapKind, Stage};
use tracing::info;

#[derive(Debug, Parser)]
#[command(
    name = "actor",
    version,
    about = "cmappo actor: steps simulated exploration teams"
)]
struct Cli {
    /// Environments stepped by this actor.
    #[arg(long, default_value_t = 8)]
    envs: usize,
    /// Policy: coordinated, nearest or random.
    #[arg(long, default_value = "coordinated")]
    policy: String,
    /// Team sizes per episode, drawn uniformly: "3" or "1-4".
    #[arg(long, default_value = "1-4")]
    agents: String,
    /// Map kinds per episode, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "maze,office")]
    maps: Vec<String>,
    /// Team steps per environment before stopping.
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    #[arg(long, default_value_t = 20)]
    height: usize,
    #[arg(long, default_value_t = 20)]
    width: usize,
    #[arg(long, default_value_t = 4)]
    stage: u8,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn parse_range(s: &str) -> Result<(usize, usize)> {
    let (lo, hi) = match s.split_once('-') {
        Some((a, b)) => (a.trim().parse()?, b.trim().parse()?),
        None => {
            let k = s.trim().parse()?;
            (k, k)
        }
    };
    if lo == 0 || lo > hi {
        bail!("--agents {s}: expected N or LO-HI with 1 <= LO <= HI");
    }
    Ok((lo, hi))
}

fn main() -> Result<()> {
    // Before anything else: no thread may exist yet.
    cmappo_actor::init_process();
    let cli = Cli::parse();
    let baseline: Baseline = cli.policy.parse().context("--policy")?;
    let agents = parse_range(&cli.agents).with_context(|| format!("--agents {}", cli.agents))?;
    let maps = cli
        .maps
        .iter()
        .map(|m| m.parse::<MapKind>())
        .collect::<Result<Vec<_>, _>>()?;
    if cli.envs == 0 {
        bail!("--envs must be at least 1");
    }
    let cfg = PoolConfig {
        env: EnvConfig {
            height: cli.height,
            width: cli.width,
            stage: Stage::new(cli.stage)?,
            ..EnvConfig::default()
        },
        agents,
        maps,
        seed: cli.seed,
    };
    let mut pool = EnvPool::new(cfg, cli.envs)?;
    let mut policies: Vec<Box<dyn TeamPolicy>> = (0..cli.envs as u64)
        .map(|i| baseline.build(cli.seed.wrapping_add(i)))
        .collect();
    let (mut episodes, mut successes, mut amd_sum) = (0u64, 0u64, 0.0f64);
    let start = Instant::now();
    for _ in 0..cli.steps {
        pool.step(&mut policies, |f| {
            episodes += 1;
            successes += f.metrics.success as u64;
            amd_sum += f.metrics.amd;
        })?;
    }
    let secs = start.elapsed().as_secs_f64();
    info!(
        policy = baseline.name(),
        envs = cli.envs,
        agent_steps = pool.agent_steps(),
        agent_steps_per_s = format!("{:.0}", pool.agent_steps() as f64 / secs),
        episodes,
        success_rate = format!("{:.3}", successes as f64 / episodes.max(1) as f64),
        mean_amd = format!("{:.1}", amd_sum / episodes.max(1) as f64),
        "actor finished"
    );
    Ok(())
}
