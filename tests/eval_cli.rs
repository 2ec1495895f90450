//! `learner eval` end to end: Table I output, files, determinism, replays,
//! and bad arguments.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests fail loudly

mod util;

use std::fs;

use cmappo_common::episode::EpisodeRecord;
use cmappo_common::{Action, Env, EnvConfig, Pos, Scenario, Stage, parse_ascii};
use util::{run, scratch};

const LEARNER: &str = env!("CARGO_BIN_EXE_learner");

fn eval(args: &[&str]) -> util::Run {
    let mut all = vec!["eval"];
    all.extend_from_slice(args);
    run(LEARNER, &all)
}

#[test]
fn table_files_and_bounds() {
    let dir = scratch("eval_table");
    let out = dir.to_str().unwrap();
    let r = eval(&[
        "--policy",
        "coordinated",
        "--episodes",
        "12",
        "--seed",
        "40",
        "--out",
        out,
    ])
    .success();
    let stdout = r.stdout();
    assert!(stdout.contains("| agents | maze | office |"), "{stdout}");
    for k in 1..=4 {
        assert!(
            stdout.contains(&format!("\n| {k} | ")),
            "row for {k} agents\n{stdout}"
        );
    }
    let summary: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let cells = summary["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 8);
    for c in cells {
        let amd = c["amd"]["mean"].as_f64().unwrap();
        let lb = c["lower_bound_amd"].as_f64().unwrap();
        assert!(lb <= amd && amd <= 1000.0, "AMD {amd} outside [{lb}, 1000]");
        assert!(c["steps_lower_bound"].is_null());
        assert!(c["lower_bound_steps"].as_f64().unwrap() <= c["steps_to_100"].as_f64().unwrap());
        assert_eq!(c["success_rate"].as_f64().unwrap(), 1.0);
    }
    let csv = fs::read_to_string(dir.join("summary.csv")).unwrap();
    assert_eq!(csv.lines().count(), 9);
    assert!(csv.starts_with("policy,kind,map_kind,agents,episodes,amd_mean"));
    assert!(
        csv.lines()
            .nth(1)
            .unwrap()
            .starts_with("coordinated,planner,"),
        "{csv}"
    );
    assert!(r.stderr().contains("time per episode: "), "{}", r.stderr());
    assert!(
        fs::read_to_string(dir.join("summary.md"))
            .unwrap()
            .contains("Table I")
    );
    let lines = fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 8 * 12);
}

/// Every episode record replays to the same result from the map, the starts
/// and the actions alone.
#[test]
fn episode_records_replay() {
    let dir = scratch("eval_replay");
    eval(&[
        "--policy",
        "nearest",
        "--episodes",
        "5",
        "--agents",
        "1,3",
        "--stage",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ])
    .success();
    let text = fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
    let mut n = 0;
    for line in text.lines() {
        let rec: EpisodeRecord = serde_json::from_str(line).unwrap();
        let grid = parse_ascii(&rec.map.join("\n")).unwrap().grid;
        let region = rec.region.as_ref().map(|rows| cmappo_common::Region {
            inside: rows
                .iter()
                .flat_map(|r| r.chars().map(|c| c == 'x'))
                .collect(),
            start_quadrant: 0,
        });
        let starts = rec
            .starts
            .iter()
            .map(|&[r, c]| Pos::new(r as usize, c as usize))
            .collect();
        let cfg = EnvConfig {
            stage: Stage::new(rec.stage).unwrap(),
            max_steps: rec.max_steps,
            scan_range: rec.scan_range,
            ..EnvConfig::default()
        };
        let mut env =
            Env::from_scenario(cfg, Scenario::from_parts(grid, region, starts).unwrap()).unwrap();
        for (t, step) in rec.actions.iter().enumerate() {
            let acts: Vec<Action> = step.iter().map(|&a| Action::try_from(a).unwrap()).collect();
            env.step(&acts).unwrap();
            for (i, p) in env.positions().iter().enumerate() {
                assert_eq!([p.row, p.col], rec.paths[i][t]);
            }
        }
        assert!(env.is_done());
        assert_eq!(env.moves(), &rec.moves[..]);
        assert_eq!(env.is_terminated(), rec.metrics.success);
        assert_eq!(env.steps(), rec.metrics.team_steps);
        let amd = rec.moves.iter().sum::<u32>() as f64 / rec.agents as f64;
        assert!(
            (amd - rec.metrics.amd).abs() < 1e-9,
            "{amd} vs {}",
            rec.metrics.amd
        );
        n += 1;
    }
    assert_eq!(n, 2 * 2 * 5);
}

