//! What every policy is to the simulator and the evaluation: a
//! [`TeamPolicy`] (one action per agent from the team's compact view) and
//! its [`PolicyKind`] (DESIGN.md section 10).

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::env::{Action, Env};
use crate::obs::CompactObs;

/// A policy for a whole team: one action per agent from the compact team view.
pub trait TeamPolicy: Send {
    /// Called once at the start of every episode, before the first
    /// [`TeamPolicy::act`]: a planner resets what it keeps between steps and
    /// reads the episode's settings (the scan range). Only the oracle reads
    /// the true map here; every online policy acts on the team map alone.
    fn begin(&mut self, _env: &Env) {}
    /// Fills `actions` (one per agent) for the team state `obs`.
    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]);
}

/// What kind of method a policy is (DESIGN.md section 10); every table
/// names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// Hand-written rules on the team map.
    Planner,
    /// Input the five planes in any form, reward eq. 4 + ICM; no planner
    /// output in input, reward, loss or action choice.
    Learned,
    /// Learned, with a planner's output in its input, reward, loss or
    /// actions.
    Hybrid,
    /// A learned choice among candidate goals, walked by a path planner.
    GoalLevel,
    /// Knows the true map: not an online method.
    Oracle,
}

impl PolicyKind {
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Planner => "planner",
            PolicyKind::Learned => "learned",
            PolicyKind::Hybrid => "hybrid",
            PolicyKind::GoalLevel => "goal-level",
            PolicyKind::Oracle => "oracle",
        }
    }
    /// Whether the method acts on what the team has seen only.
    pub fn online(self) -> bool {
        self != PolicyKind::Oracle
    }
}

impl fmt::Display for PolicyKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}
