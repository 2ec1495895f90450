//! What the gRPC handlers and the training thread share: the published
//! policy, the bounded ingest queue, the per-actor sequence numbers and the
//! counters behind the logs, TensorBoard and `/metrics`.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use cmappo_common::Stage;
use cmappo_common::trajectory::{RolloutConfig, Segment};
use cmappo_proto::pb;
use cmappo_proto::prost::bytes::Bytes;
use tokio::sync::{mpsc, watch};

/// A validated segment on its way to the training thread.
#[derive(Debug)]
pub struct Incoming {
    pub actor: Arc<str>,
    pub seq: u64,
    pub segment: Segment,
}

/// Service settings that do not come from the training config.
#[derive(Debug, Clone)]
pub struct HubConfig {
    pub rollout: RolloutConfig,
    pub token: Option<String>,
    /// Largest trajectory chunk accepted, bytes.
    pub max_chunk_bytes: usize,
    /// Segments waiting for the training thread at most.
    pub queue: usize,
    /// Agent-steps all actors together may have ahead of the learner (sent
    /// and not acknowledged, or being played); split among the open streams.
    pub ahead_samples: u64,
}

/// Totals since the learner process started, plus mirrors of the training
/// thread's state (for `/metrics`).
#[derive(Debug, Default)]
pub struct Stats {
    pub joins: AtomicU64,
    /// Chunks with a new sequence number that reached the handler.
    pub received: AtomicU64,
    /// Resends of sequence numbers already seen (ignored).
    pub duplicates: AtomicU64,
    /// Chunks refused by validation (INVALID_ARGUMENT).
    pub rejected: AtomicU64,
    /// Streams that ended with undecodable or oversized data.
    pub malformed: AtomicU64,
    /// Streams whose connection broke (an actor killed or cut off mid-stream).
    pub broken: AtomicU64,
    pub refused_auth: AtomicU64,
    /// Encoded bytes of received chunks.
    pub bytes: AtomicU64,
    pub agent_steps_received: AtomicU64,
    pub streams_open: AtomicU64,
    pub watchers: AtomicU64,
    // Mirrors, written by the training thread.
    pub accepted: AtomicU64,
    pub stale: AtomicU64,
    pub ingest_rejected: AtomicU64,
    pub samples_trained: AtomicU64,
    pub updates: AtomicU64,
    pub version: AtomicU64,
    pub stage: AtomicU64,
    pub lag_min: AtomicU64,
    pub lag_max: AtomicU64,
    /// f64 bits.
    pub lag_mean: AtomicU64,
}

impl Stats {
    /// Segments refused, at the handler or (should the two checks ever
    /// disagree) at ingest.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.load(Ordering::Relaxed) + self.ingest_rejected.load(Ordering::Relaxed)
    }
}

/// Per actor, since the learner process started.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ActorInfo {
    pub hostname: String,
    pub envs: u32,
    pub joins: u64,
    pub segments: u64,
    pub samples: u64,
    pub accepted: u64,
    pub stale: u64,
    pub rejected: u64,
    #[serde(skip)]
    pub last_seen: Option<Instant>,
}

/// One actor's slot: the last sequence number seen (locked while a chunk
/// is being handled, so two streams of one actor cannot race) and its info.
#[derive(Debug, Default)]
pub struct ActorSlot {
    pub last_seq: tokio::sync::Mutex<u64>,
    pub info: Mutex<ActorInfo>,
}

#[derive(Debug)]
pub struct Hub {
    pub cfg: HubConfig,
    pub stats: Stats,
    pub started: Instant,
    policy: watch::Sender<Option<Arc<pb::PolicyUpdate>>>,
    pub ingest: mpsc::Sender<Incoming>,
    actors: Mutex<HashMap<String, Arc<ActorSlot>>>,
    pub shutdown: watch::Sender<bool>,
}

impl Hub {
    /// A hub and the receiving end of its ingest queue.
    pub fn new(cfg: HubConfig) -> (Arc<Self>, mpsc::Receiver<Incoming>) {
        let (tx, rx) = mpsc::channel(cfg.queue.max(1));
        let hub = Self {
            cfg,
            stats: Stats::default(),
            started: Instant::now(),
            policy: watch::channel(None).0,
            ingest: tx,
            actors: Mutex::new(HashMap::new()),
            shutdown: watch::channel(false).0,
        };
        (Arc::new(hub), rx)
    }

    /// Hands a new policy to every watcher.
    pub fn publish(&self, version: u64, stage: Stage, weights: Vec<u8>) {
        let u = cmappo_proto::policy_update(
            version,
            stage,
            Bytes::from(weights),
            self.cfg.rollout.preset,
        );
        self.stats.version.store(version, Ordering::Relaxed);
        self.stats
            .stage
            .store(stage.get() as u64, Ordering::Relaxed);
        self.policy.send_replace(Some(Arc::new(u)));
    }

    pub fn policy(&self) -> watch::Receiver<Option<Arc<pb::PolicyUpdate>>> {
        self.policy.subscribe()
    }

    /// The slot of `actor`, created at Join.
    pub fn join(&self, actor: &str, hostname: &str, envs: u32) -> Arc<ActorSlot> {
        let mut m = match self.actors.lock() {
            Ok(m) => m,
            Err(p) => p.into_inner(),
        };
        let slot = m.entry(actor.to_string()).or_default().clone();
        if let Ok(mut i) = slot.info.lock() {
            i.hostname = hostname.to_string();
            i.envs = envs;
            i.joins += 1;
            i.last_seen = Some(Instant::now());
        }
        slot
    }

