//! The training loop behind `learner train` and `learner serve`: the learner
//! core on the calling thread, fed either by the gRPC service (remote
//! actors, and for `learner train` N actor clients in this process that
//! connect to it over loopback, the same code as the `actor` binary), or,
//! in the deterministic `--sync` mode, by one actor core stepped on the same
//! thread between updates.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cmappo_actor::client::{ClientError, ClientOptions, ClientReport};
use cmappo_actor::rollout::{RolloutConfig, RolloutWorker};
use cmappo_common::goals::Teacher as ImitationTeacher;
use cmappo_common::trajectory::Segment;
use serde::Serialize;
use thiserror::Error;
use tokio::sync::{mpsc, watch};
use tracing::{info, warn};

use crate::checkpoint::{self, CheckpointError};
use crate::config::TrainConfig;
use crate::metrics;
use crate::runlog::RunLog;
use crate::service::hub::{ActorInfo, Hub, HubConfig, Incoming};
use crate::service::server::{self, Running, ServeOptions, ServiceError};
use crate::train::learner::{Ingest, Learner, LearnerError, UpdateStats};

#[derive(Debug, Error)]
pub enum TrainError {
    #[error(transparent)]
    Learner(#[from] LearnerError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{0} already holds checkpoints: pass --resume to continue that run, or choose another --run-dir"
    )]
    RunDirInUse(PathBuf),
    #[error("actor {index} failed: {msg}")]
    Actor { index: usize, msg: String },
    #[error(transparent)]
    Service(#[from] ServiceError),
}

/// How to run.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub run_dir: PathBuf,
    /// Actor clients started in this process (0 for `learner serve`). In
    /// `sync` mode: the one actor core steps this many actors' envs.
    pub actors: usize,
    pub resume: bool,
    /// Deterministic mode: one actor core stepped on the learner's thread,
    /// alternating with updates (same seed, same run), no sockets. Otherwise
    /// the gRPC service runs, which is faster and not bit-reproducible.
    pub sync: bool,
    /// Set from outside (SIGINT / SIGTERM) to stop after the current update
    /// with a final checkpoint.
    pub stop: Option<Arc<AtomicBool>>,
    pub service: ServiceOptions,
}

/// The gRPC side of a run.
#[derive(Debug, Clone)]
pub struct ServiceOptions {
    pub serve: ServeOptions,
    /// Bearer token every call must carry.
    pub token: Option<String>,
    /// Segments waiting for the training thread at most.
    pub queue: usize,
    /// Largest trajectory chunk accepted, bytes.
    pub max_chunk_bytes: usize,
}

impl Default for ServiceOptions {
    fn default() -> Self {
        Self {
            serve: ServeOptions {
                listen: SocketAddr::from(([127, 0, 0, 1], 0)),
                tls: None,
                metrics: None,
            },
            token: None,
            queue: 8,
            max_chunk_bytes: cmappo_proto::DEFAULT_MAX_CHUNK_BYTES,
        }
    }
}

/// Where a running learner listens (`RUN_DIR/serve.json`).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct ServeInfo {
    /// The URL actors connect to.
    pub url: String,
    pub metrics: Option<String>,
    pub pid: u32,
}

/// What `learner train` reports at the end (also `summary.json`).
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub run_dir: PathBuf,
    pub seconds: f64,
    pub samples_trained: u64,
    pub updates: u64,
    pub version: u64,
    pub stage: u8,
    pub beta: f32,
    pub episodes: u64,
    pub dropped_stale: u64,
    pub rejected: u64,
    pub skipped_steps: u64,
    /// (trained samples at promotion, from, to)
    pub promotions: Vec<(u64, u8, u8)>,
    pub last_amd: f64,
    pub last_success_rate: f64,
    pub samples_per_s: f64,
    pub checkpoint: PathBuf,
    /// Service runs: what came over the wire in this process's lifetime.
    pub wire: Option<WireSummary>,
}

