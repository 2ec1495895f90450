//! The distributed service with real processes on 127.0.0.1 (port 0 unless
//! a restart needs the same port): two actors and a learner train; actors and
//! the learner die and come back; bad input, missing tokens and untrusted
//! TLS are refused while a good actor keeps training; 16 connections stream
//! at full speed and every segment is counted exactly once.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests fail loudly

mod util;

use std::collections::HashMap;
use std::fs;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use cmappo_actor::rollout::RolloutWorker;
use cmappo_common::trajectory::Segment;
use cmappo_proto::pb::learner_client::LearnerClient;
use cmappo_proto::pb::{self, JoinRequest, PushAck, TrajectoryChunk, WatchRequest};
use cmappo_proto::{rollout_from_join, segment_to_wire, verify_policy_update};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Request};
use util::{
    Proc, latest_state, metrics, peak_rss_kib, run, scratch, serve_info, tail, try_latest_state,
    wait_for,
};

const LEARNER: &str = env!("CARGO_BIN_EXE_learner");

/// The `actor` binary sits beside `learner` (`cargo test --workspace`
/// builds both).
fn actor_bin() -> String {
    let p = Path::new(LEARNER).with_file_name("actor");
    assert!(
        p.exists(),
        "{} is missing: run the tests with `cargo test --workspace` (or build -p cmappo-actor first)",
        p.display()
    );
    p.to_str().unwrap().to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `learner serve --preset smoke` with metrics on a free port.
fn serve(dir: &Path, name: &str, extra: &[&str]) -> Proc {
    let rd = dir.join("run");
    let mut args = vec![
        "serve",
        "--preset",
        "smoke",
        "--run-dir",
        s(&rd),
        "--metrics",
        "127.0.0.1:0",
    ];
    args.extend_from_slice(extra);
    if !extra.contains(&"--listen") {
        args.extend_from_slice(&["--listen", "127.0.0.1:0"]);
    }
    Proc::spawn(name, LEARNER, &args, &dir.join(format!("{name}.log")))
}

fn actor(dir: &Path, name: &str, url: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["--connect", url, "--envs", "4"];
    args.extend_from_slice(extra);
    Proc::spawn(name, &actor_bin(), &args, &dir.join(format!("{name}.log")))
}

fn metric(m: &HashMap<String, f64>, k: &str) -> f64 {
    m.get(k).copied().unwrap_or(0.0)
}

fn actor_samples(m: &HashMap<String, f64>, id: &str) -> f64 {
    metric(m, &format!("cmappo_actor_samples_total{{actor=\"{id}\"}}"))
}

fn summary(p: &Proc) -> serde_json::Value {
    serde_json::from_str(&p.stdout())
        .unwrap_or_else(|e| panic!("{}: no summary on stdout ({e}): {}", p.name, p.stdout()))
}

#[test]
fn two_actors_train_the_learner_and_the_checkpoint_evaluates() {
    let dir = scratch("service_two_actors");
    let rd = dir.join("run");
    let mut learner = serve(
        &dir,
        "learner",
        &["--max-samples", "6000", "--token", "two-actors"],
    );
    let (url, _) = serve_info(&rd, 30.0);
    let mut a = actor(
        &dir,
        "actor-a",
        &url,
        &["--token", "two-actors", "--actor-id", "a-one"],
    );
    let mut b = actor(
        &dir,
        "actor-b",
        &url,
        &["--token", "two-actors", "--actor-id", "a-two"],
    );
    let status = learner.wait(240.0);
    assert!(
        status.success(),
        "learner: {status}\n{}",
        tail(&learner.logs(), 30)
    );
    let sum = summary(&learner);
    assert!(sum["version"].as_u64().unwrap() >= 3, "{sum}");
    let actors = sum["wire"]["actors"].as_array().unwrap();
    for id in ["a-one", "a-two"] {
        let a = actors
            .iter()
            .find(|a| a["actor_id"] == id)
            .unwrap_or_else(|| panic!("{id} missing: {sum}"));
        assert!(
            a["accepted"].as_u64().unwrap() > 0,
            "{id} contributed nothing: {sum}"
        );
    }
    assert_eq!(sum["wire"]["segments_rejected"], 0, "{sum}");
    // The actors outlive the learner (retrying), then stop cleanly.
    assert!(
        a.running() && b.running(),
        "an actor exited with the learner"
    );
    a.terminate(20.0);
    b.terminate(20.0);
    for p in [&a, &b] {
        let log = p.logs();
        let line = log
            .lines()
            .find(|l| l.contains("actor finished"))
            .unwrap_or_else(|| panic!("{}", tail(&log, 20)));
        let versions: u64 = field(line, "versions").parse().unwrap();
        assert!(
            versions >= 2,
            "{} applied {versions} weight versions: {line}",
            p.name
        );
    }
    eval_small(&rd, 1, 3, 8, 50, &[]);
}

/// A run of the `goals-privileged` preset through the service: its actor
/// learns the preset from the join and sends the true map with every
/// segment, the learner accepts them all (its critic reads the map as a
/// sixth plane), and the checkpoint acts as a goal-level policy in `eval`.
#[test]
fn a_privileged_critic_trains_through_the_service() {
    use cmappo_common::preset::ModelPreset;
    let dir = scratch("service_privileged");
    let rd = dir.join("run");
    let mut c = cmappo_learner::config::TrainConfig::table1_goals();
    c.model = ModelPreset::GoalsPrivileged;
    c.env.height = 10;
    c.env.width = 10;
    c.env.max_steps = 60;
    c.agents_max = 2;
    c.envs_per_actor = 4;
    c.ppo.batch = 600;
    c.ppo.minibatch = 64;
    c.goals.decide_every = 5;
    c.validate().unwrap();
    let cfg = dir.join("privileged.json");
    fs::write(&cfg, serde_json::to_string_pretty(&c).unwrap()).unwrap();
    let mut learner = Proc::spawn(
        "learner",
        LEARNER,
        &[
            "serve",
            "--config",
            s(&cfg),
            "--run-dir",
            s(&rd),
            "--max-samples",
            "1800",
            "--listen",
            "127.0.0.1:0",
        ],
        &dir.join("learner.log"),
    );
    let (url, _) = serve_info(&rd, 30.0);
    let mut a = actor(&dir, "actor", &url, &["--actor-id", "privileged"]);
    let status = learner.wait(240.0);
    assert!(
        status.success(),
        "learner: {status}\n{}",
        tail(&learner.logs(), 30)
    );
    let sum = summary(&learner);
    assert!(sum["version"].as_u64().unwrap() >= 2, "{sum}");
    assert!(
        sum["wire"]["segments_accepted"].as_u64().unwrap() > 0,
        "{sum}"
    );
    assert_eq!(sum["wire"]["segments_rejected"], 0, "{sum}");
    a.terminate(20.0);
    let out = dir.join("eval");
    eval_small(&rd, 2, 2, 10, 60, &["--out", s(&out)]);
    let table = fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(table.contains("goal-level"), "{table}");
}

/// `learner eval` of the run in `rd` on `episodes` small stage-1 offices
/// of `agents` agents, `size` x `size`, truncated after `max_steps` (and
/// `extra` arguments); it must succeed.
fn eval_small(
    rd: &Path,
    agents: usize,
    episodes: usize,
    size: usize,
    max_steps: u32,
    extra: &[&str],
) {
    let [agents, episodes, size, max_steps] =
        [agents, episodes, size, max_steps as usize].map(|n| n.to_string());
    let mut args = vec![
        "eval",
        "--policy",
        s(rd),
        "--maps",
        "office",
        "--agents",
        &agents,
        "--episodes",
        &episodes,
        "--height",
        &size,
        "--width",
        &size,
        "--stage",
        "1",
        "--max-steps",
        &max_steps,
    ];
    args.extend_from_slice(extra);
    run(LEARNER, &args).success();
}

/// `key=value` out of a tracing line.
fn field<'a>(line: &'a str, key: &str) -> &'a str {
    let k = format!("{key}=");
    let start = line
        .find(&k)
        .unwrap_or_else(|| panic!("{key} not in {line}"))
        + k.len();
    line[start..]
        .split_whitespace()
        .next()
        .unwrap()
        .trim_matches('"')
}

