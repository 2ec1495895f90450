//! What the gRPC handlers and the training thread share: the published
//! policy, the bounded ingest queue, the per-actor sequence numbers and the
//! counters behind the logs, TensorBoard and `/metrics`.

use std::collections::HashMap;
use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use cmappo_common::Stage;
use cmappo_common::trajectory::{RolloutConfig, Segment};
use cmappo_proto::pb;
use cmappo_proto::prost::bytes::Bytes;
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;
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

    /// The OpenMetrics text exposition of everything above (through
    /// `prometheus-client`: names prefixed `cmappo_`, counters suffixed
    /// `_total`, label values escaped by the crate).
    pub fn prometheus(self: &Arc<Self>) -> String {
        let mut registry = Registry::with_prefix("cmappo");
        registry.register_collector(Box::new(HubCollector(self.clone())));
        let mut out = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &registry);
        out
    }
}

/// Reads the hub's counters at every scrape (they live in atomics the
/// handlers and the training thread update).
#[derive(Debug)]
struct HubCollector(Arc<Hub>);

fn gauge(enc: &mut DescriptorEncoder<'_>, name: &str, help: &str, v: f64) -> fmt::Result {
    let m = ConstGauge::new(v);
    m.encode(enc.encode_descriptor(name, help, None, m.metric_type())?)
}

fn counter(enc: &mut DescriptorEncoder<'_>, name: &str, help: &str, v: u64) -> fmt::Result {
    let m = ConstCounter::new(v);
    m.encode(enc.encode_descriptor(name, help, None, m.metric_type())?)
}

/// One metric with a value per value of `label`.
fn family<M: EncodeMetric>(
    enc: &mut DescriptorEncoder<'_>,
    (name, help, kind): (&str, &str, MetricType),
    label: &str,
    values: impl IntoIterator<Item = (String, M)>,
) -> fmt::Result {
    let mut fam = enc.encode_descriptor(name, help, None, kind)?;
    for (l, m) in values {
        m.encode(fam.encode_family(&[(label, l.as_str())])?)?;
    }
    Ok(())
}

impl Collector for HubCollector {
    fn encode(&self, mut enc: DescriptorEncoder<'_>) -> fmt::Result {
        let hub = &self.0;
        let s = &hub.stats;
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let e = &mut enc;
        gauge(
            e,
            "policy_version",
            "Version of the published policy.",
            g(&s.version) as f64,
        )?;
        gauge(
            e,
            "curriculum_stage",
            "Curriculum stage of new episodes.",
            g(&s.stage) as f64,
        )?;
        counter(e, "updates", "Policy updates.", g(&s.updates))?;
        counter(
            e,
            "samples_trained",
            "Agent-steps that went through an update.",
            g(&s.samples_trained),
        )?;
        counter(
            e,
            "agent_steps_received",
            "Agent-steps in chunks received.",
            g(&s.agent_steps_received),
        )?;
        family(
            e,
            (
                "segments",
                "Trajectory segments by outcome.",
                MetricType::Counter,
            ),
            "outcome",
            [
                ("accepted".to_string(), ConstCounter::new(g(&s.accepted))),
                ("stale".to_string(), ConstCounter::new(g(&s.stale))),
                (
                    "rejected".to_string(),
                    ConstCounter::new(s.rejected_total()),
                ),
                ("duplicate".to_string(), ConstCounter::new(g(&s.duplicates))),
            ],
        )?;
        counter(
            e,
            "segments_received",
            "Chunks with a new sequence number.",
            g(&s.received),
        )?;
        counter(
            e,
            "malformed_streams",
            "Trajectory streams ended by undecodable or oversized data.",
            g(&s.malformed),
        )?;
        counter(
            e,
            "broken_streams",
            "Trajectory streams whose connection broke mid-stream.",
            g(&s.broken),
        )?;
        counter(
            e,
            "unauthenticated",
            "Calls refused for a missing or wrong token.",
            g(&s.refused_auth),
        )?;
        counter(
            e,
            "bytes_received",
            "Encoded bytes of trajectory chunks received.",
            g(&s.bytes),
        )?;
        gauge(
            e,
            "ingest_queue_depth",
            "Segments waiting for the training thread.",
            hub.queue_depth() as f64,
        )?;
        gauge(
            e,
            "trajectory_streams",
            "Open PushTrajectories streams.",
            g(&s.streams_open) as f64,
        )?;
        gauge(
            e,
            "policy_watchers",
            "Open WatchPolicy streams.",
            g(&s.watchers) as f64,
        )?;
        family(
            e,
            (
                "policy_lag",
                "Policy lag (versions) of the last update's batch.",
                MetricType::Gauge,
            ),
            "stat",
            [
                ("min".to_string(), ConstGauge::new(g(&s.lag_min) as f64)),
                (
                    "mean".to_string(),
                    ConstGauge::new(f64::from_bits(g(&s.lag_mean))),
                ),
                ("max".to_string(), ConstGauge::new(g(&s.lag_max) as f64)),
            ],
        )?;
        let actors = hub.actors();
        family(
            e,
            (
                "actor_samples",
                "Agent-steps received per actor.",
                MetricType::Counter,
            ),
            "actor",
            actors
                .iter()
                .map(|(id, i)| (id.clone(), ConstCounter::new(i.samples))),
        )?;
        family(
            e,
            (
                "actor_segments",
                "Segments received per actor.",
                MetricType::Counter,
            ),
            "actor",
            actors
                .iter()
                .map(|(id, i)| (id.clone(), ConstCounter::new(i.segments))),
        )?;
        gauge(
            e,
            "uptime_seconds",
            "Seconds since the learner started.",
            hub.started.elapsed().as_secs_f64(),
        )
    }
}