/// Service counters at the end of a run.
#[derive(Debug, Clone, Serialize)]
pub struct WireSummary {
    pub actors_joined: usize,
    pub segments_received: u64,
    pub segments_accepted: u64,
    pub segments_stale: u64,
    pub segments_rejected: u64,
    pub segments_duplicate: u64,
    pub agent_steps_received: u64,
    pub bytes_received: u64,
    pub bytes_per_agent_step: f64,
    /// Fresh agent-steps received per second.
    pub agent_steps_received_per_s: f64,
    /// What the in-process actors reported.
    pub local_actors: Vec<LocalActorReport>,
    /// Every actor that joined, as the learner saw it.
    pub actors: Vec<ActorSummary>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ActorSummary {
    pub actor_id: String,
    #[serde(flatten)]
    pub info: ActorInfo,
}

#[derive(Debug, Clone, Serialize)]
pub struct LocalActorReport {
    pub segments_sent: u64,
    pub segments_acked: u64,
    pub agent_steps: u64,
    pub versions: u64,
    pub bytes_sent: u64,
}

/// Per-update progress for a progress bar.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub samples: u64,
    pub max_samples: u64,
    pub updates: u64,
    pub stage: u8,
    pub amd: f64,
    pub success_rate: f64,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Where segments come from.
enum Source {
    Service(Box<ServiceSource>),
    Sync {
        worker: Box<RolloutWorker>,
        out: Vec<Segment>,
        ended: Vec<cmappo_actor::rollout::EpisodeEnd>,
    },
}

struct ServiceSource {
    rt: tokio::runtime::Runtime,
    hub: Arc<Hub>,
    rx: mpsc::Receiver<Incoming>,
    server: Option<Running>,
    actors: Vec<std::thread::JoinHandle<Result<ClientReport, ClientError>>>,
    actor_stop: watch::Sender<bool>,
    last_log: (Instant, u64),
}

fn ingest_all(learner: &mut Learner, segs: &mut Vec<Segment>) {
    for seg in segs.drain(..) {
        if let Ingest::Rejected(e) = learner.ingest(seg) {
            warn!(error = %e, "segment rejected");
        }
    }
}

impl ServiceSource {
    fn ingest(&self, learner: &mut Learner, inc: Incoming) {
        let st = &self.hub.stats;
        match learner.ingest(inc.segment) {
            Ingest::Accepted => {
                st.accepted.fetch_add(1, Ordering::Relaxed);
                self.hub.with_actor(&inc.actor, |i| i.accepted += 1);
            }
            Ingest::DroppedStale { lag } => {
                st.stale.fetch_add(1, Ordering::Relaxed);
                self.hub.with_actor(&inc.actor, |i| i.stale += 1);
                tracing::debug!(actor = %inc.actor, seq = inc.seq, lag, "stale segment dropped");
            }
            Ingest::Rejected(e) => {
                st.ingest_rejected.fetch_add(1, Ordering::Relaxed);
                self.hub.with_actor(&inc.actor, |i| i.rejected += 1);
                warn!(actor = %inc.actor, seq = inc.seq, error = %e, "segment rejected at ingest");
            }
        }
    }

    /// Throughput per actor and in total, every 10 s.
    fn log(&mut self) {
        let now = Instant::now();
        let dt = now.duration_since(self.last_log.0).as_secs_f64();
        if dt < 10.0 {
            return;
        }
        let st = &self.hub.stats;
        let received = st.agent_steps_received.load(Ordering::Relaxed);
        let rate = (received - self.last_log.1) as f64 / dt;
        self.last_log = (now, received);
        let actors = self.hub.actors();
        for (id, a) in &actors {
            tracing::debug!(actor = %id, hostname = %a.hostname, samples = a.samples, accepted = a.accepted,
                            stale = a.stale, rejected = a.rejected, "actor");
        }
        info!(
            actors = self.hub.active_actors(30.0),
            agent_steps_per_s = format!("{rate:.0}"),
            queue = self.hub.queue_depth(),
            accepted = st.accepted.load(Ordering::Relaxed),
            stale = st.stale.load(Ordering::Relaxed),
            rejected =
                st.rejected.load(Ordering::Relaxed) + st.ingest_rejected.load(Ordering::Relaxed),
            duplicates = st.duplicates.load(Ordering::Relaxed),
            version = st.version.load(Ordering::Relaxed),
            "service"
        );
    }