#[test]
fn actors_and_the_learner_die_and_come_back() {
    let dir = scratch("service_faults");
    let rd = dir.join("run");
    let mut learner = serve(&dir, "learner", &["--checkpoint-every", "3"]);
    let (url, maddr) = serve_info(&rd, 30.0);
    let maddr = maddr.unwrap();
    let port = url.rsplit(':').next().unwrap().to_string();
    let mut a = actor(&dir, "actor-a", &url, &["--actor-id", "fa-a"]);
    let mut b = actor(&dir, "actor-b", &url, &["--actor-id", "fa-b"]);
    let m = wait_for("both actors contributing", 120.0, || {
        let m = metrics(&maddr)?;
        (actor_samples(&m, "fa-a") > 0.0
            && actor_samples(&m, "fa-b") > 0.0
            && metric(&m, "cmappo_policy_version") >= 3.0)
            .then_some(m)
    });

    // kill -9 one actor: training goes on with the other.
    a.kill9();
    let v0 = metric(&m, "cmappo_policy_version");
    let b0 = actor_samples(&metrics(&maddr).unwrap(), "fa-b");
    let m = wait_for("training on the remaining actor", 120.0, || {
        let m = metrics(&maddr)?;
        (metric(&m, "cmappo_policy_version") >= v0 + 3.0 && actor_samples(&m, "fa-b") > b0)
            .then_some(m)
    });
    // It comes back under the same id (its sequence numbers continue past
    // what the learner has seen) and contributes again.
    let a_before = actor_samples(&m, "fa-a");
    let mut a = actor(&dir, "actor-a2", &url, &["--actor-id", "fa-a"]);
    wait_for("the restarted actor contributing", 120.0, || {
        let m = metrics(&maddr)?;
        (actor_samples(&m, "fa-a") > a_before + 50.0).then_some(())
    });

    // kill -9 the learner after a checkpoint: actors keep retrying.
    wait_for("a checkpoint", 120.0, || try_latest_state(&rd));
    learner.kill9();
    let ckpt_version = latest_version(&rd);
    std::thread::sleep(Duration::from_secs(2));
    assert!(a.running() && b.running(), "an actor died with the learner");
    fs::remove_file(rd.join("serve.json")).unwrap();

    // Restart it on the same port with --resume: the version continues from
    // the checkpoint and the actors reconnect by themselves.
    let listen = format!("127.0.0.1:{port}");
    let mut learner = serve(
        &dir,
        "learner2",
        &["--resume", "--checkpoint-every", "3", "--listen", &listen],
    );
    let (_, maddr) = serve_info(&rd, 30.0);
    let maddr = maddr.unwrap();
    let m = wait_for("both actors back and new versions", 120.0, || {
        let m = metrics(&maddr)?;
        (actor_samples(&m, "fa-a") > 0.0
            && actor_samples(&m, "fa-b") > 0.0
            && metric(&m, "cmappo_policy_version") >= ckpt_version as f64 + 2.0)
            .then_some(m)
    });
    let logs = learner.logs();
    let resumed = logs
        .lines()
        .find(|l| l.contains("resumed"))
        .unwrap_or_else(|| panic!("{}", tail(&logs, 20)));
    assert_eq!(
        field(resumed, "version"),
        ckpt_version.to_string(),
        "{resumed}"
    );
    eprintln!(
        "faults: checkpoint version {ckpt_version}, after restart {}",
        metric(&m, "cmappo_policy_version")
    );

    // SIGTERM: a final checkpoint, clean exits everywhere.
    learner.terminate(60.0);
    assert!(latest_version(&rd) >= ckpt_version + 2);
    a.terminate(20.0);
    b.terminate(20.0);
}

