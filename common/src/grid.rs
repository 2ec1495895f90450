//! The true map of a world (Free / Wall cells) and its ASCII form.
//!
//! ASCII: `#` wall, `.` free, digits `0`-`9` agents (standing on free
//! cells), `?` a cell the team has not seen yet (only in team-map printouts
//! and fixtures that give a partially known map).

use crate::error::{CommonError, Result};

/// Most agents in one team (agents print as digits 0-9 in ASCII).
pub const MAX_AGENTS: usize = 10;
/// Smallest and largest supported side length of a grid.
pub const MIN_SIDE: usize = 6;
pub const MAX_SIDE: usize = 64;

/// A cell position, row first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Pos {
    pub row: u16,
    pub col: u16,
}

impl Pos {
    pub fn new(row: usize, col: usize) -> Self {
        // Grids are at most 64 x 64, so both fit in u16 by construction.
        Self {
            row: row as u16,
            col: col as u16,
        }
    }
    pub fn row(self) -> usize {
        self.row as usize
    }
    pub fn col(self) -> usize {
        self.col as usize
    }
}

/// The true map: which cells are free and which are walls.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grid {
    height: usize,
    width: usize,
    /// Row-major, `true` for a wall.
    walls: Vec<bool>,
}

impl Grid {
    /// A grid of the given size with only the outer ring walled.
    pub fn open(height: usize, width: usize) -> Result<Self> {
        check_size(height, width)?;
        let mut g = Self::filled(height, width);
        for r in 1..height - 1 {
            for c in 1..width - 1 {
                g.walls[r * width + c] = false;
            }
        }
        Ok(g)
    }

    /// A grid of walls only (generators carve into it). Size must be valid.
    pub(crate) fn filled(height: usize, width: usize) -> Self {
        Self {
            height,
            width,
            walls: vec![true; height * width],
        }
    }

    pub fn height(&self) -> usize {
        self.height
    }
    pub fn width(&self) -> usize {
        self.width
    }
    pub fn len(&self) -> usize {
        self.walls.len()
    }
    pub fn is_empty(&self) -> bool {
        self.walls.is_empty()
    }
    pub fn index(&self, p: Pos) -> usize {
        p.row() * self.width + p.col()
    }
    pub fn pos(&self, index: usize) -> Pos {
        Pos::new(index / self.width, index % self.width)
    }
    pub fn is_wall(&self, p: Pos) -> bool {
        self.walls[self.index(p)]
    }
    pub fn is_wall_at(&self, index: usize) -> bool {
        self.walls[index]
    }
    pub fn set_wall(&mut self, p: Pos, wall: bool) {
        let i = self.index(p);
        self.walls[i] = wall;
    }
    pub(crate) fn walls(&self) -> &[bool] {
        &self.walls
    }
    pub fn free_count(&self) -> usize {
        self.walls.iter().filter(|w| !**w).count()
    }
    /// Indices of all free cells, row-major.
    pub fn free_cells(&self) -> Vec<usize> {
        (0..self.len()).filter(|&i| !self.walls[i]).collect()
    }

    /// The map as ASCII lines, with agents drawn as digits.
    pub fn to_ascii_lines(&self, agents: &[Pos]) -> Vec<String> {
        let mut rows: Vec<Vec<u8>> = (0..self.height)
            .map(|r| {
                (0..self.width)
                    .map(|c| {
                        if self.walls[r * self.width + c] {
                            b'#'
                        } else {
                            b'.'
                        }
                    })
                    .collect()
            })
            .collect();
        for (i, p) in agents.iter().enumerate() {
            rows[p.row()][p.col()] = agent_digit(i);
        }
        rows.into_iter()
            .map(|r| String::from_utf8_lossy(&r).into_owned())
            .collect()
    }

    pub fn to_ascii(&self, agents: &[Pos]) -> String {
        let mut s = self.to_ascii_lines(agents).join("\n");
        s.push('\n');
        s
    }
}

/// The ASCII digit of agent `i` (agents beyond 9 print as `*`).
pub fn agent_digit(i: usize) -> u8 {
    if i < 10 { b'0' + i as u8 } else { b'*' }
}

pub(crate) fn check_size(height: usize, width: usize) -> Result<()> {
    if !(MIN_SIDE..=MAX_SIDE).contains(&height) || !(MIN_SIDE..=MAX_SIDE).contains(&width) {
        return Err(CommonError::GridSize {
            height,
            width,
            min: MIN_SIDE,
            max: MAX_SIDE,
        });
    }
    Ok(())
}

