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

impl EpisodeRecord {
    /// The episode's environment after its first `steps` team steps (all
    /// of them when there are fewer): the scenario generated again from the
    /// seed, checked against the recorded map and starts, then the recorded
    /// actions.
    pub fn replay(&self, steps: usize) -> Result<Env> {
        let bad = |msg: String| crate::error::CommonError::Record(msg);
        let cfg = EnvConfig {
            height: self.map.len(),
            width: self.map.first().map_or(0, |r| r.chars().count()),
            map_kind: self.map_kind,
            agents: self.agents,
            scan_range: self.scan_range,
            max_steps: self.max_steps,
            stage: crate::curriculum::Stage::new(self.stage)?,
            ..EnvConfig::default()
        };
        let mut env = Env::from_scenario(cfg.clone(), Scenario::generate(&cfg, self.seed)?)?;
        if env.grid().to_ascii_lines(&[]) != self.map {
            return Err(bad(format!(
                "seed {} does not generate the recorded {} map (recorded with another version of the generator?)",
                self.seed, self.map_kind
            )));
        }
        let starts: Vec<[u16; 2]> = env.starts().iter().map(|p| [p.row, p.col]).collect();
        if starts != self.starts {
            return Err(bad(format!(
                "seed {} starts the agents at {starts:?}, the record at {:?}",
                self.seed, self.starts
            )));
        }
        for (t, step) in self.actions.iter().take(steps).enumerate() {
            let acts = step
                .iter()
                .map(|&a| Action::try_from(a))
                .collect::<Result<Vec<_>>>()
                .map_err(|e| bad(format!("team step {t}: {e}")))?;
            env.step(&acts)?;
        }
        Ok(env)
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontier::Baseline;

    /// Replaying a record's first t steps puts every agent where the
    /// record's paths (written while the episode was played) say it was
    /// after step t; a record whose map or actions were altered is refused.
    #[test]
    fn a_replay_puts_the_agents_where_the_record_says() {
        let cfg = EnvConfig {
            map_kind: MapKind::Office,
            agents: 3,
            ..EnvConfig::default()
        };
        let mut p = Baseline::Nearest.build(7);
        let rec = run_episode(&cfg, 7, "nearest", p.as_mut()).unwrap();
        for t in [1, rec.actions.len() / 2, rec.actions.len()] {
            let env = rec.replay(t).unwrap();
            let at: Vec<[u16; 2]> = env.positions().iter().map(|p| [p.row, p.col]).collect();
            let want: Vec<[u16; 2]> = rec.paths.iter().map(|path| path[t - 1]).collect();
            assert_eq!(at, want, "after {t} steps");
        }
        assert!(rec.replay(rec.actions.len() + 5).unwrap().is_done());
        let mut other_map = rec.clone();
        other_map.seed += 1;
        assert!(other_map.replay(0).is_err());
        let mut bad_action = rec.clone();
        bad_action.actions[0][0] = 9;
        let err = bad_action.replay(1).unwrap_err().to_string();
        assert!(err.contains("team step 0"), "{err}");
    }
}