fn latest_version(rd: &Path) -> u64 {
    latest_state(rd).1["version"].as_u64().unwrap()
}

// ---------------------------------------------------------------- clients

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

fn authed<T>(msg: T, token: &str) -> Request<T> {
    let mut r = Request::new(msg);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    r
}

async fn channel(url: &str) -> Channel {
    Channel::from_shared(url.to_string())
        .unwrap()
        .connect()
        .await
        .unwrap()
}

/// Joins as `id` and plays a few real segments with the learner's policy.
async fn real_segments(
    url: &str,
    token: &str,
    id: &str,
    n: usize,
) -> (pb::JoinReply, Vec<Segment>) {
    let mut c = LearnerClient::new(channel(url).await);
    let reply = c
        .join(authed(
            JoinRequest {
                actor_id: id.into(),
                envs: 4,
                hostname: "test".into(),
                build: "test".into(),
            },
            token,
        ))
        .await
        .unwrap()
        .into_inner();
    let cfg = rollout_from_join(&reply, 4).unwrap();
    let mut watch = c
        .watch_policy(authed(
            WatchRequest {
                actor_id: id.into(),
            },
            token,
        ))
        .await
        .unwrap()
        .into_inner();
    let u = watch.message().await.unwrap().unwrap();
    let stage = verify_policy_update(&u, cfg.preset).unwrap();
    let mut w = RolloutWorker::new(cfg, &u.weights, u.version, stage).unwrap();
    let (mut out, mut ended) = (Vec::new(), Vec::new());
    while out.len() < n {
        w.step(&mut out, &mut ended).unwrap();
    }
    (reply, out)
}

