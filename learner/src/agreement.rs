//! How much of a policy is a planner (`learner eval --agreement`): while the
//! policy plays, each reference planner is asked what it would do in the
//! same state, and every agent's action is compared with the planner's. A
//! second, planner-free number: the share of decisions that are a move one
//! step closer to the nearest frontier cell of the team map (what the
//! `ego-frontier` plane marks), among the decisions where a frontier is
//! reachable. A learned policy that follows the planners' rule scores near
//! 100% on the second; one that found its own way does not need to.
//!
//! The planners keep their own state (goals, commitment) along the policy's
//! trajectory, as they would had they been steering: they are asked, never
//! obeyed. This is measurement after the fact, not part of any policy.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use cmappo_common::bfs::{Bfs, UNREACHED};
use cmappo_common::env::{Action, Env};
use cmappo_common::obs::{CELL_FREE, CompactObs};
use cmappo_common::policy::TeamPolicy;
use serde::Serialize;

/// Counts shared by every episode's [`Agreement`] wrapper.
#[derive(Debug)]
pub struct Tally {
    planners: Vec<String>,
    decisions: AtomicU64,
    same: Vec<AtomicU64>,
    with_frontier: AtomicU64,
    closer: AtomicU64,
}

impl Tally {
    pub fn new(planners: Vec<String>) -> Arc<Self> {
        let same = planners.iter().map(|_| AtomicU64::new(0)).collect();
        Arc::new(Self {
            planners,
            decisions: AtomicU64::new(0),
            same,
            with_frontier: AtomicU64::new(0),
            closer: AtomicU64::new(0),
        })
    }

    /// The shares so far.
    pub fn report(&self) -> AgreementReport {
        let n = self.decisions.load(Ordering::Relaxed);
        let share = |k: u64, of: u64| {
            if of == 0 {
                f64::NAN
            } else {
                k as f64 / of as f64
            }
        };
        let f = self.with_frontier.load(Ordering::Relaxed);
        AgreementReport {
            decisions: n,
            planners: self
                .planners
                .iter()
                .zip(&self.same)
                .map(|(p, s)| PlannerShare {
                    planner: p.clone(),
                    same_action: share(s.load(Ordering::Relaxed), n),
                })
                .collect(),
            decisions_with_frontier: f,
            closer_to_frontier: share(self.closer.load(Ordering::Relaxed), f),
        }
    }
}

/// The share of a policy's decisions equal to one planner's.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlannerShare {
    pub planner: String,
    pub same_action: f64,
}

/// What `--agreement` writes to `agreement.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AgreementReport {
    /// Agent decisions (one per agent per team step).
    pub decisions: u64,
    pub planners: Vec<PlannerShare>,
    /// Decisions where some frontier cell was reachable from the agent.
    pub decisions_with_frontier: u64,
    /// Of those, the share that moved one step closer to the nearest one.
    pub closer_to_frontier: f64,
}

/// A policy that plays `inner` and asks every reference planner on the way.
pub struct Agreement {
    inner: Box<dyn TeamPolicy>,
    references: Vec<Box<dyn TeamPolicy>>,
    tally: Arc<Tally>,
    planned: Vec<Action>,
    bfs: Bfs,
}

impl std::fmt::Debug for Agreement {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Agreement")
            .field("references", &self.references.len())
            .finish_non_exhaustive()
    }
}

impl Agreement {
    /// `references` in the order of the tally's planner names.
    pub fn new(
        inner: Box<dyn TeamPolicy>,
        references: Vec<Box<dyn TeamPolicy>>,
        tally: Arc<Tally>,
    ) -> Self {
        Self {
            inner,
            references,
            tally,
            planned: Vec::new(),
            bfs: Bfs::default(),
        }
    }
}

