//! `learner eval`: runs a policy over (map kind x team size x episode) in
//! parallel and aggregates the Table I metrics.
//!
//! Episode `j` of every cell uses seed `seed + j`, so every team size, map
//! kind and policy is evaluated on the same maps for the same seed (paired
//! comparisons), and the numbers do not depend on the thread count.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use cmappo_common::episode::{EpisodeRecord, run_episode};
use cmappo_common::metrics::{CellSummary, EpisodeMetrics};
use cmappo_common::policy::PolicyKind;
use cmappo_common::{CommonError, EnvConfig, MapKind, Scenario};
use serde::Serialize;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum EvalError {
    #[error("--agents must list at least one team size")]
    NoAgents,
    #[error("--maps must list at least one map kind")]
    NoMaps,
    #[error("--episodes must be at least 1")]
    NoEpisodes,
    #[error(
        "--seed {seed} with {episodes} episodes reaches the training seed range (2^63 and above, see TRAINING_SEED_BIT): evaluate on seeds below 2^63"
    )]
    TrainingSeeds { seed: u64, episodes: usize },
    #[error("{kind} map with {agents} agents: {source}")]
    Cell {
        kind: MapKind,
        agents: usize,
        #[source]
        source: CommonError,
    },
    #[error("episode seed {seed} ({kind}, {agents} agents): {source}")]
    Episode {
        seed: u64,
        kind: MapKind,
        agents: usize,
        #[source]
        source: CommonError,
    },
}

/// Named seed ranges (DESIGN.md section 10). Episode j of a cell uses seed
/// base + j. Planner defaults and recipes are chosen on `dev`; the final
/// tables are computed on `test`, on which nothing is chosen. Both lie far
/// from the seeds 0.. that earlier recipes were compared on, and below the
/// training range (2^63 and above).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Seeds 1,000,000,000 and up: where choices are made.
    Dev,
    /// Seeds 2,000,000,000 and up: where nothing is chosen.
    Test,
}

impl Split {
    pub const fn base(self) -> u64 {
        match self {
            Split::Dev => 1_000_000_000,
            Split::Test => 2_000_000_000,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Split::Dev => "dev",
            Split::Test => "test",
        }
    }
    /// What a table on these seeds may claim.
    pub fn meaning(self) -> &'static str {
        match self {
            Split::Dev => "development seeds: defaults and recipes were chosen on them",
            Split::Test => "test seeds: no choice was made on them",
        }
    }
}

/// What to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct EvalSpec {
    pub policy: String,
    /// What kind of method the policy is (DESIGN.md section 10).
    pub kind: PolicyKind,
    /// One line on what the policy is (the comparison's legend).
    #[serde(skip)]
    pub description: String,
    /// The named seed range `seed` starts, if any.
    pub split: Option<Split>,
    pub maps: Vec<MapKind>,
    pub agents: Vec<usize>,
    pub episodes: usize,
    pub seed: u64,
    /// Size, stage, scan range, step limit and rewards; `agents` and
    /// `map_kind` are set per cell.
    pub env: EnvConfig,
}

/// One cell of Table I.
#[derive(Debug, Clone, Serialize)]
pub struct CellResult {
    pub map_kind: MapKind,
    pub agents: usize,
    #[serde(flatten)]
    pub summary: CellSummary,
}

/// The whole evaluation: the spec, one result per cell, and the episodes.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub spec: EvalSpec,
    pub cells: Vec<CellResult>,
    /// Mean wall-clock seconds of one episode on one worker thread
    /// (planning and simulation; the machine's, not a fixed number: kept
    /// out of summary.json and the tables, which are the same on every run).
    #[serde(skip)]
    pub seconds_per_episode: f64,
    #[serde(skip)]
    pub episodes: Vec<EpisodeRecord>,
}

impl EvalSpec {
    fn cell_config(&self, kind: MapKind, agents: usize) -> EnvConfig {
        EnvConfig {
            map_kind: kind,
            agents,
            ..self.env.clone()
        }
    }

    /// Checks the arguments and that every cell can build its first episode.
    pub fn validate(&self) -> Result<(), EvalError> {
        if self.agents.is_empty() {
            return Err(EvalError::NoAgents);
        }
        if self.maps.is_empty() {
            return Err(EvalError::NoMaps);
        }
        if self.episodes == 0 {
            return Err(EvalError::NoEpisodes);
        }
        let last = self.seed.checked_add(self.episodes as u64 - 1);
        if last.is_none_or(|l| l & cmappo_common::TRAINING_SEED_BIT != 0) {
            return Err(EvalError::TrainingSeeds {
                seed: self.seed,
                episodes: self.episodes,
            });
        }
        for &kind in &self.maps {
            for &agents in &self.agents {
                Scenario::generate(&self.cell_config(kind, agents), self.seed).map_err(
                    |source| EvalError::Cell {
                        kind,
                        agents,
                        source,
                    },
                )?;
            }
        }
        Ok(())
    }
}

