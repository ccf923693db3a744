//! Shape: the template's linear modifiers solved against the scan under the current pose.
//!
//! Bone lengths are taken by the pose's stretch along each bone (so every finger segment gets
//! its measured length, which one `hand-fingers-length` slider cannot give); the modifiers here
//! set the girths. Each modifier is two linear halves, so the unknowns are 2 x M coefficients
//! in [0, 1] (`value = c+ * max + c- * min`). Under the pose the skinned offset of a half is
//! `A_v D_v` (`A_v` the blended bone map's linear part), so the point-to-plane residuals to the
//! scan are linear in the coefficients: a bounded, ridge-regularised least squares, solved by
//! projected Gauss-Seidel on the small normal equations. Modifiers that move along the bones
//! (the length sliders, the hand's translation, the finger spacing) are left out: the pose
//! already owns those.

use glam::{Mat3, Vec3};
use limbrig_template::{Shape, ShapeError, TemplateArm};
use rayon::prelude::*;

use crate::scan::ScanIndex;

/// Modifiers the scan fit leaves alone (the pose sets lengths and spacing).
pub const POSE_OWNED: [&str; 5] = [
    "measure-upperarm-length",
    "measure-lowerarm-length",
    "hand-fingers-length",
    "hand-trans",
    "hand-fingers-distance",
];

/// Settings of the modifier solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapeSettings {
    /// Ridge weight toward 0, as the squared residual (m^2) a full-strength half costs.
    pub ridge_m2: f64,
    /// Correspondences farther than this are not used, metres.
    pub max_distance: f32,
    /// Residuals are clamped to this (a Huber-like guard), metres.
    pub clamp: f32,
}

impl Default for ShapeSettings {
    fn default() -> Self {
        Self {
            ridge_m2: 0.3e-6,
            max_distance: 0.012,
            clamp: 0.006,
        }
    }
}

/// Modifier coefficients: per modifier, (positive half, negative half) in [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct Coefficients {
    /// Per modifier index.
    pub halves: Vec<[f64; 2]>,
}

impl Coefficients {
    /// All zero.
    #[must_use]
    pub fn zero(arm: &TemplateArm) -> Self {
        Self {
            halves: vec![[0.0; 2]; arm.modifiers().len()],
        }
    }

    /// Net slider values (`c+ * max + c- * min`) per modifier.
    #[must_use]
    pub fn values(&self, arm: &TemplateArm) -> Vec<f32> {
        arm.modifiers()
            .iter()
            .zip(&self.halves)
            .map(|(m, h)| (h[0] as f32) * m.max + (h[1] as f32) * m.min)
            .collect()
    }

    /// The shape these coefficients give.
    ///
    /// # Errors
    /// [`ShapeError`] (cannot happen for coefficients in range).
    pub fn shape(&self, arm: &TemplateArm) -> Result<Shape, ShapeError> {
        let mut pairs = Vec::new();
        for (k, (m, h)) in arm.modifiers().iter().zip(&self.halves).enumerate() {
            if h[0] > 0.0 {
                pairs.push((k, ((h[0] as f32) * m.max).min(m.max)));
            }
            if h[1] > 0.0 {
                pairs.push((k, ((h[1] as f32) * m.min).max(m.min)));
            }
        }
        arm.shape(&pairs)
    }
}

