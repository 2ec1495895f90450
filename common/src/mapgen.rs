//! Seeded map generators: `maze` (randomized depth-first maze with loops) and
//! `office` (rooms by recursive division, with random doors). Every free cell
//! of a generated map is reachable from every other one.

use std::fmt;
use std::str::FromStr;

use rand::Rng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::error::{CommonError, Result};
use crate::grid::{Grid, Pos, check_size};

/// The kinds of map of the paper's Table I.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapKind {
    Maze,
    Office,
}

impl MapKind {
    pub const ALL: [MapKind; 2] = [MapKind::Maze, MapKind::Office];
    pub fn name(self) -> &'static str {
        match self {
            MapKind::Maze => "maze",
            MapKind::Office => "office",
        }
    }
}

impl fmt::Display for MapKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for MapKind {
    type Err = CommonError;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "maze" => Ok(MapKind::Maze),
            "office" => Ok(MapKind::Office),
            _ => Err(CommonError::MapKind(s.to_string())),
        }
    }
}

/// Generates a map of `kind`; the same rng state gives the same map.
pub fn generate(kind: MapKind, height: usize, width: usize, rng: &mut impl Rng) -> Result<Grid> {
    check_size(height, width)?;
    Ok(match kind {
        MapKind::Maze => maze(height, width, rng),
        MapKind::Office => office(height, width, rng),
    })
}

/// Share of the maze's remaining inner walls (those between two corridor
/// cells) that are knocked out to make loops.
const MAZE_LOOP_SHARE: f64 = 0.12;

/// Randomized depth-first maze on the odd lattice, then loops. On an even side
/// the spare row/column next to the border gets random dead-end nubs, so no
/// band of solid wall is left.
fn maze(height: usize, width: usize, rng: &mut impl Rng) -> Grid {
    let mut g = Grid::filled(height, width);
    // Lattice cells: odd rows/cols up to height-2 / width-2.
    let lr = (height - 1) / 2; // number of lattice rows
    let lc = (width - 1) / 2;
    let lat = |i: usize, j: usize| Pos::new(2 * i + 1, 2 * j + 1);
    let mut visited = vec![false; lr * lc];
    let start = (rng.random_range(0..lr), rng.random_range(0..lc));
    let mut stack = vec![start];
    visited[start.0 * lc + start.1] = true;
    g.set_wall(lat(start.0, start.1), false);
    let mut dirs = [(0i32, 1i32), (0, -1), (1, 0), (-1, 0)];
    while let Some(&(i, j)) = stack.last() {
        dirs.shuffle(rng);
        let mut moved = false;
        for &(di, dj) in &dirs {
            let (ni, nj) = (i as i32 + di, j as i32 + dj);
            if ni < 0 || nj < 0 || ni >= lr as i32 || nj >= lc as i32 {
                continue;
            }
            let (ni, nj) = (ni as usize, nj as usize);
            if visited[ni * lc + nj] {
                continue;
            }
            visited[ni * lc + nj] = true;
            let a = lat(i, j);
            let b = lat(ni, nj);
            g.set_wall(b, false);
            g.set_wall(
                Pos::new((a.row() + b.row()) / 2, (a.col() + b.col()) / 2),
                false,
            );
            stack.push((ni, nj));
            moved = true;
            break;
        }
        if !moved {
            stack.pop();
        }
    }
    // Loops: knock out a share of the walls that separate two corridor cells.
    let mut candidates = Vec::new();
    for r in 1..height - 1 {
        for c in 1..width - 1 {
            let p = Pos::new(r, c);
            if !g.is_wall(p) || (r % 2 == 1) == (c % 2 == 1) {
                continue; // not a wall between two lattice cells
            }
            let horiz = r % 2 == 1 && c + 1 < width - 1 && c >= 1;
            let vert = c % 2 == 1 && r + 1 < height - 1 && r >= 1;
            let ok = (horiz && !g.is_wall(Pos::new(r, c - 1)) && !g.is_wall(Pos::new(r, c + 1)))
                || (vert && !g.is_wall(Pos::new(r - 1, c)) && !g.is_wall(Pos::new(r + 1, c)));
            if ok {
                candidates.push(p);
            }
        }
    }
    candidates.shuffle(rng);
    let knock = ((candidates.len() as f64) * MAZE_LOOP_SHARE).round() as usize;
    for &p in candidates.iter().take(knock) {
        g.set_wall(p, false);
    }
    // Spare row / column on even sides: open nubs next to corridor cells.
    if height.is_multiple_of(2) {
        let r = height - 2;
        for c in 1..width - 1 {
            if !g.is_wall(Pos::new(r - 1, c)) && rng.random_bool(0.5) {
                g.set_wall(Pos::new(r, c), false);
            }
        }
    }
    if width.is_multiple_of(2) {
        let c = width - 2;
        for r in 1..height - 1 {
            if !g.is_wall(Pos::new(r, c - 1)) && rng.random_bool(0.5) {
                g.set_wall(Pos::new(r, c), false);
            }
        }
    }
    g
}

