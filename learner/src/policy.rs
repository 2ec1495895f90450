//! Policies by name for `learner eval` and `render`: a built-in baseline, or
//! a trained checkpoint (a checkpoint directory, or a run directory for its
//! latest checkpoint).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::Device;
use cmappo_common::frontier::{Baseline, PlannerParams};
use cmappo_common::goals::{GoalAgreement, GoalConfig, GoalLevel, Measured};
use cmappo_common::policy::{PolicyKind, TeamPolicy};
use cmappo_common::preset::ModelPreset;
use cmappo_common::rollout::RolloutOver;
use cmappo_nn::nets::{NetChooser, NetPolicy, PolicyModel, goal_chooser, goal_policy};
use thiserror::Error;

use crate::checkpoint::{self, CheckpointError};

#[derive(Debug, Error)]
pub enum PolicyError {
    #[error(
        "--policy {0}: neither a built-in policy (coordinated, coordinated-gain, nearest, nearest-gain, minpos, utility, assignment, tour, nearest-goal, random, oracle, oracle-goal, rollout-goal, rollout-sampled) nor a checkpoint or run directory"
    )]
    Unknown(String),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("checkpoint {path}: {msg}")]
    Load { path: PathBuf, msg: String },
}

/// The policy network of a checkpoint, run or model directory on the grid
/// size it was trained on (what an export writes), with the verified
/// checkpoint it came from.
pub fn open_trained(path: &Path) -> Result<(checkpoint::Loaded, PolicyModel), PolicyError> {
    let loaded = checkpoint::read(path)?;
    let s = &loaded.state;
    let load = |msg: String| PolicyError::Load {
        path: loaded.path.clone(),
        msg,
    };
    let model = PolicyModel::new(s.model, s.height, s.width, &Device::Cpu)
        .map_err(|e| load(e.to_string()))?;
    model
        .load_bytes(&loaded.model)
        .map_err(|e| load(e.to_string()))?;
    Ok((loaded, model))
}

/// The prefix of a `--policy` that names the rule of one rolled-out step
/// over a goal-level model (`rollout-over:models/table1-goals`).
pub const ROLLOUT_OVER: &str = "rollout-over:";

/// The `rollout-over:` rule of a goal model: every rollout's later
/// decisions are the model's greedy choices under its own executor.
fn rollout_over(
    model: &Arc<PolicyModel>,
    goals: GoalConfig,
) -> RolloutOver<NetChooser, impl Fn() -> GoalLevel<NetChooser> + Sync + Send + use<>> {
    let model = model.clone();
    RolloutOver::new(move || GoalLevel::new(goal_chooser(&model, true, 1.0, 0), goals, 0))
}

/// How a learned policy picks actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ActionMode {
    /// Sample from the policy's distribution.
    Sample,
    /// Take the most likely action.
    Greedy,
}

/// A ready-to-use policy source.
pub enum PolicySource {
    Baseline(Baseline, PlannerParams),
    Learned {
        model: Arc<PolicyModel>,
        path: PathBuf,
        mode: ActionMode,
        /// Sampling temperature (1: the policy's own distribution).
        temperature: f32,
        version: u64,
        kind: PolicyKind,
        /// The candidates and decision rule of a goal-level model.
        goals: GoalConfig,
        /// `rollout-over:PATH`: not the model's own choice but one rolled-out
        /// step over its greedy choice on the true map
        /// ([`cmappo_common::rollout::RolloutOver`]; privileged, kind
        /// `oracle`).
        rollout: bool,
    },
}

impl std::fmt::Debug for PolicySource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

impl PolicySource {
    /// `name` is a baseline or a path; a learned policy is loaded for a
    /// `height` x `width` grid (the `grid` preset needs the size it was
    /// trained on; the `paper` preset takes any size). `rollout-over:PATH`
    /// is the rule of one rolled-out step over a goal-level model's greedy
    /// choice, on the true map.
    pub fn open(
        name: &str,
        mode: ActionMode,
        height: usize,
        width: usize,
    ) -> Result<Self, PolicyError> {
        if let Ok(b) = name.parse::<Baseline>() {
            return Ok(Self::Baseline(b, PlannerParams::default()));
        }
        let (name, rollout) = match name.strip_prefix(ROLLOUT_OVER) {
            Some(rest) => (rest, true),
            None => (name, false),
        };
        let p = Path::new(name);
        if !p.exists() {
            return Err(PolicyError::Unknown(name.to_string()));
        }
        let loaded = checkpoint::read(p)?;
        let s = &loaded.state;
        let load = |msg: String| PolicyError::Load {
            path: loaded.path.clone(),
            msg,
        };
        // grid: the trained size only; ego, ego-frontier, ego-voronoi: that size or larger (seen
        // through a window of the trained size); paper (upsampled) and vin (fully
        // convolutional up to the readout at the agent's cell): any size.
        let fits = match s.model {
            ModelPreset::Grid => (s.height, s.width) == (height, width),
            ModelPreset::Ego | ModelPreset::EgoFrontier | ModelPreset::EgoVoronoi => {
                height >= s.height && width >= s.width
            }
            // goals: candidates from the team map of any size.
            ModelPreset::Paper
            | ModelPreset::Vin
            | ModelPreset::VinFar
            | ModelPreset::VinPure
            | ModelPreset::VinPath
            | ModelPreset::VinPathCritic
            | ModelPreset::VinPathWalls
            | ModelPreset::VinPathFar
            | ModelPreset::Goals
            | ModelPreset::GoalsPrivileged
            | ModelPreset::GoalsAlone
            | ModelPreset::GoalsPatch => true,
        };
        if !fits {
            return Err(load(format!(
                "the {} preset was trained on {}x{} maps and cannot run on {height}x{width}; evaluate with --height {} --width {}{} (or train the paper preset for any size)",
                s.model,
                s.height,
                s.width,
                s.height,
                s.width,
                if s.model.centred() { " or larger" } else { "" }
            )));
        }
        let (mh, mw) = match s.model {
            ModelPreset::Paper
            | ModelPreset::Vin
            | ModelPreset::VinFar
            | ModelPreset::VinPure
            | ModelPreset::VinPath
            | ModelPreset::VinPathCritic
            | ModelPreset::VinPathWalls
            | ModelPreset::VinPathFar
            | ModelPreset::Goals
            | ModelPreset::GoalsPrivileged
            | ModelPreset::GoalsAlone
            | ModelPreset::GoalsPatch => (height, width),
            _ => (s.height, s.width),
        };
        if rollout && !s.model.goal_level() {
            return Err(load(format!(
                "{ROLLOUT_OVER} needs a goal-level model; the {} preset is not one",
                s.model
            )));
        }
        let model =
            PolicyModel::new(s.model, mh, mw, &Device::Cpu).map_err(|e| load(e.to_string()))?;
        model
            .load_bytes(&loaded.model)
            .map_err(|e| load(e.to_string()))?;
        Ok(Self::Learned {
            model: Arc::new(model),
            path: loaded.path.clone(),
            mode,
            temperature: 1.0,
            version: s.version,
            kind: if rollout {
                PolicyKind::Oracle
            } else {
                s.kind()
            },
            goals: s.config.goals,
            rollout,
        })
    }