/// One solve of the coefficients against the scan: `posed` is the skinned current shape,
/// `normals` its vertex normals, `linear` the per-vertex blended map ([`crate::pose::skin_linear`]),
/// `weight` a per-vertex weight (0 leaves a vertex out). Returns the new coefficients and the
/// RMS of the used residuals before the solve (metres).
#[must_use]
pub fn solve(
    arm: &TemplateArm,
    current: &Coefficients,
    posed: &[Vec3],
    normals: &[Vec3],
    linear: &[Mat3],
    weight: &[f32],
    scan: &ScanIndex,
    settings: &ShapeSettings,
) -> (Coefficients, f64) {
    // Correspondences: residual r_v = n . (p_v - q) and the normal n.
    let corr: Vec<Option<(Vec3, f32)>> = posed
        .par_iter()
        .zip(normals.par_iter())
        .zip(weight.par_iter())
        .map_init(Vec::new, |scratch, ((&p, &n), &w)| {
            if w <= 0.0 {
                return None;
            }
            let t = scan.target(p, n, settings.max_distance, 0.5, 6, scratch)?;
            let r = t.normal.dot(p - t.point);
            Some((t.normal, r.clamp(-settings.clamp, settings.clamp)))
        })
        .collect();
    let used: Vec<usize> = (0..posed.len()).filter(|&v| corr[v].is_some()).collect();
    let count = used.len().max(1) as f64;
    let rms = (used
        .iter()
        .map(|&v| corr[v].map_or(0.0, |(_, r)| f64::from(r * r)))
        .sum::<f64>()
        / count)
        .sqrt();
    // Unknowns: every half of every free modifier.
    let free: Vec<(usize, usize)> = arm
        .modifiers()
        .iter()
        .enumerate()
        .filter(|(_, m)| !POSE_OWNED.contains(&m.name.as_str()))
        .flat_map(|(k, _)| [(k, 0), (k, 1)])
        .collect();
    let nu = free.len();
    // Per unknown: sparse column of d r_v / d c = n . (A_v D_v) (scaled per vertex weight).
    let mut cols: Vec<Vec<(u32, f64)>> = Vec::with_capacity(nu);
    for &(k, half) in &free {
        let m = &arm.modifiers()[k];
        let off = if half == 0 { &m.positive } else { &m.negative };
        let mut col = Vec::with_capacity(off.vertices.len());
        for (&v, d) in off.vertices.iter().zip(&off.vertex_offsets) {
            let vi = v as usize;
            if let Some((n, _)) = corr[vi] {
                let j = n.dot(linear[vi] * Vec3::from(*d));
                col.push((v, f64::from(j) * f64::from(weight[vi]).sqrt()));
            }
        }
        cols.push(col);
    }
    // Normal equations (J^T J + ridge) dc = -J^T r, in the change of the coefficients.
    let mut dense_r = vec![0.0f64; posed.len()];
    for &v in &used {
        if let Some((_, r)) = corr[v] {
            dense_r[v] = f64::from(r) * f64::from(weight[v]).sqrt();
        }
    }
    let mut jtj = vec![0.0f64; nu * nu];
    let mut jtr = vec![0.0f64; nu];
    let mut dense = vec![0.0f64; posed.len()];
    for a in 0..nu {
        for &(v, j) in &cols[a] {
            dense[v as usize] = j;
        }
        jtr[a] = cols[a].iter().map(|&(v, j)| j * dense_r[v as usize]).sum();
        for b in a..nu {
            let s: f64 = cols[b].iter().map(|&(v, j)| j * dense[v as usize]).sum();
            jtj[a * nu + b] = s;
            jtj[b * nu + a] = s;
        }
        for &(v, _) in &cols[a] {
            dense[v as usize] = 0.0;
        }
    }
    let ridge = settings.ridge_m2 * count;
    let c0: Vec<f64> = free.iter().map(|&(k, h)| current.halves[k][h]).collect();
    // Minimise |J dc + r|^2 + ridge |c0 + dc|^2 over c = c0 + dc in [0, 1]: projected
    // Gauss-Seidel on (J^T J + ridge I) c = J^T J c0 - J^T r.
    let mut rhs = vec![0.0f64; nu];
    for a in 0..nu {
        rhs[a] = (0..nu).map(|b| jtj[a * nu + b] * c0[b]).sum::<f64>() - jtr[a];
    }
    let mut c = c0.clone();
    for _ in 0..400 {
        let mut change = 0.0f64;
        for a in 0..nu {
            let diag = jtj[a * nu + a] + ridge;
            if diag <= 0.0 {
                continue;
            }
            let off: f64 = (0..nu)
                .filter(|&b| b != a)
                .map(|b| jtj[a * nu + b] * c[b])
                .sum();
            let new = ((rhs[a] - off) / diag).clamp(0.0, 1.0);
            change = change.max((new - c[a]).abs());
            c[a] = new;
        }
        if change < 1e-7 {
            break;
        }
    }
    let mut out = current.clone();
    for (i, &(k, h)) in free.iter().enumerate() {
        out.halves[k][h] = c[i];
    }
    (out, rms)
}
