//! The gRPC server: `cmappo.v1.Learner` behind a bearer-token check, the
//! standard health service, optional TLS (rustls), and an optional
//! Prometheus text endpoint. Handlers validate and queue; the training
//! thread (see `run`) does all tensor work.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use cmappo_proto::pb::learner_server::{Learner, LearnerServer};
use cmappo_proto::pb::{
    JoinReply, JoinRequest, PolicyUpdate, PushAck, TrajectoryChunk, WatchRequest,
};
use cmappo_proto::prost::Message as _;
use cmappo_proto::{
    MAX_POLICY_BYTES, SERVICE_NAME, check_actor_id, join_from_wire, rollout_to_join,
    segment_from_wire,
};
use thiserror::Error;
use tokio::net::TcpListener;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, ServerTlsConfig};
use tonic::{Request, Response, Status, Streaming};
use tracing::{debug, info, warn};

use super::hub::{Hub, Incoming};

#[derive(Debug, Error)]
pub enum ServiceError {
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("TLS: {0}")]
    Tls(String),
}

/// Why a call is refused or a stream ended: the one place that decides
/// each gRPC status code of the handlers.
#[derive(Debug, Error)]
pub enum HandlerError {
    #[error("wrong bearer token")]
    WrongToken,
    #[error("missing bearer token: send `authorization: Bearer <token>` (actor --token)")]
    MissingToken,
    /// A request that fails validation (`proto::convert`, or the stream's
    /// own rules below).
    #[error(transparent)]
    Wire(#[from] cmappo_proto::WireError),
    #[error("chunk {seq}: actor_id changed within the stream ({from} -> {to})")]
    ActorChanged { seq: u64, from: String, to: String },
    #[error("seq: 0, sequence numbers start at 1")]
    SeqZero,
    #[error("chunk {seq}: {source}")]
    Segment {
        seq: u64,
        #[source]
        source: cmappo_proto::WireError,
    },
    #[error("actor {0} has not joined: call Join first")]
    NotJoined(String),
    #[error("the learner is shutting down")]
    ShuttingDown,
    /// What the transport reported on an inbound stream (undecodable or
    /// oversized data, or a broken connection): passed on as it came.
    #[error("{}", .0.message())]
    Inbound(Status),
}

impl From<HandlerError> for Status {
    fn from(e: HandlerError) -> Status {
        let msg = e.to_string();
        match e {
            HandlerError::WrongToken | HandlerError::MissingToken => Status::unauthenticated(msg),
            HandlerError::Wire(_)
            | HandlerError::ActorChanged { .. }
            | HandlerError::SeqZero
            | HandlerError::Segment { .. } => Status::invalid_argument(msg),
            HandlerError::NotJoined(_) => Status::failed_precondition(msg),
            HandlerError::ShuttingDown => Status::unavailable(msg),
            HandlerError::Inbound(s) => s,
        }
    }
}

/// Whether an inbound stream's error is bad data (undecodable: INTERNAL,
/// tonic's decode error; oversized: OUT_OF_RANGE) rather than a connection
/// that broke (an actor killed or cut off: the transport's other codes).
fn is_bad_data(s: &Status) -> bool {
    matches!(s.code(), tonic::Code::Internal | tonic::Code::OutOfRange)
}

/// Where and how to listen.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub listen: SocketAddr,
    /// PEM certificate chain and private key: serve https.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
    /// Serve Prometheus text on http://ADDR/metrics.
    pub metrics: Option<SocketAddr>,
}

/// A running server.
#[derive(Debug)]
pub struct Running {
    pub addr: SocketAddr,
    pub metrics_addr: Option<SocketAddr>,
    pub task: JoinHandle<Result<(), tonic::transport::Error>>,
    health: tonic_health::server::HealthReporter,
}

