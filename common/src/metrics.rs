//! Fleet metrics computed from positions alone, shared by the simulator and by tests.

/// Minimum pairwise distance among `positions` (`f64::INFINITY` with fewer than two robots), and
/// the index pair that attains it.
pub fn min_pairwise(positions: &[[f64; 2]]) -> (f64, Option<(usize, usize)>) {
    let mut best = (f64::INFINITY, None);
    for i in 0..positions.len() {
        for j in i + 1..positions.len() {
            let d = (positions[i][0] - positions[j][0]).hypot(positions[i][1] - positions[j][1]);
            if d < best.0 {
                best = (d, Some((i, j)));
            }
        }
    }
    best
}

/// Nearest-rank percentile of `values` (need not be sorted); 0 for an empty slice.
pub fn percentile(values: &[u64], p: f64) -> u64 {
    if values.is_empty() {
        return 0;
    }
    let mut v = values.to_vec();
    v.sort_unstable();
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_and_pairs() {
        let p = [[0.0, 0.0], [3.0, 0.0], [0.0, 0.1]];
        let (d, pair) = min_pairwise(&p);
        assert!((d - 0.1).abs() < 1e-12);
        assert_eq!(pair, Some((0, 2)));
        assert_eq!(min_pairwise(&p[..1]).0, f64::INFINITY);
    }

    #[test]
    fn percentiles() {
        let v: Vec<u64> = (1..=100).collect();
        assert_eq!(percentile(&v, 50.0), 50);
        assert_eq!(percentile(&v, 99.0), 99);
        assert_eq!(percentile(&v, 100.0), 100);
        assert_eq!(percentile(&[], 50.0), 0);
    }
}
