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

/// Solve times (µs) in a fixed number of buckets, so that a fleet that runs until it is stopped
/// keeps constant memory: exact below 100 µs, then buckets 1 % wide (4 bytes' worth of error
/// on a 400 µs median); [`LogHistogram::BUCKETS`] buckets reach past 10⁹ µs.
#[derive(Debug, Clone)]
pub struct LogHistogram {
    counts: Vec<u64>,
    n: u64,
    max: u64,
}

impl Default for LogHistogram {
    fn default() -> Self {
        LogHistogram {
            counts: vec![0; Self::BUCKETS],
            n: 0,
            max: 0,
        }
    }
}

impl LogHistogram {
    pub const BUCKETS: usize = 2000;
    const EXACT: u64 = 100;

    fn bucket(v: u64) -> usize {
        if v < Self::EXACT {
            return v as usize;
        }
        let b = Self::EXACT as f64 + ((v as f64) / Self::EXACT as f64).ln() / 1.01f64.ln();
        (b as usize).min(Self::BUCKETS - 1)
    }

    /// The smallest value of bucket `b`.
    fn lower(b: usize) -> u64 {
        if b < Self::EXACT as usize {
            return b as u64;
        }
        (Self::EXACT as f64 * 1.01f64.powf((b - Self::EXACT as usize) as f64)).ceil() as u64
    }

    pub fn record(&mut self, v: u64) {
        self.counts[Self::bucket(v)] += 1;
        self.n += 1;
        self.max = self.max.max(v);
    }

    pub fn len(&self) -> u64 {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn max(&self) -> u64 {
        self.max
    }

    /// Nearest-rank percentile, as [`percentile`], to the bucket's lower edge (never above the
    /// maximum seen); 0 when empty.
    pub fn percentile(&self, p: f64) -> u64 {
        if self.n == 0 {
            return 0;
        }
        let rank = (((p / 100.0) * self.n as f64).ceil() as u64).clamp(1, self.n);
        let mut seen = 0;
        for (b, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Self::lower(b).min(self.max);
            }
        }
        self.max
    }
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

    #[test]
    fn the_histogram_agrees_with_exact_percentiles_within_a_percent() {
        let mut h = LogHistogram::default();
        let mut v = Vec::new();
        let mut x: u64 = 12345;
        for _ in 0..20_000 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let us = 30 + (x >> 40) % 20_000;
            h.record(us);
            v.push(us);
        }
        for p in [50.0, 90.0, 99.0, 100.0] {
            let (exact, approx) = (percentile(&v, p) as f64, h.percentile(p) as f64);
            assert!(
                (approx - exact).abs() <= 0.011 * exact + 1.0,
                "p{p}: {approx} vs {exact}"
            );
        }
        assert_eq!(h.max(), *v.iter().max().unwrap());
        assert_eq!(h.len(), 20_000);
        assert_eq!(LogHistogram::default().percentile(50.0), 0);
        let mut huge = LogHistogram::default();
        huge.record(u64::MAX);
        assert_eq!(huge.max(), u64::MAX);
    }
}
