//! Breadth-first search over 4-connected grid cells with reusable buffers.

/// Distance value of a cell the search did not reach.
pub const UNREACHED: u32 = u32::MAX;

/// Reusable BFS state for one grid size.
#[derive(Debug, Clone, Default)]
pub struct Bfs {
    pub dist: Vec<u32>,
    queue: Vec<u32>,
}

impl Bfs {
    pub fn new(len: usize) -> Self {
        Self {
            dist: vec![UNREACHED; len],
            queue: Vec::with_capacity(len),
        }
    }

    /// Fills `self.dist` with 4-connected path lengths from `sources` through
    /// cells for which `passable` holds (sources are always entered). Calls
    /// `visit(cell, dist)` on every reached cell in BFS order; when `visit`
    /// returns `true` the search stops early.
    pub fn run(
        &mut self,
        height: usize,
        width: usize,
        sources: &[usize],
        passable: impl Fn(usize) -> bool,
        mut visit: impl FnMut(usize, u32) -> bool,
    ) {
        let len = height * width;
        self.dist.clear();
        self.dist.resize(len, UNREACHED);
        self.queue.clear();
        for &s in sources {
            if self.dist[s] == UNREACHED {
                self.dist[s] = 0;
                self.queue.push(s as u32);
            }
        }
        let mut head = 0;
        while head < self.queue.len() {
            let cell = self.queue[head] as usize;
            head += 1;
            let d = self.dist[cell];
            if visit(cell, d) {
                return;
            }
            let (r, c) = (cell / width, cell % width);
            let mut push = |n: usize| {
                if self.dist[n] == UNREACHED && passable(n) {
                    self.dist[n] = d + 1;
                    self.queue.push(n as u32);
                }
            };
            if r > 0 {
                push(cell - width);
            }
            if r + 1 < height {
                push(cell + width);
            }
            if c > 0 {
                push(cell - 1);
            }
            if c + 1 < width {
                push(cell + 1);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_on_open_3x4() {
        // 3 x 4 grid, all passable, source at the top-left corner: the
        // distance is the Manhattan distance r + c.
        let mut b = Bfs::new(12);
        b.run(3, 4, &[0], |_| true, |_, _| false);
        for cell in 0..12 {
            assert_eq!(b.dist[cell], (cell / 4 + cell % 4) as u32);
        }
    }

    #[test]
    fn walls_block_and_early_stop() {
        // Column 1 blocked except row 2: from (0,0) to (0,2) is 2 + 2 + 2 = 6.
        let mut b = Bfs::new(9);
        let blocked = [1usize, 4];
        b.run(3, 3, &[0], |c| !blocked.contains(&c), |_, _| false);
        assert_eq!(b.dist[2], 6);
        assert_eq!(b.dist[1], UNREACHED);
        let mut seen = 0;
        b.run(
            3,
            3,
            &[0],
            |_| true,
            |_, d| {
                seen += 1;
                d == 1
            },
        );
        assert_eq!(seen, 2, "stops at the first cell at distance 1");
    }
}
