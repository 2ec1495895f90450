//! `actor`: steps many simulated teams. With `--connect URL` it joins a
//! learner, plays the learner's policy and streams the experience back
//! (the training deployment). Without it, it runs a built-in baseline
//! locally and reports throughput and episode statistics (a smoke test of
//! an actor machine).

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use cmappo_actor::client::{self, ClientOptions};
use cmappo_actor::{EnvPool, PoolConfig};
use cmappo_common::frontier::Baseline;
use cmappo_common::policy::TeamPolicy;
use cmappo_common::{EnvConfig, MapKind, Stage};
use tracing::info;

#[derive(Debug, Parser)]
#[command(
    name = "actor",
    version,
    about = "cmappo actor: steps simulated exploration teams"
)]
struct Cli {
    /// The learner to feed: http://HOST:PORT or https://HOST:PORT. Its run
    /// configuration and policy replace --policy, --agents, --maps, --steps,
    /// --height, --width and --stage.
    #[arg(long)]
    connect: Option<String>,
    /// Bearer token the learner expects.
    #[arg(long, env = "CMAPPO_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM file of the CA that signed the learner's certificate (https).
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Name the learner's certificate must carry (default: the URL's host).
    #[arg(long)]
    tls_domain: Option<String>,
    /// Identity at the learner (default: HOSTNAME-PID-RANDOM, new per process).
    #[arg(long)]
    actor_id: Option<String>,
    /// Exit with an error after this many seconds without a connection
    /// (default: keep retrying).
    #[arg(long)]
    give_up_after: Option<f64>,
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
    if cli.envs == 0 {
        bail!("--envs must be at least 1");
    }
    if let Some(url) = &cli.connect {
        return connect(&cli, url);
    }
    let baseline: Baseline = cli.policy.parse().context("--policy")?;
    let agents = parse_range(&cli.agents).with_context(|| format!("--agents {}", cli.agents))?;
    let maps = cli
        .maps
        .iter()
        .map(|m| m.parse::<MapKind>())
        .collect::<Result<Vec<_>, _>>()?;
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

/// `--connect`: feed a learner until SIGINT / SIGTERM.
fn connect(cli: &Cli, url: &str) -> Result<()> {
    let mut opts = ClientOptions::new(url, cli.envs);
    opts.token = cli.token.clone().filter(|t| !t.is_empty());
    if let Some(p) = &cli.tls_ca {
        opts.tls_ca = Some(std::fs::read(p).with_context(|| format!("--tls-ca {}", p.display()))?);
    }
    opts.tls_domain = cli.tls_domain.clone();
    if let Some(id) = &cli.actor_id {
        opts.actor_id = id.clone();
    }
    if let Some(s) = cli.give_up_after {
        if !(s.is_finite() && s > 0.0) {
            bail!("--give-up-after {s}: expected a positive number of seconds");
        }
        opts.give_up_after = Some(Duration::from_secs_f64(s));
    }
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    ctrlc::set_handler(move || {
        let _ = stop_tx.send(true);
    })
    .context("installing the SIGINT / SIGTERM handler")?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    info!(learner = url, actor = %opts.actor_id, envs = cli.envs, "actor starting");
    let report = rt.block_on(client::run(opts, stop_rx))?;
    info!(
        segments_sent = report.segments_sent,
        segments_acked = report.segments_acked,
        resent = report.resent,
        rejected = report.rejected,
        connections = report.connections,
        versions = report.versions,
        last_version = report.last_version,
        agent_steps = report.agent_steps,
        bytes_per_agent_step = format!(
            "{:.1}",
            report.bytes_sent as f64 / report.agent_steps.max(1) as f64
        ),
        "actor finished"
    );
    Ok(())
}
