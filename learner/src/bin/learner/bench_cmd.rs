//! `learner bench env` and `learner bench nets` (with the PyTorch peers).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use cmappo_common::preset::ModelPreset;
use cmappo_learner::bench;

use crate::WorldArgs;

pub(crate) fn bench_env(
    seconds: f64,
    map: &str,
    agents: usize,
    json: bool,
    world: &WorldArgs,
) -> Result<()> {
    let cfg = world.config(map.parse()?, agents)?;
    if !(seconds > 0.0 && seconds.is_finite()) {
        bail!("--seconds must be a positive number");
    }
    for encode in [false, true] {
        let r = bench::env_throughput(&cfg, seconds, encode)?;
        if json {
            println!("{}", serde_json::to_string(&r)?);
        } else {
            println!(
                "env_{}: {:.0} agent-steps/s ({}x{} {}, {} agents, one thread, {} team steps, {} episodes, {:.1} s)",
                r.name.replace('+', "_"),
                r.agent_steps_per_s,
                cfg.height,
                cfg.width,
                cfg.map_kind,
                agents,
                r.team_steps,
                r.episodes,
                r.seconds
            );
        }
    }
    Ok(())
}

/// The PyTorch peers to run beside `bench nets`.
pub(crate) struct Peer {
    pub(crate) python: PathBuf,
    pub(crate) threads: usize,
    pub(crate) grid: PathBuf,
    pub(crate) paper: PathBuf,
    pub(crate) vin: PathBuf,
    pub(crate) goals: PathBuf,
}

impl Peer {
    /// Runs the peer of `preset`; its JSON numbers by operation name.
    fn run(
        &self,
        preset: ModelPreset,
        height: usize,
        width: usize,
        seconds: f64,
    ) -> Result<serde_json::Value> {
        let mut cmd = std::process::Command::new(&self.python);
        match preset {
            // The grid networks, and the goal network (16 candidates and 4
            // agents per decision, the critic on the grid): the same
            // arguments, each preset kind its own peer script.
            ModelPreset::Grid
            | ModelPreset::Ego
            | ModelPreset::EgoFrontier
            | ModelPreset::EgoVoronoi
            | ModelPreset::Goals
            | ModelPreset::GoalsPrivileged
            | ModelPreset::GoalsAlone
            | ModelPreset::GoalsPatch => cmd
                .arg(if preset.goal_level() {
                    &self.goals
                } else {
                    &self.grid
                })
                .args([
                    "--height",
                    &height.to_string(),
                    "--width",
                    &width.to_string(),
                    "--channels",
                    &preset.channels().to_string(),
                    "--seconds",
                    &seconds.to_string(),
                ])
                // `goals-patch`: the candidates' team-map patches too.
                .args(
                    preset
                        .goal_net()
                        .filter(|g| g.patch > 0)
                        .map(|g| {
                            [
                                "--patch-len".to_string(),
                                cmappo_common::goals::patch_len(g.patch).to_string(),
                            ]
                        })
                        .into_iter()
                        .flatten(),
                ),
            // The paper network's input is 84x84 whatever the grid.
            ModelPreset::Paper => cmd.arg(&self.paper),
            ModelPreset::Vin | ModelPreset::VinFar | ModelPreset::VinPure => {
                let spec = preset.vin().context("a vin preset without its sizes")?;
                cmd.arg(&self.vin).args([
                    "--height",
                    &height.to_string(),
                    "--width",
                    &width.to_string(),
                    "--iterations",
                    &spec.iterations.to_string(),
                    "--seconds",
                    &seconds.to_string(),
                ]);
                if spec.discounted {
                    cmd.arg("--discounted");
                }
                &mut cmd
            }
            ModelPreset::VinPath
            | ModelPreset::VinPathCritic
            | ModelPreset::VinPathWalls
            | ModelPreset::VinPathFar => {
                let spec = preset
                    .path()
                    .context("a vin-path preset without its sizes")?;
                cmd.arg(&self.vin).args([
                    "--max-plus",
                    "--height",
                    &height.to_string(),
                    "--width",
                    &width.to_string(),
                    "--iterations",
                    &spec.iterations.to_string(),
                    "--seconds",
                    &seconds.to_string(),
                ]);
                if spec.critic {
                    cmd.arg("--path-critic");
                }
                if spec.walls {
                    cmd.arg("--walls");
                }
                if spec.converge {
                    cmd.arg("--converge");
                }
                if spec.bounded_cost {
                    cmd.arg("--bounded-cost");
                }
                &mut cmd
            }
        };
        cmd.args(["--threads", &self.threads.to_string(), "--json"]);
        let out = cmd
            .output()
            .with_context(|| format!("running {}", self.python.display()))?;
        if !out.status.success() {
            bail!(
                "the PyTorch peer of {preset} failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text.lines().last().unwrap_or("");
        serde_json::from_str(line).with_context(|| format!("peer output {line:?}"))
    }
}

pub(crate) fn bench_nets(
    preset: &str,
    seconds: f64,
    height: usize,
    width: usize,
    json: bool,
    peer: Option<&Peer>,
) -> Result<()> {
    let presets = match preset {
        "both" => vec![ModelPreset::Grid, ModelPreset::Paper],
        p => vec![p.parse::<ModelPreset>()?],
    };
    let threads = cmappo_nn::ops::par::op_threads();
    for p in presets {
        let ours = bench::nets_throughput(p, height, width, seconds)?;
        let theirs = match peer {
            Some(peer) => Some(peer.run(p, height, width, seconds)?),
            None => None,
        };
        if json {
            for r in &ours {
                let torch = theirs.as_ref().and_then(|t| t[r.name.as_str()].as_f64());
                println!(
                    "{}",
                    serde_json::json!({"preset": r.preset, "name": r.name, "samples_per_s": r.samples_per_s,
                                       "torch_samples_per_s": torch, "ratio": torch.map(|t| r.samples_per_s / t)})
                );
            }
            continue;
        }
        match &theirs {
            None => {
                for r in &ours {
                    println!("{} {}: {:.0} samples/s", r.preset, r.name, r.samples_per_s);
                }
            }
            Some(t) => {
                println!(
                    "{p} (ours: {threads} thread(s) per op; PyTorch {}: {} threads)",
                    t["torch"].as_str().unwrap_or("?"),
                    t["threads"]
                );
                println!("| operation | cmappo | PyTorch | ratio |\n|---|---:|---:|---:|");
                for r in &ours {
                    match t[r.name.as_str()].as_f64() {
                        Some(v) => println!(
                            "| {} | {:.0} | {:.0} | {:.2} |",
                            r.name,
                            r.samples_per_s,
                            v,
                            r.samples_per_s / v
                        ),
                        None => println!("| {} | {:.0} | - | - |", r.name, r.samples_per_s),
                    }
                }
            }
        }
    }
    Ok(())
}
