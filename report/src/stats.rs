//! Summary statistics of a set of deviations, as the paper's Table 1 and Geomagic report them.
//!
//! Inputs are millimetres, signed by [`crate::sign::SIGN_RULE`]. The standard deviation is the
//! population one about the signed mean (Geomagic's "Std Dev"); the RMS is about zero; the 95th
//! percentile is of the absolute deviation.

use serde::Serialize;

/// Histogram range, mm: deviations from `-HISTOGRAM_HALF_RANGE_MM` to `+HISTOGRAM_HALF_RANGE_MM`.
pub const HISTOGRAM_HALF_RANGE_MM: f64 = 5.0;
/// Histogram bin width, mm.
pub const HISTOGRAM_BIN_MM: f64 = 0.25;
/// Number of histogram bins.
pub const HISTOGRAM_BINS: usize = 40;

/// A histogram of deviations over [-5, +5) mm in 0.25 mm bins, with the counts outside.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Histogram {
    /// Lower edge of the first bin, mm.
    pub from_mm: f64,
    /// Upper edge of the last bin, mm.
    pub to_mm: f64,
    /// Bin width, mm.
    pub bin_mm: f64,
    /// Counts per bin, from `from_mm` upwards; bin `i` holds `from + i*bin <= d < from + (i+1)*bin`.
    pub counts: Vec<u64>,
    /// Deviations below `from_mm`.
    pub below: u64,
    /// Deviations at or above `to_mm`.
    pub above: u64,
}

impl Histogram {
    fn of(values: &[f64]) -> Self {
        let mut counts = vec![0u64; HISTOGRAM_BINS];
        let (mut below, mut above) = (0, 0);
        for &d in values {
            let k = ((d + HISTOGRAM_HALF_RANGE_MM) / HISTOGRAM_BIN_MM).floor();
            if k < 0.0 {
                below += 1;
            } else if k >= HISTOGRAM_BINS as f64 {
                above += 1;
            } else {
                counts[k as usize] += 1;
            }
        }
        Self {
            from_mm: -HISTOGRAM_HALF_RANGE_MM,
            to_mm: HISTOGRAM_HALF_RANGE_MM,
            bin_mm: HISTOGRAM_BIN_MM,
            counts,
            below,
            above,
        }
    }
}

/// Statistics of a set of signed deviations, mm (all `None`-free: an empty set gives zeros and
/// `count == 0`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Stats {
    /// Number of deviations.
    pub count: usize,
    /// Mean of |d|, mm.
    pub mean_abs_mm: f64,
    /// Signed mean, mm (the paper's "Avg").
    pub mean_mm: f64,
    /// Mean of the positive deviations, mm (0 without any).
    pub mean_positive_mm: f64,
    /// Mean of the negative deviations, mm (0 without any).
    pub mean_negative_mm: f64,
    /// How many deviations are positive.
    pub positive_count: usize,
    /// How many deviations are negative.
    pub negative_count: usize,
    /// Population standard deviation about the signed mean, mm.
    pub std_mm: f64,
    /// Root mean square about zero, mm.
    pub rms_mm: f64,
    /// 95th percentile of |d|, mm (nearest rank).
    pub p95_abs_mm: f64,
    /// Smallest deviation, mm.
    pub min_mm: f64,
    /// Largest deviation, mm.
    pub max_mm: f64,
    /// The histogram over +-5 mm.
    pub histogram: Histogram,
}