    fn summary(&self, reports: Vec<LocalActorReport>, seconds: f64) -> WireSummary {
        let st = &self.hub.stats;
        let g = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
        let steps = g(&st.agent_steps_received);
        WireSummary {
            actors_joined: self.hub.actors().len(),
            segments_received: g(&st.received),
            segments_accepted: g(&st.accepted),
            segments_stale: g(&st.stale),
            segments_rejected: st.rejected_total(),
            segments_duplicate: g(&st.duplicates),
            agent_steps_received: steps,
            bytes_received: g(&st.bytes),
            bytes_per_agent_step: g(&st.bytes) as f64 / steps.max(1) as f64,
            agent_steps_received_per_s: steps as f64 / seconds.max(1e-9),
            local_actors: reports,
            actors: self
                .hub
                .actors()
                .into_iter()
                .map(|(actor_id, info)| ActorSummary { actor_id, info })
                .collect(),
        }
    }
}

impl Source {
    /// Feeds the learner; `false` when no more segments will come.
    fn fill(&mut self, learner: &mut Learner) -> Result<bool, TrainError> {
        match self {
            Source::Service(s) => {
                let first = s.rt.block_on(async {
                    tokio::time::timeout(Duration::from_millis(200), s.rx.recv()).await
                });
                match first {
                    Ok(Some(inc)) => {
                        s.ingest(learner, inc);
                        while !learner.ready() {
                            let Ok(inc) = s.rx.try_recv() else { break };
                            s.ingest(learner, inc);
                        }
                    }
                    Ok(None) => return Ok(false),
                    Err(_) => {}
                }
                s.log();
                Ok(true)
            }
            Source::Sync { worker, out, ended } => {
                worker.step(out, ended).map_err(|e| TrainError::Actor {
                    index: 0,
                    msg: e.to_string(),
                })?;
                ended.clear();
                ingest_all(learner, out);
                Ok(true)
            }
        }
    }

    /// Hands the learner's new weights and stage to the actors.
    fn publish(&mut self, learner: &Learner) -> Result<(), TrainError> {
        let weights = learner.nets.policy_bytes().map_err(LearnerError::from)?;
        match self {
            Source::Service(s) => s.hub.publish(learner.version, learner.stage(), weights),
            Source::Sync { worker, out, .. } => {
                worker
                    .set_policy(&weights, learner.version, learner.stage(), out)
                    .map_err(|e| TrainError::Actor {
                        index: 0,
                        msg: e.to_string(),
                    })?;
            }
        }
        Ok(())
    }

    /// Mirrors the learner's state into the service counters.
    fn after_update(&self, learner: &Learner, stats: &UpdateStats) {
        if let Source::Service(s) = self {
            let st = &s.hub.stats;
            st.samples_trained
                .store(learner.counters.samples_trained, Ordering::Relaxed);
            st.updates
                .store(learner.counters.updates, Ordering::Relaxed);
            st.lag_min.store(stats.lag_min, Ordering::Relaxed);
            st.lag_max.store(stats.lag_max, Ordering::Relaxed);
            st.lag_mean
                .store((stats.lag_mean as f64).to_bits(), Ordering::Relaxed);
        }
    }

    /// TensorBoard / CSV values of the service.
    fn values(&self) -> Vec<(String, f64)> {
        match self {
            Source::Service(s) => metrics::hub_values(&s.hub),
            Source::Sync { .. } => Vec::new(),
        }
    }