/// Builds a fresh team policy for one episode from its seed.
pub type PolicyFactory<'a> = dyn Fn(u64) -> Box<dyn cmappo_common::policy::TeamPolicy> + Sync + 'a;

/// Runs every episode of `spec` on `threads` threads; `progress` is called
/// once per finished episode.
pub fn evaluate(
    spec: &EvalSpec,
    factory: &PolicyFactory<'_>,
    threads: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<EvalReport, EvalError> {
    spec.validate()?;
    let jobs: Vec<(MapKind, usize, usize)> = spec
        .maps
        .iter()
        .flat_map(|&k| {
            spec.agents
                .iter()
                .flat_map(move |&a| (0..spec.episodes).map(move |j| (k, a, j)))
        })
        .collect();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<EpisodeRecord>>> = Mutex::new(vec![None; jobs.len()]);
    let busy_ns = std::sync::atomic::AtomicU64::new(0);
    let first_error: Mutex<Option<EvalError>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&(kind, agents, j)) = jobs.get(i) else {
                        break;
                    };
                    let seed = spec.seed.wrapping_add(j as u64);
                    let cfg = spec.cell_config(kind, agents);
                    let policy_seed = cmappo_common::episode::policy_seed(seed, agents, kind);
                    let started = Instant::now();
                    let mut policy = factory(policy_seed);
                    let played = run_episode(&cfg, seed, &spec.policy, policy.as_mut());
                    busy_ns.fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
                    match played {
                        Ok(rec) => {
                            if let Ok(mut r) = results.lock() {
                                r[i] = Some(rec);
                            }
                        }
                        Err(source) => {
                            if let Ok(mut e) = first_error.lock() {
                                e.get_or_insert(EvalError::Episode {
                                    seed,
                                    kind,
                                    agents,
                                    source,
                                });
                            }
                            next.store(jobs.len(), Ordering::Relaxed);
                        }
                    }
                    progress();
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let episodes: Vec<EpisodeRecord> = results
        .into_inner()
        .unwrap_or_default()
        .into_iter()
        .flatten()
        .collect();
    let mut cells = Vec::new();
    for &agents in &spec.agents {
        for &kind in &spec.maps {
            let metrics: Vec<EpisodeMetrics> = episodes
                .iter()
                .filter(|e| e.map_kind == kind && e.agents == agents)
                .map(|e| e.metrics)
                .collect();
            cells.push(CellResult {
                map_kind: kind,
                agents,
                summary: CellSummary::of(&metrics),
            });
        }
    }
    let seconds_per_episode = busy_ns.into_inner() as f64 * 1e-9 / episodes.len().max(1) as f64;
    Ok(EvalReport {
        spec: spec.clone(),
        cells,
        seconds_per_episode,
        episodes,
    })
}

impl EvalReport {
    pub fn cell(&self, kind: MapKind, agents: usize) -> Option<&CellResult> {
        self.cells
            .iter()
            .find(|c| c.map_kind == kind && c.agents == agents)
    }

    /// The episodes of one cell in seed order.
    pub fn cell_episodes(&self, kind: MapKind, agents: usize) -> Vec<&EpisodeRecord> {
        let mut e: Vec<&EpisodeRecord> = self
            .episodes
            .iter()
            .filter(|e| e.map_kind == kind && e.agents == agents)
            .collect();
        e.sort_by_key(|e| e.seed);
        e
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(seed: u64, episodes: usize) -> EvalSpec {
        EvalSpec {
            policy: "random".into(),
            kind: PolicyKind::Planner,
            description: String::new(),
            split: None,
            maps: vec![MapKind::Office],
            agents: vec![1],
            episodes,
            seed,
            env: EnvConfig::default(),
        }
    }

    #[test]
    fn evaluation_seeds_stay_below_the_training_seed_range() {
        let top = cmappo_common::TRAINING_SEED_BIT;
        assert!(spec(0, 100).validate().is_ok());
        assert!(spec(top - 100, 100).validate().is_ok());
        for (seed, n) in [(top - 99, 100), (top, 1), (u64::MAX, 2)] {
            let e = spec(seed, n).validate().unwrap_err();
            assert!(matches!(e, EvalError::TrainingSeeds { .. }), "{e}");
            assert!(e.to_string().contains("training seed range"), "{e}");
        }
        // Every training map seed carries the bit.
        for raw in [0, 1, top - 1, u64::MAX] {
            assert_ne!(cmappo_common::training_seed(raw) & top, 0);
        }
    }
}
