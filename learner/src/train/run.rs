//! `learner train` in one process: the learner core on this thread, N actor
//! cores on their own threads, segments through a bounded channel, weights
//! published as safetensors bytes that actors pick up between steps.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use cmappo_actor::rollout::{RolloutConfig, RolloutWorker};
use cmappo_common::Stage;
use cmappo_common::trajectory::Segment;
use serde::Serialize;
use thiserror::Error;
use tracing::{info, warn};

use super::learner::{EpisodeNote, Ingest, Learner, LearnerError, UpdateStats};
use crate::checkpoint::{self, CheckpointError};
use crate::config::TrainConfig;
use crate::runlog::RunLog;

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
}

/// How to run.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub run_dir: PathBuf,
    pub actors: usize,
    pub resume: bool,
    /// Deterministic mode: one actor core stepped on the learner's thread,
    /// alternating with updates (same seed, same run). Otherwise actors run
    /// on their own threads, which is faster and not bit-reproducible.
    pub sync: bool,
    /// Set from outside (SIGINT / SIGTERM) to stop after the current update
    /// with a final checkpoint.
    pub stop: Option<Arc<AtomicBool>>,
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
}

#[derive(Debug)]
struct Published {
    version: u64,
    stage: Stage,
    weights: Arc<Vec<u8>>,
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

fn actor_loop(
    index: usize,
    cfg: RolloutConfig,
    published: Arc<Mutex<Published>>,
    tx: mpsc::SyncSender<Segment>,
    stop: Arc<AtomicBool>,
) -> Result<(), String> {
    let (weights, version, stage) = {
        let p = published.lock().map_err(|_| "lock poisoned".to_string())?;
        (p.weights.clone(), p.version, p.stage)
    };
    let mut worker =
        RolloutWorker::new(cfg, &weights, version, stage).map_err(|e| e.to_string())?;
    let (mut out, mut ended) = (Vec::new(), Vec::new());
    while !stop.load(Ordering::Relaxed) {
        let newer = {
            let p = published.lock().map_err(|_| "lock poisoned".to_string())?;
            (p.version != worker.version()).then(|| (p.weights.clone(), p.version, p.stage))
        };
        if let Some((w, v, s)) = newer {
            worker
                .set_policy(&w, v, s, &mut out)
                .map_err(|e| e.to_string())?;
        }
        worker
            .step(&mut out, &mut ended)
            .map_err(|e| e.to_string())?;
        ended.clear();
        for seg in out.drain(..) {
            if tx.send(seg).is_err() {
                return Ok(()); // the learner is done
            }
        }
    }
    tracing::debug!(index, "actor stopped");
    Ok(())
}

/// Where segments come from.
enum Source {
    Threads {
        rx: mpsc::Receiver<Segment>,
        handles: Vec<std::thread::JoinHandle<Result<(), String>>>,
        stop: Arc<AtomicBool>,
        published: Arc<Mutex<Published>>,
    },
    Sync {
        worker: Box<RolloutWorker>,
        out: Vec<Segment>,
        ended: Vec<cmappo_actor::rollout::EpisodeEnd>,
    },
}

fn ingest_all(learner: &mut Learner, segs: &mut Vec<Segment>) {
    for seg in segs.drain(..) {
        if let Ingest::Rejected(e) = learner.ingest(seg) {
            warn!(error = %e, "segment rejected");
        }
    }
}

impl Source {
    /// Feeds the learner; `false` when no more segments will come.
    fn fill(&mut self, learner: &mut Learner) -> Result<bool, TrainError> {
        match self {
            Source::Threads { rx, .. } => match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(seg) => {
                    ingest_all(learner, &mut vec![seg]);
                    Ok(true)
                }
                Err(RecvTimeoutError::Timeout) => Ok(true),
                Err(RecvTimeoutError::Disconnected) => Ok(false),
            },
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
            Source::Threads { published, .. } => {
                if let Ok(mut p) = published.lock() {
                    *p = Published {
                        version: learner.version,
                        stage: learner.stage(),
                        weights: Arc::new(weights),
                    };
                }
            }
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

    fn failed(&self) -> bool {
        match self {
            Source::Threads { handles, .. } => handles.iter().any(|h| h.is_finished()),
            Source::Sync { .. } => false,
        }
    }

    /// Stops the actors and reports the first one that failed.
    fn finish(self) -> Result<(), TrainError> {
        let Source::Threads {
            rx, handles, stop, ..
        } = self
        else {
            return Ok(());
        };
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        for (index, h) in handles.into_iter().enumerate() {
            match h.join() {
                Ok(Ok(())) => {}
                Ok(Err(msg)) => return Err(TrainError::Actor { index, msg }),
                Err(_) => {
                    return Err(TrainError::Actor {
                        index,
                        msg: "panicked".into(),
                    });
                }
            }
        }
        Ok(())
    }
}

/// Episode means over `notes` (all, and per team size).
fn episode_values(notes: &[EpisodeNote], agents_max: usize) -> Vec<(String, f64)> {
    let mut v = Vec::new();
    let mean = |xs: &[&EpisodeNote], f: &dyn Fn(&EpisodeNote) -> f64| {
        xs.iter().map(|e| f(e)).sum::<f64>() / xs.len() as f64
    };
    let all: Vec<&EpisodeNote> = notes.iter().collect();
    v.push(("charts/episodes".to_string(), notes.len() as f64));
    if !all.is_empty() {
        v.push(("charts/amd".into(), mean(&all, &|e| e.metrics.amd)));
        v.push((
            "charts/success_rate".into(),
            mean(&all, &|e| e.metrics.success as u8 as f64),
        ));
        v.push((
            "charts/episode_length".into(),
            mean(&all, &|e| e.metrics.team_steps as f64),
        ));
    }
    for k in 1..=agents_max {
        let of_k: Vec<&EpisodeNote> = notes.iter().filter(|e| e.agents == k).collect();
        if !of_k.is_empty() {
            v.push((
                format!("charts/amd_agents_{k}"),
                mean(&of_k, &|e| e.metrics.amd),
            ));
            v.push((
                format!("charts/success_agents_{k}"),
                mean(&of_k, &|e| e.metrics.success as u8 as f64),
            ));
            v.push((
                format!("charts/length_agents_{k}"),
                mean(&of_k, &|e| e.metrics.team_steps as f64),
            ));
        }
    }
    v
}

fn update_values(s: &UpdateStats, l: &Learner, wall: f64, sps: f64) -> Vec<(String, f64)> {
    let c = &l.counters;
    vec![
        ("samples".into(), c.samples_trained as f64),
        ("updates".into(), c.updates as f64),
        ("version".into(), l.version as f64),
        ("wall_s".into(), wall),
        ("losses/policy_loss".into(), s.policy_loss as f64),
        ("losses/value_loss".into(), s.value_loss as f64),
        ("losses/kl".into(), s.kl as f64),
        ("losses/beta".into(), s.beta as f64),
        ("losses/entropy".into(), s.entropy as f64),
        (
            "losses/explained_variance".into(),
            s.explained_variance as f64,
        ),
        ("losses/icm_inverse".into(), s.icm_inverse_loss as f64),
        ("losses/icm_forward".into(), s.icm_forward_loss as f64),
        ("charts/intrinsic_reward".into(), s.intrinsic_reward as f64),
        ("charts/extrinsic_reward".into(), s.extrinsic_reward as f64),
        ("charts/samples_per_s".into(), sps),
        ("charts/policy_lag_mean".into(), s.lag_mean as f64),
        ("charts/policy_lag_max".into(), s.lag_max as f64),
        ("charts/skipped_steps".into(), s.skipped_steps as f64),
        ("charts/early_stopped".into(), s.early_stopped as u8 as f64),
        ("charts/stage".into(), l.stage().get() as f64),
    ]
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
    } else {
        Learner::new(cfg.clone())?
    };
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
        // Distinct per actor and per resume, fixed by the run seed.
        seed: cfg.seed
            ^ ((index as u64 + 1) << 32)
            ^ learner.version.wrapping_mul(0x2545_f491_4f6c_dd1d),
    };
    let weights = learner.nets.policy_bytes().map_err(LearnerError::from)?;
    let mut source = if opts.sync {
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
        let published = Arc::new(Mutex::new(Published {
            version: learner.version,
            stage: learner.stage(),
            weights: Arc::new(weights),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        // A short queue keeps the data fresh (policy lag low): actors wait for
        // the learner rather than run ahead on old weights.
        let (tx, rx) = mpsc::sync_channel::<Segment>(8);
        let mut handles = Vec::new();
        for index in 0..opts.actors.max(1) {
            let rc = rollout(index, cfg.envs_per_actor);
            let (p, t, st) = (published.clone(), tx.clone(), stop.clone());
            handles.push(
                std::thread::Builder::new()
                    .name(format!("actor-{index}"))
                    .spawn(move || actor_loop(index, rc, p, t, st))
                    .map_err(io(run_dir))?,
            );
        }
        Source::Threads {
            rx,
            handles,
            stop,
            published,
        }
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
        let now = Instant::now();
        let sps = (learner.counters.samples_trained - last.1) as f64
            / now.duration_since(last.0).as_secs_f64().max(1e-9);
        last = (now, learner.counters.samples_trained);
        let notes = std::mem::take(&mut learner.episodes);
        let mut values = update_values(&stats, &learner, start.elapsed().as_secs_f64(), sps);
        let ep = episode_values(&notes, cfg.agents_max);
        for (n, v) in &ep {
            if n == "charts/amd" {
                last_amd = *v;
            }
            if n == "charts/success_rate" {
                last_success = *v;
            }
        }
        values.extend(ep);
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
    source.finish()?;
    let ckpt = checkpoint::save(run_dir, &learner)?;
    let seconds = start.elapsed().as_secs_f64();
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
    };
    let sp = run_dir.join("summary.json");
    std::fs::write(
        &sp,
        serde_json::to_string_pretty(&summary).unwrap_or_default(),
    )
    .map_err(io(&sp))?;
    Ok(summary)
}