/// Sends `chunks` on one new stream; the first error status or the last ack.
async fn push(url: &str, token: &str, chunks: Vec<TrajectoryChunk>) -> Result<u64, tonic::Status> {
    let mut c = LearnerClient::new(channel(url).await).max_encoding_message_size(64 << 20);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let want = chunks.last().map(|c| c.seq).unwrap_or(0);
    tokio::spawn(async move {
        for c in chunks {
            if tx.send(c).await.is_err() {
                return;
            }
        }
        // Keep the stream open until the learner answers.
        tokio::time::sleep(Duration::from_secs(30)).await;
    });
    let mut acks = c
        .push_trajectories(authed(ReceiverStream::new(rx), token))
        .await?
        .into_inner();
    loop {
        match acks.message().await? {
            Some(PushAck { acked_seq, .. }) if acked_seq >= want => return Ok(acked_seq),
            Some(_) => {}
            None => return Err(tonic::Status::unknown("stream ended without an ack")),
        }
    }
}

/// What the garbage test sends as a TrajectoryChunk: field 3 (segment)
/// holding bytes that are not a Segment.
#[derive(Clone, PartialEq, prost::Message)]
struct Garbage {
    #[prost(bytes = "vec", tag = "3")]
    segment: Vec<u8>,
}

async fn push_garbage(url: &str, token: &str) -> tonic::Status {
    let mut grpc = tonic::client::Grpc::new(channel(url).await);
    grpc.ready().await.unwrap();
    let msg = Garbage {
        segment: vec![0xff; 32],
    };
    let req = authed(tokio_stream::iter(vec![msg]), token);
    let path =
        tonic::codegen::http::uri::PathAndQuery::from_static("/cmappo.v1.Learner/PushTrajectories");
    let codec = tonic_prost::ProstCodec::<Garbage, PushAck>::default();
    match grpc.streaming(req, path, codec).await {
        Err(s) => s,
        Ok(r) => {
            let mut st = r.into_inner();
            loop {
                match st.message().await {
                    Err(s) => return s,
                    Ok(Some(_)) => {}
                    Ok(None) => panic!("garbage was accepted"),
                }
            }
        }
    }
}

fn chunk(id: &str, seq: u64, seg: &Segment) -> TrajectoryChunk {
    TrajectoryChunk {
        actor_id: id.into(),
        seq,
        segment: Some(segment_to_wire(seg)),
    }
}