impl Running {
    /// Reports NOT_SERVING, ends every stream and waits (at most `grace`)
    /// for the server to stop.
    pub async fn stop(self, hub: &Hub, grace: Duration) {
        self.health
            .set_service_status(SERVICE_NAME, tonic_health::ServingStatus::NotServing)
            .await;
        self.health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        hub.shutdown.send_replace(true);
        match tokio::time::timeout(grace, self.task).await {
            Ok(Ok(Ok(()))) => debug!("gRPC server stopped"),
            Ok(Ok(Err(e))) => warn!(error = %e, "gRPC server ended with an error"),
            Ok(Err(e)) => warn!(error = %e, "gRPC server task failed"),
            Err(_) => warn!("gRPC server did not stop within {grace:?}; leaving it"),
        }
    }
}

/// Constant-time comparison, so the check does not leak the token's prefix.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[derive(Clone)]
struct Auth {
    token: Option<Arc<str>>,
    hub: Arc<Hub>,
}

impl Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else {
            return Ok(req);
        };
        let given = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(t) if same(t.as_bytes(), token.as_bytes()) => Ok(req),
            Some(_) => {
                self.hub.stats.refused_auth.fetch_add(1, Ordering::Relaxed);
                Err(HandlerError::WrongToken.into())
            }
            None => {
                self.hub.stats.refused_auth.fetch_add(1, Ordering::Relaxed);
                Err(HandlerError::MissingToken.into())
            }
        }
    }
}

struct Service {
    hub: Arc<Hub>,
}