#[test]
fn same_seed_same_numbers_whatever_the_threads() {
    let a = scratch("eval_det_a");
    let b = scratch("eval_det_b");
    let args = |d: &str, t: &'static str| {
        vec![
            "--policy",
            "random",
            "--episodes",
            "4",
            "--max-steps",
            "300",
            "--seed",
            "9",
            "--threads",
            t,
            "--out",
        ]
        .into_iter()
        .map(String::from)
        .chain([d.to_string()])
        .collect::<Vec<_>>()
    };
    let run_with =
        |v: Vec<String>| eval(&v.iter().map(String::as_str).collect::<Vec<_>>()).success();
    let ra = run_with(args(a.to_str().unwrap(), "1"));
    let rb = run_with(args(b.to_str().unwrap(), "2"));
    assert_eq!(ra.stdout(), rb.stdout());
    for f in ["summary.json", "episodes.jsonl"] {
        assert_eq!(
            fs::read(a.join(f)).unwrap(),
            fs::read(b.join(f)).unwrap(),
            "{f} differs"
        );
    }
    // The random policy does not finish 20x20 maps in 300 steps: AMD is max_steps.
    assert!(ra.stdout().contains("300.0"), "{}", ra.stdout());
}

#[test]
fn bad_arguments_fail_with_a_clear_message() {
    eval(&["--agents", "0"]).failure_mentioning("at least one agent");
    eval(&["--maps", "maze,cave"]).failure_mentioning("unknown map kind \"cave\"");
    eval(&["--policy", "greedy"]).failure_mentioning("--policy greedy: neither a built-in policy");
    eval(&[
        "--height",
        "6",
        "--width",
        "6",
        "--agents",
        "5",
        "--stage",
        "1",
        "--episodes",
        "1",
    ])
    .failure_mentioning("too few for 5");
    eval(&["--agents", "11"]).failure_mentioning("11 agents");
    eval(&["--height", "100"]).failure_mentioning("outside the supported range");
    eval(&["--episodes", "0"]).failure_mentioning("--episodes");
    eval(&["--stage", "7"]).failure_mentioning("stage 7");
    eval(&["--temperature", "0"]).failure_mentioning("--temperature");
    eval(&["--temperature=-1"]).failure_mentioning("--temperature");
    eval(&["--temperature", "inf"]).failure_mentioning("--temperature");
}