#[test]
fn bad_input_is_refused_while_a_good_actor_trains() {
    let dir = scratch("service_bad_input");
    let rd = dir.join("run");
    let tok = "s3cret";
    let mut learner = serve(&dir, "learner", &["--token", tok]);
    let (url, maddr) = serve_info(&rd, 30.0);
    let maddr = maddr.unwrap();
    let mut good = actor(&dir, "good", &url, &["--token", tok, "--actor-id", "good"]);
    wait_for("the good actor training", 120.0, || {
        let m = metrics(&maddr)?;
        (metric(&m, "cmappo_policy_version") >= 2.0).then_some(())
    });
    let rt = rt();
    rt.block_on(async {
        // No token, wrong token.
        let mut c = LearnerClient::new(channel(&url).await);
        let join = JoinRequest {
            actor_id: "bad".into(),
            envs: 1,
            hostname: String::new(),
            build: String::new(),
        };
        let e = c.join(join.clone()).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
        let e = c.join(authed(join.clone(), "guess")).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
        let e = push(&url, "guess", vec![]).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");

        let (_, segs) = real_segments(&url, tok, "bad", 4).await;
        let mut seq = 0;
        let mut next = || {
            seq += 1;
            seq
        };
        type Damage = Box<dyn Fn(&mut pb::Segment)>;
        let cases: Vec<(&str, Damage, &str)> = vec![
            (
                "wrong shape",
                Box::new(|w| w.height = 20),
                "segment.height/width",
            ),
            (
                "wrong cell count",
                Box::new(|w| {
                    w.cells.pop();
                }),
                "segment.cells",
            ),
            (
                "action out of range",
                Box::new(|w| w.actions[0] = 9),
                "actions[0] = 9",
            ),
            (
                "NaN reward",
                Box::new(|w| w.rewards[0] = f32::NAN),
                "rewards[0] is not finite",
            ),
            (
                "NaN logit",
                Box::new(|w| w.logits[1] = f32::NAN),
                "logits[1]",
            ),
        ];
        for (what, f, needle) in &cases {
            let mut c = chunk("bad", next(), &segs[0]);
            f(c.segment.as_mut().unwrap());
            let e = push(&url, tok, vec![c]).await.unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "{what}: {e:?}");
            assert!(
                e.message().contains(needle),
                "{what}: {:?} lacks {needle:?}",
                e.message()
            );
        }
        // Oversized: past the learner's 4 MiB limit.
        let mut big = chunk("bad", next(), &segs[0]);
        big.segment.as_mut().unwrap().logits = vec![0.0; 1_200_000];
        let e = push(&url, tok, vec![big]).await.unwrap_err();
        assert_eq!(e.code(), Code::OutOfRange, "oversized: {e:?}");
        // Not a TrajectoryChunk at all.
        let e = push_garbage(&url, tok).await;
        assert_eq!(e.code(), Code::Internal, "garbage: {e:?}");
        assert!(e.message().contains("decode"), "{e:?}");
        // The same connection identity still works with good data.
        let good_seq = next();
        let acked = push(&url, tok, vec![chunk("bad", good_seq, &segs[1])])
            .await
            .unwrap();
        assert_eq!(acked, good_seq);
        // A resend of a seen number is acknowledged, not counted again.
        let acked = push(&url, tok, vec![chunk("bad", good_seq, &segs[1])])
            .await
            .unwrap();
        assert_eq!(acked, good_seq);
    });
    let m = metrics(&maddr).unwrap();
    assert_eq!(
        metric(&m, "cmappo_segments_total{outcome=\"rejected\"}"),
        5.0,
        "{m:?}"
    );
    assert_eq!(
        metric(&m, "cmappo_segments_total{outcome=\"duplicate\"}"),
        1.0,
        "{m:?}"
    );
    assert_eq!(metric(&m, "cmappo_malformed_streams_total"), 2.0, "{m:?}");
    assert!(metric(&m, "cmappo_unauthenticated_total") >= 3.0, "{m:?}");
    // Training went on.
    let v = metric(&m, "cmappo_policy_version");
    wait_for("more versions after the bad input", 120.0, || {
        (metric(&metrics(&maddr)?, "cmappo_policy_version") >= v + 2.0).then_some(())
    });
    assert!(good.running());
    learner.terminate(60.0);
    good.terminate(20.0);
    // The final weights are finite.
    let bytes = fs::read(latest_state(&rd).0.join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    for (name, t) in st.tensors() {
        let data = t.data();
        assert!(
            data.chunks_exact(4)
                .all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()),
            "{name} has non-finite weights"
        );
    }
}

