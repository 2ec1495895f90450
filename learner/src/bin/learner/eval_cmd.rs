//! `learner eval` and `learner render`: their arguments and commands.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use cmappo_common::MapKind;
use cmappo_common::frontier::{Baseline, PlannerParams};
use cmappo_common::goals::GoalAgreement;
use cmappo_common::planners::Leftover;
use cmappo_common::planning::TieBreak;
use cmappo_common::policy::TeamPolicy;
use cmappo_learner::agreement::{Agreement, Tally};
use cmappo_learner::eval::{EvalSpec, Split, evaluate};
use cmappo_learner::policy::{ActionMode, PolicySource};
use cmappo_learner::{render, report};
use indicatif::{ProgressBar, ProgressStyle};
use tracing::{info, warn};

use crate::{WorldArgs, parse_maps};

/// Planner parameters: each overrides the default of the planners that
/// have it (docs/planners.md lists them); learned policies ignore them.
#[derive(Debug, Args)]
pub(crate) struct PlannerArgs {
    /// Path-cost weight: coordinated's beta of eq. 9 (default 0.05),
    /// utility's weight of one step against one cell of gain (default 2),
    /// assignment's weight of one cell of a cluster's gain against one step
    /// (default 0: path lengths alone), or tour's weight of the longest
    /// route per agent against the total length (default 0).
    #[arg(long)]
    planner_beta: Option<f64>,
    /// Range (Chebyshev cells): coordinated's utility discount around an
    /// assigned target (default 2), or utility's claim range (default 3).
    #[arg(long)]
    planner_range: Option<usize>,
    /// assignment, tour and nearest-goal: the largest frontier cluster, in
    /// cells (default 8).
    #[arg(long)]
    planner_cluster: Option<usize>,
    /// How every frontier planner picks among equally short moves: order
    /// (the first shortest path; nearest and coordinated), gain (the move
    /// whose scan reveals the most; the -gain variants, minpos, utility,
    /// assignment, tour) or gain+M (the gain move where it reveals at least
    /// M cells more than the order move, the order move otherwise).
    #[arg(long)]
    planner_tie_break: Option<TieBreak>,
    /// assignment: what an agent it leaves over (more agents than clusters)
    /// does until the next re-assignment: wait (the idle rule: a move into
    /// a known wall, no move counted; default) or share (walk to the
    /// cheapest cluster it can reach, held by a team-mate).
    #[arg(long)]
    planner_leftover: Option<Leftover>,
    /// rollout-sampled: the maps sampled per decision, 1 to 64 (default 16).
    #[arg(long)]
    planner_samples: Option<usize>,
}

impl PlannerArgs {
    fn params(&self) -> Result<PlannerParams> {
        if let Some(b) = self.planner_beta
            && !(b.is_finite() && b >= 0.0)
        {
            bail!("--planner-beta must be a finite number >= 0, got {b}");
        }
        if let Some(s) = self.planner_samples
            && !(1..=cmappo_common::sampled::MAX_SAMPLES).contains(&s)
        {
            bail!(
                "--planner-samples {s}: from 1 to {} maps",
                cmappo_common::sampled::MAX_SAMPLES
            );
        }
        if self.planner_cluster == Some(0) {
            bail!("--planner-cluster must be at least 1 cell");
        }
        if let Some(r) = self.planner_range
            && r > cmappo_common::grid::MAX_SIDE
        {
            bail!(
                "--planner-range {r}: at most {} cells (the largest grid side)",
                cmappo_common::grid::MAX_SIDE
            );
        }
        Ok(PlannerParams {
            beta: self.planner_beta,
            range: self.planner_range,
            cluster: self.planner_cluster,
            tie_break: self.planner_tie_break,
            leftover: self.planner_leftover,
            samples: self.planner_samples,
        })
    }
}

