//! Minimum-cost assignment (the Hungarian method, Kuhn 1955 / Munkres 1957,
//! in the O(n^2 m) shortest-augmenting-path form with potentials).

/// Assigns every row to a distinct column minimising the summed cost, for a
/// `rows x cols` matrix in row-major order with `rows <= cols`; returns the
/// column of each row. With more rows than columns, call it on the
/// transpose. Costs must be finite.
pub fn assign(cost: &[f64], rows: usize, cols: usize) -> Vec<usize> {
    assert!(rows <= cols, "assign: {rows} rows > {cols} columns");
    assert_eq!(cost.len(), rows * cols, "assign: cost matrix size");
    assert!(
        cost.iter().all(|c| c.is_finite()),
        "assign: costs must be finite"
    );
    if rows == 0 {
        return Vec::new();
    }
    // 1-based potentials u (rows), v (columns); p[j] = row matched to column j.
    let mut u = vec![0.0f64; rows + 1];
    let mut v = vec![0.0f64; cols + 1];
    let mut p = vec![0usize; cols + 1];
    let mut way = vec![0usize; cols + 1];
    for i in 1..=rows {
        p[0] = i;
        let mut j0 = 0usize;
        let mut minv = vec![f64::INFINITY; cols + 1];
        let mut used = vec![false; cols + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=cols {
                if used[j] {
                    continue;
                }
                let cur = cost[(i0 - 1) * cols + (j - 1)] - u[i0] - v[j];
                if cur < minv[j] {
                    minv[j] = cur;
                    way[j] = j0;
                }
                if minv[j] < delta {
                    delta = minv[j];
                    j1 = j;
                }
            }
            for j in 0..=cols {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![0usize; rows];
    for j in 1..=cols {
        if p[j] != 0 {
            out[p[j] - 1] = j - 1;
        }
    }
    out
}

/// [`assign`] for any shape: `Some(column)` per row, `None` for the rows
/// left over when there are more rows than columns.
pub fn assign_any(cost: &[f64], rows: usize, cols: usize) -> Vec<Option<usize>> {
    if rows <= cols {
        return assign(cost, rows, cols).into_iter().map(Some).collect();
    }
    let mut t = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = cost[r * cols + c];
        }
    }
    let col_to_row = assign(&t, cols, rows);
    let mut out = vec![None; rows];
    for (c, r) in col_to_row.into_iter().enumerate() {
        out[r] = Some(c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The independent computation: every injective row -> column map.
    fn brute_force(cost: &[f64], rows: usize, cols: usize) -> f64 {
        fn go(cost: &[f64], rows: usize, cols: usize, r: usize, used: &mut Vec<bool>) -> f64 {
            if r == rows {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for c in 0..cols {
                if !used[c] {
                    used[c] = true;
                    best = best.min(cost[r * cols + c] + go(cost, rows, cols, r + 1, used));
                    used[c] = false;
                }
            }
            best
        }
        go(cost, rows, cols, 0, &mut vec![false; cols])
    }

    fn total(cost: &[f64], cols: usize, a: &[Option<usize>]) -> f64 {
        a.iter()
            .enumerate()
            .filter_map(|(r, c)| c.map(|c| cost[r * cols + c]))
            .sum()
    }

    #[test]
    fn a_known_three_by_three() {
        // Rows take columns 1, 0, 2: 1 + 2 + 2 = 5; the other five
        // permutations cost 6, 7, 9, 11 and 6 (by hand).
        let c = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        let a = assign(&c, 3, 3);
        assert_eq!(a, vec![1, 0, 2]);
        assert_eq!(
            total(&c, 3, &a.iter().map(|&x| Some(x)).collect::<Vec<_>>()),
            5.0
        );
    }

    #[test]
    fn more_rows_than_columns_leaves_the_costliest_rows_out() {
        // Three agents, one cluster: the cheapest agent (row 1) takes it.
        let c = [5.0, 1.0, 7.0];
        assert_eq!(assign_any(&c, 3, 1), vec![None, Some(0), None]);
    }

    proptest! {
        #[test]
        fn matches_brute_force(rows in 1usize..5, cols in 1usize..6, seed in any::<u64>()) {
            let mut x = seed | 1;
            let cost: Vec<f64> = (0..rows * cols)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x % 20) as f64
                })
                .collect();
            let a = assign_any(&cost, rows, cols);
            let assigned: Vec<usize> = a.iter().flatten().copied().collect();
            prop_assert_eq!(assigned.len(), rows.min(cols));
            let mut seen = assigned.clone();
            seen.sort_unstable();
            seen.dedup();
            prop_assert_eq!(seen.len(), assigned.len(), "distinct columns");
            let want = if rows <= cols {
                brute_force(&cost, rows, cols)
            } else {
                let mut t = vec![0.0; rows * cols];
                for r in 0..rows {
                    for c in 0..cols {
                        t[c * rows + r] = cost[r * cols + c];
                    }
                }
                brute_force(&t, cols, rows)
            };
            prop_assert_eq!(total(&cost, cols, &a), want);
        }
    }
}