#[test]
fn tls_with_a_self_signed_certificate() {
    let dir = scratch("service_tls");
    let rd = dir.join("run");
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    fs::write(&cert, ck.cert.pem()).unwrap();
    fs::write(&key, ck.signing_key.serialize_pem()).unwrap();
    let mut learner = serve(
        &dir,
        "learner",
        &[
            "--tls-cert",
            s(&cert),
            "--tls-key",
            s(&key),
            "--max-samples",
            "3000",
        ],
    );
    let (url, _) = serve_info(&rd, 30.0);
    assert!(url.starts_with("https://"), "{url}");
    // An actor that does not trust the certificate is refused.
    let mut untrusted = actor(
        &dir,
        "untrusted",
        &url,
        &["--tls-domain", "localhost", "--give-up-after", "3"],
    );
    let mut trusted = actor(
        &dir,
        "trusted",
        &url,
        &[
            "--tls-ca",
            s(&cert),
            "--tls-domain",
            "localhost",
            "--actor-id",
            "tls-ok",
        ],
    );
    let st = untrusted.wait(60.0);
    assert!(!st.success(), "the untrusted actor exited with {st}");
    let log = untrusted.logs();
    assert!(
        log.contains("giving up") && (log.contains("certificate") || log.contains("UnknownIssuer")),
        "{}",
        tail(&log, 20)
    );
    let st = learner.wait(240.0);
    assert!(st.success(), "learner: {st}\n{}", tail(&learner.logs(), 30));
    let sum = summary(&learner);
    let a = sum["wire"]["actors"].as_array().unwrap();
    assert_eq!(a.len(), 1, "only the trusted actor joined: {sum}");
    assert!(a[0]["accepted"].as_u64().unwrap() > 0, "{sum}");
    trusted.terminate(20.0);
}