#[derive(Debug, Args)]
pub(crate) struct EvalArgs {
    /// A built-in policy (coordinated, coordinated-gain, nearest,
    /// nearest-gain, minpos, utility, assignment, nearest-goal, random, oracle) or a
    /// checkpoint / run directory.
    #[arg(long, default_value = "coordinated")]
    policy: String,
    /// Action selection of a learned policy.
    #[arg(long, value_enum, default_value_t = ActionMode::Sample)]
    action: ActionMode,
    /// Sample a learned policy from softmax(logits / T): below 1 sharper.
    /// A diagnostic of how much the policy's randomness costs; the README's
    /// tables use 1.
    #[arg(long, default_value_t = 1.0)]
    temperature: f32,
    /// Map kinds, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "maze,office")]
    maps: Vec<String>,
    /// Team sizes, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
    agents: Vec<usize>,
    /// Episodes per (map kind, team size) cell.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Episode j of every cell uses seed SEED + j (default 0; with --split,
    /// the split's first seed).
    #[arg(long, conflicts_with = "split")]
    seed: Option<u64>,
    /// A named seed range: dev (seeds 1,000,000,000 + j: where planner
    /// defaults and recipes are chosen) or test (2,000,000,000 + j: where
    /// nothing is chosen; the README's Table I).
    #[arg(long, value_enum)]
    split: Option<Split>,
    /// Directory for summary.{md,csv,json} and episodes.jsonl (with
    /// --compare also table1.md, compare.csv, compare.json, and each
    /// compared policy's files in a subdirectory named after it).
    #[arg(long)]
    out: Option<PathBuf>,
    /// More policies evaluated on the same seeds, comma separated (e.g.
    /// nearest,minpos,oracle): prints one table with a column per policy
    /// and the paper's Table I beside it, then every policy against the
    /// reference, paired by seed.
    #[arg(long, value_delimiter = ',')]
    compare: Vec<String>,
    /// The policy the others are paired against (default: --policy).
    #[arg(long)]
    reference: Option<String>,
    /// Planners (comma separated) asked, on every state --policy visits,
    /// what they would do: the share of --policy's decisions equal to each,
    /// and the share that move one step closer to the nearest frontier
    /// (stderr, and agreement.json with --out). Measures how much of a
    /// learned policy is a planner.
    #[arg(long, value_delimiter = ',')]
    agreement: Vec<String>,
    #[command(flatten)]
    planner: PlannerArgs,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[command(flatten)]
    world: WorldArgs,
}

#[derive(Debug, Args)]
pub(crate) struct RenderArgs {
    /// A built-in policy (as for eval) or a checkpoint / run directory.
    #[arg(long, default_value = "coordinated")]
    policy: String,
    /// Action selection of a learned policy.
    #[arg(long, value_enum, default_value_t = ActionMode::Sample)]
    action: ActionMode,
    #[arg(long, default_value = "maze")]
    map: String,
    #[arg(long, default_value_t = 3)]
    agents: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The GIF to write.
    #[arg(long, default_value = "episode.gif")]
    out: PathBuf,
    /// The PNG of the last frame (default: the GIF's path with .png).
    #[arg(long)]
    png: Option<PathBuf>,
    /// A second policy played on the same map and seed, drawn to the right
    /// (e.g. --policy models/table1 --beside coordinated).
    #[arg(long)]
    beside: Option<String>,
    /// Pixels per cell.
    #[arg(long, default_value_t = 16)]
    cell: usize,
    /// Keep every N-th step as a frame.
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// Frame delay in hundredths of a second.
    #[arg(long, default_value_t = 8)]
    delay: u16,
    #[command(flatten)]
    planner: PlannerArgs,
    #[command(flatten)]
    world: WorldArgs,
}

