//! A run stops and resumes: version, stage, beta and counters continue from
//! the checkpoint; the checkpoint evaluates and plots; a damaged checkpoint
//! and a wrong config are refused with clear messages. (That restored
//! weights and optimizer moments equal the saved ones is checked bit for bit
//! in learner/src/checkpoint.rs.)

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests fail loudly

mod util;

use std::fs;
use std::path::Path;

use util::{latest_state, run, scratch};

const LEARNER: &str = env!("CARGO_BIN_EXE_learner");

#[test]
fn stop_resume_evaluate_plot_and_refuse_damage() {
    let dir = scratch("train_resume");
    let rd = dir.join("run");
    let rds = rd.to_str().unwrap();
    run(
        LEARNER,
        &[
            "train",
            "--preset",
            "smoke",
            "--sync",
            "--run-dir",
            rds,
            "--max-samples",
            "1500",
        ],
    )
    .success();
    let (_, first) = latest_state(&rd);
    let v1 = first["version"].as_u64().unwrap();
    let s1 = first["counters"]["samples_trained"].as_u64().unwrap();
    assert!(v1 >= 2 && s1 >= 1500, "{first}");

    run(
        LEARNER,
        &["train", "--preset", "smoke", "--sync", "--run-dir", rds],
    )
    .failure_mentioning("--resume");

    let r = run(
        LEARNER,
        &[
            "train",
            "--preset",
            "smoke",
            "--sync",
            "--run-dir",
            rds,
            "--resume",
            "--max-samples",
            "3000",
        ],
    )
    .success();
    assert!(
        r.stderr().contains("resumed") && r.stderr().contains(&format!("version={v1}")),
        "{}",
        r.stderr()
    );
    let (_, second) = latest_state(&rd);
    assert!(second["version"].as_u64().unwrap() > v1);
    assert!(second["counters"]["samples_trained"].as_u64().unwrap() >= 3000);
    assert!(
        second["counters"]["episodes"].as_u64().unwrap()
            >= first["counters"]["episodes"].as_u64().unwrap()
    );
    assert_eq!(second["stage"], first["stage"]);
    let rows = fs::read_to_string(rd.join("metrics.csv"))
        .unwrap()
        .lines()
        .count()
        - 1;
    assert_eq!(
        rows as u64,
        second["counters"]["updates"].as_u64().unwrap(),
        "one CSV row per update, across the resume"
    );
    assert_eq!(
        fs::read_dir(rd.join("tb")).unwrap().count(),
        2,
        "one event file per session"
    );

    run(LEARNER, &["plot", "--run-dir", rds]).success();
    assert_eq!(&fs::read(rd.join("curves.png")).unwrap()[..4], b"\x89PNG");
    for action in ["sample", "greedy"] {
        run(
            LEARNER,
            &[
                "eval",
                "--policy",
                rds,
                "--action",
                action,
                "--maps",
                "office",
                "--agents",
                "1,2",
                "--height",
                "8",
                "--width",
                "8",
                "--stage",
                "1",
                "--max-steps",
                "100",
                "--episodes",
                "3",
            ],
        )
        .success();
    }
    run(LEARNER, &["eval", "--policy", rds, "--episodes", "1"])
        .failure_mentioning("--height 8 --width 8");

    let (ck, _) = latest_state(&rd);
    let model = ck.join("model.safetensors");
    let bytes = fs::read(&model).unwrap();
    fs::write(&model, &bytes[..bytes.len() - 100]).unwrap();
    run(
        LEARNER,
        &[
            "eval",
            "--policy",
            ck.to_str().unwrap(),
            "--height",
            "8",
            "--width",
            "8",
        ],
    )
    .failure_mentioning("truncated");
    run(
        LEARNER,
        &[
            "train",
            "--preset",
            "smoke",
            "--sync",
            "--run-dir",
            rds,
            "--resume",
        ],
    )
    .failure_mentioning("truncated");

    let bad = dir.join("bad.json");
    fs::write(&bad, r#"{"ppo": {"gama": 0.9}}"#).unwrap();
    run(
        LEARNER,
        &[
            "train",
            "--config",
            bad.to_str().unwrap(),
            "--run-dir",
            dir.join("other").to_str().unwrap(),
        ],
    )
    .failure_mentioning("gama");
    run(
        LEARNER,
        &[
            "train",
            "--preset",
            "giant",
            "--run-dir",
            dir.join("other").to_str().unwrap(),
        ],
    )
    .failure_mentioning("giant");
}

/// SIGINT (Ctrl-C) ends a run cleanly: exit 0, and a final checkpoint that
/// holds every update the run logged.
#[test]
fn interrupt_writes_a_final_checkpoint() {
    use std::process::{Command, Stdio};
    use std::time::{Duration, Instant};
    let dir = scratch("train_interrupt");
    let rd = dir.join("run");
    let mut child = Command::new(LEARNER)
        .args([
            "train",
            "--preset",
            "smoke",
            "--sync",
            "--max-samples",
            "100000000",
            "--run-dir",
            rd.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let rows = |p: &Path| {
        fs::read_to_string(p.join("metrics.csv")).map_or(0, |t| t.lines().count().saturating_sub(1))
    };
    let start = Instant::now();
    while rows(&rd) < 3 {
        assert!(start.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(100));
    }
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("learner did not stop after SIGINT");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status}");
    let (_, state) = latest_state(&rd);
    assert_eq!(
        state["counters"]["updates"].as_u64().unwrap() as usize,
        rows(&rd)
    );
    assert!(rd.join("summary.json").is_file());
}
