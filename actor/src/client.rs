//! `actor --connect`: the actor as a gRPC client of the learner.
//!
//! Two threads of control. The stepping thread owns the [`RolloutWorker`]
//! (tensor work, off the async runtime): it switches to the newest weights
//! between steps and hands finished segments to a bounded channel, so a slow
//! learner slows the actor down instead of filling its memory. The async
//! side owns the connection: Join, WatchPolicy, PushTrajectories; it numbers
//! segments 1, 2, 3, ..., keeps every segment until the learner acknowledges
//! it, and after a lost connection reconnects with exponential backoff and
//! jitter and resends what was not acknowledged (the learner ignores
//! sequence numbers it has seen, so nothing is counted twice).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cmappo_common::Stage;
use cmappo_common::trajectory::{RolloutConfig, Segment};
use cmappo_proto::pb::learner_client::LearnerClient;
use cmappo_proto::pb::{self, JoinRequest, TrajectoryChunk, WatchRequest};
use cmappo_proto::prost::bytes::Bytes;
use cmappo_proto::{MAX_POLICY_BYTES, rollout_from_join, segment_to_wire, verify_policy_update};
use rand::Rng;
use thiserror::Error;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Request, Status};
use tracing::{debug, error, info, warn};

use crate::rollout::{RolloutError, RolloutWorker};

#[derive(Debug, Error)]
pub enum ClientError {
    #[error("--connect {url}: {msg}")]
    Url { url: String, msg: String },
    #[error("no connection to the learner for {0:?}; giving up")]
    GaveUp(Duration),
    #[error(
        "the learner's run configuration changed (config hash {old:016x} -> {new:016x}); restart the actor"
    )]
    ConfigChanged { old: u64, new: u64 },
    #[error("the learner refused this actor: {0}")]
    Refused(String),
    #[error("stepping: {0}")]
    Rollout(#[from] RolloutError),
    #[error("stepping thread: {0}")]
    Thread(String),
}

/// How to reach the learner.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// `http://host:port` or `https://host:port`.
    pub url: String,
    pub envs: usize,
    /// Shared bearer token.
    pub token: Option<String>,
    /// PEM of the CA that signed the learner's certificate (https only).
    pub tls_ca: Option<Vec<u8>>,
    /// Name to check the certificate against (default: the URL's host).
    pub tls_domain: Option<String>,
    /// Stable for the life of this actor; reconnects keep it.
    pub actor_id: String,
    /// Give up after this long without a working connection (None: never).
    pub give_up_after: Option<Duration>,
    /// Segments kept for resending at most; the stepping pauses beyond it.
    pub max_unacked: usize,
    /// Longest pause between reconnect attempts.
    pub max_backoff: Duration,
}

impl ClientOptions {
    pub fn new(url: impl Into<String>, envs: usize) -> Self {
        Self {
            url: url.into(),
            envs,
            token: None,
            tls_ca: None,
            tls_domain: None,
            actor_id: default_actor_id(),
            give_up_after: None,
            max_unacked: 64,
            max_backoff: Duration::from_secs(10),
        }
    }
}

/// `HOSTNAME-PID-RANDOM`: distinct per process, so a restarted actor never
/// reuses the sequence numbers of its previous life.
pub fn default_actor_id() -> String {
    let host: String = hostname()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '-'
            }
        })
        .take(64)
        .collect();
    let host = if host.is_empty() {
        "actor".into()
    } else {
        host
    };
    format!(
        "{host}-{}-{:08x}",
        std::process::id(),
        rand::rng().random::<u32>()
    )
}

/// The machine's name (`HOSTNAME`, else the kernel's), or "".
pub fn hostname() -> String {
    std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/proc/sys/kernel/hostname").ok())
        .map(|h| h.trim().to_string())
        .unwrap_or_default()
}

/// What the actor did, for its exit log and for tests.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClientReport {
    /// Distinct segments sent (sequence numbers used).
    pub segments_sent: u64,
    pub segments_acked: u64,
    /// Chunk sends after a reconnect.
    pub resent: u64,
    /// Segments the learner rejected (INVALID_ARGUMENT).
    pub rejected: u64,
    pub connections: u64,
    /// Weight versions applied.
    pub versions: u64,
    pub last_version: u64,
    pub agent_steps: u64,
    /// Bytes of trajectory chunks encoded (first sends only).
    pub bytes_sent: u64,
}