type Stream<T> = Pin<Box<dyn tokio_stream::Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for Service {
    async fn join(&self, req: Request<JoinRequest>) -> Result<Response<JoinReply>, Status> {
        let r = join_from_wire(req.into_inner()).map_err(HandlerError::from)?;
        let hostname = r.hostname;
        let slot = self.hub.join(&r.actor_id, &hostname, r.envs);
        let last_seq = *slot.last_seq.lock().await;
        let joins = self.hub.stats.joins.fetch_add(1, Ordering::Relaxed) + 1;
        let mut rc = self.hub.cfg.rollout.clone();
        // Distinct environments per actor and per join, fixed by the run seed.
        rc.seed = rc.seed ^ fnv(r.actor_id.as_bytes()) ^ joins.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        info!(actor = %r.actor_id, hostname = %hostname, envs = r.envs, build = %r.build, last_seq, "actor joined");
        Ok(Response::new(rollout_to_join(
            &rc,
            last_seq,
            self.hub.cfg.max_chunk_bytes,
            self.hub.actor_budget(),
            env!("CARGO_PKG_VERSION"),
        )))
    }

    type WatchPolicyStream = Stream<PolicyUpdate>;

    async fn watch_policy(
        &self,
        req: Request<WatchRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        let actor = req.into_inner().actor_id;
        check_actor_id(&actor).map_err(HandlerError::from)?;
        let mut policy = self.hub.policy();
        policy.mark_changed();
        let mut shutdown = self.hub.shutdown.subscribe();
        let hub = self.hub.clone();
        let (tx, rx) = mpsc::channel(2);
        tokio::spawn(async move {
            hub.stats.watchers.fetch_add(1, Ordering::Relaxed);
            loop {
                tokio::select! {
                    c = policy.changed() => if c.is_err() { break },
                    _ = shutdown.changed() => break,
                    _ = tx.closed() => break,
                }
                let current = policy.borrow_and_update().clone();
                if let Some(u) = current
                    && tx.send(Ok((*u).clone())).await.is_err()
                {
                    break;
                }
            }
            hub.stats.watchers.fetch_sub(1, Ordering::Relaxed);
            debug!(actor = %actor, "policy watch ended");
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type PushTrajectoriesStream = Stream<PushAck>;

    async fn push_trajectories(
        &self,
        req: Request<Streaming<TrajectoryChunk>>,
    ) -> Result<Response<Self::PushTrajectoriesStream>, Status> {
        let inbound = req.into_inner();
        let (tx, rx) = mpsc::channel(16);
        let hub = self.hub.clone();
        tokio::spawn(async move {
            hub.stats.streams_open.fetch_add(1, Ordering::Relaxed);
            if let Err(e) = pump(&hub, inbound, &tx).await {
                let _ = tx.send(Err(e.into())).await;
            }
            hub.stats.streams_open.fetch_sub(1, Ordering::Relaxed);
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

fn fnv(b: &[u8]) -> u64 {
    b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| {
        (h ^ x as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Reads one actor's trajectory stream until it ends: duplicates are
/// acknowledged and ignored, bad chunks end the stream with
/// INVALID_ARGUMENT, good ones wait for room in the ingest queue (this is
/// where backpressure reaches the actor: we stop reading, HTTP/2 flow
/// control does the rest).
async fn pump(
    hub: &Hub,
    mut inbound: Streaming<TrajectoryChunk>,
    tx: &mpsc::Sender<Result<PushAck, Status>>,
) -> Result<(), HandlerError> {
    let mut shutdown = hub.shutdown.subscribe();
    let mut actor: Option<(Arc<str>, Arc<super::hub::ActorSlot>)> = None;
    let mut pending_ack: Option<u64> = None;
    let stats = &hub.stats;
    loop {
        let ack = |seq| PushAck {
            acked_seq: seq,
            version: stats.version.load(Ordering::Relaxed),
            max_unacked_samples: hub.actor_budget(),
        };
        let msg = tokio::select! {
            biased;
            _ = shutdown.changed() => return Err(HandlerError::ShuttingDown),
            permit = tx.reserve(), if pending_ack.is_some() => {
                let Ok(permit) = permit else { return Ok(()) };
                if let Some(seq) = pending_ack.take() {
                    permit.send(Ok(ack(seq)));
                }
                continue;
            }
            m = inbound.message() => m,
        };
        let mut chunk = match msg {
            Ok(Some(c)) => c,
            Ok(None) => {
                // The actor closed its side; the last ack still goes out.
                if let Some(seq) = pending_ack {
                    let _ = tx.send(Ok(ack(seq))).await;
                }
                return Ok(());
            }
            Err(status) if is_bad_data(&status) => {
                stats.malformed.fetch_add(1, Ordering::Relaxed);
                warn!(code = ?status.code(), error = %status.message(), "trajectory stream ended by bad data");
                return Err(HandlerError::Inbound(status));
            }
            Err(status) => {
                stats.broken.fetch_add(1, Ordering::Relaxed);
                info!(code = ?status.code(), error = %status.message(), "trajectory stream broken (actor gone or cut off)");
                return Err(HandlerError::Inbound(status));
            }
        };
        let (id, slot) = match &actor {
            Some((id, slot)) => {
                if chunk.actor_id != **id {
                    stats.rejected.fetch_add(1, Ordering::Relaxed);
                    return Err(HandlerError::ActorChanged {
                        seq: chunk.seq,
                        from: id.to_string(),
                        to: chunk.actor_id,
                    });
                }
                (id.clone(), slot.clone())
            }
            None => {
                check_actor_id(&chunk.actor_id)?;
                let Some(slot) = hub.slot(&chunk.actor_id) else {
                    return Err(HandlerError::NotJoined(chunk.actor_id));
                };
                let id: Arc<str> = chunk.actor_id.as_str().into();
                actor = Some((id.clone(), slot.clone()));
                (id, slot)
            }
        };
        if chunk.seq == 0 {
            stats.rejected.fetch_add(1, Ordering::Relaxed);
            return Err(HandlerError::SeqZero);
        }
        let mut last = slot.last_seq.lock().await;
        if chunk.seq <= *last {
            stats.duplicates.fetch_add(1, Ordering::Relaxed);
            pending_ack = Some(*last);
            continue;
        }
        stats.received.fetch_add(1, Ordering::Relaxed);
        stats
            .bytes
            .fetch_add(chunk.encoded_len() as u64, Ordering::Relaxed);
        let seg = match chunk.segment.take() {
            None => Err(cmappo_proto::WireError {
                field: "segment".into(),
                msg: "missing".into(),
            }),
            Some(w) => segment_from_wire(w, &hub.cfg.rollout),
        };
        let seg = match seg {
            Ok(s) => s,
            Err(e) => {
                *last = chunk.seq;
                stats.rejected.fetch_add(1, Ordering::Relaxed);
                hub.with_actor(&id, |i| i.rejected += 1);
                warn!(actor = %id, seq = chunk.seq, error = %e, "segment rejected");
                return Err(HandlerError::Segment {
                    seq: chunk.seq,
                    source: e,
                });
            }
        };
        let samples = seg.samples() as u64;
        stats
            .agent_steps_received
            .fetch_add(samples, Ordering::Relaxed);
        hub.with_actor(&id, |i| {
            i.segments += 1;
            i.samples += samples;
            i.last_seen = Some(Instant::now());
        });
        let item = Incoming {
            actor: id.clone(),
            seq: chunk.seq,
            segment: seg,
        };
        tokio::select! {
            r = hub.ingest.send(item) => if r.is_err() {
                return Err(HandlerError::ShuttingDown);
            },
            _ = shutdown.changed() => return Err(HandlerError::ShuttingDown),
        }
        *last = chunk.seq;
        pending_ack = Some(chunk.seq);
    }
}

/// Binds, then serves until the hub's shutdown flag is set.
pub async fn start(hub: Arc<Hub>, opts: &ServeOptions) -> Result<Running, ServiceError> {
    let listener = TcpListener::bind(opts.listen)
        .await
        .map_err(|source| ServiceError::Bind {
            addr: opts.listen,
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| ServiceError::Bind {
        addr: opts.listen,
        source,
    })?;
    let metrics_addr = match opts.metrics {
        Some(m) => Some(serve_metrics(hub.clone(), m).await?),
        None => None,
    };
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_service_status(SERVICE_NAME, tonic_health::ServingStatus::Serving)
        .await;
    health
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;
    let learner = LearnerServer::new(Service { hub: hub.clone() })
        .max_decoding_message_size(hub.cfg.max_chunk_bytes)
        .max_encoding_message_size(MAX_POLICY_BYTES + 4096);
    let auth = Auth {
        token: hub.cfg.token.as_deref().map(Arc::from),
        hub: hub.clone(),
    };
    let mut builder = tonic::transport::Server::builder()
        .tcp_nodelay(true)
        .http2_keepalive_interval(Some(Duration::from_secs(20)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)));
    if let Some((cert, key)) = &opts.tls {
        builder = builder
            .tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))
            .map_err(|e| ServiceError::Tls(e.to_string()))?;
    }
    let router = builder
        .add_service(health_service)
        .add_service(InterceptedService::new(learner, auth));
    let mut stop = hub.shutdown.subscribe();
    let incoming = TcpListenerStream::new(listener);
    let task = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async move {
        let _ = stop.wait_for(|s| *s).await;
    }));
    info!(%addr, tls = opts.tls.is_some(), token = hub.cfg.token.is_some(), "gRPC server listening");
    Ok(Running {
        addr,
        metrics_addr,
        task,
        health,
    })
}

/// `GET /metrics` (OpenMetrics text from [`Hub::prometheus`]) and `GET
/// /healthz` on an axum router; everything else 404. Stops with the service.
async fn serve_metrics(hub: Arc<Hub>, addr: SocketAddr) -> Result<SocketAddr, ServiceError> {
    use axum::http::header::CONTENT_TYPE;
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|source| ServiceError::Bind { addr, source })?;
    let local = listener
        .local_addr()
        .map_err(|source| ServiceError::Bind { addr, source })?;
    let mut stop = hub.shutdown.subscribe();
    let scraped = hub.clone();
    let app = axum::Router::new()
        .route(
            "/metrics",
            axum::routing::get(move || {
                let hub = scraped.clone();
                async move {
                    (
                        [(
                            CONTENT_TYPE,
                            "application/openmetrics-text; version=1.0.0; charset=utf-8",
                        )],
                        hub.prometheus(),
                    )
                }
            }),
        )
        .route("/healthz", axum::routing::get(|| async { "ok\n" }));
    tokio::spawn(async move {
        let stopped = async move {
            let _ = stop.changed().await;
        };
        if let Err(e) = axum::serve(listener, app)
            .with_graceful_shutdown(stopped)
            .await
        {
            warn!(error = %e, "the metrics endpoint stopped");
        }
    });
    info!(addr = %local, "Prometheus metrics at http://{local}/metrics");
    Ok(local)
}
