//! `learner`: training (`train`: learner and actors in one command, over
//! loopback gRPC), the service alone (`serve`, for remote actors),
//! evaluation (`eval`), training curves (`plot`), rendering (`render`), map
//! printing (`map`) and benchmarks (`bench`).

#![forbid(unsafe_code)]

mod bench_cmd;
mod eval_cmd;
mod maps_cmd;

use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use cmappo_common::preset::ModelPreset;
use cmappo_common::{EnvConfig, MapKind, Scenario, Stage};
use cmappo_learner::config::TrainConfig;
use cmappo_learner::plot;
use cmappo_learner::run::{ServiceOptions, TrainOptions, train};
use cmappo_learner::service::server::ServeOptions;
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
        /// Runs of the same recipe as --run-dir (its other training seeds):
        /// draws their mean with a band from the lowest to the highest run.
        #[arg(long, value_delimiter = ',', conflicts_with = "compare")]
        average: Vec<PathBuf>,
        /// Output PNG (default: RUN_DIR/curves.png, RUN_DIR/compare.png or
        /// RUN_DIR/mean.png).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Evaluate a policy on maze and office maps for several team sizes (Table I).
    Eval(eval_cmd::EvalArgs),
    /// Write the policy of a checkpoint (or a run directory's newest) as a
    /// small model directory that `eval` and `render` load (as in models/),
    /// or its network as an ONNX graph (docs/export.md).
    Export(ExportArgs),
    /// Render one episode as an animated GIF plus a PNG of its last frame.
    Render(eval_cmd::RenderArgs),
    /// Print a generated map in ASCII.
    Map(MapArgs),
    /// What a `vin-path*` policy sees at one step of an evaluated episode
    /// (`learner eval --out DIR` writes DIR/episodes.jsonl): the team map,
    /// the goal map, the step costs, the path values and the move
    /// probabilities, as text.
    Maps(maps_cmd::MapsArgs),
    /// Benchmarks of the hot paths.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

/// `learner export`: exactly one of --out and --onnx.
#[derive(Debug, Args)]
struct ExportArgs {
    /// A checkpoint directory, a run directory or a model directory.
    #[arg(long)]
    policy: PathBuf,
    /// The model directory to write (replaced if it exists).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The ONNX file to write instead (opset 17): the policy network, input
    /// `planes` (N, C, H, W), output `logits` (N, 4); see docs/export.md.
    #[arg(long)]
    onnx: Option<PathBuf>,
    /// Diagnostic, with --onnx: also write DIR/planes.npy (32 real
    /// observations of the policy's own task, encoded as `eval` encodes
    /// them), DIR/logits.npy (Candle's logits on them), and
    /// DIR/edge_planes.npy, DIR/edge_logits.npy (those rows with the agent
    /// moved to the edge of the grid), for comparing the graph with the
    /// network.
    #[arg(long, value_name = "DIR", requires = "onnx")]
    check_batch: Option<PathBuf>,
}

/// World settings shared by the commands.
#[derive(Debug, Args, Clone)]
pub(crate) struct WorldArgs {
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
    /// table1-ego (the paper's five input channels and rewards). table1-raw:
    /// the task learned from the five planes alone (kind learned, the
    /// vin-path-walls network). table1-goals: goal-level decisions.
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
    /// Override the model preset (grid, ego, ego-frontier, ego-voronoi, paper, vin, vin-far, vin-pure, vin-path, vin-path-critic, vin-path-walls, vin-path-far, goals, goals-privileged, goals-alone or goals-patch; a goal network's patch radius sets goals.patch).
    #[arg(long)]
    model: Option<String>,
    /// Override the config's checkpoint period (updates).
    #[arg(long)]
    checkpoint_every: Option<u64>,
    /// Warm start (the config's init_from): begin with the weights of this
    /// checkpoint, run directory or exported policy (same preset and grid;
    /// a fresh optimizer). A run continued with --resume reads its own
    /// checkpoints instead.
    #[arg(long, value_name = "PATH")]
    init_from: Option<PathBuf>,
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
        /// The `vin` preset's peer.
        #[arg(long, default_value = "bench/torch_vin_net.py")]
        vin_peer: PathBuf,
        /// The `goals` preset's peer.
        #[arg(long, default_value = "bench/torch_goal_net.py")]
        goal_peer: PathBuf,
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
            average,
            out,
        } => plot_cmd(&run_dir, &compare, &average, out),
        Command::Eval(a) => eval_cmd::eval(a),
        Command::Export(a) => export_cmd(a),
        Command::Render(a) => eval_cmd::render_cmd(a),
        Command::Map(a) => map(a),
        Command::Maps(a) => maps_cmd::maps(a),
        Command::Bench { what } => match what {
            BenchCommand::Env {
                seconds,
                map,
                agents,
                json,
                world,
            } => bench_cmd::bench_env(seconds, &map, agents, json, &world),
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
                vin_peer,
                goal_peer,
            } => {
                if threads == 0 {
                    bail!("--threads must be at least 1");
                }
                cmappo_nn::ops::par::set_op_threads(threads);
                let peer = torch.map(|python| bench_cmd::Peer {
                    python,
                    threads: torch_threads.unwrap_or(threads),
                    grid: grid_peer,
                    paper: paper_peer,
                    vin: vin_peer,
                    goals: goal_peer,
                });
                bench_cmd::bench_nets(&preset, seconds, height, width, json, peer.as_ref())
            }
        },
    }
}