#[derive(Clone)]
struct Auth(Option<MetadataValue<tonic::metadata::Ascii>>);

impl Interceptor for Auth {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

type Client = LearnerClient<tonic::service::interceptor::InterceptedService<Channel, Auth>>;

/// The newest policy, handed from the connection to the stepping thread.
#[derive(Debug)]
struct Policy {
    version: u64,
    stage: Stage,
    weights: Bytes,
}

/// The stepping thread and what it shares with the connection.
struct Stepper {
    cfg_hash: u64,
    latest: Arc<Mutex<Arc<Policy>>>,
    stop: Arc<AtomicBool>,
    agent_steps: Arc<AtomicU64>,
    applied: Arc<AtomicU64>,
    handle: Option<JoinHandle<Result<(), RolloutError>>>,
}

/// How far the stepping may run ahead of the learner: agent-steps sent and
/// not acknowledged (kept current by the connection side) plus those in
/// open segments must stay under the learner's limit. Without it the open
/// segments of many envs hold several batches of old-version experience,
/// which arrives stale.
#[derive(Debug)]
struct Budget {
    unacked: AtomicU64,
    limit: AtomicU64,
}

impl Stepper {
    fn start(
        cfg: RolloutConfig,
        cfg_hash: u64,
        first: Policy,
        tx: mpsc::Sender<Segment>,
        budget: Arc<Budget>,
    ) -> Result<Self, ClientError> {
        let latest = Arc::new(Mutex::new(Arc::new(first)));
        let stop = Arc::new(AtomicBool::new(false));
        let agent_steps = Arc::new(AtomicU64::new(0));
        let applied = Arc::new(AtomicU64::new(1));
        let (l, s, a, ap) = (
            latest.clone(),
            stop.clone(),
            agent_steps.clone(),
            applied.clone(),
        );
        let handle = std::thread::Builder::new()
            .name("stepping".into())
            .spawn(move || stepping(cfg, l, s, a, ap, tx, budget))
            .map_err(|e| ClientError::Thread(e.to_string()))?;
        Ok(Self {
            cfg_hash,
            latest,
            stop,
            agent_steps,
            applied,
            handle: Some(handle),
        })
    }

    fn offer(&self, p: Policy) {
        if let Ok(mut l) = self.latest.lock() {
            *l = Arc::new(p);
        }
    }

    /// An error if the thread ended on its own.
    fn check(&mut self) -> Result<(), ClientError> {
        if self.handle.as_ref().is_some_and(|h| h.is_finished()) {
            return self.join();
        }
        Ok(())
    }