/// The policy shipped under models/ loads on a fresh clone: evaluated beside
/// the coordinated frontier on the same seeds (one table with the paper's
/// numbers), on larger maps through its window, and refused on smaller ones.
#[test]
fn the_shipped_model_evaluates_beside_the_frontier() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/table1");
    let dir = scratch("eval_shipped");
    let out = dir.to_str().unwrap();
    let r = eval(&[
        "--policy",
        model,
        "--compare",
        "coordinated,nearest",
        "--episodes",
        "2",
        "--agents",
        "1,2",
        "--seed",
        "1000000",
        "--out",
        out,
    ])
    .success();
    let table = fs::read_to_string(dir.join("table1.md")).unwrap();
    assert_eq!(r.stdout(), table);
    assert!(
        table.contains("| agents | maze: table1 | maze: coordinated | maze: nearest | maze: lower bound | maze: paper CMAPPO | maze: paper frontier |"),
        "{table}"
    );
    assert!(table.contains("| 501 | 758 |"), "{table}");
    // The model's kind is recorded with it (state.json) and shown.
    assert!(table.contains("- `table1` (hybrid):"), "{table}");
    for sub in ["", "coordinated", "nearest"] {
        let lines = fs::read_to_string(dir.join(sub).join("episodes.jsonl")).unwrap();
        assert_eq!(lines.lines().count(), 2 * 2 * 2, "{sub}");
    }
    // 32 x 32 and six agents: the window of the trained size.
    eval(&[
        "--policy",
        model,
        "--episodes",
        "1",
        "--agents",
        "6",
        "--maps",
        "office",
        "--height",
        "32",
        "--width",
        "32",
        "--max-steps",
        "50",
    ])
    .success();
    eval(&[
        "--policy",
        model,
        "--episodes",
        "1",
        "--height",
        "16",
        "--width",
        "16",
    ])
    .failure_mentioning("trained on 20x20");
    // Training seeds are refused.
    eval(&[
        "--policy",
        "random",
        "--episodes",
        "2",
        "--seed",
        "9223372036854775807",
    ])
    .failure_mentioning("training seed range");
}

/// `rollout-over:MODEL` (one rolled-out step over a goal-level model's
/// greedy choice, on the true map) evaluates beside the model under its
/// own label, as a privileged (oracle) kind, its goal decisions counted
/// against the planners' goals; a model that is not
/// goal-level is refused by name.
#[test]
fn a_rollout_over_the_goal_model_is_a_privileged_rule() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/table1-goals");
    let over = format!("rollout-over:{model}");
    let dir = scratch("eval_rollout_over");
    let out = dir.to_str().unwrap();
    eval(&[
        "--policy",
        &over,
        "--compare",
        model,
        "--reference",
        model,
        "--episodes",
        "1",
        "--maps",
        "office",
        "--agents",
        "2",
        "--split",
        "dev",
        "--action",
        "greedy",
        "--agreement",
        "assignment",
        "--out",
        out,
    ])
    .success();
    // Its goal decisions are counted against the planners' goals.
    let agreement = fs::read_to_string(dir.join("agreement.json")).unwrap();
    assert!(agreement.contains("\"goal_decisions\""), "{agreement}");
    let table = fs::read_to_string(dir.join("table1.md")).unwrap();
    assert!(
        table.contains("| office | rollout-over-table1-goals | oracle |"),
        "{table}"
    );
    assert!(dir.join("table1-goals").join("episodes.jsonl").exists());
    let lines = fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 1);
    let lone = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/table1");
    eval(&[
        "--policy",
        &format!("rollout-over:{lone}"),
        "--episodes",
        "1",
    ])
    .failure_mentioning("needs a goal-level model");
}