/// Probability that a dividing wall of length >= 6 gets a second door.
const OFFICE_SECOND_DOOR: f64 = 0.35;

/// Offices: the interior is split by recursive division into rooms; every
/// dividing wall gets one door (sometimes two) at a random place, and no wall
/// is ever laid across an existing door, so every room stays reachable.
fn office(height: usize, width: usize, rng: &mut impl Rng) -> Grid {
    let mut g = Grid::filled(height, width);
    for r in 1..height - 1 {
        for c in 1..width - 1 {
            g.set_wall(Pos::new(r, c), false);
        }
    }
    // Rooms at least this many cells wide; rooms wider than `max_room` are
    // always divided further, smaller ones sometimes.
    let min_room = if height.min(width) >= 16 { 3 } else { 2 };
    let max_room = (height.max(width) / 3).max(2 * min_room + 1);
    divide(&mut g, 1, height - 2, 1, width - 2, min_room, max_room, rng);
    g
}

#[allow(clippy::too_many_arguments)]
fn divide(
    g: &mut Grid,
    r0: usize,
    r1: usize,
    c0: usize,
    c1: usize,
    min_room: usize,
    max_room: usize,
    rng: &mut impl Rng,
) {
    let h = r1 + 1 - r0;
    let w = c1 + 1 - c0;
    let can_h = h > 2 * min_room; // room for a horizontal wall
    let can_v = w > 2 * min_room;
    if !can_h && !can_v {
        return;
    }
    if h.max(w) <= max_room && rng.random_bool(0.4) {
        return; // a larger room left whole
    }
    let horizontal = match (can_h, can_v) {
        (true, false) => true,
        (false, true) => false,
        _ if h > w => true,
        _ if w > h => false,
        _ => rng.random_bool(0.5),
    };
    if horizontal {
        // Wall rows whose two ends meet walls (never a door).
        let rows: Vec<usize> = (r0 + min_room..=r1 - min_room)
            .filter(|&r| g.is_wall(Pos::new(r, c0 - 1)) && g.is_wall(Pos::new(r, c1 + 1)))
            .collect();
        let Some(&wr) = pick(&rows, rng) else { return };
        for c in c0..=c1 {
            g.set_wall(Pos::new(wr, c), true);
        }
        open_doors(g, (c0..=c1).map(|c| Pos::new(wr, c)).collect(), rng);
        divide(g, r0, wr - 1, c0, c1, min_room, max_room, rng);
        divide(g, wr + 1, r1, c0, c1, min_room, max_room, rng);
    } else {
        let cols: Vec<usize> = (c0 + min_room..=c1 - min_room)
            .filter(|&c| g.is_wall(Pos::new(r0 - 1, c)) && g.is_wall(Pos::new(r1 + 1, c)))
            .collect();
        let Some(&wc) = pick(&cols, rng) else { return };
        for r in r0..=r1 {
            g.set_wall(Pos::new(r, wc), true);
        }
        open_doors(g, (r0..=r1).map(|r| Pos::new(r, wc)).collect(), rng);
        divide(g, r0, r1, c0, wc - 1, min_room, max_room, rng);
        divide(g, r0, r1, wc + 1, c1, min_room, max_room, rng);
    }
}

fn pick<'a, T>(items: &'a [T], rng: &mut impl Rng) -> Option<&'a T> {
    if items.is_empty() {
        None
    } else {
        Some(&items[rng.random_range(0..items.len())])
    }
}

