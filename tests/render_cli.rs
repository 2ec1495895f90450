//! `learner render` writes a real animated GIF and a PNG of the last frame;
//! `learner maps` draws what a path policy sees at one step of an episode.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests fail loudly

mod util;

use std::fs;

use util::{run, scratch};

const LEARNER: &str = env!("CARGO_BIN_EXE_learner");

#[test]
fn renders_an_episode_as_gif_and_png() {
    let dir = scratch("render");
    let gif = dir.join("episode.gif");
    let r = run(
        LEARNER,
        &[
            "render",
            "--policy",
            "coordinated",
            "--map",
            "office",
            "--agents",
            "3",
            "--seed",
            "4",
            "--cell",
            "8",
            "--out",
            gif.to_str().unwrap(),
        ],
    )
    .success();
    let bytes = fs::read(&gif).unwrap();
    let mut decoder = gif::DecodeOptions::new();
    decoder.set_color_output(gif::ColorOutput::Indexed);
    let mut d = decoder.read_info(bytes.as_slice()).unwrap();
    assert_eq!((d.width(), d.height()), (160, 160 + 20));
    let mut frames = 0;
    while d.read_next_frame().unwrap().is_some() {
        frames += 1;
    }
    assert!(frames > 10, "{frames} frames");
    let png = fs::read(dir.join("episode.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let decoder = png::Decoder::new(std::io::Cursor::new(png));
    let reader = decoder.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (160, 180));
    assert!(r.stderr().contains("success=true"), "{}", r.stderr());
}

#[test]
fn render_refuses_bad_input() {
    let dir = scratch("render_bad");
    let out = dir.join("x.gif");
    let o = out.to_str().unwrap();
    run(LEARNER, &["render", "--map", "cave", "--out", o]).failure_mentioning("cave");
    run(LEARNER, &["render", "--agents", "0", "--out", o]).failure_mentioning("0 agents");
    run(LEARNER, &["render", "--cell", "0", "--out", o]).failure_mentioning("--cell");
}

/// Every built-in policy renders beside another on the same map and seed.
#[test]
fn every_new_planner_renders_beside_another() {
    let dir = scratch("render_beside");
    for (policy, beside) in [
        ("minpos", "utility"),
        ("assignment", "oracle"),
        ("nearest-gain", "coordinated-gain"),
    ] {
        let gif = dir.join(format!("{policy}.gif"));
        let r = run(
            LEARNER,
            &[
                "render",
                "--policy",
                policy,
                "--beside",
                beside,
                "--map",
                "maze",
                "--agents",
                "2",
                "--seed",
                "5",
                "--cell",
                "4",
                "--every",
                "10",
                "--out",
                gif.to_str().unwrap(),
            ],
        )
        .success();
        assert_eq!(
            r.stderr().matches("success=true").count(),
            2,
            "{}",
            r.stderr()
        );
        let bytes = fs::read(&gif).unwrap();
        let d = gif::DecodeOptions::new()
            .read_info(bytes.as_slice())
            .unwrap();
        assert!(d.width() > 2 * 80, "two panels side by side: {}", d.width());
    }
}

/// `learner maps` on an episode of the shipped `table1-raw` (a
/// `vin-path-far` policy): the four grids, one row per map row, the move
/// probabilities summing to 1; an ambiguous seed, a missing one and a
/// network without a path value are refused by name.
#[test]
fn maps_draws_what_a_path_policy_sees() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/table1-raw");
    let dir = scratch("maps_cli");
    let out = dir.to_str().unwrap();
    run(
        LEARNER,
        &[
            "eval",
            "--policy",
            model,
            "--episodes",
            "1",
            "--seed",
            "5",
            "--agents",
            "1,2",
            "--maps",
            "maze",
            "--out",
            out,
        ],
    )
    .success();
    let file = dir.join("episodes.jsonl");
    let file = file.to_str().unwrap();
    let base = ["maps", "--policy", model, "--episodes", file, "--seed", "5"];
    let with = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        run(LEARNER, &a)
    };
    let text = with(&["--agents", "2", "--agent", "1", "--step", "3"])
        .success()
        .stdout();
    for title in ["team map", "goal map G", "step cost C", "path value V"] {
        assert!(text.contains(title), "{text}");
    }
    assert!(text.contains("after 3 of"), "{text}");
    let rows = text
        .lines()
        .filter(|l| l.split_whitespace().count() == 20)
        .count();
    assert_eq!(rows, 4 * 20, "{text}");
    let p: f32 = text
        .lines()
        .filter_map(|l| l.split_once(": ").and_then(|(_, p)| p.parse::<f32>().ok()))
        .sum();
    assert!((p - 1.0).abs() < 1e-2, "{text}");
    with(&[]).failure_mentioning("choose one with --map and --agents");
    with(&["--agents", "3"]).failure_mentioning("no episode with seed 5");
    with(&["--agents", "2", "--agent", "2"]).failure_mentioning("the episode has 2 agents");
    let hybrid = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/table1");
    run(
        LEARNER,
        &[
            "maps",
            "--policy",
            hybrid,
            "--episodes",
            file,
            "--seed",
            "5",
            "--agents",
            "1",
        ],
    )
    .failure_mentioning("not a max-plus value-iteration network");
}
