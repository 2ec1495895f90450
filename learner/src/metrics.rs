//! The names of every scalar a training run logs (`metrics.csv` columns and
//! TensorBoard tags, the same strings), defined here once, and the values
//! of one row: the update's statistics, the episodes that finished since the
//! previous row, the service's counters. Names follow CleanRL's `losses/*`
//! and `charts/*` convention; the scripts that read a run
//! (scripts/check_tensorboard.py) take them from the CSV header.

use std::sync::atomic::Ordering;

use crate::service::hub::Hub;
use crate::train::learner::{EpisodeNote, Learner, UpdateStats};

pub const SAMPLES: &str = "samples";
pub const UPDATES: &str = "updates";
pub const VERSION: &str = "version";
pub const WALL_S: &str = "wall_s";
pub const POLICY_LOSS: &str = "losses/policy_loss";
pub const VALUE_LOSS: &str = "losses/value_loss";
pub const KL: &str = "losses/kl";
pub const BETA: &str = "losses/beta";
pub const ENTROPY: &str = "losses/entropy";
pub const EXPLAINED_VARIANCE: &str = "losses/explained_variance";
/// `ppo.oracle_baseline`: the lone decisions' returns explained by the
/// critic alone and by the fitted oracle baseline.
pub const ALONE_EXPLAINED_VARIANCE: &str = "losses/alone_explained_variance";
pub const BASELINE_EXPLAINED_VARIANCE: &str = "losses/baseline_explained_variance";
pub const ICM_INVERSE: &str = "losses/icm_inverse";
pub const ICM_FORWARD: &str = "losses/icm_forward";
/// The auxiliary imitation term, unweighted: `ppo.progress_loss`'s for a
/// move-level run, `ppo.imitation`'s cross-entropy for a goal-level one.
pub const PROGRESS: &str = "losses/progress";
/// The reward prediction of `ppo.reveal_loss`, unweighted.
pub const REVEAL: &str = "losses/reveal";
/// The reach prediction of `ppo.reach_loss`, unweighted.
pub const REACH: &str = "losses/reach";
pub const INTRINSIC_REWARD: &str = "charts/intrinsic_reward";
pub const EXTRINSIC_REWARD: &str = "charts/extrinsic_reward";
pub const SAMPLES_PER_S: &str = "charts/samples_per_s";
pub const POLICY_LAG_MEAN: &str = "charts/policy_lag_mean";
pub const POLICY_LAG_MAX: &str = "charts/policy_lag_max";
pub const SKIPPED_STEPS: &str = "charts/skipped_steps";
pub const EARLY_STOPPED: &str = "charts/early_stopped";
pub const STAGE: &str = "charts/stage";
pub const EPISODES: &str = "charts/episodes";
pub const AMD: &str = "charts/amd";
pub const SUCCESS_RATE: &str = "charts/success_rate";
pub const EPISODE_LENGTH: &str = "charts/episode_length";
pub const POLICY_LAG_MIN: &str = "charts/policy_lag_min";
pub const SERVICE_ACTORS: &str = "service/actors";
pub const SERVICE_QUEUE_DEPTH: &str = "service/queue_depth";
pub const SERVICE_SEGMENTS_ACCEPTED: &str = "service/segments_accepted";
pub const SERVICE_SEGMENTS_STALE: &str = "service/segments_stale";
pub const SERVICE_SEGMENTS_REJECTED: &str = "service/segments_rejected";
pub const SERVICE_SEGMENTS_DUPLICATE: &str = "service/segments_duplicate";
pub const SERVICE_AGENT_STEPS_RECEIVED: &str = "service/agent_steps_received";
pub const SERVICE_BYTES_PER_AGENT_STEP: &str = "service/bytes_per_agent_step";
pub const LEARNING_RATE: &str = "charts/learning_rate";

