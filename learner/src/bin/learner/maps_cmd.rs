//! `learner maps`: what a max-plus value-iteration policy sees at one step
//! of an evaluated episode: the team map, its goal map G, its step costs C,
//! the path values V and the probabilities of the four moves, as text.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use cmappo_common::env::Action;
use cmappo_common::episode::EpisodeRecord;
use cmappo_common::obs::{CELL_FREE, CELL_WALL};
use cmappo_common::preset::encode_input;
use cmappo_nn::nets::PolicyNet;

#[derive(Debug, Args)]
pub struct MapsArgs {
    /// A checkpoint, run or model directory of a `vin-path*` policy.
    #[arg(long)]
    policy: PathBuf,
    /// The episodes.jsonl of a `learner eval --out DIR` run.
    #[arg(long)]
    episodes: PathBuf,
    /// The episode's seed.
    #[arg(long)]
    seed: u64,
    /// Its map kind, where the file holds this seed for several cells.
    #[arg(long)]
    map: Option<String>,
    /// Its team size, where the file holds this seed for several cells.
    #[arg(long)]
    agents: Option<usize>,
    /// Team steps played before the maps are drawn (default: all of them).
    #[arg(long)]
    step: Option<usize>,
    /// Whose view (0 = the first agent).
    #[arg(long, default_value_t = 0)]
    agent: usize,
}

pub fn maps(a: MapsArgs) -> Result<()> {
    let text = std::fs::read_to_string(&a.episodes)
        .with_context(|| format!("reading {}", a.episodes.display()))?;
    let kind: Option<cmappo_common::MapKind> = a.map.as_deref().map(str::parse).transpose()?;
    let mut found = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let rec: EpisodeRecord = serde_json::from_str(line)
            .with_context(|| format!("{} line {}", a.episodes.display(), i + 1))?;
        if rec.seed == a.seed
            && kind.is_none_or(|k| k == rec.map_kind)
            && a.agents.is_none_or(|k| k == rec.agents)
        {
            found.push(rec);
        }
    }
    let rec = match found.len() {
        1 => found.remove(0),
        0 => bail!(
            "{} has no episode with seed {} in that cell",
            a.episodes.display(),
            a.seed
        ),
        _ => bail!(
            "{} has seed {} in {} cells ({}); choose one with --map and --agents",
            a.episodes.display(),
            a.seed,
            found.len(),
            found
                .iter()
                .map(|r| format!("{} x {}", r.map_kind, r.agents))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    if a.agent >= rec.agents {
        bail!("--agent {}: the episode has {} agents", a.agent, rec.agents);
    }
    let step = a.step.unwrap_or(rec.actions.len()).min(rec.actions.len());
    let env = rec.replay(step)?;
    let (loaded, model) = cmappo_learner::policy::open_trained(&a.policy)?;
    let preset = loaded.state.model;
    let PolicyNet::Path(net) = model.net() else {
        bail!("the {preset} preset is not a max-plus value-iteration network (vin-path*)")
    };
    let (h, w) = (env.height(), env.width());
    if (h, w) != (model.height, model.width) {
        bail!(
            "the episode's {h}x{w} map is not the policy's {}x{}",
            model.height,
            model.width
        );
    }
    let per = preset.input_len(h, w);
    let mut input = vec![0f32; rec.agents * per];
    encode_input(preset, &env.observation(), &mut input);
    let mine = &input[a.agent * per..(a.agent + 1) * per];
    let x = candle_core::Tensor::from_slice(
        mine,
        (1, preset.channels(), h, w),
        &candle_core::Device::Cpu,
    )?;
    let [goal, cost, value] = net.value_maps(&x)?;
    let logits = model.logits(mine, 1)?;
    let team = env.team_map();
    let at = env.positions();
    println!(
        "{} ({preset}, v{}), {}, agents {}, seed {}, after {step} of {} team steps, agent {} at ({}, {})",
        a.policy.display(),
        loaded.state.version,
        rec.map_kind,
        rec.agents,
        rec.seed,
        rec.actions.len(),
        a.agent,
        at[a.agent].row,
        at[a.agent].col
    );
    let grid = |title: &str, cell: &dyn Fn(usize) -> String| {
        println!("\n{title}");
        for r in 0..h {
            let row: Vec<String> = (0..w).map(|c| format!("{:>5}", cell(r * w + c))).collect();
            println!("{}", row.join(""));
        }
    };
    let agent_at = |i: usize| {
        at.iter()
            .position(|p| p.row as usize * w + p.col as usize == i)
    };
    grid(
        "team map (# known wall, . known free, ? unknown, digits: agents)",
        &|i| match agent_at(i) {
            Some(k) => k.to_string(),
            None => match team[i] {
                CELL_WALL => "#".into(),
                CELL_FREE => ".".into(),
                _ => "?".into(),
            },
        },
    );
    // (+ 0.0: no "-0")
    let whole = |x: f32| format!("{:.0}", x.round() + 0.0);
    grid("goal map G", &|i| whole(goal[i]));
    grid("step cost C (#: a known wall, C + 1000)", &|i| {
        if team[i] == CELL_WALL && cost[i] >= cmappo_common::preset::WALL_COST {
            "#".into()
        } else {
            format!("{:.2}", cost[i])
        }
    });
    grid("path value V", &|i| whole(value[i]));
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = logits.iter().map(|l| (l - m).exp()).collect();
    let total: f32 = e.iter().sum();
    println!();
    for (act, p) in Action::ALL.iter().zip(&e) {
        println!("{act:?}: {:.3}", p / total);
    }
    Ok(())
}