impl Stats {
    /// Statistics of `values` (mm; non-finite values are left out).
    #[must_use]
    pub fn of(values: &[f64]) -> Self {
        let v: Vec<f64> = values.iter().copied().filter(|d| d.is_finite()).collect();
        let n = v.len();
        if n == 0 {
            return Self {
                count: 0,
                mean_abs_mm: 0.0,
                mean_mm: 0.0,
                mean_positive_mm: 0.0,
                mean_negative_mm: 0.0,
                positive_count: 0,
                negative_count: 0,
                std_mm: 0.0,
                rms_mm: 0.0,
                p95_abs_mm: 0.0,
                min_mm: 0.0,
                max_mm: 0.0,
                histogram: Histogram::of(&[]),
            };
        }
        let nf = n as f64;
        let (mut sum, mut sum_abs, mut sum_sq) = (0.0, 0.0, 0.0);
        let (mut pos, mut neg, mut npos, mut nneg) = (0.0, 0.0, 0usize, 0usize);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &d in &v {
            sum += d;
            sum_abs += d.abs();
            sum_sq += d * d;
            if d > 0.0 {
                pos += d;
                npos += 1;
            } else if d < 0.0 {
                neg += d;
                nneg += 1;
            }
            lo = lo.min(d);
            hi = hi.max(d);
        }
        let mean = sum / nf;
        // Two-pass variance: exact even when the mean is large against the spread.
        let var = v.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / nf;
        let mut abs: Vec<f64> = v.iter().map(|d| d.abs()).collect();
        // Nearest rank: the smallest value with at least 95 % of the values at or below it.
        let rank = ((0.95 * nf).ceil() as usize).clamp(1, n) - 1;
        let (_, p95, _) = abs.select_nth_unstable_by(rank, f64::total_cmp);
        let p95 = *p95;
        Self {
            count: n,
            mean_abs_mm: sum_abs / nf,
            mean_mm: mean,
            mean_positive_mm: if npos > 0 { pos / npos as f64 } else { 0.0 },
            mean_negative_mm: if nneg > 0 { neg / nneg as f64 } else { 0.0 },
            positive_count: npos,
            negative_count: nneg,
            std_mm: var.sqrt(),
            rms_mm: (sum_sq / nf).sqrt(),
            p95_abs_mm: p95,
            min_mm: lo,
            max_mm: hi,
            histogram: Histogram::of(&v),
        }
    }

    /// The paper's Table 1 cell: "Avg (positive avg / negative avg), std".
    #[must_use]
    pub fn paper_cell(&self) -> String {
        format!(
            "{:.2} ({:.2}/{:.2}), {:.2}",
            self.mean_mm, self.mean_positive_mm, self.mean_negative_mm, self.std_mm
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_values() {
        let s = Stats::of(&[1.0, -1.0, 2.0, -2.0, 3.0, f64::NAN]);
        assert_eq!(s.count, 5);
        assert!((s.mean_mm - 0.6).abs() < 1e-12);
        assert!((s.mean_abs_mm - 1.8).abs() < 1e-12);
        assert!((s.mean_positive_mm - 2.0).abs() < 1e-12);
        assert!((s.mean_negative_mm + 1.5).abs() < 1e-12);
        assert_eq!((s.positive_count, s.negative_count), (3, 2));
        let var = [0.4f64, -1.6, 1.4, -2.6, 2.4]
            .iter()
            .map(|d| d * d)
            .sum::<f64>()
            / 5.0;
        assert!((s.std_mm - var.sqrt()).abs() < 1e-12);
        assert!((s.rms_mm - (19.0f64 / 5.0).sqrt()).abs() < 1e-12);
        assert_eq!(s.p95_abs_mm, 3.0);
        assert_eq!((s.min_mm, s.max_mm), (-2.0, 3.0));
        assert_eq!(s.histogram.counts.iter().sum::<u64>(), 5);
        // -1.0 falls in bin 16 ([-1.0, -0.75)), 3.0 in bin 32.
        assert_eq!(s.histogram.counts[16], 1);
        assert_eq!(s.histogram.counts[32], 1);
        assert_eq!(s.paper_cell(), "0.60 (2.00/-1.50), 1.85");
    }

    #[test]
    fn histogram_edges_and_outliers() {
        let h = Histogram::of(&[-5.0, -5.0001, 4.9999, 5.0, 0.0]);
        assert_eq!(h.counts[0], 1);
        assert_eq!(h.counts[39], 1);
        assert_eq!(h.counts[20], 1);
        assert_eq!((h.below, h.above), (1, 1));
    }

    #[test]
    fn empty_set_is_zero() {
        let s = Stats::of(&[]);
        assert_eq!(s.count, 0);
        assert_eq!(s.histogram.counts.len(), HISTOGRAM_BINS);
    }
}