/// The columns of `metrics.csv`, in order (a resumed run's file keeps the
/// order it was started with).
pub const COLUMNS: [&str; 39] = [
    SAMPLES,
    UPDATES,
    VERSION,
    WALL_S,
    POLICY_LOSS,
    VALUE_LOSS,
    KL,
    BETA,
    ENTROPY,
    EXPLAINED_VARIANCE,
    ICM_INVERSE,
    ICM_FORWARD,
    PROGRESS,
    REVEAL,
    INTRINSIC_REWARD,
    EXTRINSIC_REWARD,
    SAMPLES_PER_S,
    POLICY_LAG_MEAN,
    POLICY_LAG_MAX,
    SKIPPED_STEPS,
    EARLY_STOPPED,
    STAGE,
    EPISODES,
    AMD,
    SUCCESS_RATE,
    EPISODE_LENGTH,
    POLICY_LAG_MIN,
    SERVICE_ACTORS,
    SERVICE_QUEUE_DEPTH,
    SERVICE_SEGMENTS_ACCEPTED,
    SERVICE_SEGMENTS_STALE,
    SERVICE_SEGMENTS_REJECTED,
    SERVICE_SEGMENTS_DUPLICATE,
    SERVICE_AGENT_STEPS_RECEIVED,
    SERVICE_BYTES_PER_AGENT_STEP,
    LEARNING_RATE,
    REACH,
    ALONE_EXPLAINED_VARIANCE,
    BASELINE_EXPLAINED_VARIANCE,
];

/// Mean AMD of the episodes of `k` agents.
pub fn amd_agents(k: usize) -> String {
    format!("charts/amd_agents_{k}")
}

/// Success rate of the episodes of `k` agents.
pub fn success_agents(k: usize) -> String {
    format!("charts/success_agents_{k}")
}

/// Mean length (team steps) of the episodes of `k` agents.
pub fn length_agents(k: usize) -> String {
    format!("charts/length_agents_{k}")
}

/// Every scalar, in CSV column order: [`COLUMNS`], then the three per team
/// size for 1 to `agents_max` agents. Episode numbers are means over the
/// episodes that finished since the previous row.
pub fn columns(agents_max: usize) -> Vec<String> {
    let mut c: Vec<String> = COLUMNS.iter().map(|s| s.to_string()).collect();
    for k in 1..=agents_max {
        c.push(amd_agents(k));
        c.push(success_agents(k));
        c.push(length_agents(k));
    }
    c
}

/// The service's counters as TensorBoard / CSV values.
pub(crate) fn hub_values(hub: &Hub) -> Vec<(String, f64)> {
    let st = &hub.stats;
    let g = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed) as f64;
    vec![
        (SERVICE_ACTORS.into(), hub.active_actors(30.0) as f64),
        (SERVICE_QUEUE_DEPTH.into(), hub.queue_depth() as f64),
        (SERVICE_SEGMENTS_ACCEPTED.into(), g(&st.accepted)),
        (SERVICE_SEGMENTS_STALE.into(), g(&st.stale)),
        (SERVICE_SEGMENTS_REJECTED.into(), st.rejected_total() as f64),
        (SERVICE_SEGMENTS_DUPLICATE.into(), g(&st.duplicates)),
        (
            SERVICE_AGENT_STEPS_RECEIVED.into(),
            g(&st.agent_steps_received),
        ),
        (
            SERVICE_BYTES_PER_AGENT_STEP.into(),
            g(&st.bytes) / g(&st.agent_steps_received).max(1.0),
        ),
    ]
}

/// Episode means over `notes` (all, and per team size).
pub(crate) fn episode_values(notes: &[EpisodeNote], agents_max: usize) -> Vec<(String, f64)> {
    let mut v = Vec::new();
    let mean = |xs: &[&EpisodeNote], f: &dyn Fn(&EpisodeNote) -> f64| {
        xs.iter().map(|e| f(e)).sum::<f64>() / xs.len() as f64
    };
    let all: Vec<&EpisodeNote> = notes.iter().collect();
    v.push((EPISODES.to_string(), notes.len() as f64));
    if !all.is_empty() {
        v.push((AMD.into(), mean(&all, &|e| e.metrics.amd)));
        v.push((
            SUCCESS_RATE.into(),
            mean(&all, &|e| e.metrics.success as u8 as f64),
        ));
        v.push((
            EPISODE_LENGTH.into(),
            mean(&all, &|e| e.metrics.team_steps as f64),
        ));
    }
    for k in 1..=agents_max {
        let of_k: Vec<&EpisodeNote> = notes.iter().filter(|e| e.agents == k).collect();
        if !of_k.is_empty() {
            v.push((amd_agents(k), mean(&of_k, &|e| e.metrics.amd)));
            v.push((
                success_agents(k),
                mean(&of_k, &|e| e.metrics.success as u8 as f64),
            ));
            v.push((
                length_agents(k),
                mean(&of_k, &|e| e.metrics.team_steps as f64),
            ));
        }
    }
    v
}

