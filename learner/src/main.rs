//! `learner`: evaluation (`eval`), rendering (`render`), map printing (`map`)
//! and benchmarks (`bench`).

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use cmappo_common::frontier::Baseline;
use cmappo_common::{EnvConfig, MapKind, Scenario, Stage};
use cmappo_learner::eval::{EvalSpec, baseline_factory, evaluate};
use cmappo_learner::{bench, render, report};
use indicatif::{ProgressBar, ProgressStyle};
use tracing::info;

#[derive(Debug, Parser)]
#[command(
    name = "learner",
    version,
    about = "cmappo learner: multi-agent exploration with CMAPPO"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Evaluate a policy on maze and office maps for several team sizes (Table I).
    Eval(EvalArgs),
    /// Render one episode as an animated GIF plus a PNG of its last frame.
    Render(RenderArgs),
    /// Print a generated map in ASCII.
    Map(MapArgs),
    /// Benchmarks of the hot paths.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

/// World settings shared by the commands.
#[derive(Debug, Args, Clone)]
struct WorldArgs {
    /// Grid height in cells (6 to 64).
    #[arg(long, default_value_t = 20)]
    height: usize,
    /// Grid width in cells (6 to 64).
    #[arg(long, default_value_t = 20)]
    width: usize,
    /// Curriculum stage 1 to 4 (4: the whole map).
    #[arg(long, default_value_t = 4)]
    stage: u8,
    /// Chebyshev scan range of every agent.
    #[arg(long, default_value_t = 1)]
    scan_range: usize,
    /// Team steps before an episode is truncated.
    #[arg(long, default_value_t = 1000)]
    max_steps: u32,
}

