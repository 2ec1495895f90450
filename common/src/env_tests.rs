//! Rules of DESIGN.md section 2 on ASCII fixtures, plus property tests of the
//! incremental bookkeeping and of the observation encoding.

use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::env::{Action, Env, EnvConfig, Scenario, random_actions};
use crate::error::CommonError;
use crate::grid::MAX_AGENTS;
use crate::grid::{Pos, parse_ascii};
use crate::mapgen::MapKind;
use crate::obs::{CELL_FREE, CELL_UNKNOWN, CHANNELS, PAPER_SIDE};
use crate::{Region, Stage};

use Action::{Down, Left, Right, Up};

fn env_from(text: &str, cfg: EnvConfig) -> Env {
    let m = parse_ascii(text).unwrap();
    Env::from_scenario(cfg, Scenario::from_parts(m.grid, None, m.starts).unwrap()).unwrap()
}

fn trim(text: &str) -> String {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(|l| format!("{l}\n"))
        .collect()
}

const ROOM: &str = "
    #########
    #.......#
    #.......#
    #.......#
    #...0...#
    #.......#
    #.......#
    #.......#
    #########";

#[test]
fn reset_scans_the_3x3_around_each_agent() {
    let env = env_from(ROOM, EnvConfig::default());
    let expected = "
        ?????????
        ?????????
        ?????????
        ???...???
        ???.0.???
        ???...???
        ?????????
        ?????????
        ?????????";
    assert_eq!(env.team_ascii(), trim(expected));
    assert_eq!(env.total_targets(), 49);
    assert_eq!(env.known_targets(), 9);
    assert_eq!(env.initial_unknown_targets(), 40);
}

#[test]
fn scan_range_two_reveals_the_5x5() {
    let cfg = EnvConfig {
        scan_range: 2,
        ..EnvConfig::default()
    };
    let mut env = env_from(ROOM, cfg);
    assert_eq!(env.known_targets(), 25);
    env.step(&[Up]).unwrap();
    // Moving up one row reveals the new top row of the 5x5: 2r + 1 = 5 cells.
    assert_eq!(env.known_targets(), 30);
    assert_eq!(env.positions(), &[Pos::new(3, 4)]);
}

#[test]
fn moves_into_walls_and_off_the_grid_are_blocked_but_count() {
    // No border on the top row: row 0 is the edge of the grid.
    let text = "
        0.....
        #....#
        #....#
        #....#
        #....#
        ######";
    let mut env = env_from(text, EnvConfig::default());
    env.step(&[Up]).unwrap(); // off the grid
    assert_eq!(env.positions(), &[Pos::new(0, 0)]);
    env.step(&[Left]).unwrap(); // off the grid
    env.step(&[Down]).unwrap(); // into the wall at (1, 0)
    assert_eq!(env.positions(), &[Pos::new(0, 0)]);
    assert_eq!(env.steps(), 3);
    assert_eq!(env.moves(), &[0]);
    env.step(&[Right]).unwrap();
    assert_eq!(env.positions(), &[Pos::new(0, 1)]);
    assert_eq!(env.moves(), &[1]);
}

#[test]
fn collisions_resolve_in_index_order() {
    let text = "
        ########
        #01....#
        #......#
        #......#
        #......#
        ########";
    // Agent 0 moves right into agent 1, which moves away only afterwards.
    let mut env = env_from(text, EnvConfig::default());
    env.step(&[Right, Right]).unwrap();
    assert_eq!(env.positions(), &[Pos::new(1, 1), Pos::new(1, 3)]);
    // Agent 1 moves left into the cell agent 0 left first: both move.
    let mut env = env_from(text, EnvConfig::default());
    env.step(&[Down, Left]).unwrap();
    assert_eq!(env.positions(), &[Pos::new(2, 1), Pos::new(1, 1)]);
    // Two agents swapping cells: agent 0 is blocked by 1, then 1 by 0.
    let mut env = env_from(text, EnvConfig::default());
    env.step(&[Right, Left]).unwrap();
    assert_eq!(env.positions(), &[Pos::new(1, 1), Pos::new(1, 2)]);
    assert_eq!(env.moves(), &[0, 0]);
    // Agent 1 cannot follow into a cell that agent 0 just entered.
    let text2 = "
        ########
        #0.1...#
        #......#
        #......#
        #......#
        ########";
    let mut env = env_from(text2, EnvConfig::default());
    env.step(&[Right, Left]).unwrap();
    assert_eq!(env.positions(), &[Pos::new(1, 2), Pos::new(1, 3)]);
}

