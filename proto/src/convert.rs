//! Conversions between wire messages and domain types. Everything that comes
//! off the wire is checked here before it becomes a domain value: sizes are
//! checked before anything is allocated, then the domain invariants
//! ([`RolloutConfig::check_segment`]).

use cmappo_common::crc32c::crc32c;
use cmappo_common::goals::{GoalConfig, MAX_CANDIDATES};
use cmappo_common::metrics::EpisodeMetrics;
use cmappo_common::preset::ModelPreset;
use cmappo_common::trajectory::{
    GoalDecision, GoalTrack, MAX_SEGMENT_STEPS, RolloutConfig, Segment,
};
use cmappo_common::{Action, EnvConfig, MapKind, Pos, RewardConfig, Stage};
use thiserror::Error;

use crate::pb;

/// A message that does not fit the contract; names the field.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{field}: {msg}")]
pub struct WireError {
    pub field: String,
    pub msg: String,
}

fn err<T>(field: impl Into<String>, msg: impl Into<String>) -> Result<T, WireError> {
    Err(WireError {
        field: field.into(),
        msg: msg.into(),
    })
}

/// Checks an actor identity: 1 to 128 characters of A-Z a-z 0-9 - _ . :
pub fn check_actor_id(id: &str) -> Result<(), WireError> {
    if id.is_empty()
        || id.len() > 128
        || !id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.:".contains(&b))
    {
        return err(
            "actor_id",
            format!("{id:?}: expected 1 to 128 characters of A-Z a-z 0-9 - _ . :"),
        );
    }
    Ok(())
}

/// Most environments one actor may announce.
pub const MAX_ACTOR_ENVS: u32 = 4096;

/// A `Join` request, checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Joining {
    pub actor_id: String,
    pub envs: u32,
    /// At most 128 characters (longer ones are cut, it is only shown).
    pub hostname: String,
    pub build: String,
}

/// Checks a `Join` request like every other message from the wire.
pub fn join_from_wire(r: pb::JoinRequest) -> Result<Joining, WireError> {
    check_actor_id(&r.actor_id)?;
    if r.envs == 0 || r.envs > MAX_ACTOR_ENVS {
        return err(
            "envs",
            format!("{}, expected 1 to {MAX_ACTOR_ENVS}", r.envs),
        );
    }
    Ok(Joining {
        actor_id: r.actor_id,
        envs: r.envs,
        hostname: r.hostname.chars().take(128).collect(),
        build: r.build.chars().take(128).collect(),
    })
}

/// Bytes of one packed team map of `cells` cells (four cells per byte).
pub fn packed_len(cells: usize) -> usize {
    cells.div_ceil(4)
}

/// Appends the 2-bit packing of `cells` (codes 0 to 3, low bits first).
pub fn pack_cells(cells: &[u8], out: &mut Vec<u8>) {
    for chunk in cells.chunks(4) {
        let mut b = 0u8;
        for (i, &c) in chunk.iter().enumerate() {
            b |= (c & 3) << (2 * i);
        }
        out.push(b);
    }
}

/// Unpacks `steps` team maps of `n` cells each; `field` names the source in
/// errors. Padding bits must be zero.
pub fn unpack_cells(
    field: &str,
    bytes: &[u8],
    n: usize,
    steps: usize,
) -> Result<Vec<u8>, WireError> {
    let per = packed_len(n);
    if bytes.len() != per * steps {
        return err(
            field,
            format!(
                "{} bytes, expected {} ({steps} maps of {n} cells, 4 per byte)",
                bytes.len(),
                per * steps
            ),
        );
    }
    let mut out = Vec::with_capacity(n * steps);
    for (s, map) in bytes.chunks(per.max(1)).enumerate().take(steps) {
        for (i, &b) in map.iter().enumerate() {
            for j in 0..4 {
                let idx = i * 4 + j;
                let c = (b >> (2 * j)) & 3;
                if idx < n {
                    out.push(c);
                } else if c != 0 {
                    return err(field, format!("map {s}: padding bits are not zero"));
                }
            }
        }
    }
    Ok(out)
}