    fn join(&mut self) -> Result<(), ClientError> {
        self.stop.store(true, Ordering::Relaxed);
        match self.handle.take().map(|h| h.join()) {
            None | Some(Ok(Ok(()))) => Ok(()),
            Some(Ok(Err(e))) => Err(e.into()),
            Some(Err(_)) => Err(ClientError::Thread("panicked".into())),
        }
    }
}

fn stepping(
    cfg: RolloutConfig,
    latest: Arc<Mutex<Arc<Policy>>>,
    stop: Arc<AtomicBool>,
    agent_steps: Arc<AtomicU64>,
    applied: Arc<AtomicU64>,
    tx: mpsc::Sender<Segment>,
    budget: Arc<Budget>,
) -> Result<(), RolloutError> {
    let current = |l: &Mutex<Arc<Policy>>| l.lock().map(|p| p.clone()).ok();
    let Some(first) = current(&latest) else {
        return Ok(());
    };
    let mut worker = RolloutWorker::new(cfg, &first.weights, first.version, first.stage)?;
    let mut held = first;
    let (mut out, mut ended) = (Vec::new(), Vec::new());
    while !stop.load(Ordering::Relaxed) {
        if let Some(p) = current(&latest)
            && !Arc::ptr_eq(&p, &held)
        {
            worker.set_policy(&p.weights, p.version, p.stage, &mut out)?;
            debug!(
                version = p.version,
                stage = p.stage.get(),
                "weights switched"
            );
            applied.fetch_add(1, Ordering::Relaxed);
            held = p;
        }
        let limit = budget.limit.load(Ordering::Relaxed);
        let ahead = budget.unacked.load(Ordering::Relaxed) + worker.open_samples() as u64;
        if ahead >= limit {
            if worker.open_samples() > 0 {
                // Send what was played so it can be acknowledged.
                worker.flush(&mut out);
            } else {
                std::thread::sleep(Duration::from_millis(2));
            }
        } else {
            worker.step(&mut out, &mut ended)?;
            ended.clear();
            agent_steps.store(worker.agent_steps(), Ordering::Relaxed);
        }
        for seg in out.drain(..) {
            // Blocks while the connection side is behind: backpressure.
            if tx.blocking_send(seg).is_err() {
                return Ok(());
            }
        }
    }
    Ok(())
}

/// Connection state that survives reconnects.
struct State {
    opts: ClientOptions,
    next_seq: u64,
    /// Sent (or to be sent) and not acknowledged, oldest first, with their
    /// agent-steps.
    unacked: VecDeque<(u64, TrajectoryChunk, u64)>,
    /// Their agent-steps (`budget.unacked`) and the learner's limit on agent-steps ahead, shared with the stepping.
    budget: Arc<Budget>,
    stepper: Option<Stepper>,
    seg_tx: mpsc::Sender<Segment>,
    seg_rx: mpsc::Receiver<Segment>,
    report: ClientReport,
    max_chunk_bytes: usize,
}

/// Runs the actor until `stop` turns true (then flushes what it can for a
/// few seconds) or a fatal error.
pub async fn run(
    opts: ClientOptions,
    mut stop: watch::Receiver<bool>,
) -> Result<ClientReport, ClientError> {
    let endpoint = endpoint(&opts)?;
    let (seg_tx, seg_rx) = mpsc::channel(2);
    let mut st = State {
        next_seq: 1,
        unacked: VecDeque::new(),
        budget: Arc::new(Budget {
            unacked: AtomicU64::new(0),
            limit: AtomicU64::new(u64::MAX),
        }),
        stepper: None,
        seg_tx,
        seg_rx,
        report: ClientReport::default(),
        max_chunk_bytes: cmappo_proto::DEFAULT_MAX_CHUNK_BYTES,
        opts,
    };
    let mut backoff = Duration::from_millis(100);
    let mut last_ok = Instant::now();
    let result = loop {
        if *stop.borrow() {
            break Ok(());
        }
        let connected_before = st.report.connections;
        match session(&endpoint, &mut st, &mut stop).await {
            Ok(()) => break Ok(()),
            Err(Fail::Fatal(e)) => break Err(e),
            Err(Fail::Retry(status)) => {
                if st.report.connections > connected_before {
                    backoff = Duration::from_millis(100);
                    last_ok = Instant::now();
                }
                if let Some(limit) = st.opts.give_up_after
                    && last_ok.elapsed() > limit
                {
                    break Err(ClientError::GaveUp(limit));
                }
                // Full jitter on an exponential ceiling.
                let pause = backoff.mul_f64(rand::rng().random_range(0.5..1.0));
                warn!(error = %status, retry_in_ms = pause.as_millis() as u64, unacked = st.unacked.len(),
                      "connection to the learner lost");
                backoff = (backoff * 2).min(st.opts.max_backoff);
                tokio::select! {
                    _ = tokio::time::sleep(pause) => {}
                    _ = stop.changed() => {}
                }
            }
        }
    };
    if let Some(mut s) = st.stepper.take() {
        st.report.agent_steps = s.agent_steps.load(Ordering::Relaxed);
        st.report.versions = s.applied.load(Ordering::Relaxed);
        // Unblock a stepping thread waiting on the full channel.
        st.seg_rx.close();
        s.join()?;
    }
    info!(actor = %st.opts.actor_id, sent = st.report.segments_sent, acked = st.report.segments_acked,
          resent = st.report.resent, unacked = st.unacked.len(), connections = st.report.connections,
          agent_steps = st.report.agent_steps, "actor stopped");
    result.map(|()| st.report)
}

enum Fail {
    Retry(Status),
    Fatal(ClientError),
}

impl From<Status> for Fail {
    fn from(s: Status) -> Self {
        Fail::Retry(s)
    }
}

fn endpoint(opts: &ClientOptions) -> Result<Endpoint, ClientError> {
    let bad = |msg: String| ClientError::Url {
        url: opts.url.clone(),
        msg,
    };
    let mut ep = Endpoint::from_shared(opts.url.clone())
        .map_err(|e| bad(e.to_string()))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(20))
        .keep_alive_timeout(Duration::from_secs(20));
    if opts.url.starts_with("https://") {
        let mut tls = ClientTlsConfig::new();
        if let Some(ca) = &opts.tls_ca {
            tls = tls.ca_certificate(Certificate::from_pem(ca));
        }
        if let Some(d) = &opts.tls_domain {
            tls = tls.domain_name(d.clone());
        }
        ep = ep.tls_config(tls).map_err(|e| bad(e.to_string()))?;
    } else if opts.tls_ca.is_some() {
        return Err(bad("--tls-ca needs an https:// URL".into()));
    } else if !opts.url.starts_with("http://") {
        return Err(bad("expected http://HOST:PORT or https://HOST:PORT".into()));
    }
    Ok(ep)
}