/// Whether `action` takes the agent at cell `at` to a known free cell one
/// step nearer the frontier (`dist`: the team map's frontier distances).
fn closer(obs: &CompactObs<'_>, dist: &[u32], at: usize, action: Action) -> bool {
    let (dr, dc) = action.delta();
    let (r, c) = (
        (at / obs.width) as isize + dr,
        (at % obs.width) as isize + dc,
    );
    if r < 0 || c < 0 || r as usize >= obs.height || c as usize >= obs.width {
        return false;
    }
    let to = r as usize * obs.width + c as usize;
    obs.cells[to] == CELL_FREE && dist[to] != UNREACHED && dist[to] + 1 == dist[at]
}

impl TeamPolicy for Agreement {
    fn begin(&mut self, env: &Env) {
        self.inner.begin(env);
        for r in &mut self.references {
            r.begin(env);
        }
    }

    fn act(&mut self, obs: CompactObs<'_>, actions: &mut [Action]) {
        self.inner.act(obs, actions);
        let t = &self.tally;
        t.decisions
            .fetch_add(actions.len() as u64, Ordering::Relaxed);
        self.planned.clear();
        self.planned.resize(actions.len(), Action::Up);
        for (r, same) in self.references.iter_mut().zip(&t.same) {
            r.act(obs, &mut self.planned);
            let n = actions
                .iter()
                .zip(&self.planned)
                .filter(|(a, b)| a == b)
                .count();
            same.fetch_add(n as u64, Ordering::Relaxed);
        }
        obs.frontier_distances(&mut self.bfs);
        for (p, &a) in obs.positions.iter().zip(actions.iter()) {
            let at = p.row as usize * obs.width + p.col as usize;
            let d = self.bfs.dist[at];
            if d == UNREACHED || d == 0 {
                continue;
            }
            t.with_frontier.fetch_add(1, Ordering::Relaxed);
            if closer(&obs, &self.bfs.dist, at, a) {
                t.closer.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cmappo_common::frontier::Baseline;
    use cmappo_common::{EnvConfig, MapKind, Scenario};

    fn play(policy: &mut dyn TeamPolicy, seed: u64) {
        let cfg = EnvConfig {
            height: 12,
            width: 12,
            agents: 2,
            map_kind: MapKind::Office,
            ..EnvConfig::default()
        };
        let scenario = Scenario::generate(&cfg, seed).unwrap();
        let mut env = Env::from_scenario(cfg, scenario).unwrap();
        let mut actions = vec![Action::Up; 2];
        policy.begin(&env);
        while !env.is_done() {
            policy.act(env.observation(), &mut actions);
            env.step(&actions).unwrap();
        }
    }

    #[test]
    fn a_planner_agrees_with_itself_and_descends_the_field() {
        // `nearest` against itself: every decision the same; and (on a
        // step with a reachable frontier) it moves one step closer, except
        // where a team-mate blocks the way and the idle rule steps aside.
        let tally = Tally::new(vec!["nearest".into(), "random".into()]);
        for seed in 0..5 {
            let mut p = Agreement::new(
                Baseline::Nearest.build(seed),
                vec![
                    Baseline::Nearest.build(seed),
                    Baseline::Random.build(seed + 100),
                ],
                tally.clone(),
            );
            play(&mut p, seed);
        }
        let r = tally.report();
        assert!(r.decisions > 50);
        assert_eq!(r.planners[0].same_action, 1.0);
        assert!(r.planners[1].same_action < 0.6, "{r:?}");
        assert!(r.closer_to_frontier > 0.9, "{r:?}");
        // The random policy descends the field about as often as chance.
        let random = Tally::new(vec!["nearest".into()]);
        for seed in 0..5 {
            let mut p = Agreement::new(
                Baseline::Random.build(seed),
                vec![Baseline::Nearest.build(seed)],
                random.clone(),
            );
            play(&mut p, seed);
        }
        let r = random.report();
        assert!(r.closer_to_frontier < 0.6, "{r:?}");
        assert!(r.planners[0].same_action < 0.6, "{r:?}");
    }
}