fn pack_positions(ps: &[Pos], out: &mut Vec<u8>) {
    for p in ps {
        // Grids are at most 64x64 (checked by every config), so a byte holds a coordinate.
        out.push(p.row as u8);
        out.push(p.col as u8);
    }
}

fn unpack_positions(field: &str, bytes: &[u8], count: usize) -> Result<Vec<Pos>, WireError> {
    if bytes.len() != 2 * count {
        return err(
            field,
            format!(
                "{} bytes, expected {} ({count} row, col pairs)",
                bytes.len(),
                2 * count
            ),
        );
    }
    Ok(bytes
        .chunks_exact(2)
        .map(|rc| Pos {
            row: rc[0] as u16,
            col: rc[1] as u16,
        })
        .collect())
}

fn map_kind(field: &str, s: &str) -> Result<MapKind, WireError> {
    s.parse::<MapKind>().or_else(|e| err(field, e.to_string()))
}

/// The wire form of a segment.
pub fn segment_to_wire(s: &Segment) -> pb::Segment {
    let n = s.height * s.width;
    let steps = s.steps();
    let mut cells = Vec::with_capacity(packed_len(n) * steps);
    for t in 0..steps {
        pack_cells(&s.cells[t * n..(t + 1) * n], &mut cells);
    }
    let mut final_cells = Vec::with_capacity(packed_len(n));
    pack_cells(&s.final_cells, &mut final_cells);
    let mut positions = Vec::with_capacity(2 * s.positions.len());
    pack_positions(&s.positions, &mut positions);
    let mut final_positions = Vec::with_capacity(2 * s.final_positions.len());
    pack_positions(&s.final_positions, &mut final_positions);
    let mut true_cells = Vec::new();
    if !s.true_cells.is_empty() {
        pack_cells(&s.true_cells, &mut true_cells);
    }
    pb::Segment {
        height: s.height as u32,
        width: s.width as u32,
        agents: s.agents as u32,
        map_kind: s.map_kind.name().to_string(),
        stage: s.stage as u32,
        policy_version: s.policy_version,
        steps: steps as u32,
        cells,
        positions,
        actions: s.actions.clone(),
        logits: s.logits.clone(),
        rewards: s.rewards.clone(),
        final_cells,
        final_positions,
        terminated: s.terminated,
        truncated: s.truncated,
        goals: s.goals.as_ref().map(goals_to_wire),
        true_cells,
        episode: s.episode.map(|m| pb::EpisodeSummary {
            team_steps: m.team_steps,
            success: m.success,
            amd: m.amd,
            steps_to_90: m.steps_to_90,
            steps_to_100: m.steps_to_100,
            overlap: m.overlap,
            lower_bound_amd: m.lower_bound_amd,
            lower_bound_steps: m.lower_bound_steps,
        }),
    }
}

fn goals_to_wire(g: &GoalTrack) -> pb::GoalTrack {
    pb::GoalTrack {
        held: g.held.iter().map(|h| h.map_or(0, |c| c + 1)).collect(),
        steps: g.decisions.iter().map(|d| d.step).collect(),
        agents: g.decisions.iter().map(|d| d.agent).collect(),
        choices: g.decisions.iter().map(|d| d.choice).collect(),
        counts: g.decisions.iter().map(|d| d.logits.len() as u32).collect(),
        logits: g
            .decisions
            .iter()
            .flat_map(|d| d.logits.iter().copied())
            .collect(),
    }
}

