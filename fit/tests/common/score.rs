//! Scoring a fitted model against the simulator's truth and against the scan (test code: the
//! report crate builds the full deviation report).

#![allow(dead_code, clippy::unwrap_used)]

use glam::Vec3;
use limbrig_fit::FitResult;
use limbrig_geometry::{Bvh, KdTree, SignedDistance, TriangleMesh};

/// Regions scored.
pub const REGIONS: [&str; 4] = ["arm", "forearm", "hand", "hidden"];

/// Figures of one model.
#[derive(Debug, Clone, Default)]
pub struct Score {
    /// RMS distance to the truth, both directions, area-weighted, mm: arm, forearm, hand, and
    /// where the scan had no point within 3 mm (all regions).
    pub rms_mm: [f64; 4],
    /// Mean distance per region (both directions), mm.
    pub mean_mm: [f64; 4],
    /// Paper's convention vs the scan: mean and standard deviation of the signed distance of
    /// the scan points to the model, positive where the model lies outside the scan, mm.
    pub scan_mean_mm: f64,
    /// Standard deviation, mm.
    pub scan_std_mm: f64,
    /// Mean of the positive and of the negative values, mm.
    pub scan_pos_neg_mm: (f64, f64),
    /// Largest distance of a model joint from the measured keypoint it was fitted to, mm.
    pub joint_max_mm: f64,
}

impl std::fmt::Display for Score {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "truth RMS mm: arm {:.3} forearm {:.3} hand {:.3} hidden {:.3} | vs scan (paper sign): mean {:+.3} ({:+.3}/{:+.3}) std {:.3} | joints <= {:.2} mm",
            self.rms_mm[0],
            self.rms_mm[1],
            self.rms_mm[2],
            self.rms_mm[3],
            self.scan_mean_mm,
            self.scan_pos_neg_mm.0,
            self.scan_pos_neg_mm.1,
            self.scan_std_mm,
            self.joint_max_mm
        )
    }
}

/// Area per vertex (a third of each incident triangle).
pub fn vertex_areas(p: &[Vec3], t: &[[u32; 3]]) -> Vec<f64> {
    let mut a = vec![0.0; p.len()];
    for tri in t {
        let [x, y, z] = tri.map(|i| p[i as usize]);
        let area = f64::from((y - x).cross(z - x).length()) / 6.0;
        for &i in tri {
            a[i as usize] += area;
        }
    }
    a
}

/// Region of a model vertex: 0 arm, 1 forearm, 2 hand (by its skin's bones).
pub fn vertex_region(fit: &FitResult, v: usize) -> usize {
    let (j, w) = fit.model.skin[v];
    let mut s = [0.0f32; 3];
    for k in 0..4 {
        let name = &fit.template.bones()[usize::from(j[k])].name;
        let r = if name.starts_with("upperarm") {
            0
        } else if name.starts_with("lowerarm") {
            1
        } else {
            2
        };
        s[r] += w[k];
    }
    (0..3).max_by(|&a, &b| s[a].total_cmp(&s[b])).unwrap_or(0)
}

/// Score `fit` against `truth` and the scan points (with their kd-tree), `measured` the
/// keypoints given to the fit. Truth beyond the model's cap plane (the arm start, where the
/// scan ends) is left out, as are the model's cap vertices.
pub fn score(
    fit: &FitResult,
    truth: &TriangleMesh,
    scan: &[Vec3],
    measured: &[Option<Vec3>; 23],
) -> Score {
    let regions: Vec<usize> = (0..fit.model.positions.len())
        .map(|v| vertex_region(fit, v))
        .collect();
    score_mesh(
        &fit.model.positions,
        &fit.model.triangles,
        &regions,
        &fit.model.cap,
        fit,
        truth,
        scan,
        measured,
    )
}

/// Score another mesh (the Blender peer's) the same way, its regions and cap taken from the
/// nearest vertex of `fit`'s model.
pub fn score_other(
    positions: &[Vec3],
    triangles: &[[u32; 3]],
    fit: &FitResult,
    truth: &TriangleMesh,
    scan: &[Vec3],
    measured: &[Option<Vec3>; 23],
) -> Score {
    let tree = KdTree::build(&fit.model.positions).unwrap();
    let (regions, cap): (Vec<usize>, Vec<bool>) = positions
        .iter()
        .map(|p| {
            let v = tree.nearest(*p).unwrap().index as usize;
            (vertex_region(fit, v), fit.model.cap[v])
        })
        .unzip();
    score_mesh(
        positions, triangles, &regions, &cap, fit, truth, scan, measured,
    )
}