#[test]
fn sixteen_connections_at_full_speed_lose_nothing_and_count_nothing_twice() {
    let secs: f64 = std::env::var("CMAPPO_LOAD_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0);
    let dir = scratch("service_load");
    let rd = dir.join("run");
    let tok = "load";
    let learner = serve(&dir, "learner", &["--token", tok]);
    let (url, maddr) = serve_info(&rd, 30.0);
    let maddr = maddr.unwrap();
    let rt = rt();
    let sent = Arc::new(AtomicU64::new(0));
    let resent = Arc::new(AtomicU64::new(0));
    let mut rss = Vec::new();
    rt.block_on(async {
        let (_, segs) = real_segments(&url, tok, "load-template", 64).await;
        let segs = Arc::new(segs);
        let start = Instant::now();
        let mut tasks = Vec::new();
        for i in 0..16 {
            let (url, segs, sent, resent) =
                (url.clone(), segs.clone(), sent.clone(), resent.clone());
            tasks.push(tokio::spawn(async move {
                let id = format!("load-{i}");
                let mut c = LearnerClient::new(channel(&url).await);
                c.join(authed(
                    JoinRequest {
                        actor_id: id.clone(),
                        envs: 1,
                        hostname: "load".into(),
                        build: "test".into(),
                    },
                    tok,
                ))
                .await
                .unwrap();
                let mut seq = 0u64;
                let mut version = Arc::new(AtomicU64::new(0));
                // Two streams per connection; the second resends the last 8
                // chunks of the first (a reconnect), which must not count twice.
                for round in 0..2 {
                    let (tx, rx) = tokio::sync::mpsc::channel::<TrajectoryChunk>(8);
                    let mut acks = c
                        .push_trajectories(authed(ReceiverStream::new(rx), tok))
                        .await
                        .unwrap()
                        .into_inner();
                    let v = version.clone();
                    let reader = tokio::spawn(async move {
                        while let Ok(Some(a)) = acks.message().await {
                            v.store(a.version, Ordering::Relaxed);
                        }
                    });
                    if round == 1 {
                        for back in (seq.saturating_sub(7)..=seq).filter(|s| *s > 0) {
                            let mut seg = segs[back as usize % segs.len()].clone();
                            seg.policy_version = 0;
                            tx.send(chunk(&id, back, &seg)).await.unwrap();
                            resent.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    let until = secs * (round + 1) as f64 / 2.0;
                    while start.elapsed().as_secs_f64() < until {
                        seq += 1;
                        let mut seg = segs[seq as usize % segs.len()].clone();
                        seg.policy_version = version.load(Ordering::Relaxed);
                        if tx.send(chunk(&id, seq, &seg)).await.is_err() {
                            panic!("{id}: stream closed");
                        }
                        sent.fetch_add(1, Ordering::Relaxed);
                    }
                    drop(tx);
                    reader.await.unwrap();
                    version = Arc::new(AtomicU64::new(version.load(Ordering::Relaxed)));
                }
            }));
        }
        let pid = learner.pid();
        let sampler = tokio::spawn(async move {
            let mut v = Vec::new();
            loop {
                tokio::time::sleep(Duration::from_secs(5)).await;
                let m = fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
                let kib: u64 = m
                    .lines()
                    .find(|l| l.starts_with("VmRSS:"))
                    .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
                    .unwrap_or(0);
                v.push(kib);
                if v.len() as f64 * 5.0 >= secs {
                    return v;
                }
            }
        });
        for t in tasks {
            t.await.unwrap();
        }
        rss = sampler.await.unwrap();
    });
    let sent = sent.load(Ordering::Relaxed) as f64;
    // Everything sent is accounted for once the queue drains.
    let m = wait_for("the learner to account for every segment", 120.0, || {
        let m = metrics(&maddr)?;
        let got = metric(&m, "cmappo_segments_total{outcome=\"accepted\"}")
            + metric(&m, "cmappo_segments_total{outcome=\"stale\"}")
            + metric(&m, "cmappo_segments_total{outcome=\"rejected\"}");
        // The 64-segment template join does not send any.
        (got >= sent).then_some(m)
    });
    let accepted = metric(&m, "cmappo_segments_total{outcome=\"accepted\"}");
    let stale = metric(&m, "cmappo_segments_total{outcome=\"stale\"}");
    let rejected = metric(&m, "cmappo_segments_total{outcome=\"rejected\"}");
    assert_eq!(
        accepted + stale + rejected,
        sent,
        "sent {sent} != accepted {accepted} + stale {stale} + rejected {rejected}"
    );
    assert_eq!(rejected, 0.0);
    assert_eq!(metric(&m, "cmappo_segments_received_total"), sent);
    let dup = metric(&m, "cmappo_segments_total{outcome=\"duplicate\"}");
    // Every resend came after its stream had been fully processed.
    assert_eq!(dup, resent.load(Ordering::Relaxed) as f64, "duplicates");
    let peak = peak_rss_kib(learner.pid()).unwrap();
    let steps = metric(&m, "cmappo_agent_steps_received_total");
    eprintln!(
        "load: {secs} s, 16 connections: sent {sent} segments ({:.0}/s, {:.0} agent-steps/s), accepted {accepted}, stale {stale}, duplicates {dup}; learner RSS samples (MiB) {:?}, peak {} MiB",
        sent / secs,
        steps / secs,
        rss.iter().map(|k| k / 1024).collect::<Vec<_>>(),
        peak / 1024
    );
    // Bounded memory: the queue is bounded, so the resident set must not
    // keep growing with the number of segments sent.
    assert!(peak < 1024 * 1024, "peak RSS {peak} KiB");
    if rss.len() >= 4 {
        let early = rss[1].max(1);
        let last = *rss.last().unwrap();
        assert!(
            last < early * 2 + 64 * 1024,
            "RSS grew from {early} to {last} KiB"
        );
    }
    drop(learner);
}