#[test]
fn exploration_reward_goes_to_the_first_agent_to_reveal() {
    // Two agents side by side; moving down, both scans reveal row 3. Agent 0
    // scans first and takes every cell they share; agent 1 still reveals
    // (3, 4), which agent 0's scan does not reach.
    let text = "
        ########
        #......#
        #.01...#
        #......#
        #......#
        #......#
        ########";
    let mut env = env_from(text, EnvConfig::default());
    env.step(&[Down, Down]).unwrap();
    let r = env.rewards();
    assert!((r[0] - (0.2 - 0.001)).abs() < 1e-7, "{r:?}");
    assert!((r[1] - (0.2 - 0.001)).abs() < 1e-7, "{r:?}");
    // Moving back up into cells both have seen reveals nothing for either.
    env.step(&[Up, Up]).unwrap();
    let r = env.rewards();
    assert!((r[0] + 0.001).abs() < 1e-7, "{r:?}");
    assert!((r[1] + 0.001).abs() < 1e-7, "{r:?}");
}

/// Agent 1 stands right of agent 0 with a wall below it.
const WALL_BELOW_AGENT_1: &str = "
    ########
    #......#
    #01....#
    #.#....#
    #......#
    #......#
    ########";

#[test]
fn shared_reveal_is_credited_once() {
    // Agent 1 stands right of agent 0 and both step down; agent 1 is then
    // blocked (wall) so its scan covers a subset of agent 0's new cells.
    let text = WALL_BELOW_AGENT_1;
    let mut env = env_from(text, EnvConfig::default());
    // Agent 0 moves down to (3,1), revealing row 4 columns 0-2; agent 1 tries
    // down into the wall at (3,2) and stays: its scan reveals nothing new.
    env.step(&[Down, Down]).unwrap();
    assert_eq!(env.positions(), &[Pos::new(3, 1), Pos::new(2, 2)]);
    let r = env.rewards();
    assert!((r[0] - 0.199).abs() < 1e-7, "{r:?}");
    assert!((r[1] + 0.001).abs() < 1e-7, "{r:?}");
}

#[test]
fn the_team_move_cost_is_shared_and_sums_to_the_amd() {
    // The shared_reveal fixture with eq. 4 off and a team move cost of -1:
    // agent 0 moves, agent 1 walks into a wall. Each agent gets
    // -1 x 1 moved / 2 agents - 0.01 (the step cost); then both move.
    let text = WALL_BELOW_AGENT_1;
    let cfg = EnvConfig {
        rewards: crate::env::RewardConfig {
            explore: 0.0,
            step: -0.01,
            finish: 0.0,
            team_move: -1.0,
        },
        ..EnvConfig::default()
    };
    let mut env = env_from(text, cfg);
    let mut total = 0.0f32;
    env.step(&[Down, Down]).unwrap();
    assert_eq!(env.positions(), &[Pos::new(3, 1), Pos::new(2, 2)]);
    for r in env.rewards() {
        assert!((r - (-0.5 - 0.01)).abs() < 1e-6, "{r}");
    }
    total += env.rewards()[0];
    env.step(&[Down, Right]).unwrap();
    assert_eq!(env.positions(), &[Pos::new(4, 1), Pos::new(2, 3)]);
    for r in env.rewards() {
        assert!((r - (-1.0 - 0.01)).abs() < 1e-6, "{r}");
    }
    total += env.rewards()[0];
    // Summed: minus the team's AMD (3 cells over 2 agents) and the steps.
    let amd = env.moves().iter().sum::<u32>() as f32 / 2.0;
    assert!((total - (-amd - 0.02)).abs() < 1e-6, "{total} {amd}");
}

