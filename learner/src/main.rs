//! `learner`: training (`train`: learner and actors in one command, over
//! loopback gRPC), the service alone (`serve`, for remote actors),
//! evaluation (`eval`), training curves (`plot`), rendering (`render`), map
//! printing (`map`) and benchmarks (`bench`).

#![forbid(unsafe_code)]

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use cmappo_common::frontier::PlannerParams;
use cmappo_common::planning::TieBreak;
use cmappo_common::policy::TeamPolicy;
use cmappo_common::preset::ModelPreset;
use cmappo_common::{EnvConfig, MapKind, Scenario, Stage};
use cmappo_learner::config::TrainConfig;
use cmappo_learner::eval::{EvalSpec, Split, evaluate};
use cmappo_learner::policy::{ActionMode, PolicySource};
use cmappo_learner::service::server::ServeOptions;
use cmappo_learner::train::run::{ServiceOptions, TrainOptions, train};
use cmappo_learner::{bench, plot, render, report};
use indicatif::{ProgressBar, ProgressStyle};
use tracing::{info, warn};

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
    /// Train a shared policy: the learner and N actors in one command,
    /// connected over loopback gRPC.
    Train(TrainArgs),
    /// Run the learner as a service: train on whatever actors
    /// (`actor --connect`) send, until SIGINT / SIGTERM.
    Serve(ServeArgs),
    /// Ask a learner's gRPC health service; exit 0 when it is SERVING
    /// (a container health check).
    Health(HealthArgs),
    /// Write PNG training curves of a run directory, or of several runs on
    /// shared axes with --compare.
    Plot {
        #[arg(long)]
        run_dir: PathBuf,
        /// More run directories drawn beside --run-dir (an ablation); each
        /// series is labelled by its directory name.
        #[arg(long, value_delimiter = ',')]
        compare: Vec<PathBuf>,
        /// Output PNG (default: RUN_DIR/curves.png, or RUN_DIR/compare.png).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Evaluate a policy on maze and office maps for several team sizes (Table I).
    Eval(EvalArgs),
    /// Write the policy of a checkpoint (or a run directory's newest) as a
    /// small model directory that `eval` and `render` load (as in models/).
    Export {
        /// A checkpoint directory or a run directory.
        #[arg(long)]
        policy: PathBuf,
        /// The model directory to write (replaced if it exists).
        #[arg(long)]
        out: PathBuf,
    },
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

/// What to train, shared by `train` and `serve`.
#[derive(Debug, Args)]
struct RunArgs {
    /// default (grid network, 20x20, curriculum), paper (the paper's network
    /// and hyperparameters), smoke (tiny, a minute), table1 (the README's
    /// Table I run) or its ablations table1-no-curriculum, table1-no-icm,
    /// table1-no-ci (neither); the recipes before it: table1-voronoi (no
    /// progress loss), table1-frontier (the ego-frontier network),
    /// table1-ego (the paper's five input channels and rewards).
    #[arg(long, default_value = "default")]
    preset: String,
    /// A JSON training config (every field optional; see README); replaces --preset.
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long, default_value = "runs/train")]
    run_dir: PathBuf,
    /// Continue from the latest checkpoint in --run-dir.
    #[arg(long)]
    resume: bool,
    /// Override the config's trained-sample budget (0: no limit).
    #[arg(long)]
    max_samples: Option<u64>,
    /// Override the config's seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Override the model preset (grid, ego, ego-frontier, ego-voronoi or paper).
    #[arg(long)]
    model: Option<String>,
    /// Override the config's checkpoint period (updates).
    #[arg(long)]
    checkpoint_every: Option<u64>,
    /// Threads each convolution and fully connected layer of the learner
    /// may split its work over. 1 (the default) suits a small machine: the
    /// policy phase already runs beside the value and ICM phases, and the
    /// actors of `train` share the cores. Raise it for `serve` on a machine
    /// with cores to spare.
    #[arg(long, env = "CMAPPO_OP_THREADS", default_value_t = 1)]
    op_threads: usize,
}

