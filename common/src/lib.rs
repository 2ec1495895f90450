//! What the cmappo actor and learner share: the exploration simulator, map
//! generators, curriculum stages, observation encoding, the planners (frontier
//! baselines, MinPos, utility, assignment, the full-map oracle) and
//! evaluation metrics, the network presets as data and the wire-facing
//! domain types. No sockets, no files (callers do the IO), no tensors (the
//! networks are in `cmappo-nn`) and no `unsafe`.

#![forbid(unsafe_code)]

pub mod bfs;
pub mod crc32c;
pub mod curriculum;
pub mod env;
pub mod episode;
pub mod error;
pub mod frontier;
pub mod goals;
pub mod grid;
pub mod hungarian;
pub mod mapgen;
pub mod metrics;
pub mod obs;
pub mod oracle;
pub mod planners;
pub mod planning;
pub mod policy;
pub mod preset;
pub mod rollout;
pub mod sampled;
pub mod tour;
pub mod trajectory;

pub use curriculum::{Region, Stage};
pub use env::{Action, Env, EnvConfig, RewardConfig, Scenario, StepInfo};
pub use error::{CommonError, Result};
pub use grid::{Grid, Pos, parse_ascii};
pub use mapgen::MapKind;

/// Every map seed drawn for training has this bit set, and evaluation seeds
/// are expected below it, so that no evaluation episode replays a training
/// map (checked by `learner eval`).
pub const TRAINING_SEED_BIT: u64 = 1 << 63;

/// A map seed for training: `raw` with [`TRAINING_SEED_BIT`] set.
pub fn training_seed(raw: u64) -> u64 {
    raw | TRAINING_SEED_BIT
}

#[cfg(test)]
mod env_tests;