/// The scoring behind [`score`] and [`score_other`].
pub fn score_mesh(
    mv: &[Vec3],
    mt: &[[u32; 3]],
    regions: &[usize],
    cap: &[bool],
    fit: &FitResult,
    truth: &TriangleMesh,
    scan: &[Vec3],
    measured: &[Option<Vec3>; 23],
) -> Score {
    let model = TriangleMesh::new(mv.to_vec(), mt.to_vec()).unwrap();
    let model_bvh = Bvh::build(&model).unwrap();
    let truth_bvh = Bvh::build(truth).unwrap();
    let scan_tree = KdTree::build(scan).unwrap();
    let kp = fit.pose.keypoints;
    let (e, a) = (kp[21], kp[22]);
    let axis = (a - e).normalize();
    let beyond = |p: Vec3| (p - a).dot(axis) > 0.0;
    let mut sum = [[0.0f64; 3]; 4]; // per region: (sum w d^2, sum w, sum w d)
    let mut add = |r: usize, w: f64, d: f64| {
        sum[r][0] += w * d * d;
        sum[r][1] += w;
        sum[r][2] += w * d;
    };
    let hidden = |p: Vec3| scan_tree.nearest_within(p, 0.003).is_none();
    // Model -> truth.
    let ma = vertex_areas(mv, mt);
    let md: Vec<f64> = truth_bvh
        .closest_points(mv)
        .into_iter()
        .map(|c| c.map_or(f64::NAN, |c| f64::from(c.distance())))
        .collect();
    for v in 0..mv.len() {
        if cap[v] || beyond(mv[v]) || !md[v].is_finite() {
            continue;
        }
        add(regions[v], ma[v], md[v]);
        if hidden(mv[v]) {
            add(3, ma[v], md[v]);
        }
    }
    // Truth -> model.
    let tv = truth.vertices();
    let ta = vertex_areas(tv, truth.triangles());
    let tc = model_bvh.closest_points(tv);
    for (i, c) in tc.into_iter().enumerate() {
        let Some(c) = c else { continue };
        if beyond(tv[i]) {
            continue;
        }
        let tri = mt[c.triangle as usize];
        let corner = (0..3)
            .max_by(|&x, &y| c.barycentric[x].total_cmp(&c.barycentric[y]))
            .unwrap_or(0);
        let r = regions[tri[corner] as usize];
        let d = f64::from(c.distance());
        add(r, ta[i], d);
        if hidden(tv[i]) {
            add(3, ta[i], d);
        }
    }
    let mut out = Score::default();
    for (r, acc) in sum.iter().enumerate() {
        out.rms_mm[r] = (acc[0] / acc[1].max(1e-30)).sqrt() * 1e3;
        out.mean_mm[r] = acc[2] / acc[1].max(1e-30) * 1e3;
    }
    // Against the scan, the paper's sign: scan point inside the model = model outside = +.
    let sd = SignedDistance::new(&model).unwrap();
    // Scan points beyond the cap plane (where the model ends, flat) are left out too.
    let inside: Vec<Vec3> = scan.iter().copied().filter(|p| !beyond(*p)).collect();
    let vals: Vec<f64> = sd
        .signed_distances(&inside)
        .into_iter()
        .flatten()
        .map(|s| -f64::from(s.distance) * 1e3)
        .collect();
    let n = vals.len().max(1) as f64;
    let mean = vals.iter().sum::<f64>() / n;
    let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    let pos: Vec<f64> = vals.iter().copied().filter(|v| *v > 0.0).collect();
    let neg: Vec<f64> = vals.iter().copied().filter(|v| *v < 0.0).collect();
    out.scan_mean_mm = mean;
    out.scan_std_mm = var.sqrt();
    out.scan_pos_neg_mm = (
        pos.iter().sum::<f64>() / pos.len().max(1) as f64,
        neg.iter().sum::<f64>() / neg.len().max(1) as f64,
    );
    // Joints: the model's keypoints (bone ends) against the measured ones.
    out.joint_max_mm = (0..23)
        .filter_map(|i| measured[i].map(|m| f64::from(m.distance(kp[i])) * 1e3))
        .fold(0.0, f64::max);
    out
}
