//! The cmappo actor as a library: the actor core ([`rollout`]: environments
//! stepped with one batched forward pass of the policy, cut into trajectory
//! segments), the gRPC client that feeds a learner with it ([`client`]), and
//! [`EnvPool`], environments stepped by a baseline team policy, and the
//! process set-up of both binaries ([`process`], the one module of this
//! crate with `unsafe`).

pub mod client;
pub mod process;
pub mod rollout;

pub use process::init_process;

use cmappo_common::metrics::EpisodeMetrics;
use cmappo_common::policy::TeamPolicy;
use cmappo_common::{Action, CommonError, Env, EnvConfig, MapKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What episodes an actor plays.
#[derive(Debug, Clone, PartialEq)]
pub struct PoolConfig {
    /// Size, stage, scan range, step limit and rewards of every episode.
    pub env: EnvConfig,
    /// Team sizes are drawn uniformly from this inclusive range per episode.
    pub agents: (usize, usize),
    /// Map kinds are drawn uniformly from this list per episode.
    pub maps: Vec<MapKind>,
    pub seed: u64,
}

impl PoolConfig {
    pub fn validate(&self) -> Result<(), CommonError> {
        let (lo, hi) = self.agents;
        if lo == 0 || lo > hi {
            return Err(CommonError::AgentCount {
                agents: lo.min(hi),
                max: cmappo_common::grid::MAX_AGENTS,
            });
        }
        if self.maps.is_empty() {
            return Err(CommonError::NoMapKinds);
        }
        for &kind in &self.maps {
            EnvConfig {
                map_kind: kind,
                agents: hi,
                ..self.env.clone()
            }
            .validate()?;
        }
        Ok(())
    }
}

/// One finished episode of the pool.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Finished {
    pub env_index: usize,
    pub map_kind: MapKind,
    pub agents: usize,
    pub seed: u64,
    pub metrics: EpisodeMetrics,
}

/// N environments stepped together.
#[derive(Debug)]
pub struct EnvPool {
    cfg: PoolConfig,
    rng: ChaCha8Rng,
    envs: Vec<(Env, u64)>,
    /// Per env: whether its policy has been told the episode began
    /// ([`TeamPolicy::begin`]).
    begun: Vec<bool>,
    actions: Vec<Action>,
    team_steps: u64,
    agent_steps: u64,
}

impl EnvPool {
    pub fn new(cfg: PoolConfig, envs: usize) -> Result<Self, CommonError> {
        cfg.validate()?;
        let mut pool = Self {
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            envs: Vec::with_capacity(envs),
            begun: vec![false; envs],
            actions: Vec::new(),
            team_steps: 0,
            agent_steps: 0,
        };
        for _ in 0..envs {
            let e = pool.fresh_env()?;
            pool.envs.push(e);
        }
        Ok(pool)
    }

    fn fresh_env(&mut self) -> Result<(Env, u64), CommonError> {
        let (lo, hi) = self.cfg.agents;
        let cfg = EnvConfig {
            agents: self.rng.random_range(lo..=hi),
            map_kind: self.cfg.maps[self.rng.random_range(0..self.cfg.maps.len())],
            ..self.cfg.env.clone()
        };
        let seed = cmappo_common::training_seed(self.rng.random());
        Ok((Env::new(cfg, seed)?, seed))
    }

    pub fn envs(&self) -> impl Iterator<Item = &Env> {
        self.envs.iter().map(|(e, _)| e)
    }
    pub fn team_steps(&self) -> u64 {
        self.team_steps
    }
    pub fn agent_steps(&self) -> u64 {
        self.agent_steps
    }

    /// Steps every environment once with `policies[i]` acting for env i
    /// (with fewer policies than envs they are shared round-robin, which
    /// only stateless policies allow); finished episodes are reported to
    /// `done` and replaced by new ones, and a policy is told of each new
    /// episode ([`TeamPolicy::begin`]) before it acts on it.
    pub fn step(
        &mut self,
        policies: &mut [Box<dyn TeamPolicy>],
        mut done: impl FnMut(Finished),
    ) -> Result<(), CommonError> {
        for i in 0..self.envs.len() {
            let k = self.envs[i].0.agents();
            self.actions.resize(k, Action::Up);
            let policy = &mut policies[i % policies.len().max(1)];
            if !self.begun[i] {
                policy.begin(&self.envs[i].0);
                self.begun[i] = true;
            }
            policy.act(self.envs[i].0.observation(), &mut self.actions);
            let info = self.envs[i].0.step(&self.actions)?;
            self.team_steps += 1;
            self.agent_steps += k as u64;
            if info.done() {
                let (env, seed) = &self.envs[i];
                done(Finished {
                    env_index: i,
                    map_kind: env.config().map_kind,
                    agents: k,
                    seed: *seed,
                    metrics: EpisodeMetrics::of(env),
                });
                self.envs[i] = self.fresh_env()?;
                self.begun[i] = false;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cmappo_common::frontier::Baseline;

    fn cfg() -> PoolConfig {
        PoolConfig {
            env: EnvConfig::default(),
            agents: (1, 4),
            maps: MapKind::ALL.to_vec(),
            seed: 5,
        }
    }

    #[test]
    fn pool_draws_team_sizes_and_maps_and_replaces_finished_episodes() {
        let mut pool = EnvPool::new(cfg(), 6).unwrap();
        let mut policies: Vec<Box<dyn TeamPolicy>> =
            (0..6).map(|i| Baseline::Coordinated.build(i)).collect();
        let mut finished = Vec::new();
        for _ in 0..600 {
            pool.step(&mut policies, |f| finished.push(f)).unwrap();
        }
        assert!(finished.len() >= 10, "{}", finished.len());
        assert!(finished.iter().all(|f| f.metrics.success));
        let sizes: std::collections::BTreeSet<usize> = finished.iter().map(|f| f.agents).collect();
        assert!(sizes.len() >= 3, "{sizes:?}");
        let kinds: std::collections::BTreeSet<&str> =
            finished.iter().map(|f| f.map_kind.name()).collect();
        assert_eq!(kinds.len(), 2);
        assert_eq!(pool.team_steps(), 3600);
    }

    #[test]
    fn bad_pool_configs_are_refused() {
        let mut c = cfg();
        c.agents = (0, 2);
        assert!(EnvPool::new(c, 1).is_err());
        let mut c = cfg();
        c.maps.clear();
        assert!(EnvPool::new(c, 1).is_err());
    }
}
