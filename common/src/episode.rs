//! Running one episode with a team policy and keeping a replayable record
//! (DESIGN.md section 7, `episodes.jsonl`).

use serde::{Deserialize, Serialize};

use crate::env::{Action, Env, EnvConfig, Scenario};
use crate::error::Result;
use crate::mapgen::MapKind;
use crate::metrics::EpisodeMetrics;
use crate::policy::TeamPolicy;

/// Everything needed to replay and re-check one episode from the map and the
/// actions alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub policy: String,
    pub map_kind: MapKind,
    pub seed: u64,
    pub agents: usize,
    pub stage: u8,
    pub scan_range: usize,
    pub max_steps: u32,
    /// The true map: `#` wall, `.` free.
    pub map: Vec<String>,
    /// Stage < 4: `x` inside the region, `-` outside.
    pub region: Option<Vec<String>>,
    /// Row, column of each agent at reset.
    pub starts: Vec<[u16; 2]>,
    /// One list per team step: 0 up, 1 down, 2 left, 3 right.
    pub actions: Vec<Vec<u8>>,
    /// Per agent, its cell after every team step (the start not repeated).
    pub paths: Vec<Vec<[u16; 2]>>,
    /// Cells each agent actually moved.
    pub moves: Vec<u32>,
    #[serde(flatten)]
    pub metrics: EpisodeMetrics,
}

/// The seed of a policy's own randomness (sampling, random tie-breaks) in
/// the episode of `seed` with `agents` agents on `kind` maps: it differs per
/// cell but is fixed by the episode's seed, so `learner eval` and the
/// Python package play the same episode with the same moves.
pub fn policy_seed(seed: u64, agents: usize, kind: MapKind) -> u64 {
    seed ^ ((agents as u64) << 48) ^ ((kind as u64) << 56)
}

/// Plays one episode of `cfg` with `seed` to the end and returns its record.
pub fn run_episode(
    cfg: &EnvConfig,
    seed: u64,
    policy_name: &str,
    policy: &mut dyn TeamPolicy,
) -> Result<EpisodeRecord> {
    let scenario = Scenario::generate(cfg, seed)?;
    let mut env = Env::from_scenario(cfg.clone(), scenario)?;
    let k = env.agents();
    let mut actions = vec![Action::Up; k];
    let mut history = Vec::new();
    let mut paths = vec![Vec::new(); k];
    policy.begin(&env);
    while !env.is_done() {
        policy.act(env.observation(), &mut actions);
        env.step(&actions)?;
        history.push(actions.iter().map(|a| a.id()).collect());
        for (path, p) in paths.iter_mut().zip(env.positions()) {
            path.push([p.row, p.col]);
        }
    }
    Ok(EpisodeRecord {
        policy: policy_name.to_string(),
        map_kind: cfg.map_kind,
        seed,
        agents: k,
        stage: cfg.stage.get(),
        scan_range: cfg.scan_range,
        max_steps: cfg.max_steps,
        map: env.grid().to_ascii_lines(&[]),
        region: env.region().map(|r| r.to_ascii_lines(env.width())),
        starts: env.starts().iter().map(|p| [p.row, p.col]).collect(),
        actions: history,
        paths,
        moves: env.moves().to_vec(),
        metrics: EpisodeMetrics::of(&env),
    })
}