fn transport(e: tonic::transport::Error) -> Fail {
    // Print the whole chain: the TLS reason is in the sources.
    let mut msg = e.to_string();
    let mut src = std::error::Error::source(&e);
    while let Some(s) = src {
        msg.push_str(": ");
        msg.push_str(&s.to_string());
        src = s.source();
    }
    Fail::Retry(Status::unavailable(msg))
}

/// One connection, from connect to its end: `Ok` once a stop was asked
/// (and the flush is done), `Err` when the connection failed.
async fn session(
    endpoint: &Endpoint,
    st: &mut State,
    stop: &mut watch::Receiver<bool>,
) -> Result<(), Fail> {
    let channel = tokio::select! {
        c = endpoint.connect() => c.map_err(transport)?,
        _ = stop.changed() => return Ok(()),
    };
    let auth = match &st.opts.token {
        Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| {
            Fail::Fatal(ClientError::Refused("the token is not valid ASCII".into()))
        })?),
        None => None,
    };
    let mut client: Client = LearnerClient::with_interceptor(channel, Auth(auth))
        .max_decoding_message_size(MAX_POLICY_BYTES + 4096);
    let hostname = hostname();
    let reply = client
        .join(JoinRequest {
            actor_id: st.opts.actor_id.clone(),
            envs: st.opts.envs as u32,
            hostname,
            build: env!("CARGO_PKG_VERSION").into(),
        })
        .await
        .map_err(|s| match s.code() {
            Code::Unauthenticated | Code::PermissionDenied => {
                Fail::Fatal(ClientError::Refused(s.message().to_string()))
            }
            _ => Fail::Retry(s),
        })?
        .into_inner();
    let cfg = rollout_from_join(&reply, st.opts.envs)
        .map_err(|e| Fail::Fatal(ClientError::Refused(e.to_string())))?;
    if let Some(s) = &st.stepper
        && s.cfg_hash != reply.config_hash
    {
        return Err(Fail::Fatal(ClientError::ConfigChanged {
            old: s.cfg_hash,
            new: reply.config_hash,
        }));
    }
    st.report.connections += 1;
    st.max_chunk_bytes = (reply.max_message_bytes as usize).max(1024);
    client = client.max_encoding_message_size(st.max_chunk_bytes);
    let limit = if reply.max_unacked_samples == 0 {
        u64::MAX
    } else {
        reply.max_unacked_samples
    };
    st.budget.limit.store(limit, Ordering::Relaxed);
    st.ack(reply.last_seq);
    // A restarted actor with the same id continues past what the learner saw.
    st.next_seq = st.next_seq.max(reply.last_seq + 1);
    info!(actor = %st.opts.actor_id, learner = %st.opts.url, preset = %cfg.preset, last_seq = reply.last_seq,
          resend = st.unacked.len(), "joined");

    let mut updates = client
        .watch_policy(WatchRequest {
            actor_id: st.opts.actor_id.clone(),
        })
        .await?
        .into_inner();
    if st.stepper.is_none() {
        let first = tokio::select! {
            m = updates.message() => m?,
            _ = stop.changed() => return Ok(()),
        };
        let Some(u) = first else {
            return Err(Fail::Retry(Status::unavailable("policy stream ended")));
        };
        let p = policy_of(&u, &cfg)?;
        st.report.last_version = p.version;
        st.stepper = Some(
            Stepper::start(
                cfg.clone(),
                reply.config_hash,
                p,
                st.seg_tx.clone(),
                st.budget.clone(),
            )
            .map_err(Fail::Fatal)?,
        );
    }

    let (req_tx, req_rx) = mpsc::channel::<TrajectoryChunk>(8);
    let mut acks = client
        .push_trajectories(ReceiverStream::new(req_rx))
        .await?
        .into_inner();
    // Everything not acknowledged goes (again) first, oldest first.
    let mut to_send: VecDeque<TrajectoryChunk> =
        st.unacked.iter().map(|(_, c, _)| c.clone()).collect();
    st.report.resent += to_send.len() as u64;
    let mut health = tokio::time::interval(Duration::from_millis(500));
    let mut stopping: Option<Instant> = None;
    loop {
        if let Some(t) = stopping
            && (st.unacked.is_empty() || t.elapsed() > Duration::from_secs(3))
        {
            return Ok(());
        }
        // The stepping keeps to the sample budget; this caps the count.
        let room = st.unacked.len() < st.opts.max_unacked && stopping.is_none();
        tokio::select! {
            biased;
            _ = stop.changed(), if stopping.is_none() => {
                if let Some(s) = &st.stepper {
                    s.stop.store(true, Ordering::Relaxed);
                }
                // What the stepping thread already produced still goes out.
                while let Ok(seg) = st.seg_rx.try_recv() {
                    to_send.push_back(st.chunk(&seg));
                }
                stopping = Some(Instant::now());
            }
            ack = acks.message() => match ack {
                Ok(Some(a)) => {
                    st.ack(a.acked_seq);
                    if a.max_unacked_samples > 0 {
                        st.budget.limit.store(a.max_unacked_samples, Ordering::Relaxed);
                    }
                }
                Ok(None) => return Err(Fail::Retry(Status::unavailable("the learner closed the trajectory stream"))),
                Err(s) if s.code() == Code::InvalidArgument => {
                    // The learner counted that chunk as rejected; the next Join's
                    // last_seq covers it, so it is not sent again.
                    st.report.rejected += 1;
                    error!(error = %s.message(), "the learner rejected a segment");
                    return Err(Fail::Retry(s));
                }
                Err(s) => return Err(Fail::Retry(s)),
            },
            u = updates.message() => match u {
                Ok(Some(u)) => {
                    let p = policy_of(&u, &cfg)?;
                    st.report.last_version = p.version;
                    if let Some(s) = &st.stepper {
                        s.offer(p);
                    }
                }
                Ok(None) => return Err(Fail::Retry(Status::unavailable("policy stream ended"))),
                Err(s) => return Err(Fail::Retry(s)),
            },
            seg = st.seg_rx.recv(), if room => {
                if let Some(seg) = seg {
                    to_send.push_back(st.chunk(&seg));
                }
            }
            permit = req_tx.reserve(), if !to_send.is_empty() => {
                let Ok(permit) = permit else {
                    return Err(Fail::Retry(Status::unavailable("trajectory stream closed")));
                };
                if let Some(c) = to_send.pop_front() {
                    permit.send(c);
                }
            }
            _ = health.tick() => {
                if let Some(s) = &mut st.stepper {
                    s.check().map_err(Fail::Fatal)?;
                    st.report.agent_steps = s.agent_steps.load(Ordering::Relaxed);
                }
            }
        }
    }
}