pub(crate) fn parse_maps(maps: &[String]) -> Result<Vec<MapKind>> {
    maps.iter()
        .filter(|m| !m.trim().is_empty())
        .map(|m| m.parse::<MapKind>().map_err(Into::into))
        .collect()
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

fn export_cmd(a: ExportArgs) -> Result<()> {
    use cmappo_learner::onnx;
    let onnx_out = match (&a.out, &a.onnx) {
        (Some(out), None) => {
            let dir = cmappo_learner::checkpoint::export(&a.policy, out)?;
            info!(from = %a.policy.display(), to = %dir.display(), "exported the policy");
            return Ok(());
        }
        (None, Some(file)) => file,
        _ => bail!(
            "export: give exactly one of --out DIR (a model directory, as in models/) or --onnx FILE (the policy network as an ONNX graph)"
        ),
    };
    let (loaded, model) = cmappo_learner::policy::open_trained(&a.policy)?;
    let bytes = onnx::policy_onnx(&model)?;
    write_replacing(onnx_out, &bytes)?;
    info!(
        from = %loaded.path.display(),
        to = %onnx_out.display(),
        preset = %model.preset,
        height = model.height,
        width = model.width,
        "exported the policy network as ONNX (opset {})",
        onnx::OPSET
    );
    if let Some(dir) = &a.check_batch
        && model.preset.goal_level()
    {
        let s = &loaded.state;
        let rollout = cmappo_actor::rollout::RolloutConfig {
            preset: s.model,
            env: s.config.env.clone(),
            agents_min: s.config.agents_min,
            agents_max: s.config.agents_max,
            maps: s.config.maps.clone(),
            envs: 4,
            segment_steps: s.config.segment_steps,
            seed: 7,
            goals: s.config.goals,
            true_map: false,
        };
        let b = cmappo_learner::onnx_goals::goal_check_batch(&model, &loaded.model, rollout, 32)?;
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for (name, (shape, data)) in [
            ("candidates", &b.candidates),
            ("agents", &b.agents),
            ("key_bias", &b.key_bias),
            ("logits", &b.logits),
        ]
        .into_iter()
        .chain(b.patches.as_ref().map(|p| ("patches", p)))
        {
            write_replacing(
                &dir.join(format!("{name}.npy")),
                &onnx::npy_f32(shape, data),
            )?;
        }
        info!(dir = %dir.display(), rows = b.logits.0[0], "wrote the goal check batch");
    } else if let Some(dir) = &a.check_batch {
        let s = &loaded.state;
        let agents = s
            .config
            .agents_max
            .clamp(1, cmappo_common::grid::MAX_AGENTS);
        let real = onnx::check_batch(&model, &s.config.env, &s.config.maps, agents, 32, 7)?;
        let edge = onnx::edge_batch(&model, &real)?;
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for (name, b) in [("", &real), ("edge_", &edge)] {
            let rows = b.shape[0];
            write_replacing(
                &dir.join(format!("{name}planes.npy")),
                &onnx::npy_f32(&b.shape, &b.planes),
            )?;
            write_replacing(
                &dir.join(format!("{name}logits.npy")),
                &onnx::npy_f32(&[rows, cmappo_common::Action::COUNT], &b.logits),
            )?;
        }
        info!(dir = %dir.display(), rows = real.shape[0], "wrote the check batch");
    }
    Ok(())
}

/// Writes `bytes` to `path` through a temporary file in the same directory
/// renamed into place.
fn write_replacing(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path
        .file_name()
        .with_context(|| format!("{}: not a file name", path.display()))?;
    let tmp = path.with_file_name(format!(
        ".tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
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
        // The candidates are built with the patch radius the network
        // embeds (`goals-patch`: 4; every other network: none).
        cfg.goals.patch = cfg.model.goal_net().map_or(0, |n| n.patch);
    }
    if let Some(c) = a.checkpoint_every {
        cfg.checkpoint_every = c;
    }
    if let Some(p) = &a.init_from {
        cfg.init_from = Some(p.clone());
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

fn finish_run(run_dir: &Path, summary: &cmappo_learner::run::TrainSummary) -> Result<()> {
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

fn plot_cmd(
    run_dir: &Path,
    compare: &[PathBuf],
    average: &[PathBuf],
    out: Option<PathBuf>,
) -> Result<()> {
    let (panels, default_name) = if !average.is_empty() {
        let runs: Vec<PathBuf> = std::iter::once(run_dir.to_path_buf())
            .chain(average.iter().cloned())
            .collect();
        (plot::mean_panels(&runs)?, "mean.png")
    } else if compare.is_empty() {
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