    /// A built-in planner with `params` overriding its defaults (learned
    /// policies ignore them).
    pub fn with_params(mut self, params: PlannerParams) -> Self {
        if let Self::Baseline(_, p) = &mut self {
            *p = params;
        }
        self
    }

    /// One line on what the policy is (the tables' legend): a planner's rule
    /// and the parameters set for it, or the checkpoint as named.
    pub fn describe(&self) -> String {
        match self {
            Self::Baseline(b, p) => b.describe_with(p),
            Self::Learned { .. } => self.name(),
        }
    }

    /// What kind of method this is (DESIGN.md section 10).
    pub fn kind(&self) -> PolicyKind {
        match self {
            Self::Baseline(b, _) => b.kind(),
            Self::Learned { kind, .. } => *kind,
        }
    }

    /// A learned policy sampling from softmax(logits / `t`) (a diagnostic:
    /// the README's tables use `t` = 1); baselines and greedy ignore it.
    pub fn with_temperature(mut self, t: f32) -> Self {
        if let Self::Learned { temperature, .. } = &mut self {
            *temperature = t;
        }
        self
    }

    pub fn name(&self) -> String {
        match self {
            Self::Baseline(b, p) => b.label_with(p),
            Self::Learned {
                path,
                version,
                mode,
                temperature,
                rollout,
                ..
            } => {
                if *rollout {
                    return format!("{ROLLOUT_OVER}{} (v{version}, greedy)", path.display());
                }
                let how = match mode {
                    ActionMode::Greedy => "greedy".to_string(),
                    ActionMode::Sample if *temperature == 1.0 => "sampled".to_string(),
                    ActionMode::Sample => format!("sampled at temperature {temperature}"),
                };
                format!("{} (v{version}, {how})", path.display())
            }
        }
    }

    /// Whether [`Self::build_measured`] counts this policy's goal
    /// decisions: a goal-level model, or the `rollout-over:` rule of one.
    pub fn decides_goals(&self) -> bool {
        matches!(self, Self::Learned { model, .. } if model.preset.goal_level())
    }

    /// For a goal-level policy: the team policy [`Self::build`] gives, with
    /// every decision counted in `tally` against the goals of the
    /// `nearest-goal` and `assignment` planners (the same decisions: the
    /// count draws nothing; for `rollout-over:` the rule's decisions);
    /// `None` for other policies.
    pub fn build_measured(
        &self,
        seed: u64,
        tally: &Arc<GoalAgreement>,
    ) -> Option<Box<dyn TeamPolicy>> {
        match self {
            Self::Learned {
                model,
                goals,
                rollout: true,
                ..
            } => {
                let measured =
                    Measured::new(rollout_over(model, *goals), tally.clone(), goals.cluster);
                Some(Box::new(GoalLevel::new(measured, *goals, seed)))
            }
            Self::Learned {
                model,
                mode,
                temperature,
                goals,
                ..
            } if model.preset.goal_level() => {
                let chooser = goal_chooser(model, *mode == ActionMode::Greedy, *temperature, seed);
                let measured = Measured::new(chooser, tally.clone(), goals.cluster);
                Some(Box::new(GoalLevel::new(measured, *goals, seed)))
            }
            _ => None,
        }
    }

    /// A fresh team policy for one episode.
    pub fn build(&self, seed: u64) -> Box<dyn TeamPolicy> {
        match self {
            Self::Baseline(b, p) => b.build_with(seed, p),
            Self::Learned {
                model,
                goals,
                rollout: true,
                ..
            } => Box::new(GoalLevel::new(rollout_over(model, *goals), *goals, seed)),
            Self::Learned {
                model,
                mode,
                temperature,
                goals,
                ..
            } if model.preset.goal_level() => Box::new(goal_policy(
                model.clone(),
                *goals,
                *mode == ActionMode::Greedy,
                *temperature,
                seed,
            )),
            Self::Learned {
                model,
                mode,
                temperature,
                ..
            } => Box::new(
                NetPolicy::new(model.clone(), *mode == ActionMode::Greedy, seed)
                    .with_temperature(*temperature),
            ),
        }
    }
}