impl WorldArgs {
    fn config(&self, kind: MapKind, agents: usize) -> Result<EnvConfig> {
        let cfg = EnvConfig {
            height: self.height,
            width: self.width,
            map_kind: kind,
            agents,
            scan_range: self.scan_range,
            max_steps: self.max_steps,
            stage: Stage::new(self.stage)?,
            ..EnvConfig::default()
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

#[derive(Debug, Args)]
struct EvalArgs {
    /// coordinated, nearest or random.
    #[arg(long, default_value = "coordinated")]
    policy: String,
    /// Map kinds, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "maze,office")]
    maps: Vec<String>,
    /// Team sizes, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
    agents: Vec<usize>,
    /// Episodes per (map kind, team size) cell.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Episode j of every cell uses seed SEED + j.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Directory for summary.{md,csv,json} and episodes.jsonl.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[command(flatten)]
    world: WorldArgs,
}

#[derive(Debug, Args)]
struct RenderArgs {
    /// coordinated, nearest or random.
    #[arg(long, default_value = "coordinated")]
    policy: String,
    #[arg(long, default_value = "maze")]
    map: String,
    #[arg(long, default_value_t = 3)]
    agents: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The GIF to write.
    #[arg(long, default_value = "episode.gif")]
    out: PathBuf,
    /// The PNG of the last frame (default: the GIF's path with .png).
    #[arg(long)]
    png: Option<PathBuf>,
    /// Pixels per cell.
    #[arg(long, default_value_t = 16)]
    cell: usize,
    /// Keep every N-th step as a frame.
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// Frame delay in hundredths of a second.
    #[arg(long, default_value_t = 8)]
    delay: u16,
    #[command(flatten)]
    world: WorldArgs,
}

#[derive(Debug, Args)]
struct MapArgs {
    #[arg(long, default_value = "maze")]
    kind: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 4)]
    agents: usize,
    #[command(flatten)]
    world: WorldArgs,
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Simulator agent-steps/s on one thread: 20x20 maze, 4 agents, random actions.
    Env {
        /// Seconds per measurement.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        #[arg(long, default_value = "maze")]
        map: String,
        #[arg(long, default_value_t = 4)]
        agents: usize,
        /// Print JSON lines instead of text.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        world: WorldArgs,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Eval(a) => eval(a),
        Command::Render(a) => render_cmd(a),
        Command::Map(a) => map(a),
        Command::Bench { what } => match what {
            BenchCommand::Env {
                seconds,
                map,
                agents,
                json,
                world,
            } => bench_env(seconds, &map, agents, json, &world),
        },
    }
}

fn parse_maps(maps: &[String]) -> Result<Vec<MapKind>> {
    maps.iter()
        .filter(|m| !m.trim().is_empty())
        .map(|m| m.parse::<MapKind>().map_err(Into::into))
        .collect()
}

fn parse_policy(name: &str) -> Result<Baseline> {
    name.parse::<Baseline>()
        .with_context(|| format!("--policy {name}"))
}

fn eval(a: EvalArgs) -> Result<()> {
    let baseline = parse_policy(&a.policy)?;
    let maps = parse_maps(&a.maps)?;
    if let Some(&bad) = a.agents.iter().find(|&&k| k == 0) {
        bail!("--agents: a team needs at least one agent (got {bad})");
    }
    let env = a
        .world
        .config(MapKind::Maze, a.agents.first().copied().unwrap_or(1))?;
    let spec = EvalSpec {
        policy: baseline.name().to_string(),
        maps,
        agents: a.agents.clone(),
        episodes: a.episodes,
        seed: a.seed,
        env,
    };
    spec.validate()?;
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let total = spec.maps.len() * spec.agents.len() * spec.episodes;
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} eval {msg} [{bar:30}] {pos}/{len} episodes ({eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_message(spec.policy.clone());
    let start = Instant::now();
    let factory = baseline_factory(baseline);
    let report = evaluate(&spec, &factory, threads, &|| bar.inc(1))?;
    bar.finish_and_clear();
    info!(
        episodes = report.episodes.len(),
        threads,
        seconds = format!("{:.2}", start.elapsed().as_secs_f64()),
        "evaluation done"
    );
    let md = report::markdown(&report);
    print!("{md}");
    if let Some(dir) = &a.out {
        write_eval_outputs(dir, &report, &md)?;
        info!(dir = %dir.display(), "wrote summary.md, summary.csv, summary.json and episodes.jsonl");
    }
    Ok(())
}

fn write_eval_outputs(
    dir: &Path,
    report: &cmappo_learner::eval::EvalReport,
    md: &str,
) -> Result<()> {
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let write = |name: &str, text: &str| -> Result<()> {
        let p = dir.join(name);
        fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
    };
    write("summary.md", md)?;
    write("summary.csv", &report::csv(report))?;
    write("summary.json", &serde_json::to_string_pretty(report)?)?;
    let p = dir.join("episodes.jsonl");
    let f = fs::File::create(&p).with_context(|| format!("writing {}", p.display()))?;
    let mut w = BufWriter::new(f);
    for e in &report.episodes {
        serde_json::to_writer(&mut w, e)?;
        w.write_all(b"\n")?;
    }
    w.flush()
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(())
}

fn render_cmd(a: RenderArgs) -> Result<()> {
    let baseline = parse_policy(&a.policy)?;
    let kind: MapKind = a.map.parse()?;
    if a.cell == 0 || a.cell > 64 {
        bail!("--cell must be 1 to 64 pixels");
    }
    let cfg = a.world.config(kind, a.agents)?;
    let mut policy = baseline.build(a.seed);
    let label = format!("{} {}", baseline.name(), kind);
    let r = render::play(&cfg, a.seed, policy.as_mut(), &label, a.cell, a.every)?;
    let gif = fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    render::write_gif(BufWriter::new(gif), &r, a.delay)?;
    let png_path = a.png.clone().unwrap_or_else(|| a.out.with_extension("png"));
    let png =
        fs::File::create(&png_path).with_context(|| format!("creating {}", png_path.display()))?;
    let last = r.frames.last().context("no frames were drawn")?;
    render::write_png(BufWriter::new(png), last, r.width, r.height)?;
    info!(
        gif = %a.out.display(),
        png = %png_path.display(),
        frames = r.frames.len(),
        steps = r.env.steps(),
        success = r.env.is_terminated(),
        coverage = format!("{:.3}", r.env.coverage()),
        "rendered"
    );
    Ok(())
}

fn map(a: MapArgs) -> Result<()> {
    let kind: MapKind = a.kind.parse()?;
    let cfg = a.world.config(kind, a.agents)?;
    let s = Scenario::generate(&cfg, a.seed)?;
    print!("{}", s.grid.to_ascii(&s.starts));
    if let Some(r) = &s.region {
        println!();
        for line in r.to_ascii_lines(cfg.width) {
            println!("{line}");
        }
    }
    Ok(())
}

fn bench_env(seconds: f64, map: &str, agents: usize, json: bool, world: &WorldArgs) -> Result<()> {
    let cfg = world.config(map.parse()?, agents)?;
    if !(seconds > 0.0 && seconds.is_finite()) {
        bail!("--seconds must be a positive number");
    }
    for encode in [false, true] {
        let r = bench::env_throughput(&cfg, seconds, encode)?;
        if json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!(
                "env_{}: {:.0} agent-steps/s ({}x{} {}, {} agents, one thread, {} team steps, {} episodes, {:.1} s)",
                r.name.replace('+', "_"),
                r.agent_steps_per_s,
                cfg.height,
                cfg.width,
                cfg.map_kind,
                agents,
                r.team_steps,
                r.episodes,
                r.seconds
            );
        }
    }
    Ok(())
}