    fn failed(&self) -> bool {
        match self {
            Source::Service(s) => s.actors.iter().any(|h| h.is_finished()),
            Source::Sync { .. } => false,
        }
    }

    /// Stops the service and the local actors; reports the first actor that failed.
    fn finish(self, seconds: f64) -> Result<Option<WireSummary>, TrainError> {
        let Source::Service(mut s) = self else {
            return Ok(None);
        };
        s.actor_stop.send_replace(true);
        if let Some(server) = s.server.take() {
            let hub = s.hub.clone();
            s.rt.block_on(server.stop(&hub, Duration::from_secs(5)));
        }
        let mut reports = Vec::new();
        let mut failure = None;
        for (index, h) in std::mem::take(&mut s.actors).into_iter().enumerate() {
            match h.join() {
                Ok(Ok(r)) => reports.push(LocalActorReport {
                    segments_sent: r.segments_sent,
                    segments_acked: r.segments_acked,
                    agent_steps: r.agent_steps,
                    versions: r.versions,
                    bytes_sent: r.bytes_sent,
                }),
                Ok(Err(e)) => {
                    failure.get_or_insert(TrainError::Actor {
                        index,
                        msg: e.to_string(),
                    });
                }
                Err(_) => {
                    failure.get_or_insert(TrainError::Actor {
                        index,
                        msg: "panicked".into(),
                    });
                }
            }
        }
        if let Some(f) = failure {
            return Err(f);
        }
        Ok(Some(s.summary(reports, seconds)))
    }
}

fn random_token() -> String {
    use rand::Rng;
    let mut r = rand::rng();
    (0..32)
        .map(|_| char::from(b"abcdefghijklmnopqrstuvwxyz0123456789"[r.random_range(0..36)]))
        .collect()
}

/// Starts the gRPC service (and `opts.actors` local actor clients).
fn start_service(
    cfg: &TrainConfig,
    opts: &TrainOptions,
    rollout: RolloutConfig,
    learner: &Learner,
) -> Result<Source, TrainError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("grpc")
        .enable_all()
        .build()
        .map_err(io(&opts.run_dir))?;
    let so = &opts.service;
    // Local actors need a token too when nothing else sets one: the port is
    // reachable by every user of this machine.
    let token = so
        .token
        .clone()
        .or_else(|| (opts.actors > 0).then(random_token));
    let (hub, rx) = Hub::new(HubConfig {
        rollout,
        token: token.clone(),
        max_chunk_bytes: so.max_chunk_bytes,
        queue: so.queue,
        // All actors together run at most half a batch ahead of the
        // learner: more in flight only turns into stale (dropped) segments.
        ahead_samples: (cfg.ppo.batch as u64 / 2).max(16),
    });
    hub.publish(
        learner.version,
        learner.stage(),
        learner.nets.policy_bytes().map_err(LearnerError::from)?,
    );
    let running = rt.block_on(server::start(hub.clone(), &so.serve))?;
    let scheme = if so.serve.tls.is_some() {
        "https"
    } else {
        "http"
    };
    let info = ServeInfo {
        url: format!("{scheme}://{}", running.addr),
        metrics: running.metrics_addr.map(|a| format!("http://{a}/metrics")),
        pid: std::process::id(),
    };
    let path = opts.run_dir.join("serve.json");
    let tmp = opts.run_dir.join("serve.json.tmp");
    std::fs::write(
        &tmp,
        serde_json::to_string_pretty(&info).unwrap_or_default(),
    )
    .map_err(io(&tmp))?;
    std::fs::rename(&tmp, &path).map_err(io(&path))?;
    info!(url = %info.url, file = %path.display(), "actors connect with: actor --connect {}", info.url);
    let (actor_stop, stop_rx) = watch::channel(false);
    let mut actors = Vec::new();
    for index in 0..opts.actors {
        let mut co = ClientOptions::new(format!("http://{}", running.addr), cfg.envs_per_actor);
        if so.serve.tls.is_some() {
            // Local actors reach the loopback port directly, in the clear
            // would be refused: use the same TLS, trusting the served cert.
            co.url = format!("https://{}", running.addr);
            co.tls_ca = so.serve.tls.as_ref().map(|(c, _)| c.clone());
            co.tls_domain = Some("localhost".into());
        }
        co.token = token.clone();
        co.actor_id = format!(
            "local-{index}-{}",
            &cmappo_actor::client::default_actor_id()
        );
        let rx = stop_rx.clone();
        actors.push(
            std::thread::Builder::new()
                .name(format!("actor-{index}"))
                .spawn(move || {
                    let rt = tokio::runtime::Builder::new_current_thread()
                        .enable_all()
                        .build()
                        .map_err(|e| ClientError::Thread(e.to_string()))?;
                    rt.block_on(cmappo_actor::client::run(co, rx))
                })
                .map_err(io(&opts.run_dir))?,
        );
    }
    Ok(Source::Service(Box::new(ServiceSource {
        rt,
        hub,
        rx,
        server: Some(running),
        actors,
        actor_stop,
        last_log: (Instant::now(), 0),
    })))
}

