//! Training works: on small (8 x 8) office maps at curriculum stage 1 with
//! one or two agents, `learner train --preset smoke --sync` (deterministic,
//! about half a minute) lowers the mean episode length at least 40% below
//! the random policy's on the same evaluation seeds.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests fail loudly

mod util;

use std::fs;
use std::path::Path;

use util::{run, scratch};

const LEARNER: &str = env!("CARGO_BIN_EXE_learner");

/// Mean team steps to full coverage over the cells of an eval summary.
fn mean_length(dir: &Path) -> f64 {
    let v: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let cells = v["cells"].as_array().unwrap();
    cells
        .iter()
        .map(|c| c["steps_to_100"].as_f64().unwrap())
        .sum::<f64>()
        / cells.len() as f64
}

fn eval(policy: &str, out: &Path) -> util::Run {
    run(
        LEARNER,
        &[
            "eval",
            "--policy",
            policy,
            "--maps",
            "office",
            "--agents",
            "1,2",
            "--stage",
            "1",
            "--height",
            "8",
            "--width",
            "8",
            "--max-steps",
            "100",
            "--episodes",
            "200",
            "--seed",
            "500000",
            "--out",
            out.to_str().unwrap(),
        ],
    )
    .success()
}

#[test]
fn training_beats_the_random_policy_on_small_offices() {
    let dir = scratch("train_learns");
    let run_dir = dir.join("run");
    let r = run(
        LEARNER,
        &[
            "train",
            "--preset",
            "smoke",
            "--sync",
            "--run-dir",
            run_dir.to_str().unwrap(),
        ],
    )
    .success();
    let summary: serde_json::Value = serde_json::from_str(&r.stdout()).unwrap();
    assert!(summary["samples_trained"].as_u64().unwrap() >= 40_000);
    eval("random", &dir.join("random"));
    eval(run_dir.to_str().unwrap(), &dir.join("trained"));
    let (random, trained) = (
        mean_length(&dir.join("random")),
        mean_length(&dir.join("trained")),
    );
    let reduction = 1.0 - trained / random;
    println!(
        "mean episode length on seeds 500000..500199 (8x8 office, stage 1, 1-2 agents): random {random:.2}, trained {trained:.2} ({:.0}% lower); training: {} samples in {:.0} s",
        100.0 * reduction,
        summary["samples_trained"],
        summary["seconds"].as_f64().unwrap()
    );
    assert!(
        reduction >= 0.40,
        "random {random:.2}, trained {trained:.2}: only {:.0}% lower",
        100.0 * reduction
    );
}

/// A run of kind `learned` (table1-raw declares it) refuses a planner's
/// distance plane from `--model` before anything starts.
#[test]
fn a_learned_preset_refuses_a_planner_network() {
    let dir = scratch("train-refuses-planner");
    run(
        LEARNER,
        &[
            "train",
            "--preset",
            "table1-raw",
            "--model",
            "ego-voronoi",
            "--run-dir",
            dir.to_str().unwrap(),
        ],
    )
    .failure_mentioning(
        "declares kind learned (declared_kind) but would train a hybrid policy: it switches on model ego-voronoi",
    );
    assert!(!dir.join("config.json").exists());
}