pub(crate) fn eval(a: EvalArgs) -> Result<()> {
    let maps = parse_maps(&a.maps)?;
    if let Some(&bad) = a.agents.iter().find(|&&k| k == 0) {
        bail!("--agents: a team needs at least one agent (got {bad})");
    }
    let env = a
        .world
        .config(MapKind::Maze, a.agents.first().copied().unwrap_or(1))?;
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    // Open every policy first, so that a bad name fails before any work.
    if !(a.temperature > 0.0 && a.temperature.is_finite()) {
        bail!(
            "--temperature must be a positive number, got {}",
            a.temperature
        );
    }
    let params = a.planner.params()?;
    let open = |name: &str| {
        PolicySource::open(name, a.action, a.world.height, a.world.width)
            .map(|s| s.with_temperature(a.temperature).with_params(params))
    };
    if a.reference.is_some() && a.compare.is_empty() {
        bail!("--reference needs --compare: there is nothing to pair with");
    }
    let all_names: Vec<&String> = std::iter::once(&a.policy).chain(&a.compare).collect();
    let reference = match &a.reference {
        None => 0,
        Some(r) => all_names.iter().position(|n| *n == r).with_context(|| {
            format!(
                "--reference {r}: not among the evaluated policies ({})",
                all_names
                    .iter()
                    .map(|n| n.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })?,
    };
    let mut sources = vec![open(&a.policy)?];
    for name in &a.compare {
        sources.push(open(name)?);
    }
    let labels: Vec<String> = all_names.iter().map(|n| policy_label(n)).collect();
    if let Some((i, l)) = labels
        .iter()
        .enumerate()
        .find(|(i, l)| labels[..*i].contains(l))
    {
        bail!(
            "--compare: {} and {} would both be labelled {l} (and share its output directory); list each policy once",
            all_names[labels.iter().position(|x| x == l).unwrap_or(0)],
            all_names[i]
        );
    }
    warn_unread_params(&params, &sources);
    let seed = match a.split {
        Some(sp) => sp.base(),
        None => a.seed.unwrap_or(0),
    };
    let references: Vec<Baseline> = a
        .agreement
        .iter()
        .map(|n| {
            n.parse::<Baseline>()
                .with_context(|| format!("--agreement {n}"))
        })
        .collect::<Result<_>>()?;
    let tally = (!references.is_empty()).then(|| Tally::new(a.agreement.clone()));
    // A goal-level policy's decisions are also counted against the
    // planners' goals.
    let goal_tally = (tally.is_some() && sources[0].decides_goals())
        .then(|| std::sync::Arc::new(GoalAgreement::default()));
    let mut reports = Vec::new();
    for (i, source) in sources.iter().enumerate() {
        let spec = EvalSpec {
            policy: source.name(),
            kind: source.kind(),
            description: source.describe(),
            split: a.split,
            maps: maps.clone(),
            agents: a.agents.clone(),
            episodes: a.episodes,
            seed,
            env: env.clone(),
        };
        spec.validate()?;
        let asked = match (&tally, i) {
            (Some(t), 0) => Some((references.as_slice(), &params, t.clone())),
            _ => None,
        };
        let goals = goal_tally.as_ref().filter(|_| i == 0);
        reports.push(eval_one(source, spec, threads, asked, goals)?);
    }
    if let Some(t) = &tally {
        let r = t.report();
        for p in &r.planners {
            eprintln!(
                "agreement: {:.1}% of {} decisions of {} equal {}'s",
                100.0 * p.same_action,
                r.decisions,
                a.policy,
                p.planner
            );
        }
        eprintln!(
            "agreement: {:.1}% of {} decisions with a reachable frontier move one step closer to it",
            100.0 * r.closer_to_frontier,
            r.decisions_with_frontier
        );
        let goal_cells = goal_tally.as_ref().map(|g| g.cells()).unwrap_or_default();
        for ((map, agents), c) in &goal_cells {
            let share = |k: u64| 100.0 * k as f64 / c.decisions.max(1) as f64;
            eprintln!(
                "goal agreement, {map}, {agents} agents: of {} decisions {:.1}% take the nearest-goal planner's goal, {:.1}% the assignment planner's, {:.1}% the tour planner's, {:.1}% the oracle-goal rule's",
                c.decisions,
                share(c.nearest),
                share(c.assignment),
                share(c.tour),
                share(c.oracle)
            );
        }
        if let Some(dir) = &a.out {
            fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let p = dir.join("agreement.json");
            let mut json = serde_json::to_value(&r)?;
            if !goal_cells.is_empty() {
                json["goal_decisions"] = goal_cells
                    .iter()
                    .map(|((map, agents), c)| {
                        serde_json::json!({
                            "map": map,
                            "agents": agents,
                            "decisions": c.decisions,
                            "nearest_goal": c.nearest as f64 / c.decisions.max(1) as f64,
                            "assignment": c.assignment as f64 / c.decisions.max(1) as f64,
                            "tour": c.tour as f64 / c.decisions.max(1) as f64,
                            "oracle_goal": c.oracle as f64 / c.decisions.max(1) as f64,
                        })
                    })
                    .collect();
            }
            fs::write(&p, serde_json::to_string_pretty(&json)?)
                .with_context(|| format!("writing {}", p.display()))?;
        }
    }
    for r in &reports {
        eprintln!(
            "time per episode: {:.2} ms ({}, one worker thread)",
            1e3 * r.seconds_per_episode,
            r.spec.policy
        );
    }
    let (first, rest) = reports.split_first().context("no policy evaluated")?;
    let md = report::markdown(first);
    if rest.is_empty() {
        print!("{md}");
    } else {
        let names = labels;
        let table = report::comparison_markdown(&reports, &names, reference);
        print!("{table}");
        if let Some(dir) = &a.out {
            fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let cmp = report::compare(&reports, &names, reference);
            for (file, text) in [
                ("table1.md", table.clone()),
                ("compare.csv", report::comparison_csv(&cmp)),
                ("compare.json", serde_json::to_string_pretty(&cmp)?),
            ] {
                let p = dir.join(file);
                fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
            }
            for (r, n) in rest.iter().zip(&names[1..]) {
                write_eval_outputs(&dir.join(n), r, &report::markdown(r))?;
            }
        }
    }
    if let Some(dir) = &a.out {
        write_eval_outputs(dir, first, &md)?;
        info!(dir = %dir.display(), "wrote summary.md, summary.csv, summary.json and episodes.jsonl{}",
              if rest.is_empty() { "" } else { ", table1.md, compare.csv, compare.json and one such set per --compare policy" });
    }
    Ok(())
}

/// Warns about a `--planner-*` parameter that no evaluated policy reads.
fn warn_unread_params(params: &PlannerParams, sources: &[PolicySource]) {
    let reads: Vec<cmappo_common::frontier::Reads> = sources
        .iter()
        .filter_map(|s| match s {
            PolicySource::Baseline(b, _) => Some(b.reads()),
            PolicySource::Learned { .. } => None,
        })
        .collect();
    for (set, read, flag) in [
        (
            params.beta.is_some(),
            reads.iter().any(|r| r.beta),
            "--planner-beta",
        ),
        (
            params.range.is_some(),
            reads.iter().any(|r| r.range),
            "--planner-range",
        ),
        (
            params.cluster.is_some(),
            reads.iter().any(|r| r.cluster),
            "--planner-cluster",
        ),
        (
            params.tie_break.is_some(),
            reads.iter().any(|r| r.tie_break),
            "--planner-tie-break",
        ),
        (
            params.leftover.is_some(),
            reads.iter().any(|r| r.leftover),
            "--planner-leftover",
        ),
        (
            params.samples.is_some(),
            reads.iter().any(|r| r.samples),
            "--planner-samples",
        ),
    ] {
        if set && !read {
            warn!("{flag} is set but no evaluated policy reads it");
        }
    }
}

/// A short name for a policy argument: a baseline's name, or a path's last
/// component (what labels a column and names its output directory).
fn policy_label(name: &str) -> String {
    if let Some(rest) = name.strip_prefix(cmappo_learner::policy::ROLLOUT_OVER) {
        return format!("rollout-over-{}", policy_label(rest));
    }
    let p = Path::new(name);
    let base = p
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| name.to_string());
    base.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Planners to ask on the way ([`Agreement`]), with their parameters and
/// the tally they add to.
type Asked<'a> = (&'a [Baseline], &'a PlannerParams, std::sync::Arc<Tally>);

fn eval_one(
    source: &PolicySource,
    spec: EvalSpec,
    threads: usize,
    asked: Option<Asked<'_>>,
    goals: Option<&std::sync::Arc<GoalAgreement>>,
) -> Result<cmappo_learner::eval::EvalReport> {
    let total = spec.maps.len() * spec.agents.len() * spec.episodes;
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} eval {msg} [{bar:30}] {pos}/{len} episodes ({eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_message(spec.policy.clone());
    let start = Instant::now();
    let factory = |seed: u64| -> Box<dyn TeamPolicy> {
        let inner = goals
            .and_then(|g| source.build_measured(seed, g))
            .unwrap_or_else(|| source.build(seed));
        match &asked {
            Some((planners, params, tally)) => Box::new(Agreement::new(
                inner,
                planners
                    .iter()
                    .map(|b| b.build_with(seed ^ 0x5eed, params))
                    .collect(),
                tally.clone(),
            )),
            None => inner,
        }
    };
    let report = evaluate(&spec, &factory, threads, &|| bar.inc(1))?;
    bar.finish_and_clear();
    info!(
        policy = %spec.policy,
        kind = %spec.kind,
        episodes = report.episodes.len(),
        threads,
        seconds = format!("{:.2}", start.elapsed().as_secs_f64()),
        ms_per_episode = format!("{:.2}", 1e3 * report.seconds_per_episode),
        "evaluation done"
    );
    Ok(report)
}

fn write_eval_outputs(
    dir: &Path,
    report: &cmappo_learner::eval::EvalReport,
    md: &str,
) -> Result<()> {
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let write = |name: &str, text: &str| -> Result<()> {
        let p = dir.join(name);
        fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
    };
    write("summary.md", md)?;
    write("summary.csv", &report::csv(report))?;
    write("summary.json", &serde_json::to_string_pretty(report)?)?;
    let p = dir.join("episodes.jsonl");
    let f = fs::File::create(&p).with_context(|| format!("writing {}", p.display()))?;
    let mut w = BufWriter::new(f);
    for e in &report.episodes {
        serde_json::to_writer(&mut w, e)?;
        w.write_all(b"\n")?;
    }
    w.flush()
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(())
}

pub(crate) fn render_cmd(a: RenderArgs) -> Result<()> {
    let kind: MapKind = a.map.parse()?;
    if a.cell == 0 || a.cell > 64 {
        bail!("--cell must be 1 to 64 pixels");
    }
    let cfg = a.world.config(kind, a.agents)?;
    let params = a.planner.params()?;
    let play = |name: &str| -> Result<render::Rendered> {
        let source =
            PolicySource::open(name, a.action, a.world.height, a.world.width)?.with_params(params);
        let mut policy = source.build(a.seed);
        let label = match &source {
            PolicySource::Baseline(b, _) => format!("{} {}", b.name(), kind),
            PolicySource::Learned { version, .. } => format!("cmappo v{version} {kind}"),
        };
        let r = render::play(&cfg, a.seed, policy.as_mut(), &label, a.cell, a.every)?;
        info!(
            policy = name,
            steps = r.env.steps(),
            success = r.env.is_terminated(),
            coverage = format!("{:.3}", r.env.coverage()),
            "played"
        );
        Ok(r)
    };
    let r = play(&a.policy)?;
    let other = a.beside.as_deref().map(play).transpose()?;
    let (frames, width, height) = match &other {
        Some(o) => render::beside(&r, o, a.cell),
        None => (r.frames.clone(), r.width, r.height),
    };
    let gif = fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    render::write_gif(BufWriter::new(gif), &frames, width, height, a.delay)?;
    let png_path = a.png.clone().unwrap_or_else(|| a.out.with_extension("png"));
    let png =
        fs::File::create(&png_path).with_context(|| format!("creating {}", png_path.display()))?;
    let last = frames.last().context("no frames were drawn")?;
    render::write_png(BufWriter::new(png), last, width, height)?;
    info!(
        gif = %a.out.display(),
        png = %png_path.display(),
        frames = frames.len(),
        "rendered"
    );
    Ok(())
}