/// Every planner and the oracle on the dev split against a reference: the
/// paired rows, the kinds and the split are in the table, compare.csv and
/// compare.json, and the paired mean equals the one recomputed from the
/// episode files.
#[test]
fn planners_are_compared_paired_on_a_named_split() {
    let dir = scratch("eval_paired");
    let out = dir.to_str().unwrap();
    let r = eval(&[
        "--policy",
        "nearest",
        "--compare",
        "minpos,utility,assignment,coordinated-gain,oracle",
        "--reference",
        "minpos",
        "--split",
        "dev",
        "--episodes",
        "6",
        "--agents",
        "2",
        "--out",
        out,
    ])
    .success();
    let table = r.stdout();
    assert!(
        table.contains("seeds 1000000000..1000000005: dev split"),
        "{table}"
    );
    assert!(table.contains("Paired against `minpos`"), "{table}");
    assert!(table.contains("- `oracle` (oracle):"), "{table}");
    assert!(
        table.contains("| 2 | maze | minpos | planner |")
            || table.contains("| 2 | maze | **minpos** | planner |"),
        "{table}"
    );
    let stderr = r.stderr();
    assert_eq!(stderr.matches("time per episode: ").count(), 6, "{stderr}");
    let csv = fs::read_to_string(dir.join("compare.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 6 * 2);
    let cmp: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(dir.join("compare.json")).unwrap()).unwrap();
    let read = |sub: &str| -> Vec<EpisodeRecord> {
        fs::read_to_string(dir.join(sub).join("episodes.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .filter(|e: &EpisodeRecord| e.map_kind == cmappo_common::MapKind::Office)
            .collect()
    };
    let (mine, refs) = (read("utility"), read("minpos"));
    let d: f64 = mine
        .iter()
        .zip(&refs)
        .map(|(a, b)| {
            assert_eq!(a.seed, b.seed);
            a.metrics.amd - b.metrics.amd
        })
        .sum::<f64>()
        / mine.len() as f64;
    let row = cmp["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["label"] == "utility" && r["map_kind"] == "office")
        .unwrap();
    assert!((row["amd_vs_reference"]["mean"].as_f64().unwrap() - d).abs() < 1e-9);
    assert_eq!(row["kind"], "planner");
    // One best online policy per cell, never the oracle.
    for map in ["maze", "office"] {
        let best: Vec<_> = cmp["rows"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["map_kind"] == map && r["best_online"] == true)
            .collect();
        assert_eq!(best.len(), 1, "{map}");
        assert_ne!(best[0]["kind"], "oracle");
    }
    eval(&["--split", "dev", "--seed", "3"]).failure_mentioning("--seed");
    eval(&["--compare", "nearest", "--reference", "minpos"])
        .failure_mentioning("--reference minpos");
    eval(&["--policy", "assignment", "--planner-cluster", "0"])
        .failure_mentioning("--planner-cluster");
    eval(&["--planner-tie-break", "best"]).failure_mentioning("expected order, gain or gain+M");
    eval(&["--planner-tie-break", "gain+x"]).failure_mentioning("unknown tie-break \"gain+x\"");
    eval(&["--policy", "assignment", "--planner-leftover", "stay"])
        .failure_mentioning("expected share or wait");
    eval(&["--policy", "rollout-sampled", "--planner-samples", "0"])
        .failure_mentioning("--planner-samples 0");
    eval(&["--policy", "utility", "--planner-range", "65"])
        .failure_mentioning("--planner-range 65");
    eval(&["--reference", "nearest"]).failure_mentioning("--reference needs --compare");
    eval(&["--compare", "nearest,nearest"]).failure_mentioning("list each policy once");
    // Parameters show in the policy's name; one no evaluated policy reads
    // is warned about.
    let r = eval(&[
        "--policy",
        "utility",
        "--compare",
        "minpos",
        "--planner-beta",
        "1",
        "--planner-cluster",
        "3",
        "--episodes",
        "2",
        "--agents",
        "2",
    ])
    .success();
    assert!(
        r.stdout().contains("- `utility` (planner): cost-utility with information gain (Burgard 2005 / Simmons 2000); set here: beta 1"),
        "{}",
        r.stdout()
    );
    assert!(r.stderr().contains("utility (beta 1)"), "{}", r.stderr());
    assert!(
        r.stderr()
            .contains("--planner-cluster is set but no evaluated policy reads it"),
        "{}",
        r.stderr()
    );
    let r = eval(&[
        "--policy",
        "assignment",
        "--planner-leftover",
        "share",
        "--episodes",
        "2",
        "--agents",
        "3",
    ])
    .success();
    assert!(
        r.stderr().contains("assignment (leftover share)"),
        "{}",
        r.stderr()
    );
    // The sampled rollout is an online planner, its samples in its name.
    let dir = scratch("eval_rollout_sampled");
    let out = dir.to_str().unwrap();
    let r = eval(&[
        "--policy",
        "rollout-sampled",
        "--planner-samples",
        "1",
        "--episodes",
        "1",
        "--agents",
        "2",
        "--maps",
        "office",
        "--height",
        "12",
        "--width",
        "12",
        "--out",
        out,
    ])
    .success();
    assert!(
        r.stderr().contains("rollout-sampled (samples 1)"),
        "{}",
        r.stderr()
    );
    let summary: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert!(summary.to_string().contains("\"planner\""), "{summary}");
}

/// `--agreement`: a planner asked on its own trajectory agrees with itself
/// on every decision; an unknown planner is refused by name.
#[test]
fn agreement_with_the_planners() {
    let dir = scratch("eval_agreement");
    let out = dir.to_str().unwrap();
    eval(&[
        "--policy",
        "nearest",
        "--agreement",
        "nearest,random",
        "--episodes",
        "3",
        "--agents",
        "2",
        "--maps",
        "office",
        "--out",
        out,
    ])
    .success();
    let r: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(dir.join("agreement.json")).unwrap()).unwrap();
    assert!(r["decisions"].as_u64().unwrap() > 0);
    assert_eq!(r["planners"][0]["planner"], "nearest");
    assert_eq!(r["planners"][0]["same_action"].as_f64(), Some(1.0));
    assert!(r["planners"][1]["same_action"].as_f64().unwrap() < 0.6);
    eval(&["--agreement", "greedy", "--episodes", "1"]).failure_mentioning("--agreement greedy");
}

/// The goal-level recipe end to end: `learner train --preset table1-goals`
/// (the service on loopback with its actor clients, one update) writes a
/// checkpoint of kind `goal-level`; `learner eval` plays it and, with
/// `--agreement`, counts its goal decisions against the planners' goals per
/// cell; a goal-level config with the ICM on is refused by name.
#[test]
fn goal_level_recipe_trains_through_the_service_and_evaluates() {
    let dir = scratch("eval_goal_level");
    let run_dir = dir.join("run");
    let rd = run_dir.to_str().unwrap();
    run(
        LEARNER,
        &[
            "train",
            "--preset",
            "table1-goals",
            "--max-samples",
            "1",
            "--run-dir",
            rd,
        ],
    )
    .success();
    let (_, state) = util::latest_state(&run_dir);
    assert_eq!(state["kind"], "goal-level");
    assert_eq!(state["model"], "goals-alone");
    let out = dir.join("eval");
    eval(&[
        "--policy",
        rd,
        "--agreement",
        "nearest-goal",
        "--episodes",
        "2",
        "--agents",
        "1,3",
        "--out",
        out.to_str().unwrap(),
    ])
    .success();
    let r: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(out.join("agreement.json")).unwrap()).unwrap();
    let cells = r["goal_decisions"].as_array().unwrap();
    assert_eq!(cells.len(), 4, "maze and office, 1 and 3 agents");
    for c in cells {
        assert!(c["decisions"].as_u64().unwrap() > 0);
        let (n, a, t, o) = (
            c["nearest_goal"].as_f64().unwrap(),
            c["assignment"].as_f64().unwrap(),
            c["tour"].as_f64().unwrap(),
            c["oracle_goal"].as_f64().unwrap(),
        );
        for share in [n, a, t, o] {
            assert!((0.0..=1.0).contains(&share), "{c}");
        }
        // One agent: the assignment planner's goal is a nearest one (it
        // may break a tie between equally near clusters otherwise).
        if c["agents"] == 1 {
            assert!((n - a).abs() < 0.1, "{c}");
        }
    }
    let cfg = dir.join("icm.json");
    fs::write(&cfg, r#"{"model": "goals", "icm": {"enabled": true}}"#).unwrap();
    run(
        LEARNER,
        &[
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--run-dir",
            dir.join("refused").to_str().unwrap(),
        ],
    )
    .failure_mentioning("icm.enabled");
}