/// A parsed ASCII map: the true grid, agent starts (digit `i` is agent `i`)
/// and, where the text had `?` cells, which cells start unknown.
#[derive(Debug, Clone)]
pub struct AsciiMap {
    pub grid: Grid,
    pub starts: Vec<Pos>,
    /// `Some` when the text marked cells as `?`: `true` for a cell that is
    /// unknown to the team. A `?` cell is free in the true map.
    pub unknown: Option<Vec<bool>>,
}

/// Parses an ASCII map. Leading and trailing blank lines and surrounding
/// whitespace on each line are ignored, so fixtures can be indented.
pub fn parse_ascii(text: &str) -> Result<AsciiMap> {
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
        .collect();
    let Some(&(first_line, first)) = lines.first() else {
        return Err(CommonError::Ascii {
            line: 1,
            msg: "no map lines".into(),
        });
    };
    let width = first.chars().count();
    let height = lines.len();
    if let Err(e) = check_size(height, width) {
        return Err(CommonError::Ascii {
            line: first_line,
            msg: e.to_string(),
        });
    }
    let mut grid = Grid::filled(height, width);
    let mut starts: Vec<Option<Pos>> = vec![None; 10];
    let mut unknown = vec![false; height * width];
    let mut any_unknown = false;
    for (r, &(line_no, line)) in lines.iter().enumerate() {
        if line.chars().count() != width {
            return Err(CommonError::Ascii {
                line: line_no,
                msg: format!(
                    "has {} cells, the first line has {width}",
                    line.chars().count()
                ),
            });
        }
        for (c, ch) in line.chars().enumerate() {
            let p = Pos::new(r, c);
            match ch {
                '#' => grid.set_wall(p, true),
                '.' => grid.set_wall(p, false),
                '?' => {
                    grid.set_wall(p, false);
                    unknown[r * width + c] = true;
                    any_unknown = true;
                }
                '0'..='9' => {
                    grid.set_wall(p, false);
                    let i = (ch as u8 - b'0') as usize;
                    if starts[i].is_some() {
                        return Err(CommonError::Ascii {
                            line: line_no,
                            msg: format!("agent {i} appears twice"),
                        });
                    }
                    starts[i] = Some(p);
                }
                other => {
                    return Err(CommonError::Ascii {
                        line: line_no,
                        msg: format!("unexpected character {other:?} at column {}", c + 1),
                    });
                }
            }
        }
    }
    let count = starts.iter().take_while(|s| s.is_some()).count();
    if starts[count..].iter().any(Option::is_some) {
        return Err(CommonError::Ascii {
            line: first_line,
            msg: format!("agents must be numbered 0.. without gaps; agent {count} is missing"),
        });
    }
    Ok(AsciiMap {
        grid,
        starts: starts.into_iter().flatten().collect(),
        unknown: any_unknown.then_some(unknown),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ascii_round_trip() {
        let text = "\
            ######
            #0..1#
            #.##.#
            #....#
            #..#.#
            ######";
        let m = parse_ascii(text).unwrap();
        assert_eq!(m.grid.height(), 6);
        assert_eq!(m.starts, vec![Pos::new(1, 1), Pos::new(1, 4)]);
        assert!(m.unknown.is_none());
        let printed = m.grid.to_ascii(&m.starts);
        let expected: String = text.lines().map(|l| format!("{}\n", l.trim())).collect();
        assert_eq!(printed, expected);
    }

    #[test]
    fn ascii_errors_name_the_line() {
        let err = parse_ascii("######\n#....#\n#...#\n#....#\n#....#\n######").unwrap_err();
        assert!(err.to_string().contains("line 3"), "{err}");
        let err = parse_ascii("######\n#..x.#\n#....#\n#....#\n#....#\n######").unwrap_err();
        assert!(err.to_string().contains("'x'"), "{err}");
        let err = parse_ascii("######\n#1...#\n#....#\n#....#\n#....#\n######").unwrap_err();
        assert!(err.to_string().contains("agent 0 is missing"), "{err}");
        let err = parse_ascii("####\n#..#\n####").unwrap_err();
        assert!(
            err.to_string().contains("outside the supported range"),
            "{err}"
        );
    }
}