impl State {
    /// Forgets every segment up to `seq`: the learner has it.
    fn ack(&mut self, seq: u64) {
        while let Some((s, _, n)) = self.unacked.front() {
            if *s > seq {
                break;
            }
            self.budget.unacked.fetch_sub(*n, Ordering::Relaxed);
            self.unacked.pop_front();
            self.report.segments_acked += 1;
        }
    }

    /// Numbers a new segment and keeps it until acknowledged.
    fn chunk(&mut self, seg: &Segment) -> TrajectoryChunk {
        let c = TrajectoryChunk {
            actor_id: self.opts.actor_id.clone(),
            seq: self.next_seq,
            segment: Some(segment_to_wire(seg)),
        };
        self.next_seq += 1;
        self.report.segments_sent += 1;
        self.report.bytes_sent += cmappo_proto::prost::Message::encoded_len(&c) as u64;
        let n = seg.samples() as u64;
        self.budget.unacked.fetch_add(n, Ordering::Relaxed);
        self.unacked.push_back((c.seq, c.clone(), n));
        c
    }
}

fn policy_of(u: &pb::PolicyUpdate, cfg: &RolloutConfig) -> Result<Policy, Fail> {
    let stage = verify_policy_update(u, cfg.preset)
        .map_err(|e| Fail::Fatal(ClientError::Refused(format!("policy update: {e}"))))?;
    Ok(Policy {
        version: u.version,
        stage,
        weights: u.weights.clone(),
    })
}