/// The gRPC service, shared by `train` and `serve`.
#[derive(Debug, Args)]
struct NetArgs {
    /// Shared bearer token every actor must send (or CMAPPO_TOKEN).
    #[arg(long, env = "CMAPPO_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM certificate chain: serve TLS (with --tls-key).
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Serve Prometheus text metrics on http://ADDR/metrics.
    #[arg(long)]
    metrics: Option<std::net::SocketAddr>,
    /// Segments waiting for the training thread at most (backpressure
    /// reaches the actors beyond it).
    #[arg(long, default_value_t = 8)]
    queue: usize,
    /// Largest trajectory message accepted, bytes.
    #[arg(long, default_value_t = cmappo_proto::DEFAULT_MAX_CHUNK_BYTES)]
    max_message_bytes: usize,
}

#[derive(Debug, Args)]
struct TrainArgs {
    #[command(flatten)]
    run: RunArgs,
    /// Actor clients started in this command (each steps the config's
    /// envs_per_actor environments on its own thread).
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Where the learner listens; remote actors may join too
    /// (default: a free port on 127.0.0.1).
    #[arg(long, default_value = "127.0.0.1:0")]
    listen: std::net::SocketAddr,
    /// Deterministic mode: one actor core and the learner alternate on one
    /// thread (same seed, same run), without the service.
    #[arg(long)]
    sync: bool,
    #[command(flatten)]
    net: NetArgs,
}

#[derive(Debug, Args)]
struct ServeArgs {
    #[command(flatten)]
    run: RunArgs,
    /// Address to listen on; anything but loopback should have a --token.
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: std::net::SocketAddr,
    /// Actor clients started in this process as well (default none).
    #[arg(long, default_value_t = 0)]
    actors: usize,
    #[command(flatten)]
    net: NetArgs,
}