#[test]
fn finishing_terminates_with_the_finish_reward_for_everyone() {
    // The targets are the 6 cells of row 1; the initial scans of agents 0
    // (1,1) and 1 (1,6) leave (1,3) and (1,4) unknown. Agent 0 stepping right
    // to (1,2) reveals (1,3); agent 1 stepping left to (1,5) reveals (1,4).
    let text = "
        ########
        #0....1#
        ########
        #......#
        #......#
        ########";
    let mut env = env_from(text, EnvConfig::default());
    assert_eq!(
        env.total_targets(),
        6,
        "row 1 only: rows 3-4 are unreachable"
    );
    let info = env.step(&[Right, Left]).unwrap();
    assert!(info.terminated && !info.truncated);
    for r in env.rewards() {
        assert!((r - (0.2 - 0.001 + 1.0)).abs() < 1e-6, "{r}");
    }
    assert_eq!(
        env.step(&[Right, Left]).unwrap_err(),
        CommonError::EpisodeOver
    );
}

#[test]
fn step_limit_truncates_and_termination_wins_on_the_last_step() {
    let cfg = EnvConfig {
        max_steps: 3,
        ..EnvConfig::default()
    };
    let mut env = env_from(ROOM, cfg.clone());
    for a in [Up, Down] {
        let info = env.step(&[a]).unwrap();
        assert!(!info.done());
    }
    let info = env.step(&[Up]).unwrap(); // back into known cells: nothing new
    assert!(info.truncated && !info.terminated);
    assert!(!env.is_terminated());
    assert!(
        (env.rewards()[0] + 0.001).abs() < 1e-7,
        "no finish reward on truncation"
    );

    let text = "
        ########
        #0....1#
        ########
        #......#
        #......#
        ########";
    let one = EnvConfig {
        max_steps: 1,
        ..EnvConfig::default()
    };
    let mut env = env_from(text, one);
    let info = env.step(&[Right, Left]).unwrap();
    assert!(info.terminated && !info.truncated);
}

#[test]
fn wrong_action_count_and_ids_are_errors() {
    let mut env = env_from(ROOM, EnvConfig::default());
    assert_eq!(
        env.step(&[Up, Up]).unwrap_err(),
        CommonError::ActionCount {
            expected: 1,
            got: 2
        }
    );
    assert_eq!(Action::try_from(4).unwrap_err(), CommonError::Action(4));
    assert_eq!(Action::try_from(3).unwrap(), Right);
}

#[test]
fn bad_configs_name_the_problem() {
    let bad = |cfg: EnvConfig| Env::new(cfg, 1).unwrap_err().to_string();
    let e = bad(EnvConfig {
        agents: 0,
        ..EnvConfig::default()
    });
    assert!(e.contains("0 agents"), "{e}");
    let e = bad(EnvConfig {
        agents: MAX_AGENTS + 1,
        ..EnvConfig::default()
    });
    assert!(e.contains("11 agents"), "{e}");
    let e = bad(EnvConfig {
        height: 5,
        ..EnvConfig::default()
    });
    assert!(e.contains("5x20"), "{e}");
    // A 6x6 quadrant has at most 4 free cells: 5 agents do not fit at stage 1.
    let e = bad(EnvConfig {
        height: 6,
        width: 6,
        agents: 5,
        stage: Stage::FIRST,
        ..EnvConfig::default()
    });
    assert!(e.contains("too few for 5"), "{e}");
    let m = parse_ascii(ROOM).unwrap();
    let e = Scenario::from_parts(m.grid, None, vec![Pos::new(0, 0)]).unwrap_err();
    assert!(e.to_string().contains("a wall"), "{e}");
}

