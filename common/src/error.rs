//! Errors of the simulator and its helpers: every one names what was wrong.

use thiserror::Error;

/// Everything that can go wrong when building or stepping an environment.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum CommonError {
    #[error("grid of {height}x{width} is outside the supported range {min}x{min} to {max}x{max}")]
    GridSize {
        height: usize,
        width: usize,
        min: usize,
        max: usize,
    },
    #[error("{agents} agents requested; supported are 1 to {max}")]
    AgentCount { agents: usize, max: usize },
    #[error(
        "map has only {free} free cells in the start region, too few for {agents} distinct agent starts"
    )]
    TooFewFreeCells { free: usize, agents: usize },
    #[error("scan range {0} is not supported (1 to 8)")]
    ScanRange(usize),
    #[error("max_steps must be at least 1")]
    MaxSteps,
    #[error("curriculum stage {0} does not exist (stages are 1 to 4)")]
    Stage(u8),
    #[error("unknown map kind {0:?} (expected maze or office)")]
    MapKind(String),
    #[error("no map kinds given (expected at least one of maze, office)")]
    NoMapKinds,
    #[error(
        "unknown policy {0:?} (expected coordinated, coordinated-gain, nearest, nearest-gain, minpos, utility, assignment, tour, nearest-goal, random, oracle, oracle-goal, rollout-goal or rollout-sampled)"
    )]
    PolicyName(String),
    #[error("unknown tie-break {0:?} (expected order, gain or gain+M, M a whole number of cells)")]
    TieBreak(String),
    #[error("unknown leftover rule {0:?} (expected share or wait)")]
    Leftover(String),
    #[error("action id {0} is not one of 0 up, 1 down, 2 left, 3 right")]
    Action(u8),
    #[error("expected {expected} actions (one per agent), got {got}")]
    ActionCount { expected: usize, got: usize },
    #[error("the episode is over; call reset before stepping again")]
    EpisodeOver,
    #[error("ASCII map, line {line}: {msg}")]
    Ascii { line: usize, msg: String },
    #[error("agent start {index} at ({row}, {col}) is {what}")]
    BadStart {
        index: usize,
        row: usize,
        col: usize,
        what: &'static str,
    },
    #[error(
        "unknown model preset {0:?} (expected paper, grid, ego, ego-frontier, ego-voronoi, vin or vin-far)"
    )]
    Preset(String),
    #[error("weights: {0}")]
    Weights(String),
    #[error("segment: {0}")]
    Segment(String),
    #[error("rollout config: {0}")]
    Config(String),
    #[error("episode record: {0}")]
    Record(String),
    #[error("compact observation: {0}")]
    Compact(String),
}

pub type Result<T, E = CommonError> = std::result::Result<T, E>;