/// Trains until `cfg.max_samples` trained agent-steps.
pub fn train(
    cfg: TrainConfig,
    opts: &TrainOptions,
    progress: &dyn Fn(Progress),
) -> Result<TrainSummary, TrainError> {
    cfg.validate().map_err(LearnerError::from)?;
    let run_dir = &opts.run_dir;
    std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
    let has_ckpt = !checkpoint::list(run_dir)?.is_empty();
    let mut learner = if opts.resume && has_ckpt {
        let path = checkpoint::latest(run_dir)?;
        let l = checkpoint::restore(&path, cfg.clone())?;
        info!(checkpoint = %path.display(), version = l.version, stage = l.stage().get(), beta = l.beta,
              samples = l.counters.samples_trained, "resumed");
        l
    } else if has_ckpt {
        return Err(TrainError::RunDirInUse(run_dir.clone()));
    } else if let Some(from) = &cfg.init_from {
        let l = checkpoint::warm_start(from, cfg.clone())?;
        info!(from = %from.display(), "warm start");
        l
    } else {
        Learner::new(cfg.clone())?
    };
    if cfg.ppo.uses_teacher(ImitationTeacher::Start)
        && let Some(from) = &cfg.init_from
    {
        // Resumed or not, the anchor is the policy the run started from.
        learner.set_start_policy(checkpoint::start_policy(from, &cfg)?);
        info!(from = %from.display(), "start teacher");
    }
    let cfg_path = run_dir.join("config.json");
    let cfg_text = serde_json::to_string_pretty(&cfg).unwrap_or_default();
    std::fs::write(&cfg_path, cfg_text).map_err(io(&cfg_path))?;
    let mut log = RunLog::open(run_dir, cfg.agents_max).map_err(io(run_dir))?;
    info!(run_dir = %run_dir.display(), csv = %log.csv_path().display(), tensorboard = %log.tb_path().display(),
          preset = %cfg.model, actors = opts.actors, max_samples = cfg.max_samples, "training");

    let rollout = |index: usize, envs: usize| RolloutConfig {
        preset: cfg.model,
        env: cfg.env.clone(),
        agents_min: cfg.agents_min,
        agents_max: cfg.agents_max,
        maps: cfg.maps.clone(),
        envs,
        segment_steps: cfg.segment_steps,
        goals: cfg.goals,
        true_map: cfg.ppo.reads_true_map(),
        // Distinct per actor and per resume, fixed by the run seed.
        seed: cfg.seed
            ^ ((index as u64 + 1) << 32)
            ^ learner.version.wrapping_mul(0x2545_f491_4f6c_dd1d),
    };
    let mut source = if opts.sync {
        let weights = learner.nets.policy_bytes().map_err(LearnerError::from)?;
        let worker = RolloutWorker::new(
            rollout(0, cfg.envs_per_actor * opts.actors.max(1)),
            &weights,
            learner.version,
            learner.stage(),
        )
        .map_err(|e| TrainError::Actor {
            index: 0,
            msg: e.to_string(),
        })?;
        Source::Sync {
            worker: Box::new(worker),
            out: Vec::new(),
            ended: Vec::new(),
        }
    } else {
        start_service(&cfg, opts, rollout(0, cfg.envs_per_actor), &learner)?
    };

    let start = Instant::now();
    let start_samples = learner.counters.samples_trained;
    let mut last = (start, learner.counters.samples_trained);
    let mut last_ckpt = checkpoint::list(run_dir)?.pop().unwrap_or_default();
    let (mut last_amd, mut last_success) = (f64::NAN, f64::NAN);
    while cfg.max_samples == 0 || learner.counters.samples_trained < cfg.max_samples {
        if opts
            .stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::Relaxed))
        {
            info!(
                version = learner.version,
                "stop requested: writing a final checkpoint"
            );
            break;
        }
        if !source.fill(&mut learner)? {
            break;
        }
        if !learner.ready() {
            continue;
        }
        let Some(stats) = learner.update()? else {
            continue;
        };
        if !learner.weights_finite()? {
            // Never publish non-finite weights: fall back to the last checkpoint.
            warn!("non-finite weights after an update; restoring the last checkpoint");
            learner = checkpoint::restore(&last_ckpt, cfg.clone())?;
            continue;
        }
        source.publish(&learner)?;
        source.after_update(&learner, &stats);
        let now = Instant::now();
        let sps = (learner.counters.samples_trained - last.1) as f64
            / now.duration_since(last.0).as_secs_f64().max(1e-9);
        last = (now, learner.counters.samples_trained);
        let notes = std::mem::take(&mut learner.episodes);
        let mut values =
            metrics::update_values(&stats, &learner, start.elapsed().as_secs_f64(), sps);
        let ep = metrics::episode_values(&notes, cfg.agents_max);
        for (n, v) in &ep {
            if n == metrics::AMD {
                last_amd = *v;
            }
            if n == metrics::SUCCESS_RATE {
                last_success = *v;
            }
        }
        values.extend(ep);
        values.extend(source.values());
        let refs: Vec<(&str, f64)> = values.iter().map(|(n, v)| (n.as_str(), *v)).collect();
        log.row(&refs).map_err(io(run_dir))?;
        if learner
            .counters
            .updates
            .is_multiple_of(cfg.checkpoint_every)
        {
            last_ckpt = checkpoint::save(run_dir, &learner)?;
        }
        progress(Progress {
            samples: learner.counters.samples_trained,
            max_samples: cfg.max_samples,
            updates: learner.counters.updates,
            stage: learner.stage().get(),
            amd: last_amd,
            success_rate: last_success,
        });
        if source.failed() {
            break;
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let wire = source.finish(seconds)?;
    let ckpt = checkpoint::save(run_dir, &learner)?;
    let c = &learner.counters;
    let summary = TrainSummary {
        run_dir: run_dir.clone(),
        seconds,
        samples_trained: c.samples_trained,
        updates: c.updates,
        version: learner.version,
        stage: learner.stage().get(),
        beta: learner.beta,
        episodes: c.episodes,
        dropped_stale: c.dropped_stale,
        rejected: c.rejected,
        skipped_steps: c.skipped_steps,
        promotions: learner
            .promotions
            .iter()
            .map(|(s, p)| (*s, p.from.get(), p.to.get()))
            .collect(),
        last_amd,
        last_success_rate: last_success,
        samples_per_s: (c.samples_trained - start_samples) as f64 / seconds.max(1e-9),
        checkpoint: ckpt,
        wire,
    };
    let sp = run_dir.join("summary.json");
    std::fs::write(
        &sp,
        serde_json::to_string_pretty(&summary).unwrap_or_default(),
    )
    .map_err(io(&sp))?;
    Ok(summary)
}