/// A goal track off the wire: the per-decision lists of one length, every
/// count at most [`MAX_CANDIDATES`] and the logits exactly their sum (the
/// domain invariants are [`Segment::validate`]'s).
fn goals_from_wire(g: pb::GoalTrack) -> Result<GoalTrack, WireError> {
    let f = "segment.goals";
    let n = g.steps.len();
    for (name, len) in [
        ("agents", g.agents.len()),
        ("choices", g.choices.len()),
        ("counts", g.counts.len()),
    ] {
        if len != n {
            return err(
                format!("{f}.{name}"),
                format!("{len} entries, {n} decisions in steps"),
            );
        }
    }
    if let Some(c) = g.counts.iter().find(|&&c| c as usize > MAX_CANDIDATES) {
        return err(
            format!("{f}.counts"),
            format!("{c} candidates, at most {MAX_CANDIDATES}"),
        );
    }
    let total: usize = g.counts.iter().map(|&c| c as usize).sum();
    if g.logits.len() != total {
        return err(
            format!("{f}.logits"),
            format!("{} entries, the counts add up to {total}", g.logits.len()),
        );
    }
    let mut logits = g.logits.into_iter();
    let decisions = (0..n)
        .map(|i| GoalDecision {
            step: g.steps[i],
            agent: g.agents[i],
            choice: g.choices[i],
            logits: logits.by_ref().take(g.counts[i] as usize).collect(),
        })
        .collect();
    Ok(GoalTrack {
        held: g.held.iter().map(|&h| h.checked_sub(1)).collect(),
        decisions,
    })
}

fn episode_from_wire(e: &pb::EpisodeSummary, max_steps: u32) -> Result<EpisodeMetrics, WireError> {
    let f = "segment.episode";
    if e.team_steps == 0 || e.team_steps > max_steps {
        return err(
            format!("{f}.team_steps"),
            format!("{}, expected 1 to {max_steps}", e.team_steps),
        );
    }
    for (name, v) in [
        ("amd", e.amd),
        ("overlap", e.overlap),
        ("lower_bound_amd", e.lower_bound_amd),
    ] {
        if !v.is_finite() || !(0.0..=1e6).contains(&v) {
            return err(
                format!("{f}.{name}"),
                format!("{v} is not a finite value >= 0"),
            );
        }
    }
    Ok(EpisodeMetrics {
        team_steps: e.team_steps,
        success: e.success,
        amd: e.amd,
        steps_to_90: e.steps_to_90.min(max_steps),
        steps_to_100: e.steps_to_100.min(max_steps),
        overlap: e.overlap,
        lower_bound_amd: e.lower_bound_amd,
        lower_bound_steps: e.lower_bound_steps,
        // Evaluation diagnostics: not sent by actors.
        blocked_moves: 0,
        longest_still: 0,
    })
}