fn open_doors(g: &mut Grid, wall: Vec<Pos>, rng: &mut impl Rng) {
    let n = wall.len();
    let first = rng.random_range(0..n);
    g.set_wall(wall[first], false);
    if n >= 6 && rng.random_bool(OFFICE_SECOND_DOOR) {
        let second = rng.random_range(0..n);
        if second.abs_diff(first) > 1 {
            g.set_wall(wall[second], false);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bfs::{Bfs, UNREACHED};
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn all_free_reachable(g: &Grid) -> bool {
        let free = g.free_cells();
        let Some(&start) = free.first() else {
            return false;
        };
        let mut b = Bfs::new(g.len());
        b.run(
            g.height(),
            g.width(),
            &[start],
            |c| !g.is_wall_at(c),
            |_, _| false,
        );
        free.iter().all(|&c| b.dist[c] != UNREACHED)
    }

    fn border_is_wall(g: &Grid) -> bool {
        (0..g.height()).all(|r| {
            (0..g.width()).all(|c| {
                let edge = r == 0 || c == 0 || r == g.height() - 1 || c == g.width() - 1;
                !edge || g.is_wall(Pos::new(r, c))
            })
        })
    }

    fn make(kind: MapKind, h: usize, w: usize, seed: u64) -> Grid {
        generate(kind, h, w, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap()
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
        /// Every free cell reachable, border walled, enough open space, for
        /// both kinds over thousands of seeds and every size from 6 to 64.
        #[test]
        fn generated_maps_are_connected(seed in any::<u64>(), h in 6usize..=64, w in 6usize..=64, office in any::<bool>()) {
            let kind = if office { MapKind::Office } else { MapKind::Maze };
            let g = make(kind, h, w, seed);
            prop_assert!(all_free_reachable(&g), "{}", g.to_ascii(&[]));
            prop_assert!(border_is_wall(&g));
            prop_assert!(g.free_count() * 4 >= (h - 2) * (w - 2), "too little free space\n{}", g.to_ascii(&[]));
        }

        #[test]
        fn generators_are_deterministic(seed in any::<u64>(), h in 6usize..=40, office in any::<bool>()) {
            let kind = if office { MapKind::Office } else { MapKind::Maze };
            prop_assert_eq!(make(kind, h, h, seed), make(kind, h, h, seed));
        }
    }

    #[test]
    fn different_seeds_give_different_maps() {
        for kind in MapKind::ALL {
            let maps: std::collections::HashSet<Vec<String>> = (0..50)
                .map(|s| make(kind, 20, 20, s).to_ascii_lines(&[]))
                .collect();
            assert!(
                maps.len() >= 45,
                "{kind}: only {} distinct maps",
                maps.len()
            );
        }
    }

    /// A maze has loops: more free-cell adjacencies than a tree would have.
    #[test]
    fn mazes_have_corridors_and_loops() {
        for seed in 0..200 {
            let g = make(MapKind::Maze, 21, 21, seed);
            let (free, edges) = adjacency(&g);
            assert!(
                edges >= free,
                "seed {seed}: a tree has free-1 edges, want loops"
            );
            // Corridors: almost no 2x2 block of free cells.
            assert!(open_squares(&g) <= 6, "seed {seed}: too open for a maze");
        }
    }

    /// An office has rooms (open 2x2 blocks) separated by walls with doors.
    #[test]
    fn offices_have_rooms_and_doors() {
        for seed in 0..200 {
            let g = make(MapKind::Office, 20, 20, seed);
            assert!(open_squares(&g) >= 40, "seed {seed}: rooms should be open");
            let doors = (1..19)
                .flat_map(|r| (1..19).map(move |c| Pos::new(r, c)))
                .filter(|&p| is_door(&g, p))
                .count();
            assert!(
                doors >= 2,
                "seed {seed}: {doors} doors\n{}",
                g.to_ascii(&[])
            );
        }
    }

    fn adjacency(g: &Grid) -> (usize, usize) {
        let mut edges = 0;
        for r in 0..g.height() {
            for c in 0..g.width() {
                let p = Pos::new(r, c);
                if g.is_wall(p) {
                    continue;
                }
                if c + 1 < g.width() && !g.is_wall(Pos::new(r, c + 1)) {
                    edges += 1;
                }
                if r + 1 < g.height() && !g.is_wall(Pos::new(r + 1, c)) {
                    edges += 1;
                }
            }
        }
        (g.free_count(), edges)
    }

    fn open_squares(g: &Grid) -> usize {
        let mut n = 0;
        for r in 0..g.height() - 1 {
            for c in 0..g.width() - 1 {
                let free = [(r, c), (r + 1, c), (r, c + 1), (r + 1, c + 1)]
                    .iter()
                    .all(|&(a, b)| !g.is_wall(Pos::new(a, b)));
                n += free as usize;
            }
        }
        n
    }

    /// A free cell between walls on two opposite sides and free on the other two.
    fn is_door(g: &Grid, p: Pos) -> bool {
        let w = |r: usize, c: usize| g.is_wall(Pos::new(r, c));
        let (r, c) = (p.row(), p.col());
        !w(r, c)
            && ((w(r - 1, c) && w(r + 1, c) && !w(r, c - 1) && !w(r, c + 1))
                || (w(r, c - 1) && w(r, c + 1) && !w(r - 1, c) && !w(r + 1, c)))
    }

    #[test]
    fn unknown_kind_is_an_error() {
        assert_eq!("Maze".parse::<MapKind>().unwrap(), MapKind::Maze);
        let e = "cave".parse::<MapKind>().unwrap_err();
        assert!(e.to_string().contains("\"cave\""));
    }
}