#[test]
fn curriculum_region_starts_known_outside() {
    for stage in 1..=4u8 {
        for seed in 0..20 {
            let cfg = EnvConfig {
                stage: Stage::new(stage).unwrap(),
                map_kind: if seed % 2 == 0 {
                    MapKind::Maze
                } else {
                    MapKind::Office
                },
                agents: 3,
                ..EnvConfig::default()
            };
            let env = Env::new(cfg, seed).unwrap();
            let n = env.height() * env.width();
            let region = env.region();
            assert_eq!(region.is_none(), stage == 4);
            let inside = |i: usize| region.is_none_or(|r: &Region| r.inside[i]);
            // Independent reachability: flood fill through free cells of the
            // region from the starts.
            let (h, w) = (env.height(), env.width());
            let mut reach = vec![false; n];
            let mut stack: Vec<usize> = env.starts().iter().map(|p| env.grid().index(*p)).collect();
            while let Some(i) = stack.pop() {
                if reach[i] || env.grid().is_wall_at(i) || !inside(i) {
                    continue;
                }
                reach[i] = true;
                let (r, c) = (i / w, i % w);
                if r > 0 {
                    stack.push(i - w);
                }
                if r + 1 < h {
                    stack.push(i + w);
                }
                if c > 0 {
                    stack.push(i - 1);
                }
                if c + 1 < w {
                    stack.push(i + 1);
                }
            }
            for (i, &reached) in reach.iter().enumerate() {
                if !inside(i) {
                    assert_ne!(env.team_map()[i], CELL_UNKNOWN, "outside cells start known");
                    assert!(!env.is_target(i));
                } else if !env.grid().is_wall_at(i) {
                    assert_eq!(
                        env.is_target(i),
                        reached,
                        "targets: the free cells reachable inside the region"
                    );
                    if !reached {
                        assert_eq!(
                            env.team_map()[i],
                            CELL_FREE,
                            "the rest of the region starts known"
                        );
                    }
                }
                if stage == 4 && !env.grid().is_wall_at(i) {
                    assert!(
                        env.is_target(i),
                        "generated maps: every free cell reachable"
                    );
                }
            }
            for p in env.starts() {
                assert!(
                    inside(env.grid().index(*p)),
                    "agents start inside the region"
                );
            }
            let share = region.map_or(1.0, Region::share);
            assert!((share - stage as f64 / 4.0).abs() < 1e-9);
        }
    }
}

#[test]
fn targets_grow_with_the_stage_on_the_same_map() {
    // Same seed: same map, nested regions would be a coincidence, but the
    // number of targets grows with the region on average.
    let mut totals = [0u32; 4];
    for seed in 0..50 {
        for s in 1..=4u8 {
            let cfg = EnvConfig {
                stage: Stage::new(s).unwrap(),
                map_kind: MapKind::Office,
                ..EnvConfig::default()
            };
            totals[s as usize - 1] += Env::new(cfg, seed).unwrap().total_targets();
        }
    }
    assert!(totals.windows(2).all(|w| w[0] < w[1]), "{totals:?}");
}

/// Reference rendering from the team's ASCII printout, independent of
/// the compact encoding code: `?` unknown, `#` wall, `.` or a digit free.
fn render_from_ascii(ascii: &str, agent: usize) -> Vec<f32> {
    let rows: Vec<&[u8]> = ascii.lines().map(str::as_bytes).collect();
    let (h, w) = (rows.len(), rows[0].len());
    let mut out = vec![0.0; CHANNELS * h * w];
    for (r, row) in rows.iter().enumerate() {
        for (c, &ch) in row.iter().enumerate() {
            let i = r * w + c;
            let channel = match ch {
                b'#' => 2,
                b'?' => 3,
                _ => 4,
            };
            out[channel * h * w + i] = 1.0;
            if ch.is_ascii_digit() {
                let plane = if (ch - b'0') as usize == agent { 0 } else { 1 };
                out[plane * h * w + i] = 1.0;
            }
        }
    }
    out
}