pub(crate) fn update_values(
    s: &UpdateStats,
    l: &Learner,
    wall: f64,
    sps: f64,
) -> Vec<(String, f64)> {
    let c = &l.counters;
    vec![
        (SAMPLES.into(), c.samples_trained as f64),
        (UPDATES.into(), c.updates as f64),
        (VERSION.into(), l.version as f64),
        (WALL_S.into(), wall),
        (POLICY_LOSS.into(), s.policy_loss as f64),
        (VALUE_LOSS.into(), s.value_loss as f64),
        (KL.into(), s.kl as f64),
        (BETA.into(), s.beta as f64),
        (ENTROPY.into(), s.entropy as f64),
        (EXPLAINED_VARIANCE.into(), s.explained_variance as f64),
        (
            ALONE_EXPLAINED_VARIANCE.into(),
            s.alone_explained_variance as f64,
        ),
        (
            BASELINE_EXPLAINED_VARIANCE.into(),
            s.baseline_explained_variance as f64,
        ),
        (ICM_INVERSE.into(), s.icm_inverse_loss as f64),
        (ICM_FORWARD.into(), s.icm_forward_loss as f64),
        (PROGRESS.into(), s.progress_loss as f64),
        (REVEAL.into(), s.reveal_loss as f64),
        (REACH.into(), s.reach_loss as f64),
        (INTRINSIC_REWARD.into(), s.intrinsic_reward as f64),
        (EXTRINSIC_REWARD.into(), s.extrinsic_reward as f64),
        (SAMPLES_PER_S.into(), sps),
        (
            LEARNING_RATE.into(),
            l.cfg.ppo.policy_lr * s.lr_fraction as f64,
        ),
        (POLICY_LAG_MIN.into(), s.lag_min as f64),
        (POLICY_LAG_MEAN.into(), s.lag_mean as f64),
        (POLICY_LAG_MAX.into(), s.lag_max as f64),
        (SKIPPED_STEPS.into(), s.skipped_steps as f64),
        (EARLY_STOPPED.into(), s.early_stopped as u8 as f64),
        (STAGE.into(), l.stage().get() as f64),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::service::hub::HubConfig;
    use cmappo_actor::rollout::RolloutConfig;
    use cmappo_common::MapKind;
    use cmappo_common::metrics::EpisodeMetrics;

    /// Every scalar a training row carries has a `metrics.csv` column (a
    /// name missing there would reach TensorBoard only).
    #[test]
    fn every_logged_scalar_has_a_csv_column() {
        let cfg = TrainConfig::smoke();
        let learner = Learner::new(cfg.clone()).unwrap();
        let rollout = RolloutConfig {
            preset: cfg.model,
            env: cfg.env.clone(),
            agents_min: cfg.agents_min,
            agents_max: cfg.agents_max,
            maps: cfg.maps.clone(),
            envs: 1,
            segment_steps: cfg.segment_steps,
            seed: 0,
            goals: cfg.goals,
            true_map: cfg.ppo.reads_true_map(),
        };
        let (hub, _rx) = Hub::new(HubConfig {
            rollout,
            token: None,
            max_chunk_bytes: 1 << 20,
            queue: 1,
            ahead_samples: 16,
        });
        let metrics = EpisodeMetrics {
            team_steps: 4,
            success: true,
            amd: 3.0,
            steps_to_90: 3,
            steps_to_100: 4,
            overlap: 0.0,
            lower_bound_amd: 2.0,
            lower_bound_steps: 2,
            blocked_moves: 0,
            longest_still: 0,
        };
        let notes: Vec<EpisodeNote> = (1..=cfg.agents_max)
            .map(|agents| EpisodeNote {
                map_kind: MapKind::Office,
                agents,
                stage: 1,
                metrics,
            })
            .collect();
        let mut values = update_values(&UpdateStats::default(), &learner, 1.0, 1.0);
        values.extend(episode_values(&notes, cfg.agents_max));
        values.extend(hub_values(&hub));
        let columns = columns(cfg.agents_max);
        for (name, _) in &values {
            assert!(columns.contains(name), "{name} has no metrics.csv column");
        }
    }
}
