//! Curriculum stages (paper IV.A, Fig. 2): the region the team has to explore
//! grows from one quadrant (stage 1) to half (2), three quarters (3) and the
//! whole map (4). Cells outside the region start known.

use std::fmt;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{CommonError, Result};

/// A curriculum stage, 1 to 4.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "u8", into = "u8")]
pub struct Stage(u8);

impl Stage {
    pub const FIRST: Stage = Stage(1);
    pub const FULL: Stage = Stage(4);

    pub fn new(stage: u8) -> Result<Self> {
        if (1..=4).contains(&stage) {
            Ok(Stage(stage))
        } else {
            Err(CommonError::Stage(stage))
        }
    }
    pub fn get(self) -> u8 {
        self.0
    }
    /// The next stage, or `None` at the last one.
    pub fn next(self) -> Option<Stage> {
        (self.0 < 4).then(|| Stage(self.0 + 1))
    }
}

impl Default for Stage {
    fn default() -> Self {
        Stage::FULL
    }
}

impl TryFrom<u8> for Stage {
    type Error = CommonError;
    fn try_from(v: u8) -> Result<Self> {
        Stage::new(v)
    }
}

impl From<Stage> for u8 {
    fn from(s: Stage) -> u8 {
        s.0
    }
}

impl fmt::Display for Stage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// The map split at its middle row and column into four quadrants, numbered
/// 0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right.
pub fn quadrant_of(height: usize, width: usize, row: usize, col: usize) -> usize {
    let bottom = row >= height / 2;
    let right = col >= width / 2;
    (bottom as usize) * 2 + right as usize
}

/// The region of a stage: which cells must be explored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Region {
    /// Row-major, `true` inside the region.
    pub inside: Vec<bool>,
    /// The quadrant the agents start in.
    pub start_quadrant: usize,
}

impl Region {
    /// Stage `stage` of a `height` x `width` map with the agents starting in
    /// quadrant `start`. Stage 2 adds a quadrant beside the start one
    /// (left/right or above/below, at random), stage 3 all but the diagonally
    /// opposite one, stage 4 everything.
    pub fn new(
        stage: Stage,
        height: usize,
        width: usize,
        start: usize,
        rng: &mut impl Rng,
    ) -> Self {
        let quadrants: Vec<usize> = match stage.get() {
            1 => vec![start],
            2 => {
                let side = if rng.random_bool(0.5) { 1 } else { 2 }; // xor 1: beside, xor 2: above/below
                vec![start, start ^ side]
            }
            3 => (0..4).filter(|&q| q != 3 - start).collect(),
            _ => (0..4).collect(),
        };
        let mut inside = vec![false; height * width];
        for r in 0..height {
            for c in 0..width {
                inside[r * width + c] = quadrants.contains(&quadrant_of(height, width, r, c));
            }
        }
        Region {
            inside,
            start_quadrant: start,
        }
    }

    /// The region in the ASCII form of episode records: `x` inside, `-` outside.
    pub fn to_ascii_lines(&self, width: usize) -> Vec<String> {
        self.inside
            .chunks(width)
            .map(|row| row.iter().map(|&i| if i { 'x' } else { '-' }).collect())
            .collect()
    }

    pub fn share(&self) -> f64 {
        self.inside.iter().filter(|i| **i).count() as f64 / self.inside.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn stage_bounds() {
        assert!(Stage::new(0).is_err());
        assert!(Stage::new(5).is_err());
        assert_eq!(Stage::new(3).unwrap().next(), Some(Stage::FULL));
        assert_eq!(Stage::FULL.next(), None);
    }

    #[test]
    fn region_grows_with_the_stage() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for start in 0..4 {
            let mut last = 0.0;
            for (s, expected) in [(1, 0.25), (2, 0.5), (3, 0.75), (4, 1.0)] {
                let reg = Region::new(Stage::new(s).unwrap(), 20, 20, start, &mut rng);
                assert!(
                    (reg.share() - expected).abs() < 1e-9,
                    "stage {s}: {}",
                    reg.share()
                );
                assert!(reg.share() > last);
                last = reg.share();
                // The start quadrant is always inside: check its corner cell.
                let (r, c) = [(0, 0), (0, 19), (19, 0), (19, 19)][start];
                assert!(reg.inside[r * 20 + c]);
            }
        }
    }

    #[test]
    fn stage_two_is_a_half_and_stage_three_omits_the_opposite() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..20 {
            let reg = Region::new(Stage::new(2).unwrap(), 10, 10, 0, &mut rng);
            let top = reg.inside[9]; // (0, 9): top-right quadrant
            let left = reg.inside[90]; // (9, 0): bottom-left quadrant
            assert!(top ^ left, "exactly one neighbour quadrant is added");
            assert!(!reg.inside[99], "never the diagonal one");
        }
        let reg = Region::new(Stage::new(3).unwrap(), 10, 10, 1, &mut rng);
        assert!(
            !reg.inside[90],
            "stage 3 from quadrant 1 leaves out quadrant 2"
        );
        assert_eq!(reg.to_ascii_lines(10)[9], "-----xxxxx");
    }
}