/// A segment off the wire, checked against the run's configuration: sizes
/// first (nothing is allocated for a message that lies about them), then
/// every domain invariant. Takes the message by value: the action, logit
/// and reward vectors move into the segment.
pub fn segment_from_wire(w: pb::Segment, cfg: &RolloutConfig) -> Result<Segment, WireError> {
    let (h, wd) = (w.height as usize, w.width as usize);
    if (h, wd) != (cfg.env.height, cfg.env.width) {
        return err(
            "segment.height/width",
            format!(
                "{h}x{wd}, the run plays {}x{}",
                cfg.env.height, cfg.env.width
            ),
        );
    }
    let k = w.agents as usize;
    if k < cfg.agents_min || k > cfg.agents_max {
        return err(
            "segment.agents",
            format!(
                "{k}, the run plays {} to {}",
                cfg.agents_min, cfg.agents_max
            ),
        );
    }
    let steps = w.steps as usize;
    let max = cfg.segment_steps.min(MAX_SEGMENT_STEPS);
    if steps == 0 || steps > max {
        return err("segment.steps", format!("{steps}, expected 1 to {max}"));
    }
    let map_kind = map_kind("segment.map_kind", &w.map_kind)?;
    if !cfg.maps.contains(&map_kind) {
        return err(
            "segment.map_kind",
            format!("{map_kind} is not played by this run"),
        );
    }
    if w.stage == 0 || w.stage > 4 {
        return err("segment.stage", format!("{}, expected 1 to 4", w.stage));
    }
    let per_step_logits = if w.goals.is_some() {
        0
    } else {
        steps * k * Action::COUNT
    };
    for (name, got, want) in [
        ("segment.actions", w.actions.len(), steps * k),
        ("segment.logits", w.logits.len(), per_step_logits),
        ("segment.rewards", w.rewards.len(), steps * k),
    ] {
        if got != want {
            return err(name, format!("{got} entries, expected {want}"));
        }
    }
    let n = h * wd;
    let cells = unpack_cells("segment.cells", &w.cells, n, steps)?;
    let final_cells = unpack_cells("segment.final_cells", &w.final_cells, n, 1)?;
    let positions = unpack_positions("segment.positions", &w.positions, steps * k)?;
    let final_positions = unpack_positions("segment.final_positions", &w.final_positions, k)?;
    let episode = match &w.episode {
        Some(e) => Some(episode_from_wire(e, cfg.env.max_steps)?),
        None => None,
    };
    if episode.is_some() != (w.terminated || w.truncated) {
        return err(
            "segment.episode",
            "must be set exactly when terminated or truncated is",
        );
    }
    let goals = w.goals.map(goals_from_wire).transpose()?;
    let true_cells = if w.true_cells.is_empty() {
        Vec::new()
    } else {
        unpack_cells("segment.true_cells", &w.true_cells, n, 1)?
    };
    let seg = Segment {
        height: h,
        width: wd,
        agents: k,
        map_kind,
        stage: w.stage as u8,
        policy_version: w.policy_version,
        cells,
        positions,
        actions: w.actions,
        logits: w.logits,
        rewards: w.rewards,
        final_cells,
        final_positions,
        terminated: w.terminated,
        truncated: w.truncated,
        episode,
        goals,
        true_cells,
    };
    cfg.check_segment(&seg).or_else(|e| {
        let msg = e.to_string();
        let msg = msg.strip_prefix("segment: ").unwrap_or(&msg);
        err("segment", msg)
    })?;
    Ok(seg)
}