    pub fn slot(&self, actor: &str) -> Option<Arc<ActorSlot>> {
        let m = match self.actors.lock() {
            Ok(m) => m,
            Err(p) => p.into_inner(),
        };
        m.get(actor).cloned()
    }

    /// Applies `f` to the info of `actor` (if it joined).
    pub fn with_actor(&self, actor: &str, f: impl FnOnce(&mut ActorInfo)) {
        if let Some(s) = self.slot(actor)
            && let Ok(mut i) = s.info.lock()
        {
            f(&mut i);
        }
    }

    pub fn actors(&self) -> Vec<(String, ActorInfo)> {
        let m = match self.actors.lock() {
            Ok(m) => m,
            Err(p) => p.into_inner(),
        };
        let mut v: Vec<(String, ActorInfo)> = m
            .iter()
            .filter_map(|(k, s)| s.info.lock().ok().map(|i| (k.clone(), i.clone())))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// One actor's share of `ahead_samples` (at least 16 agent-steps).
    pub fn actor_budget(&self) -> u64 {
        let streams = self.stats.streams_open.load(Ordering::Relaxed).max(1);
        (self.cfg.ahead_samples / streams).max(16)
    }

    /// Segments waiting in the ingest queue.
    pub fn queue_depth(&self) -> usize {
        self.ingest.max_capacity() - self.ingest.capacity()
    }

    /// Actors heard from in the last `secs` seconds.
    pub fn active_actors(&self, secs: f64) -> usize {
        self.actors()
            .iter()
            .filter(|(_, i)| {
                i.last_seen
                    .is_some_and(|t| t.elapsed().as_secs_f64() < secs)
            })
            .count()
    }

    /// The Prometheus text exposition of everything above.
    pub fn prometheus(&self) -> String {
        let s = &self.stats;
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let mut out = String::new();
        let mut metric = |name: &str, kind: &str, help: &str, lines: &[(String, f64)]| {
            let _ = writeln!(out, "# HELP cmappo_{name} {help}");
            let _ = writeln!(out, "# TYPE cmappo_{name} {kind}");
            for (labels, v) in lines {
                let _ = writeln!(out, "cmappo_{name}{labels} {v}");
            }
        };
        let one = |v: u64| vec![(String::new(), v as f64)];
        metric(
            "policy_version",
            "gauge",
            "Version of the published policy.",
            &one(g(&s.version)),
        );
        metric(
            "curriculum_stage",
            "gauge",
            "Curriculum stage of new episodes.",
            &one(g(&s.stage)),
        );
        metric(
            "updates_total",
            "counter",
            "Policy updates.",
            &one(g(&s.updates)),
        );
        metric(
            "samples_trained_total",
            "counter",
            "Agent-steps that went through an update.",
            &one(g(&s.samples_trained)),
        );
        metric(
            "agent_steps_received_total",
            "counter",
            "Agent-steps in chunks received.",
            &one(g(&s.agent_steps_received)),
        );
        metric(
            "segments_total",
            "counter",
            "Trajectory segments by outcome.",
            &[
                ("{outcome=\"accepted\"}".into(), g(&s.accepted) as f64),
                ("{outcome=\"stale\"}".into(), g(&s.stale) as f64),
                ("{outcome=\"rejected\"}".into(), s.rejected_total() as f64),
                ("{outcome=\"duplicate\"}".into(), g(&s.duplicates) as f64),
            ],
        );
        metric(
            "segments_received_total",
            "counter",
            "Chunks with a new sequence number.",
            &one(g(&s.received)),
        );
        metric(
            "malformed_streams_total",
            "counter",
            "Trajectory streams ended by undecodable or oversized data.",
            &one(g(&s.malformed)),
        );
        metric(
            "broken_streams_total",
            "counter",
            "Trajectory streams whose connection broke mid-stream.",
            &one(g(&s.broken)),
        );
        metric(
            "unauthenticated_total",
            "counter",
            "Calls refused for a missing or wrong token.",
            &one(g(&s.refused_auth)),
        );
        metric(
            "bytes_received_total",
            "counter",
            "Encoded bytes of trajectory chunks received.",
            &one(g(&s.bytes)),
        );
        metric(
            "ingest_queue_depth",
            "gauge",
            "Segments waiting for the training thread.",
            &one(self.queue_depth() as u64),
        );
        metric(
            "trajectory_streams",
            "gauge",
            "Open PushTrajectories streams.",
            &one(g(&s.streams_open)),
        );
        metric(
            "policy_watchers",
            "gauge",
            "Open WatchPolicy streams.",
            &one(g(&s.watchers)),
        );
        metric(
            "policy_lag",
            "gauge",
            "Policy lag (versions) of the last update's batch.",
            &[
                ("{stat=\"min\"}".into(), g(&s.lag_min) as f64),
                ("{stat=\"mean\"}".into(), f64::from_bits(g(&s.lag_mean))),
                ("{stat=\"max\"}".into(), g(&s.lag_max) as f64),
            ],
        );
        let actors = self.actors();
        let per = |f: &dyn Fn(&ActorInfo) -> u64| -> Vec<(String, f64)> {
            actors
                .iter()
                .map(|(id, i)| (format!("{{actor=\"{}\"}}", escape(id)), f(i) as f64))
                .collect()
        };
        metric(
            "actor_samples_total",
            "counter",
            "Agent-steps received per actor.",
            &per(&|i| i.samples),
        );
        metric(
            "actor_segments_total",
            "counter",
            "Segments received per actor.",
            &per(&|i| i.segments),
        );
        metric(
            "uptime_seconds",
            "gauge",
            "Seconds since the learner started.",
            &[(String::new(), self.started.elapsed().as_secs_f64())],
        );
        out
    }
}

fn escape(s: &str) -> String {
    s.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}