fn upsample_reference(native: &[f32], h: usize, w: usize) -> Vec<f32> {
    let s = PAPER_SIDE;
    let mut out = vec![0.0; CHANNELS * s * s];
    for ch in 0..CHANNELS {
        for y in 0..s {
            for x in 0..s {
                // floor(y * h / 84), as in torch.nn.functional.interpolate(mode="nearest").
                let (sy, sx) = ((y * h) / s, (x * w) / s);
                out[(ch * s + y) * s + x] = native[(ch * h + sy) * w + sx];
            }
        }
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// Compact -> tensor equals a direct rendering of the team state, for
    /// every agent, grid-native and upsampled, after random steps.
    #[test]
    fn expansion_equals_direct_rendering(seed in any::<u64>(), h in 6usize..=24, w in 6usize..=24,
                                         agents in 1usize..=4, steps in 0usize..60, office in any::<bool>()) {
        let cfg = EnvConfig { height: h, width: w, agents, map_kind: if office { MapKind::Office } else { MapKind::Maze }, ..EnvConfig::default() };
        let Ok(mut env) = Env::new(cfg, seed) else { return Ok(()) }; // tiny maze, too many agents
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut actions = vec![Up; agents];
        for _ in 0..steps {
            if env.is_done() { break; }
            random_actions(&mut rng, &mut actions);
            env.step(&actions).unwrap();
        }
        let compact = env.observation().to_owned_step();
        compact.validate().unwrap();
        let obs = compact.view();
        let per = obs.agent_len();
        let mut team = vec![0.0; agents * per];
        obs.encode_team(&mut team);
        let ascii = env.team_ascii();
        let side = PAPER_SIDE * PAPER_SIDE * CHANNELS;
        let mut team_up = vec![0.0; agents * side];
        obs.encode_team_upsampled(PAPER_SIDE, &mut team_up);
        for a in 0..agents {
            let direct = render_from_ascii(&ascii, a);
            let mut single = vec![0.0; per];
            obs.encode_agent(a, &mut single);
            prop_assert_eq!(&single, &direct);
            prop_assert_eq!(&team[a * per..(a + 1) * per], &direct[..]);
            let up = upsample_reference(&direct, h, w);
            prop_assert_eq!(&team_up[a * side..(a + 1) * side], &up[..]);
            // The ego preset's input: the same planes rolled so that agent a
            // sits at (h/2, w/2).
            let p = compact.positions[a];
            let (dr, dc) = ((h / 2 + h - p.row()) % h, (w / 2 + w - p.col()) % w);
            let mut rolled = vec![0.0; per];
            for ch in 0..CHANNELS {
                for r in 0..h {
                    for c in 0..w {
                        rolled[ch * h * w + ((r + dr) % h) * w + (c + dc) % w] = direct[ch * h * w + r * w + c];
                    }
                }
            }
            let mut centred = vec![0.0; per];
            obs.encode_agent_centered(a, &mut centred);
            prop_assert_eq!(&centred, &rolled);
            prop_assert_eq!(centred[(h / 2) * w + w / 2], 1.0);
            prop_assert_eq!(centred[..h * w].iter().sum::<f32>(), 1.0);
            let mut team_c = vec![0.0; agents * per];
            obs.encode_team_centered(&mut team_c);
            prop_assert_eq!(&team_c[a * per..(a + 1) * per], &rolled[..]);
        }
    }

    /// The incremental counters agree with a recount from scratch.
    #[test]
    fn incremental_bookkeeping_matches_a_recount(seed in any::<u64>(), agents in 1usize..=8, steps in 1usize..300) {
        let cfg = EnvConfig { height: 24, width: 24, agents, map_kind: MapKind::Office, ..EnvConfig::default() };
        let mut env = Env::new(cfg, seed).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(!seed);
        let mut actions = vec![Up; agents];
        for _ in 0..steps {
            if env.is_done() { break; }
            random_actions(&mut rng, &mut actions);
            env.step(&actions).unwrap();
        }
        let n = env.height() * env.width();
        let known = (0..n).filter(|&i| env.is_target(i) && env.team_map()[i] == CELL_FREE).count();
        prop_assert_eq!(known as u32, env.known_targets());
        let moved: u32 = env.moves().iter().sum();
        prop_assert!(moved <= env.steps() * agents as u32);
        let mut seen = env.positions().to_vec();
        seen.sort();
        seen.dedup();
        prop_assert_eq!(seen.len(), agents, "agents never share a cell");
        for p in env.positions() {
            prop_assert!(!env.grid().is_wall(*p));
        }
    }

    /// The same config and seed give the same episode, step for step.
    #[test]
    fn episodes_are_deterministic(seed in any::<u64>(), agents in 1usize..=8) {
        let cfg = EnvConfig { agents, max_steps: 200, ..EnvConfig::default() };
        let run = || {
            let mut env = Env::new(cfg.clone(), seed).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut actions = vec![Up; agents];
            while !env.is_done() {
                random_actions(&mut rng, &mut actions);
                env.step(&actions).unwrap();
            }
            (env.team_ascii(), env.moves().to_vec(), env.steps())
        };
        prop_assert_eq!(run(), run());
    }
}

#[test]
fn grids_from_6_to_64_and_up_to_8_agents_work() {
    for (h, w) in [(6, 6), (6, 64), (64, 6), (64, 64), (13, 31)] {
        for kind in MapKind::ALL {
            let agents = if h.min(w) == 6 { 2 } else { 8 };
            let cfg = EnvConfig {
                height: h,
                width: w,
                agents,
                map_kind: kind,
                ..EnvConfig::default()
            };
            let mut env = Env::new(cfg, 3).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut actions = vec![Up; agents];
            while !env.is_done() {
                random_actions(&mut rng, &mut actions);
                env.step(&actions).unwrap();
            }
            assert!(env.steps() <= 1000);
        }
    }
}

const CORRIDOR: &str = "
    #########
    #0......#
    #########
    #.......#
    #.......#
    #########";

#[test]
fn metrics_on_a_corridor_by_hand() {
    use crate::metrics::EpisodeMetrics;
    // Targets: the 7 corridor cells (rows 3-4 are unreachable). The initial
    // scan from (1,1) knows columns 1-2, so U = 5; each step right reveals one
    // more; the 5th step reveals column 7.
    let mut env = env_from(CORRIDOR, EnvConfig::default());
    assert_eq!((env.total_targets(), env.known_targets()), (7, 2));
    for step in 1..=5 {
        let info = env.step(&[Right]).unwrap();
        assert_eq!(env.known_targets(), 2 + step);
        assert_eq!(info.terminated, step == 5);
        if step == 3 {
            assert!((env.coverage() - 5.0 / 7.0).abs() < 1e-12);
            assert_eq!(env.steps_to_90(), None, "5/7 = 71% < 90%");
        }
    }
    let m = EpisodeMetrics::of(&env);
    assert!(m.success);
    assert_eq!(m.amd, 5.0);
    assert_eq!(m.team_steps, 5);
    // 90% of 7 targets needs all 7 (6.3 rounds up).
    assert_eq!(m.steps_to_90, 5);
    assert_eq!(m.steps_to_100, 5);
    // ceil(U / (2r + 1)) / k = ceil(5 / 3) / 1 = 2.
    assert_eq!(m.lower_bound_amd, 2.0);
    // The far end (1,7) is seen from (1,6) at the earliest, 5 moves away.
    assert_eq!(m.lower_bound_steps, 5);
    assert_eq!(m.overlap, 0.0);
}

#[test]
fn overlap_and_amd_of_two_agents_by_hand() {
    use crate::metrics::EpisodeMetrics;
    let text = "
        #########
        #0.....1#
        #########
        #.......#
        #.......#
        #########";
    let mut env = env_from(text, EnvConfig::default());
    // Step 1: agent 0 to column 2 (reveals 3), agent 1 to column 6 (reveals 5).
    assert!(!env.step(&[Right, Left]).unwrap().done());
    // Step 2: agent 0 to column 3 reveals 4; agent 1 at column 5 scans 4-6
    // as well, revealing nothing new: column 4 is the only cell both saw.
    assert!(env.step(&[Right, Left]).unwrap().terminated);
    assert!((env.rewards()[0] - (0.199 + 1.0)).abs() < 1e-6);
    assert!((env.rewards()[1] - (-0.001 + 1.0)).abs() < 1e-6);
    let m = EpisodeMetrics::of(&env);
    assert_eq!(m.amd, 2.0);
    assert!((m.overlap - 1.0 / 7.0).abs() < 1e-12, "{}", m.overlap);
    // U = 3 (columns 3, 4, 5): ceil(3 / 3) / 2 = 0.5.
    assert_eq!(m.lower_bound_amd, 0.5);
    // Column 4 is seen from column 3 or 5 at the earliest: 2 moves from either start.
    assert_eq!(m.lower_bound_steps, 2);
}

#[test]
fn a_truncated_episode_counts_max_steps() {
    use crate::metrics::EpisodeMetrics;
    let cfg = EnvConfig {
        max_steps: 4,
        ..EnvConfig::default()
    };
    let mut env = env_from(CORRIDOR, cfg);
    for _ in 0..4 {
        env.step(&[Right]).unwrap();
    }
    let m = EpisodeMetrics::of(&env);
    assert!(!m.success);
    assert_eq!((m.amd, m.steps_to_100, m.steps_to_90), (4.0, 4, 4));
}