/// A stable hash of everything an actor plays by (FNV-1a 64 over a
/// canonical text; the seed and the env count are left out).
pub fn config_hash(cfg: &RolloutConfig) -> u64 {
    let e = &cfg.env;
    let g = &cfg.goals;
    let text = format!(
        "{}|{}x{}|r{}|m{}|{:?}|{:?}|{:?}|a{}-{}|{:?}|t{}|g{}-{}-{}{}{}{}{}{}",
        cfg.preset.name(),
        e.height,
        e.width,
        e.scan_range,
        e.max_steps,
        e.rewards.explore.to_bits(),
        e.rewards.step.to_bits(),
        e.rewards.finish.to_bits(),
        cfg.agents_min,
        cfg.agents_max,
        cfg.maps,
        cfg.segment_steps,
        g.max_candidates,
        g.cluster,
        g.decide_every,
        // Appended only when on, so the hashes of earlier configs stay.
        if g.wait_behind { "-w" } else { "" },
        if g.whole_episodes { "-e" } else { "" },
        if g.patch > 0 {
            format!("-p{}", g.patch)
        } else {
            String::new()
        },
        if cfg.true_map { "-t" } else { "" },
        if e.rewards.team_move != 0.0 {
            format!("|tm{}", e.rewards.team_move.to_bits())
        } else {
            String::new()
        }
    );
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The Join reply for `cfg` (its `seed` is the joining actor's).
pub fn rollout_to_join(
    cfg: &RolloutConfig,
    last_seq: u64,
    max_message_bytes: usize,
    max_unacked_samples: u64,
    learner_build: &str,
) -> pb::JoinReply {
    let e = &cfg.env;
    pb::JoinReply {
        preset: cfg.preset.name().to_string(),
        env: Some(pb::EnvSettings {
            height: e.height as u32,
            width: e.width as u32,
            scan_range: e.scan_range as u32,
            max_steps: e.max_steps,
            reward_explore: e.rewards.explore,
            reward_step: e.rewards.step,
            reward_team_move: e.rewards.team_move,
            reward_finish: e.rewards.finish,
        }),
        agents_min: cfg.agents_min as u32,
        agents_max: cfg.agents_max as u32,
        maps: cfg.maps.iter().map(|m| m.name().to_string()).collect(),
        segment_steps: cfg.segment_steps as u32,
        goals: cfg.preset.goal_level().then_some(pb::GoalSettings {
            max_candidates: cfg.goals.max_candidates as u32,
            cluster: cfg.goals.cluster as u32,
            decide_every: cfg.goals.decide_every,
            wait_behind: cfg.goals.wait_behind,
            whole_episodes: cfg.goals.whole_episodes,
            patch: cfg.goals.patch as u32,
        }),
        seed: cfg.seed,
        config_hash: config_hash(cfg),
        last_seq,
        max_message_bytes: max_message_bytes as u64,
        learner_build: learner_build.to_string(),
        max_unacked_samples,
        true_map: cfg.true_map,
    }
}

/// The rollout configuration a learner handed out, checked; `envs` is the
/// actor's own choice.
pub fn rollout_from_join(r: &pb::JoinReply, envs: usize) -> Result<RolloutConfig, WireError> {
    let preset: ModelPreset = r
        .preset
        .parse()
        .or_else(|e: cmappo_common::CommonError| err("join.preset", e.to_string()))?;
    let Some(e) = &r.env else {
        return err("join.env", "missing");
    };
    let maps = r
        .maps
        .iter()
        .map(|m| map_kind("join.maps", m))
        .collect::<Result<Vec<_>, _>>()?;
    let cfg = RolloutConfig {
        preset,
        env: EnvConfig {
            height: e.height as usize,
            width: e.width as usize,
            scan_range: e.scan_range as usize,
            max_steps: e.max_steps,
            rewards: RewardConfig {
                explore: e.reward_explore,
                step: e.reward_step,
                finish: e.reward_finish,
                team_move: e.reward_team_move,
            },
            ..EnvConfig::default()
        },
        agents_min: r.agents_min as usize,
        agents_max: r.agents_max as usize,
        maps,
        envs,
        segment_steps: r.segment_steps as usize,
        seed: r.seed,
        goals: match &r.goals {
            Some(g) => GoalConfig {
                max_candidates: g.max_candidates as usize,
                cluster: g.cluster as usize,
                decide_every: g.decide_every,
                wait_behind: g.wait_behind,
                whole_episodes: g.whole_episodes,
                patch: g.patch as usize,
            },
            None if preset.goal_level() => {
                return err("join.goals", "missing for a goal-level preset");
            }
            None => GoalConfig::default(),
        },
        true_map: r.true_map,
    };
    cfg.validate().or_else(|e| err("join", e.to_string()))?;
    for (name, v) in [
        ("explore", cfg.env.rewards.explore),
        ("step", cfg.env.rewards.step),
        ("finish", cfg.env.rewards.finish),
        ("team_move", cfg.env.rewards.team_move),
    ] {
        if !v.is_finite() {
            return err(format!("join.env.reward_{name}"), "not finite");
        }
    }
    if config_hash(&cfg) != r.config_hash {
        return err(
            "join.config_hash",
            "does not match the configuration (different builds?)",
        );
    }
    Ok(cfg)
}

/// A weight update with its checksum.
pub fn policy_update(
    version: u64,
    stage: Stage,
    weights: prost::bytes::Bytes,
    preset: ModelPreset,
) -> pb::PolicyUpdate {
    pb::PolicyUpdate {
        version,
        stage: stage.get() as u32,
        crc32c: crc32c(&weights),
        weights,
        preset: preset.name().to_string(),
    }
}

/// Checks a weight update against the preset the actor plays: checksum,
/// stage and preset (the weights' tensor names and shapes are checked when
/// they are loaded).
pub fn verify_policy_update(u: &pb::PolicyUpdate, preset: ModelPreset) -> Result<Stage, WireError> {
    if u.weights.is_empty() || u.weights.len() > crate::MAX_POLICY_BYTES {
        return err(
            "policy.weights",
            format!(
                "{} bytes, expected 1 to {}",
                u.weights.len(),
                crate::MAX_POLICY_BYTES
            ),
        );
    }
    let crc = crc32c(&u.weights);
    if crc != u.crc32c {
        return err(
            "policy.crc32c",
            format!("{:08x}, the weights hash to {crc:08x}", u.crc32c),
        );
    }
    if u.preset != preset.name() {
        return err(
            "policy.preset",
            format!("{:?}, this actor plays {preset}", u.preset),
        );
    }
    u8::try_from(u.stage)
        .ok()
        .and_then(|s| Stage::new(s).ok())
        .map_or_else(
            || err("policy.stage", format!("{}, expected 1 to 4", u.stage)),
            Ok,
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn join_requests_are_checked_like_the_other_messages() {
        let req = |id: &str, envs: u32| pb::JoinRequest {
            actor_id: id.into(),
            envs,
            hostname: "h".repeat(300),
            build: "0.1.0".into(),
        };
        let ok = join_from_wire(req("actor-1.a:b_c", 8)).unwrap();
        assert_eq!((ok.envs, ok.hostname.len()), (8, 128));
        for (id, envs, field) in [
            ("", 8, "actor_id"),
            ("has space", 8, "actor_id"),
            (&"x".repeat(129)[..], 8, "actor_id"),
            ("a", 0, "envs"),
            ("a", MAX_ACTOR_ENVS + 1, "envs"),
        ] {
            let e = join_from_wire(req(id, envs)).unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
    }
    use cmappo_common::obs::{CELL_FREE, CELL_UNKNOWN, CELL_WALL};
    use proptest::prelude::*;

    fn cfg() -> RolloutConfig {
        RolloutConfig {
            preset: ModelPreset::Grid,
            env: EnvConfig {
                height: 6,
                width: 7,
                max_steps: 50,
                ..EnvConfig::default()
            },
            agents_min: 1,
            agents_max: 3,
            maps: vec![MapKind::Maze, MapKind::Office],
            envs: 2,
            segment_steps: 8,
            seed: 1,
            goals: GoalConfig::default(),
            true_map: false,
        }
    }

    /// A small valid segment: a 6x7 box, all inner cells free and known,
    /// two agents walking along row 1.
    fn segment(steps: usize) -> Segment {
        let (h, w, k) = (6, 7, 2);
        let mut map = vec![CELL_FREE; h * w];
        for r in 0..h {
            for c in 0..w {
                if r == 0 || c == 0 || r == h - 1 || c == w - 1 {
                    map[r * w + c] = CELL_WALL;
                }
            }
        }
        map[4 * w + 4] = CELL_UNKNOWN;
        let mut s = Segment::new(h, w, k, MapKind::Office, 2, 9);
        for t in 0..steps {
            s.cells.extend_from_slice(&map);
            s.positions.push(Pos::new(1, 1 + t % 4));
            s.positions.push(Pos::new(3, 1));
            s.actions.extend_from_slice(&[3, 0]);
            s.logits
                .extend_from_slice(&[0.1, -0.2, 0.3, 1.5, 0.0, 0.0, 0.0, 0.0]);
            s.rewards.extend_from_slice(&[0.2, -0.001]);
        }
        s.final_cells = map;
        s.final_positions = vec![Pos::new(1, 2), Pos::new(2, 1)];
        s
    }

    #[test]
    fn a_segment_survives_the_round_trip() {
        let s = segment(5);
        cfg().check_segment(&s).unwrap();
        let w = segment_to_wire(&s);
        // 42 cells pack into 11 bytes per map.
        assert_eq!(w.cells.len(), 5 * 11);
        assert_eq!(segment_from_wire(w, &cfg()).unwrap(), s);
    }

    /// A privileged run's segments carry the true map (packed as team
    /// maps are) and need it; every other run's must not send one.
    #[test]
    fn the_true_map_travels_only_to_a_run_that_reads_it() {
        let mut c = cfg();
        c.preset = ModelPreset::GoalsPrivileged;
        let mut s = segment(3);
        s.logits.clear();
        s.goals = Some(GoalTrack {
            held: vec![None, None],
            decisions: Vec::new(),
        });
        let refusal = |s: &Segment, c: &RolloutConfig| {
            segment_from_wire(segment_to_wire(s), c)
                .unwrap_err()
                .to_string()
        };
        let e = refusal(&s, &c);
        assert!(e.contains("true map of 0 cells"), "{e}");
        s.true_cells = s
            .final_cells
            .iter()
            .map(|&x| if x == CELL_WALL { CELL_WALL } else { CELL_FREE })
            .collect();
        let w = segment_to_wire(&s);
        assert_eq!(w.true_cells.len(), 11);
        assert_eq!(segment_from_wire(w.clone(), &c).unwrap(), s);
        let mut bad = s.clone();
        bad.true_cells[8] = CELL_UNKNOWN;
        let e = refusal(&bad, &c);
        assert!(e.contains("true map cell 8 has code 0"), "{e}");
        let mut short = w;
        short.true_cells.pop();
        assert_eq!(
            segment_from_wire(short, &c).unwrap_err().field,
            "segment.true_cells"
        );
        c.preset = ModelPreset::Goals;
        let e = refusal(&s, &c);
        assert!(e.contains("reads none"), "{e}");
        // A run whose imitation teacher reads it takes it too.
        c.true_map = true;
        assert_eq!(segment_from_wire(segment_to_wire(&s), &c).unwrap(), s);
    }

    #[test]
    fn bad_fields_are_named() {
        let c = cfg();
        let good = segment_to_wire(&segment(4));
        let field = |f: &dyn Fn(&mut pb::Segment)| {
            let mut w = good.clone();
            f(&mut w);
            segment_from_wire(w, &c).unwrap_err().field
        };
        assert_eq!(field(&|w| w.height = 20), "segment.height/width");
        assert_eq!(field(&|w| w.agents = 4), "segment.agents");
        assert_eq!(field(&|w| w.steps = 9), "segment.steps");
        assert_eq!(field(&|w| w.steps = 3), "segment.actions");
        assert_eq!(field(&|w| w.map_kind = "cave".into()), "segment.map_kind");
        assert_eq!(field(&|w| w.stage = 5), "segment.stage");
        assert_eq!(
            field(&|w| w.logits.pop().map(|_| ()).unwrap_or(())),
            "segment.logits"
        );
        assert_eq!(field(&|w| w.cells.push(0)), "segment.cells");
        assert_eq!(
            field(&|w| w.final_positions.clear()),
            "segment.final_positions"
        );
        assert_eq!(field(&|w| w.terminated = true), "segment.episode");
        // Domain invariants come back under "segment" with the index.
        let e = segment_from_wire(
            {
                let mut w = good.clone();
                w.actions[3] = 7;
                w
            },
            &c,
        )
        .unwrap_err();
        assert_eq!(e.to_string(), "segment: actions[3] = 7, expected 0 to 3");
        let e = segment_from_wire(
            {
                let mut w = good.clone();
                w.rewards[1] = f32::NAN;
                w
            },
            &c,
        )
        .unwrap_err();
        assert!(e.to_string().contains("rewards[1] is not finite"), "{e}");
        // Cell code 3 does not exist.
        let e = segment_from_wire(
            {
                let mut w = good.clone();
                w.cells[0] |= 3;
                w
            },
            &c,
        )
        .unwrap_err();
        assert!(e.to_string().contains("cells[0] = 3"), "{e}");
        // A position off the grid.
        let e = segment_from_wire(
            {
                let mut w = good.clone();
                w.positions[0] = 200;
                w
            },
            &c,
        )
        .unwrap_err();
        assert_eq!(e.field, "segment", "{e}");
    }

    #[test]
    fn join_reply_round_trip_and_hash() {
        let c = cfg();
        let r = rollout_to_join(&c, 17, 1 << 20, 512, "0.1.0");
        assert_eq!(r.last_seq, 17);
        let back = rollout_from_join(&r, c.envs).unwrap();
        assert_eq!(back, c);
        let mut other = c.clone();
        other.segment_steps = 9;
        assert_ne!(config_hash(&other), config_hash(&c));
        other = c.clone();
        other.seed = 99;
        assert_eq!(
            config_hash(&other),
            config_hash(&c),
            "the seed is per actor"
        );
        let mut r2 = r.clone();
        r2.segment_steps = 9;
        assert_eq!(
            rollout_from_join(&r2, 2).unwrap_err().field,
            "join.config_hash"
        );
        r2 = r;
        r2.maps = vec!["cave".into()];
        assert_eq!(rollout_from_join(&r2, 2).unwrap_err().field, "join.maps");
        // A goal-level config with the waiting rule, whole-episode segments,
        // a team move cost and the true map in its segments travels whole;
        // each changes the hash, and with all off the hash is the one the
        // earlier fields alone give (so it stays put).
        let mut g = cfg();
        g.preset = ModelPreset::Goals;
        let plain = config_hash(&g);
        g.goals.wait_behind = true;
        g.goals.whole_episodes = true;
        g.goals.patch = 4;
        g.env.rewards.team_move = -0.01;
        g.true_map = true;
        let r = rollout_to_join(&g, 0, 1 << 20, 512, "0.1.0");
        assert!(r.true_map);
        assert_eq!(rollout_from_join(&r, g.envs).unwrap(), g);
        let all = config_hash(&g);
        g.true_map = false;
        assert_ne!(config_hash(&g), all);
        let all = config_hash(&g);
        g.goals.patch = 0;
        assert_ne!(config_hash(&g), all);
        let all = config_hash(&g);
        g.goals.whole_episodes = false;
        assert_ne!(config_hash(&g), all);
        assert_ne!(config_hash(&g), plain);
        g.goals.wait_behind = false;
        assert_ne!(config_hash(&g), plain);
        g.env.rewards.team_move = 0.0;
        assert_eq!(config_hash(&g), plain);
        let mut r3 = rollout_to_join(&g, 0, 1 << 20, 512, "0.1.0");
        r3.env.as_mut().unwrap().reward_team_move = f32::NAN;
        assert_eq!(
            rollout_from_join(&r3, 2).unwrap_err().field,
            "join.env.reward_team_move"
        );
    }

    #[test]
    fn policy_updates_are_checked() {
        let u = policy_update(3, Stage::FIRST, vec![1u8, 2, 3].into(), ModelPreset::Grid);
        assert_eq!(
            verify_policy_update(&u, ModelPreset::Grid).unwrap(),
            Stage::FIRST
        );
        assert_eq!(
            verify_policy_update(&u, ModelPreset::Paper)
                .unwrap_err()
                .field,
            "policy.preset"
        );
        let mut bad = u.clone();
        bad.weights = vec![1u8, 2, 4].into();
        assert_eq!(
            verify_policy_update(&bad, ModelPreset::Grid)
                .unwrap_err()
                .field,
            "policy.crc32c"
        );
        bad = u;
        bad.stage = 0;
        assert_eq!(
            verify_policy_update(&bad, ModelPreset::Grid)
                .unwrap_err()
                .field,
            "policy.stage"
        );
    }

    proptest! {
        #[test]
        fn packing_is_lossless(cells in proptest::collection::vec(0u8..3, 0..200), steps in 1usize..4) {
            let mut packed = Vec::new();
            for _ in 0..steps {
                pack_cells(&cells, &mut packed);
            }
            let back = unpack_cells("c", &packed, cells.len(), steps).unwrap();
            prop_assert_eq!(back, cells.repeat(steps));
        }

        #[test]
        fn garbage_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..64), n in 0usize..40) {
            let _ = unpack_cells("c", &bytes, n, 2);
            let _ = unpack_positions("p", &bytes, n);
        }
    }
}