#[derive(Debug, Args)]
struct HealthArgs {
    /// The learner: http://HOST:PORT or https://HOST:PORT.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    connect: String,
    /// Service name to check ("" for the whole server).
    #[arg(long, default_value = cmappo_proto::SERVICE_NAME)]
    service: String,
    /// PEM of the CA that signed the learner's certificate (https).
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Name the certificate must carry (default: the URL's host).
    #[arg(long)]
    tls_domain: Option<String>,
    /// Seconds before giving up.
    #[arg(long, default_value_t = 3.0)]
    timeout: f64,
}

/// Planner parameters: each overrides the default of the planners that
/// have it (docs/planners.md lists them); learned policies ignore them.
#[derive(Debug, Args)]
struct PlannerArgs {
    /// Path-cost weight: coordinated's beta of eq. 9 (default 0.05), or
    /// utility's weight of one step against one cell of gain (default 2).
    #[arg(long)]
    planner_beta: Option<f64>,
    /// Range (Chebyshev cells): coordinated's utility discount around an
    /// assigned target (default 2), or utility's claim range (default 3).
    #[arg(long)]
    planner_range: Option<usize>,
    /// assignment: the largest frontier cluster, in cells (default 8).
    #[arg(long)]
    planner_cluster: Option<usize>,
    /// How every frontier planner picks among equally short moves: order
    /// (the first shortest path; nearest and coordinated) or gain (the move
    /// whose scan reveals the most; the -gain variants, minpos, utility,
    /// assignment).
    #[arg(long)]
    planner_tie_break: Option<TieBreak>,
}

impl PlannerArgs {
    fn params(&self) -> Result<PlannerParams> {
        if let Some(b) = self.planner_beta
            && !(b.is_finite() && b >= 0.0)
        {
            bail!("--planner-beta must be a finite number >= 0, got {b}");
        }
        if self.planner_cluster == Some(0) {
            bail!("--planner-cluster must be at least 1 cell");
        }
        if let Some(r) = self.planner_range
            && r > cmappo_common::grid::MAX_SIDE
        {
            bail!(
                "--planner-range {r}: at most {} cells (the largest grid side)",
                cmappo_common::grid::MAX_SIDE
            );
        }
        Ok(PlannerParams {
            beta: self.planner_beta,
            range: self.planner_range,
            cluster: self.planner_cluster,
            tie_break: self.planner_tie_break,
        })
    }
}

#[derive(Debug, Args)]
struct EvalArgs {
    /// A built-in policy (coordinated, coordinated-gain, nearest,
    /// nearest-gain, minpos, utility, assignment, random, oracle) or a
    /// checkpoint / run directory.
    #[arg(long, default_value = "coordinated")]
    policy: String,
    /// Action selection of a learned policy.
    #[arg(long, value_enum, default_value_t = ActionMode::Sample)]
    action: ActionMode,
    /// Sample a learned policy from softmax(logits / T): below 1 sharper.
    /// A diagnostic of how much the policy's randomness costs; the README's
    /// tables use 1.
    #[arg(long, default_value_t = 1.0)]
    temperature: f32,
    /// Map kinds, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "maze,office")]
    maps: Vec<String>,
    /// Team sizes, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
    agents: Vec<usize>,
    /// Episodes per (map kind, team size) cell.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Episode j of every cell uses seed SEED + j (default 0; with --split,
    /// the split's first seed).
    #[arg(long, conflicts_with = "split")]
    seed: Option<u64>,
    /// A named seed range: dev (seeds 1,000,000,000 + j: where planner
    /// defaults and recipes are chosen) or test (2,000,000,000 + j: where
    /// nothing is chosen; the README's Table I).
    #[arg(long, value_enum)]
    split: Option<Split>,
    /// Directory for summary.{md,csv,json} and episodes.jsonl (with
    /// --compare also table1.md, compare.csv, compare.json, and each
    /// compared policy's files in a subdirectory named after it).
    #[arg(long)]
    out: Option<PathBuf>,
    /// More policies evaluated on the same seeds, comma separated (e.g.
    /// nearest,minpos,oracle): prints one table with a column per policy
    /// and the paper's Table I beside it, then every policy against the
    /// reference, paired by seed.
    #[arg(long, value_delimiter = ',')]
    compare: Vec<String>,
    /// The policy the others are paired against (default: --policy).
    #[arg(long)]
    reference: Option<String>,
    #[command(flatten)]
    planner: PlannerArgs,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[command(flatten)]
    world: WorldArgs,
}

#[derive(Debug, Args)]
struct RenderArgs {
    /// A built-in policy (as for eval) or a checkpoint / run directory.
    #[arg(long, default_value = "coordinated")]
    policy: String,
    /// Action selection of a learned policy.
    #[arg(long, value_enum, default_value_t = ActionMode::Sample)]
    action: ActionMode,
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
    /// A second policy played on the same map and seed, drawn to the right
    /// (e.g. --policy models/table1 --beside coordinated).
    #[arg(long)]
    beside: Option<String>,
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
    planner: PlannerArgs,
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
    /// Network samples/s: inference (batch 1, 64), policy and value updates (minibatch 256).
    Nets {
        /// grid, paper, or both.
        #[arg(long, default_value = "both")]
        preset: String,
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        #[arg(long, default_value_t = 20)]
        height: usize,
        #[arg(long, default_value_t = 20)]
        width: usize,
        #[arg(long)]
        json: bool,
        /// A Python with torch: also run the PyTorch peers on this machine
        /// and print ours, theirs and the ratio.
        #[arg(long)]
        torch: Option<PathBuf>,
        /// Threads each of our convolutions and fully connected layers may
        /// split its work over (work too small to share stays on one).
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Threads for the PyTorch peers (default: --threads, the same
        /// threads on both sides).
        #[arg(long)]
        torch_threads: Option<usize>,
        /// The `grid` preset's peer.
        #[arg(long, default_value = "bench/torch_grid_net.py")]
        grid_peer: PathBuf,
        /// The `paper` preset's peer (shared/peers/torch_paper_net.py).
        #[arg(long, default_value = "../shared/peers/torch_paper_net.py")]
        paper_peer: PathBuf,
    },
}

fn main() -> Result<()> {
    // Before anything else: no thread may exist yet.
    cmappo_actor::init_process();
    match Cli::parse().command {
        Command::Train(a) => train_cmd(a),
        Command::Serve(a) => serve_cmd(a),
        Command::Health(a) => health_cmd(a),
        Command::Plot {
            run_dir,
            compare,
            out,
        } => plot_cmd(&run_dir, &compare, out),
        Command::Eval(a) => eval(a),
        Command::Export { policy, out } => {
            let dir = cmappo_learner::checkpoint::export(&policy, &out)?;
            info!(from = %policy.display(), to = %dir.display(), "exported the policy");
            Ok(())
        }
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
            BenchCommand::Nets {
                preset,
                seconds,
                height,
                width,
                json,
                torch,
                threads,
                torch_threads,
                grid_peer,
                paper_peer,
            } => {
                if threads == 0 {
                    bail!("--threads must be at least 1");
                }
                cmappo_nn::ops::par::set_op_threads(threads);
                let peer = torch.map(|python| Peer {
                    python,
                    threads: torch_threads.unwrap_or(threads),
                    grid: grid_peer,
                    paper: paper_peer,
                });
                bench_nets(&preset, seconds, height, width, json, peer.as_ref())
            }
        },
    }
}

fn parse_maps(maps: &[String]) -> Result<Vec<MapKind>> {
    maps.iter()
        .filter(|m| !m.trim().is_empty())
        .map(|m| m.parse::<MapKind>().map_err(Into::into))
        .collect()
}

fn eval(a: EvalArgs) -> Result<()> {
    let maps = parse_maps(&a.maps)?;
    if let Some(&bad) = a.agents.iter().find(|&&k| k == 0) {
        bail!("--agents: a team needs at least one agent (got {bad})");
    }
    let env = a
        .world
        .config(MapKind::Maze, a.agents.first().copied().unwrap_or(1))?;
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    // Open every policy first, so that a bad name fails before any work.
    if !(a.temperature > 0.0 && a.temperature.is_finite()) {
        bail!(
            "--temperature must be a positive number, got {}",
            a.temperature
        );
    }
    let params = a.planner.params()?;
    let open = |name: &str| {
        PolicySource::open(name, a.action, a.world.height, a.world.width)
            .map(|s| s.with_temperature(a.temperature).with_params(params))
    };
    if a.reference.is_some() && a.compare.is_empty() {
        bail!("--reference needs --compare: there is nothing to pair with");
    }
    let all_names: Vec<&String> = std::iter::once(&a.policy).chain(&a.compare).collect();
    let reference = match &a.reference {
        None => 0,
        Some(r) => all_names.iter().position(|n| *n == r).with_context(|| {
            format!(
                "--reference {r}: not among the evaluated policies ({})",
                all_names
                    .iter()
                    .map(|n| n.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })?,
    };
    let mut sources = vec![open(&a.policy)?];
    for name in &a.compare {
        sources.push(open(name)?);
    }
    let labels: Vec<String> = all_names.iter().map(|n| policy_label(n)).collect();
    if let Some((i, l)) = labels
        .iter()
        .enumerate()
        .find(|(i, l)| labels[..*i].contains(l))
    {
        bail!(
            "--compare: {} and {} would both be labelled {l} (and share its output directory); list each policy once",
            all_names[labels.iter().position(|x| x == l).unwrap_or(0)],
            all_names[i]
        );
    }
    warn_unread_params(&params, &sources);
    let seed = match a.split {
        Some(sp) => sp.base(),
        None => a.seed.unwrap_or(0),
    };
    let mut reports = Vec::new();
    for source in &sources {
        let spec = EvalSpec {
            policy: source.name(),
            kind: source.kind(),
            split: a.split,
            maps: maps.clone(),
            agents: a.agents.clone(),
            episodes: a.episodes,
            seed,
            env: env.clone(),
        };
        spec.validate()?;
        reports.push(eval_one(source, spec, threads)?);
    }
    for r in &reports {
        eprintln!(
            "time per episode: {:.2} ms ({}, one worker thread)",
            1e3 * r.seconds_per_episode,
            r.spec.policy
        );
    }
    let (first, rest) = reports.split_first().context("no policy evaluated")?;
    let md = report::markdown(first);
    if rest.is_empty() {
        print!("{md}");
    } else {
        let names = labels;
        let table = report::comparison_markdown(&reports, &names, reference);
        print!("{table}");
        if let Some(dir) = &a.out {
            fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let cmp = report::compare(&reports, &names, reference);
            for (file, text) in [
                ("table1.md", table.clone()),
                ("compare.csv", report::comparison_csv(&cmp)),
                ("compare.json", serde_json::to_string_pretty(&cmp)?),
            ] {
                let p = dir.join(file);
                fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
            }
            for (r, n) in rest.iter().zip(&names[1..]) {
                write_eval_outputs(&dir.join(n), r, &report::markdown(r))?;
            }
        }
    }
    if let Some(dir) = &a.out {
        write_eval_outputs(dir, first, &md)?;
        info!(dir = %dir.display(), "wrote summary.md, summary.csv, summary.json and episodes.jsonl{}",
              if rest.is_empty() { "" } else { ", table1.md, compare.csv, compare.json and one such set per --compare policy" });
    }
    Ok(())
}

/// Warns about a `--planner-*` parameter that no evaluated policy reads.
fn warn_unread_params(params: &PlannerParams, sources: &[PolicySource]) {
    let reads: Vec<(bool, bool, bool, bool)> = sources
        .iter()
        .filter_map(|s| match s {
            PolicySource::Baseline(b, _) => Some(b.reads()),
            PolicySource::Learned { .. } => None,
        })
        .collect();
    for (set, read, flag) in [
        (
            params.beta.is_some(),
            reads.iter().any(|r| r.0),
            "--planner-beta",
        ),
        (
            params.range.is_some(),
            reads.iter().any(|r| r.1),
            "--planner-range",
        ),
        (
            params.cluster.is_some(),
            reads.iter().any(|r| r.2),
            "--planner-cluster",
        ),
        (
            params.tie_break.is_some(),
            reads.iter().any(|r| r.3),
            "--planner-tie-break",
        ),
    ] {
        if set && !read {
            warn!("{flag} is set but no evaluated policy reads it");
        }
    }
}

/// A short name for a policy argument: a baseline's name, or a path's last
/// component (what labels a column and names its output directory).
fn policy_label(name: &str) -> String {
    let p = Path::new(name);
    let base = p
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| name.to_string());
    base.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn eval_one(
    source: &PolicySource,
    spec: EvalSpec,
    threads: usize,
) -> Result<cmappo_learner::eval::EvalReport> {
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
    let factory = |seed: u64| -> Box<dyn TeamPolicy> { source.build(seed) };
    let report = evaluate(&spec, &factory, threads, &|| bar.inc(1))?;
    bar.finish_and_clear();
    info!(
        policy = %spec.policy,
        kind = %spec.kind,
        episodes = report.episodes.len(),
        threads,
        seconds = format!("{:.2}", start.elapsed().as_secs_f64()),
        ms_per_episode = format!("{:.2}", 1e3 * report.seconds_per_episode),
        "evaluation done"
    );
    Ok(report)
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
    let kind: MapKind = a.map.parse()?;
    if a.cell == 0 || a.cell > 64 {
        bail!("--cell must be 1 to 64 pixels");
    }
    let cfg = a.world.config(kind, a.agents)?;
    let params = a.planner.params()?;
    let play = |name: &str| -> Result<render::Rendered> {
        let source =
            PolicySource::open(name, a.action, a.world.height, a.world.width)?.with_params(params);
        let mut policy = source.build(a.seed);
        let label = match &source {
            PolicySource::Baseline(b, _) => format!("{} {}", b.name(), kind),
            PolicySource::Learned { version, .. } => format!("cmappo v{version} {kind}"),
        };
        let r = render::play(&cfg, a.seed, policy.as_mut(), &label, a.cell, a.every)?;
        info!(
            policy = name,
            steps = r.env.steps(),
            success = r.env.is_terminated(),
            coverage = format!("{:.3}", r.env.coverage()),
            "played"
        );
        Ok(r)
    };
    let r = play(&a.policy)?;
    let other = a.beside.as_deref().map(play).transpose()?;
    let (frames, width, height) = match &other {
        Some(o) => render::beside(&r, o, a.cell),
        None => (r.frames.clone(), r.width, r.height),
    };
    let gif = fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    render::write_gif(BufWriter::new(gif), &frames, width, height, a.delay)?;
    let png_path = a.png.clone().unwrap_or_else(|| a.out.with_extension("png"));
    let png =
        fs::File::create(&png_path).with_context(|| format!("creating {}", png_path.display()))?;
    let last = frames.last().context("no frames were drawn")?;
    render::write_png(BufWriter::new(png), last, width, height)?;
    info!(
        gif = %a.out.display(),
        png = %png_path.display(),
        frames = frames.len(),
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

fn load_config(a: &RunArgs, unlimited: bool) -> Result<TrainConfig> {
    if a.op_threads == 0 {
        bail!("--op-threads must be at least 1");
    }
    cmappo_nn::ops::par::set_op_threads(a.op_threads);
    let mut cfg = match &a.config {
        Some(path) => {
            let text =
                fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            TrainConfig::from_json(&path.display().to_string(), &text)?
        }
        None => TrainConfig::preset(&a.preset)?,
    };
    if unlimited {
        cfg.max_samples = 0;
    }
    if let Some(m) = a.max_samples {
        cfg.max_samples = m;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(m) = &a.model {
        cfg.model = m.parse::<ModelPreset>()?;
    }
    if let Some(c) = a.checkpoint_every {
        cfg.checkpoint_every = c;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn service_options(net: &NetArgs, listen: std::net::SocketAddr) -> Result<ServiceOptions> {
    let read = |p: &Path| fs::read(p).with_context(|| format!("reading {}", p.display()));
    let tls = match (&net.tls_cert, &net.tls_key) {
        (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
        _ => None,
    };
    if net.queue == 0 {
        bail!("--queue must be at least 1");
    }
    if net.max_message_bytes < 1024 {
        bail!("--max-message-bytes must be at least 1024");
    }
    let token = net.token.clone().filter(|t| !t.is_empty());
    if let Some(t) = &token
        && !t.bytes().all(|b| b.is_ascii_graphic())
    {
        bail!("--token: only printable ASCII without spaces can travel in a gRPC header");
    }
    Ok(ServiceOptions {
        serve: ServeOptions {
            listen,
            tls,
            metrics: net.metrics,
        },
        token,
        queue: net.queue,
        max_chunk_bytes: net.max_message_bytes,
    })
}

/// Ctrl-C or SIGTERM: finish the current update, checkpoint, exit 0.
fn stop_flag() -> std::sync::Arc<std::sync::atomic::AtomicBool> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    if let Err(e) =
        ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::Relaxed))
    {
        tracing::warn!(error = %e, "no signal handler: an interrupt will lose the updates since the last checkpoint");
    }
    stop
}

fn health_cmd(a: HealthArgs) -> Result<()> {
    use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
    use tonic_health::pb::HealthCheckRequest;
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    if !(a.timeout.is_finite() && a.timeout > 0.0) {
        bail!(
            "--timeout {}: expected a positive number of seconds",
            a.timeout
        );
    }
    let limit = std::time::Duration::from_secs_f64(a.timeout);
    let mut ep = Endpoint::from_shared(a.connect.clone())
        .with_context(|| format!("--connect {}", a.connect))?
        .connect_timeout(limit)
        .timeout(limit);
    if a.connect.starts_with("https://") {
        let mut tls = ClientTlsConfig::new();
        if let Some(p) = &a.tls_ca {
            let pem = fs::read(p).with_context(|| format!("--tls-ca {}", p.display()))?;
            tls = tls.ca_certificate(Certificate::from_pem(pem));
        }
        if let Some(d) = &a.tls_domain {
            tls = tls.domain_name(d.clone());
        }
        ep = ep.tls_config(tls)?;
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let status = rt.block_on(async {
        let channel = ep.connect().await?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest {
                service: a.service.clone(),
            })
            .await?;
        anyhow::Ok(reply.into_inner().status())
    });
    let status = status.with_context(|| format!("health check of {}", a.connect))?;
    println!("{}", status.as_str_name());
    if status != ServingStatus::Serving {
        bail!(
            "{} reports {} for {:?}",
            a.connect,
            status.as_str_name(),
            a.service
        );
    }
    Ok(())
}

fn serve_cmd(a: ServeArgs) -> Result<()> {
    let cfg = load_config(&a.run, true)?;
    let service = service_options(&a.net, a.listen)?;
    if !a.listen.ip().is_loopback() && service.token.is_none() {
        tracing::warn!(listen = %a.listen, "listening beyond loopback without --token: anyone who can reach this port can feed the learner");
    }
    let opts = TrainOptions {
        run_dir: a.run.run_dir.clone(),
        actors: a.actors,
        resume: a.run.resume,
        sync: false,
        stop: Some(stop_flag()),
        service,
    };
    let summary = train(cfg, &opts, &|p| {
        tracing::debug!(
            samples = p.samples,
            updates = p.updates,
            stage = p.stage,
            "update"
        );
    })?;
    finish_run(&a.run.run_dir, &summary)
}

fn train_cmd(a: TrainArgs) -> Result<()> {
    let cfg = load_config(&a.run, false)?;
    if a.actors == 0 && a.listen.port() == 0 {
        bail!("--actors must be at least 1 (or give --listen HOST:PORT for remote actors)");
    }
    let bar = ProgressBar::new(cfg.max_samples);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} train [{bar:30}] {pos}/{len} samples ({per_sec}, {eta}) {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let opts = TrainOptions {
        run_dir: a.run.run_dir.clone(),
        actors: a.actors,
        resume: a.run.resume,
        sync: a.sync,
        stop: Some(stop_flag()),
        service: service_options(&a.net, a.listen)?,
    };
    let summary = train(cfg, &opts, &|p| {
        bar.set_position(p.samples);
        bar.set_message(format!(
            "updates {} stage {} AMD {:.1} success {:.0}%",
            p.updates,
            p.stage,
            p.amd,
            100.0 * p.success_rate
        ));
    })?;
    bar.finish_and_clear();
    finish_run(&a.run.run_dir, &summary)
}

fn finish_run(run_dir: &Path, summary: &cmappo_learner::train::run::TrainSummary) -> Result<()> {
    let png = run_dir.join("curves.png");
    match plot::training_panels(run_dir) {
        Ok(panels) => {
            let f =
                fs::File::create(&png).with_context(|| format!("creating {}", png.display()))?;
            plot::write_figure(BufWriter::new(f), &panels, 2)?;
        }
        Err(e) => tracing::warn!(error = %e, "no training curves written"),
    }
    info!(
        run_dir = %summary.run_dir.display(),
        seconds = format!("{:.0}", summary.seconds),
        samples = summary.samples_trained,
        updates = summary.updates,
        stage = summary.stage,
        amd = format!("{:.1}", summary.last_amd),
        success = format!("{:.2}", summary.last_success_rate),
        samples_per_s = format!("{:.0}", summary.samples_per_s),
        checkpoint = %summary.checkpoint.display(),
        "training done"
    );
    println!("{}", serde_json::to_string_pretty(summary)?);
    Ok(())
}

fn plot_cmd(run_dir: &Path, compare: &[PathBuf], out: Option<PathBuf>) -> Result<()> {
    let (panels, default_name) = if compare.is_empty() {
        (plot::training_panels(run_dir)?, "curves.png")
    } else {
        let label = |p: &Path| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| p.display().to_string())
        };
        let runs: Vec<(String, PathBuf)> = std::iter::once(run_dir)
            .chain(compare.iter().map(PathBuf::as_path))
            .map(|p| (label(p), p.to_path_buf()))
            .collect();
        (plot::compare_panels(&runs)?, "compare.png")
    };
    let out = out.unwrap_or_else(|| run_dir.join(default_name));
    let f = fs::File::create(&out).with_context(|| format!("creating {}", out.display()))?;
    plot::write_figure(BufWriter::new(f), &panels, 2)?;
    info!(png = %out.display(), "wrote training curves");
    Ok(())
}

/// The PyTorch peers to run beside `bench nets`.
struct Peer {
    python: PathBuf,
    threads: usize,
    grid: PathBuf,
    paper: PathBuf,
}

impl Peer {
    /// Runs the peer of `preset`; its JSON numbers by operation name.
    fn run(
        &self,
        preset: ModelPreset,
        height: usize,
        width: usize,
        seconds: f64,
    ) -> Result<serde_json::Value> {
        let mut cmd = std::process::Command::new(&self.python);
        match preset {
            ModelPreset::Grid
            | ModelPreset::Ego
            | ModelPreset::EgoFrontier
            | ModelPreset::EgoVoronoi => cmd.arg(&self.grid).args([
                "--height",
                &height.to_string(),
                "--width",
                &width.to_string(),
                "--channels",
                &preset.channels().to_string(),
                "--seconds",
                &seconds.to_string(),
            ]),
            // The paper network's input is 84x84 whatever the grid.
            ModelPreset::Paper => cmd.arg(&self.paper),
        };
        cmd.args(["--threads", &self.threads.to_string(), "--json"]);
        let out = cmd
            .output()
            .with_context(|| format!("running {}", self.python.display()))?;
        if !out.status.success() {
            bail!(
                "the PyTorch peer of {preset} failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text.lines().last().unwrap_or("");
        serde_json::from_str(line).with_context(|| format!("peer output {line:?}"))
    }
}

fn bench_nets(
    preset: &str,
    seconds: f64,
    height: usize,
    width: usize,
    json: bool,
    peer: Option<&Peer>,
) -> Result<()> {
    let presets = match preset {
        "both" => vec![ModelPreset::Grid, ModelPreset::Paper],
        p => vec![p.parse::<ModelPreset>()?],
    };
    let threads = cmappo_nn::ops::par::op_threads();
    for p in presets {
        let ours = bench::nets_throughput(p, height, width, seconds)?;
        let theirs = match peer {
            Some(peer) => Some(peer.run(p, height, width, seconds)?),
            None => None,
        };
        if json {
            for r in &ours {
                let torch = theirs.as_ref().and_then(|t| t[r.name.as_str()].as_f64());
                println!(
                    "{}",
                    serde_json::json!({"preset": r.preset, "name": r.name, "samples_per_s": r.samples_per_s,
                                       "torch_samples_per_s": torch, "ratio": torch.map(|t| r.samples_per_s / t)})
                );
            }
            continue;
        }
        match &theirs {
            None => {
                for r in &ours {
                    println!("{} {}: {:.0} samples/s", r.preset, r.name, r.samples_per_s);
                }
            }
            Some(t) => {
                println!(
                    "{p} (ours: {threads} thread(s) per op; PyTorch {}: {} threads)",
                    t["torch"].as_str().unwrap_or("?"),
                    t["threads"]
                );
                println!("| operation | cmappo | PyTorch | ratio |\n|---|---:|---:|---:|");
                for r in &ours {
                    match t[r.name.as_str()].as_f64() {
                        Some(v) => println!(
                            "| {} | {:.0} | {:.0} | {:.2} |",
                            r.name,
                            r.samples_per_s,
                            v,
                            r.samples_per_s / v
                        ),
                        None => println!("| {} | {:.0} | - | - |", r.name, r.samples_per_s),
                    }
                }
            }
        }
    }
    Ok(())
}
