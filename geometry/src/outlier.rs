//! Statistical outlier removal: drop points whose mean distance to their k nearest neighbours is
//! far above the cloud's typical value.
//!
//! Each point's neighbourhood includes the point itself (so `k = 20` means the point and 19
//! others), the per-point mean of the k distances is compared with the cloud's mean plus
//! `std_ratio` sample standard deviations, and points at or below that threshold are kept. These
//! are the definitions of Open3D's `remove_statistical_outlier(k, std_ratio)`, so results can be
//! compared point for point (Open3D also drops points whose mean distance is exactly zero; this
//! keeps them, since a duplicated point is not an outlier).

use glam::Vec3;
use rayon::prelude::*;

use crate::kdtree::{KdTree, KdTreeError, SelfKnnScratch};

/// Errors from outlier removal.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OutlierError {
    /// `k` below 2 gives no neighbour distance.
    #[error("k = {0} neighbours gives no distance statistics; use k >= 2 (typically 20)")]
    KTooSmall(usize),
    /// The ratio is negative or not finite.
    #[error("std_ratio {0} must be a non-negative finite number (typically 1 to 3)")]
    BadRatio(f64),
    /// The spatial index could not be built.
    #[error("cannot index the points: {0}")]
    Index(#[from] KdTreeError),
}

/// The outcome of [`statistical_outlier_removal`].
#[derive(Debug, Clone, PartialEq)]
pub struct OutlierResult {
    /// Indices of the kept points, ascending.
    pub inliers: Vec<usize>,
    /// Each point's mean distance to its k nearest neighbours, metres.
    pub mean_distances: Vec<f32>,
    /// The threshold used: mean + std_ratio * std of `mean_distances`, metres.
    pub threshold: f64,
}

impl OutlierResult {
    /// Number of removed points.
    #[must_use]
    pub fn removed(&self) -> usize {
        self.mean_distances.len() - self.inliers.len()
    }
}

