//! Truncated generalized advantage estimation (paper eq. 3) over one
//! segment, for every agent of the team.

/// Advantages and returns of a segment of `T` team steps of `k` agents,
/// laid out `[t * k + i]`. `values` are V(s_t) for t < T; `bootstrap` is
/// V(s_T) per agent, used when the segment did not end in termination
/// (truncation, or a segment cut mid-episode); `None` after termination.
#[allow(clippy::too_many_arguments)] // the plain-loop form of eq. 3, kept flat on purpose
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    bootstrap: Option<&[f32]>,
    k: usize,
    gamma: f32,
    lambda: f32,
    advantages: &mut [f32],
    returns: &mut [f32],
) {
    let t_len = rewards.len() / k.max(1);
    for i in 0..k {
        let mut last = 0.0f32;
        for t in (0..t_len).rev() {
            let next = if t + 1 < t_len {
                values[(t + 1) * k + i]
            } else {
                bootstrap.map_or(0.0, |b| b[i])
            };
            let idx = t * k + i;
            let delta = rewards[idx] + gamma * next - values[idx];
            last = delta + gamma * lambda * last;
            advantages[idx] = last;
            returns[idx] = last + values[idx];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Golden values from a plain-loop Python reference (CleanRL's GAE loop):
    /// r = [0.199, -0.001, 0.199, 1.199], V = [0.5, 0.4, 0.3, 0.2],
    /// V(s_T) = 0.6, gamma 0.7, lambda 0.95.
    ///   terminated: A = [0.163017, 0.276718, 0.703335, 0.999]
    ///   truncated:  A = [0.286531, 0.462452, 0.982635, 1.419]
    #[test]
    fn matches_the_reference_for_termination_and_truncation() {
        let r = [0.199, -0.001, 0.199, 1.199];
        let v = [0.5, 0.4, 0.3, 0.2];
        let (mut a, mut ret) = ([0.0; 4], [0.0; 4]);
        gae(&r, &v, None, 1, 0.7, 0.95, &mut a, &mut ret);
        for (x, y) in a.iter().zip([0.163017, 0.276718, 0.703335, 0.999]) {
            assert!((x - y).abs() < 1e-5, "{a:?}");
        }
        for (x, y) in ret.iter().zip([0.663017, 0.676718, 1.003335, 1.199]) {
            assert!((x - y).abs() < 1e-5, "{ret:?}");
        }
        gae(&r, &v, Some(&[0.6]), 1, 0.7, 0.95, &mut a, &mut ret);
        for (x, y) in a.iter().zip([0.286531, 0.462452, 0.982635, 1.419]) {
            assert!((x - y).abs() < 1e-5, "{a:?}");
        }
    }

    #[test]
    fn agents_are_independent_trajectories() {
        // Two agents interleaved [t * 2 + i]: agent 1 is agent 0's data
        // shifted; each must equal its own single-agent result.
        let r0 = [0.199f32, -0.001, 0.199, 1.199];
        let v0 = [0.5f32, 0.4, 0.3, 0.2];
        let r1 = [-0.001f32, -0.001, 0.199, 0.999];
        let v1 = [0.1f32, 0.2, 0.3, 0.4];
        let mut r = [0.0; 8];
        let mut v = [0.0; 8];
        for t in 0..4 {
            r[t * 2] = r0[t];
            r[t * 2 + 1] = r1[t];
            v[t * 2] = v0[t];
            v[t * 2 + 1] = v1[t];
        }
        let (mut a, mut ret) = ([0.0; 8], [0.0; 8]);
        gae(&r, &v, Some(&[0.6, -0.2]), 2, 0.9, 0.9, &mut a, &mut ret);
        let (mut a1, mut ret1) = ([0.0; 4], [0.0; 4]);
        gae(&r1, &v1, Some(&[-0.2]), 1, 0.9, 0.9, &mut a1, &mut ret1);
        for t in 0..4 {
            assert!((a[t * 2 + 1] - a1[t]).abs() < 1e-6);
            assert!((ret[t * 2 + 1] - ret1[t]).abs() < 1e-6);
        }
    }
}
