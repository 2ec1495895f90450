//! The curriculum teacher (paper IV.A): a rolling window of the episodes
//! finished at the current stage; when the window is full, its success rate
//! is at least `promote_success` and its mean AMD at most the stage's
//! threshold, the run moves to the next stage and the window starts over.

use std::collections::VecDeque;

use cmappo_common::Stage;
use cmappo_common::metrics::EpisodeMetrics;

use crate::config::CurriculumConfig;

#[derive(Debug, Clone)]
pub struct Teacher {
    cfg: CurriculumConfig,
    stage: Stage,
    window: VecDeque<(bool, f64)>,
}

/// A promotion that happened.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Promotion {
    pub from: Stage,
    pub to: Stage,
    pub success_rate: f64,
    pub amd: f64,
}

impl Teacher {
    pub fn new(cfg: CurriculumConfig, stage: Stage) -> Self {
        Self {
            cfg,
            stage,
            window: VecDeque::new(),
        }
    }

    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// (success rate, mean AMD) of the current window.
    pub fn window_stats(&self) -> (f64, f64, usize) {
        let n = self.window.len();
        if n == 0 {
            return (0.0, f64::NAN, 0);
        }
        let s = self.window.iter().filter(|e| e.0).count() as f64 / n as f64;
        let a = self.window.iter().map(|e| e.1).sum::<f64>() / n as f64;
        (s, a, n)
    }

    /// Records an episode played at `stage`; episodes of another stage (still
    /// in flight when the stage changed) do not count.
    pub fn record(&mut self, stage: Stage, m: &EpisodeMetrics) -> Option<Promotion> {
        if !self.cfg.enabled || stage != self.stage {
            return None;
        }
        self.window.push_back((m.success, m.amd));
        while self.window.len() > self.cfg.window {
            self.window.pop_front();
        }
        let next = self.stage.next()?;
        let (success_rate, amd, n) = self.window_stats();
        let threshold = self.cfg.promote_amd[(self.stage.get() - 1) as usize];
        if n >= self.cfg.window && success_rate >= self.cfg.promote_success && amd <= threshold {
            let p = Promotion {
                from: self.stage,
                to: next,
                success_rate,
                amd,
            };
            self.stage = next;
            self.window.clear();
            return Some(p);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(success: bool, amd: f64) -> EpisodeMetrics {
        EpisodeMetrics {
            team_steps: amd as u32,
            success,
            amd,
            steps_to_90: 0,
            steps_to_100: 0,
            overlap: 0.0,
            lower_bound_amd: 0.0,
            lower_bound_steps: 0,
            blocked_moves: 0,
            longest_still: 0,
        }
    }

    fn cfg() -> CurriculumConfig {
        CurriculumConfig {
            enabled: true,
            start_stage: 1,
            window: 10,
            promote_success: 0.9,
            promote_amd: [50.0, 100.0, 150.0],
        }
    }

    #[test]
    fn promotes_only_on_a_full_window_that_passes_both_thresholds() {
        let mut t = Teacher::new(cfg(), Stage::FIRST);
        for _ in 0..9 {
            assert_eq!(
                t.record(Stage::FIRST, &ep(true, 10.0)),
                None,
                "window not full"
            );
        }
        let p = t.record(Stage::FIRST, &ep(true, 10.0)).unwrap();
        assert_eq!(
            (p.from.get(), p.to.get(), p.success_rate, p.amd),
            (1, 2, 1.0, 10.0)
        );
        assert_eq!(t.stage().get(), 2);
        // Stage 2: 2 failures in 10 (80% < 90%): no promotion; then the
        // window slides past them.
        for i in 0..10 {
            assert_eq!(t.record(Stage::new(2).unwrap(), &ep(i >= 2, 60.0)), None);
        }
        let mut promoted = None;
        for _ in 0..2 {
            promoted = promoted.or(t.record(Stage::new(2).unwrap(), &ep(true, 60.0)));
        }
        assert_eq!(promoted.unwrap().to.get(), 3);
        // Stage 3: every episode succeeds but the AMD is above 150.
        for _ in 0..30 {
            assert_eq!(t.record(Stage::new(3).unwrap(), &ep(true, 151.0)), None);
        }
        // Late episodes of an old stage are ignored.
        assert_eq!(t.record(Stage::FIRST, &ep(true, 1.0)), None);
        assert_eq!(t.window_stats().2, 10);
    }

    #[test]
    fn disabled_or_last_stage_never_promotes() {
        let mut c = cfg();
        c.enabled = false;
        let mut t = Teacher::new(c, Stage::FIRST);
        for _ in 0..20 {
            assert_eq!(t.record(Stage::FIRST, &ep(true, 1.0)), None);
        }
        let mut t = Teacher::new(cfg(), Stage::FULL);
        for _ in 0..20 {
            assert_eq!(t.record(Stage::FULL, &ep(true, 1.0)), None);
        }
    }
}