/// Find the inliers of `points` (see the module notes for the exact rule).
///
/// # Errors
/// [`OutlierError::KTooSmall`], [`OutlierError::BadRatio`], [`OutlierError::Index`].
pub fn statistical_outlier_removal(
    points: &[Vec3],
    k: usize,
    std_ratio: f64,
) -> Result<OutlierResult, OutlierError> {
    if k < 2 {
        return Err(OutlierError::KTooSmall(k));
    }
    if !(std_ratio >= 0.0 && std_ratio.is_finite()) {
        return Err(OutlierError::BadRatio(std_ratio));
    }
    if points.len() < 2 {
        return Ok(OutlierResult {
            inliers: (0..points.len()).collect(),
            mean_distances: vec![0.0; points.len()],
            threshold: 0.0,
        });
    }
    let tree = KdTree::build(points)?;
    let k = k.min(points.len());
    // One result vector per rayon job (not per leaf: a million points are some 100k leaves).
    let chunks: Vec<Vec<(u32, f32)>> = (0..tree.leaf_count())
        .into_par_iter()
        .with_min_len(64)
        .fold(
            || (SelfKnnScratch::default(), Vec::new()),
            |(mut scratch, mut out), leaf| {
                tree.self_knn_distances_in_leaf(leaf, k, &mut scratch, |i, d2| {
                    let s: f32 = d2.iter().map(|d| d.sqrt()).sum();
                    out.push((i, s / d2.len() as f32));
                });
                (scratch, out)
            },
        )
        .map(|(_, out)| out)
        .collect();
    let mut mean_distances = vec![0.0f32; points.len()];
    for (i, d) in chunks.into_iter().flatten() {
        mean_distances[i as usize] = d;
    }
    let n = mean_distances.len() as f64;
    let mean = mean_distances.iter().map(|&d| f64::from(d)).sum::<f64>() / n;
    let var = mean_distances
        .iter()
        .map(|&d| (f64::from(d) - mean).powi(2))
        .sum::<f64>()
        / (n - 1.0);
    let threshold = mean + std_ratio * var.sqrt();
    let inliers = mean_distances
        .iter()
        .enumerate()
        .filter_map(|(i, &d)| (f64::from(d) <= threshold).then_some(i))
        .collect();
    Ok(OutlierResult {
        inliers,
        mean_distances,
        threshold,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{self, SplitMix64};

    #[test]
    fn removes_scattered_outliers_and_keeps_the_surface() {
        let (mut pts, _) = synthetic::sphere(20_000, Vec3::ZERO, 0.1, 1);
        let mut rng = SplitMix64::new(2);
        let surface = pts.len();
        for _ in 0..200 {
            pts.push(Vec3::new(
                rng.range(-0.3, 0.3) as f32,
                rng.range(-0.3, 0.3) as f32,
                rng.range(-0.3, 0.3) as f32,
            ));
        }
        let r = statistical_outlier_removal(&pts, 20, 2.0).unwrap();
        let removed_outliers = (surface..pts.len())
            .filter(|i| r.inliers.binary_search(i).is_err())
            .count();
        let removed_surface = r.removed() - removed_outliers;
        // Far outliers (more than 5 cm from the sphere, beyond the ~3 cm threshold that these
        // statistics give) must all go; the surface stays.
        let far: Vec<usize> = (surface..pts.len())
            .filter(|&i| (pts[i].length() - 0.1).abs() > 0.05)
            .collect();
        assert!(far.iter().all(|i| r.inliers.binary_search(i).is_err()));
        assert!(removed_outliers >= far.len());
        assert!(
            removed_surface < surface / 100,
            "{removed_surface} surface points removed"
        );
    }

    #[test]
    fn statistics_match_brute_force() {
        let mut rng = SplitMix64::new(8);
        let pts: Vec<Vec3> = (0..1500).map(|_| rng.gaussian_vec(1.0).as_vec3()).collect();
        let r = statistical_outlier_removal(&pts, 8, 1.0).unwrap();
        // Every point, against brute force (the sums differ only in summation order).
        for (i, p) in pts.iter().enumerate() {
            let mut d: Vec<f32> = pts.iter().map(|q| (*q - *p).length()).collect();
            d.sort_by(f32::total_cmp);
            let m = d[..8].iter().sum::<f32>() / 8.0;
            assert!(
                (r.mean_distances[i] - m).abs() <= 1e-6 * m.max(1e-3),
                "point {i}"
            );
        }
        let kept_brute = r
            .mean_distances
            .iter()
            .filter(|&&d| f64::from(d) <= r.threshold)
            .count();
        assert_eq!(r.inliers.len(), kept_brute);
        assert!(r.removed() > 0);
    }

    #[test]
    fn dense_scan_with_outliers_matches_brute_force() {
        // A dense noisy sheet (the batched fast path) plus scattered outliers (the fallbacks),
        // k = 20 as in the benchmark: every mean distance against brute force.
        let mut rng = SplitMix64::new(31);
        let mut pts: Vec<Vec3> = (0..6000)
            .map(|_| {
                let (u, v) = (rng.range(0.0, 0.08) as f32, rng.range(0.0, 0.05) as f32);
                Vec3::new(u, v, 0.01 * (u * 40.0).sin()) + rng.gaussian_vec(0.0003).as_vec3()
            })
            .collect();
        pts.extend((0..60).map(|_| {
            Vec3::new(
                rng.range(-0.02, 0.1) as f32,
                rng.range(-0.02, 0.07) as f32,
                rng.range(-0.03, 0.03) as f32,
            )
        }));
        let r = statistical_outlier_removal(&pts, 20, 2.0).unwrap();
        let mut removed_brute = 0;
        let mut d = vec![0.0f32; pts.len()];
        for (i, p) in pts.iter().enumerate() {
            for (dj, q) in d.iter_mut().zip(&pts) {
                *dj = (*q - *p).length_squared();
            }
            d.sort_by(f32::total_cmp);
            let m = d[..20].iter().map(|v| v.sqrt()).sum::<f32>() / 20.0;
            assert!((r.mean_distances[i] - m).abs() <= 1e-6 * m, "point {i}");
            removed_brute += usize::from(f64::from(r.mean_distances[i]) > r.threshold);
        }
        assert_eq!(r.removed(), removed_brute);
        assert!(r.removed() >= 30, "{} removed", r.removed());
    }

    #[test]
    fn bad_parameters_are_rejected() {
        let p = vec![Vec3::ZERO; 4];
        assert_eq!(
            statistical_outlier_removal(&p, 1, 2.0),
            Err(OutlierError::KTooSmall(1))
        );
        assert!(matches!(
            statistical_outlier_removal(&p, 5, -1.0),
            Err(OutlierError::BadRatio(_))
        ));
        assert!(matches!(
            statistical_outlier_removal(&[Vec3::ZERO, Vec3::NAN], 5, 1.0),
            Err(OutlierError::Index(KdTreeError::NonFinite(1)))
        ));
    }
}
