//! limbrig's deviation report: how well a rigged model matches its scan (and, on the simulated
//! ring, the true surface), as the paper measures it, plus the figures a therapist takes with a
//! tape and a goniometer.
//!
//! - [`deviation`]: the 3D deviation of every tester point, signed by [`sign::SIGN_RULE`];
//! - [`stats`]: the paper's Table 1 figures (mean |d|, signed mean, positive/negative means,
//!   std, RMS, p95, histogram), whole and per [`region`] (from the rig's skin weights);
//! - [`section`]: the four sections of Table 2 (mid upper arm, mid forearm, wrist, palm);
//! - [`measure`]: circumferences, lengths, angles;
//! - [`render`] and [`html`]: the pictures and the self-contained `report.html`;
//! - [`ply_out`]: `deviation.ply`, the model with colours and the deviation as properties;
//! - [`inputs`]: the model, scan and truth directories read through their file formats;
//! - [`fixture`]: a model directory from any closed mesh and its keypoints (tests, benches, and
//!   reports on the simulator's truth itself).
//!
//! [`build`] makes a [`Report`] from read inputs (the step `limbrig fit` calls), [`Report::write`]
//! puts it into a new directory, [`run`] does both from paths (`limbrig report`).

pub mod deviation;
pub mod fixture;
pub mod html;
pub mod inputs;
pub mod measure;
pub mod ply_out;
pub mod region;
pub mod render;
pub mod section;
pub mod sign;
pub mod stats;

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::{DVec3, Vec3};
use limbrig_geometry::TriangleMesh;
use limbrig_template::Side;
use rayon::prelude::*;
use serde::Serialize;

use crate::deviation::{ModelSurface, PointDeviation, SignMethod};
use crate::inputs::{InputError, Keypoints, ModelDir, ScanDir, TruthDir};
use crate::measure::{Measure, MeasureComparison};
use crate::region::Region;
use crate::section::{Section, SectionKind};
use crate::sign::SignRuleJson;
use crate::stats::Stats;

/// The format name `report.json` carries.
pub const REPORT_FORMAT: &str = "limbrig-report/1";

/// Default half-range of the colour map, mm (+-3 mm spans the paper's figures).
pub const DEFAULT_COLOUR_RANGE_MM: f64 = 3.0;

/// A true-surface point with no scan point within this distance is "unseen", metres (issue 15's
/// acceptance: the model's RMS where the scan had no point within 3 mm is held to its own bound,
/// the seen surface to the tighter one).
pub const UNSEEN_GAP_M: f32 = 0.003;

/// Spacing of the points sampled on the true surface for the truth comparison, metres: area
/// uniform, a fixed seed, so the figures repeat (the truth mesh's own vertices are 0.5 mm apart,
/// four times as many points for the same figures within 0.01 mm; see the README).
pub const TRUTH_SAMPLE_SPACING_M: f32 = 0.001;

/// Errors from making or writing a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// An input could not be read.
    #[error(transparent)]
    Input(#[from] InputError),
    /// The model cannot be measured against.
    #[error(transparent)]
    Deviation(#[from] deviation::DeviationError),
    /// A picture could not be made.
    #[error(transparent)]
    Render(#[from] render::RenderError),
    /// No scan directory was given and `fit.json` names none that exists.
    #[error(
        "no scan to compare with: give --scan SCAN_DIR (fit.json names {hint:?}, which has no scan.ply)"
    )]
    NoScan {
        /// What fit.json named, if anything.
        hint: Option<PathBuf>,
    },
    /// The model has no side and the inputs say none.
    #[error(
        "cannot tell the arm's side: fit.json has no \"side\" and the bone names carry neither .L nor .R"
    )]
    NoSide,
    /// The output directory exists.
    #[error("{0} already exists; the report goes into a new directory (choose another --out)")]
    OutExists(PathBuf),
    /// The output path has no usable name.
    #[error("{0} is not a usable output directory name")]
    BadOut(PathBuf),
    /// Writing failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The JSON could not be serialised.
    #[error("cannot serialise report.json: {0}")]
    Json(String),
    /// deviation.ply could not be encoded (a per-vertex value missing: a bug to report).
    #[error("cannot encode deviation.ply: {0}")]
    DeviationPly(limbrig_geometry::PlyError),
}

/// Settings of a report.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportOptions {
    /// Half-range of the colour map, mm.
    pub colour_range_mm: f64,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self {
            colour_range_mm: DEFAULT_COLOUR_RANGE_MM,
        }
    }
}

/// Everything a report is made from.
#[derive(Debug, Clone)]
pub struct ReportInputs {
    /// The model directory.
    pub model: ModelDir,
    /// The scan directory, if there is one to compare with.
    pub scan: Option<ScanDir>,
    /// The simulator's truth, if known.
    pub truth: Option<TruthDir>,
}

/// A region's row of the per-region table.
#[derive(Debug, Clone, Serialize)]
pub struct RegionRow {
    /// Region name (`upper_arm`, ..., and `hand` for the palm with the digits).
    pub region: &'static str,
    /// Name for people.
    pub label: &'static str,
    /// Its statistics.
    pub stats: Stats,
}

/// A section's row of Table 2.
#[derive(Debug, Clone, Serialize)]
pub struct SectionRow {
    /// Section name.
    pub section: &'static str,
    /// Name for people.
    pub label: &'static str,
    /// Plane origin (the section's centre), scan frame, mm.
    pub origin_mm: [f64; 3],
    /// Plane normal (distal), unit.
    pub normal: [f64; 3],
    /// First in-plane axis of the plot, unit.
    pub e1: [f64; 3],
    /// Second in-plane axis of the plot (`normal x e1`), unit.
    pub e2: [f64; 3],
    /// Length of the model's contour, mm (`None` when the plane misses the model).
    pub contour_length_mm: Option<f64>,
    /// Perimeter of the contour's convex hull (the tape), mm.
    pub hull_perimeter_mm: Option<f64>,
    /// How many polylines the plane cuts from the model (the section uses one).
    pub loops: usize,
    /// In-plane deviations of the tester points within +-1 mm of the plane.
    pub stats: Stats,
}

/// One comparison of the model with a tester (the scan, or the true surface).
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// `scan` or `truth`.
    pub tester: &'static str,
    /// Tester points measured.
    pub points: usize,
    /// Tester points left out beyond the model's proximal end ([`model_end`]: the plane square
    /// to the model's elbow -> arm start axis through its farthest vertex along it; the model
    /// is cut there, flat, by design, so a point beyond has no model surface to be measured
    /// against).
    pub points_beyond_model_end: usize,
    /// Table 1: every point.
    pub whole: Stats,
    /// Per region (points whose closest model point is in it).
    pub regions: Vec<RegionRow>,
    /// Table 2: the four sections (those whose keypoints are known).
    pub sections: Vec<SectionRow>,
}

/// What `report.json` says about the model.
#[derive(Debug, Clone, Serialize)]
pub struct ModelFacts {
    /// The model directory, as given.
    pub dir: String,
    /// Vertices.
    pub vertices: usize,
    /// Triangles.
    pub triangles: usize,
    /// How deviations are signed (pseudo-normals for a closed model).
    pub sign_method: SignMethod,
    /// Vertices merged because they shared a position.
    pub welded_vertices: usize,
    /// `left` or `right`.
    pub side: &'static str,
    /// Skin joints.
    pub bones: usize,
    /// Vertices without weight on a known bone (no region).
    pub vertices_without_region: usize,
    /// The keypoints the measurements use: name, source, found.
    pub keypoints: Vec<KeypointFact>,
}

/// One keypoint as the report used it.
#[derive(Debug, Clone, Serialize)]
pub struct KeypointFact {
    /// Keypoint name.
    pub name: &'static str,
    /// `source` from keypoints.json.
    pub source: String,
    /// Position, scan frame, mm (`None`: not found).
    pub position_mm: Option<[f64; 3]>,
}

/// What `report.json` says about the scan.
#[derive(Debug, Clone, Serialize)]
pub struct ScanFacts {
    /// The scan directory, as given.
    pub dir: String,
    /// Points in scan.ply.
    pub points: usize,
    /// registration.json's session name, if any.
    pub session: Option<String>,
    /// registration.json's acquisitions as written (without their matrices).
    pub acquisitions: Vec<serde_json::Value>,
}

/// The comparison with the simulator's truth.
#[derive(Debug, Clone, Serialize)]
pub struct TruthReport {
    /// The truth directory, as given or found.
    pub dir: String,
    /// truth.json's preset, size, side and seed.
    pub patient: serde_json::Value,
    /// The model against the true surface.
    pub deviation: Comparison,
    /// The scan against the true surface, when there is a scan (how good the input was).
    pub scan_deviation: Option<Stats>,
    /// Each measurement on the model and on the true surface (true keypoints).
    pub measurements: Vec<MeasureComparison>,
    /// The true surface is compared only as far up the arm as the scan reaches (the simulated
    /// patient goes on to the shoulder, the scan and the model stop): the plane's distance from
    /// the true elbow along the upper arm, mm (`None`: the whole true surface was used).
    pub proximal_limit_mm: Option<f64>,
    /// True-surface points left out beyond that plane.
    pub points_beyond_limit: usize,
    /// The same model-vs-truth deviations split by whether the scan saw the place (a scan point
    /// within [`UNSEEN_GAP_M`]) or not, when there is a scan.
    pub coverage: Option<Coverage>,
}

/// The truth comparison split into where the scan saw the surface and where it did not.
#[derive(Debug, Clone, Serialize)]
pub struct Coverage {
    /// The gap that makes a true-surface point unseen, mm.
    pub gap_mm: f64,
    /// Every point the scan saw.
    pub seen: Stats,
    /// Every point it did not.
    pub unseen: Stats,
    /// Per region (as in [`Comparison::regions`]).
    pub regions: Vec<CoverageRow>,
}

/// One region's seen and unseen deviations.
#[derive(Debug, Clone, Serialize)]
pub struct CoverageRow {
    /// Region name.
    pub region: &'static str,
    /// Where the scan saw the surface.
    pub seen: Stats,
    /// Where it did not.
    pub unseen: Stats,
}

impl Coverage {
    /// Split per-point deviations (mm, NaN: none) with their regions by `seen`.
    fn of(point_mm: &[f64], regions: &[Option<Region>], seen: &[bool], gap_m: f32) -> Self {
        let n = Region::ALL.len();
        let (mut s, mut u) = (Vec::new(), Vec::new());
        let (mut rs, mut ru) = (vec![Vec::new(); n + 1], vec![Vec::new(); n + 1]);
        for ((&mm, r), &v) in point_mm.iter().zip(regions).zip(seen) {
            if !mm.is_finite() {
                continue;
            }
            let (all, per) = if v {
                (&mut s, &mut rs)
            } else {
                (&mut u, &mut ru)
            };
            all.push(mm);
            if let Some(r) = r {
                per[*r as usize].push(mm);
                if r.is_hand() {
                    per[n].push(mm);
                }
            }
        }
        let mut rows = Vec::new();
        for r in Region::ALL {
            rows.push(CoverageRow {
                region: r.name(),
                seen: Stats::of(&rs[r as usize]),
                unseen: Stats::of(&ru[r as usize]),
            });
            if r == Region::Wrist {
                rows.push(CoverageRow {
                    region: "hand",
                    seen: Stats::of(&rs[n]),
                    unseen: Stats::of(&ru[n]),
                });
            }
        }
        Self {
            gap_mm: f64::from(gap_m) * 1e3,
            seen: Stats::of(&s),
            unseen: Stats::of(&u),
            regions: rows,
        }
    }
}

/// `report.json`: every figure of the page, mm and degrees, with the sign rule.
#[derive(Debug, Clone, Serialize)]
pub struct ReportJson {
    /// [`REPORT_FORMAT`].
    pub format: &'static str,
    /// Units of every figure.
    pub units: serde_json::Value,
    /// The sign rule of every deviation.
    pub sign_rule: SignRuleJson,
    /// Half-range of the colour map, mm.
    pub colour_range_mm: f64,
    /// The model.
    pub model: ModelFacts,
    /// The scan, if compared.
    pub scan: Option<ScanFacts>,
    /// Model vs scan (Tables 1 and 2), if there is a scan.
    pub deviation: Option<Comparison>,
    /// Measurements of the model.
    pub measurements: Vec<Measure>,
    /// The truth comparison, on the simulator.
    pub truth: Option<TruthReport>,
    /// Wall time of each step, ms.
    pub timings_ms: serde_json::Map<String, serde_json::Value>,
}

/// A finished report: the JSON, the page and the coloured PLY, in memory.
#[derive(Debug, Clone)]
pub struct Report {
    /// `report.json`'s content.
    pub json: ReportJson,
    /// `report.html`.
    pub html: String,
    /// `deviation.ply`.
    pub deviation_ply: Vec<u8>,
}

/// The tester's deviations, with the sections, summarised.
struct Measured {
    comparison: Comparison,
    /// Per model vertex, mm (NaN: no data).
    vertex_mm: Vec<f32>,
    sections: Vec<Section>,
    /// Per tester point: its deviation, mm (NaN: none), and its region.
    point_mm: Vec<f64>,
    point_region: Vec<Option<Region>>,
}

fn region_of(
    model_regions: &[Option<Region>],
    mesh: &TriangleMesh,
    d: &PointDeviation,
) -> Option<Region> {
    let t = mesh.triangles()[d.triangle as usize];
    let k = (0..3)
        .max_by(|&a, &b| d.barycentric[a].total_cmp(&d.barycentric[b]))
        .unwrap_or(0);
    model_regions[t[k] as usize]
}

fn compare_with(
    tester: &'static str,
    points: &[Vec3],
    surface: &ModelSurface,
    mesh: &TriangleMesh,
    regions: &[Option<Region>],
    keypoints: &Keypoints,
) -> Measured {
    let devs = surface.deviations(points);
    let point_mm: Vec<f64> = devs
        .iter()
        .map(|d| d.map_or(f64::NAN, |d| f64::from(d.deviation_m) * 1e3))
        .collect();
    let whole = Stats::of(&point_mm);
    let mut per: Vec<Vec<f64>> = vec![Vec::new(); Region::ALL.len()];
    let mut hand = Vec::new();
    let point_region: Vec<Option<Region>> = devs
        .iter()
        .map(|d| d.as_ref().and_then(|d| region_of(regions, mesh, d)))
        .collect();
    for (r, &mm) in point_region.iter().zip(&point_mm) {
        if let Some(r) = *r {
            per[r as usize].push(mm);
            if r.is_hand() {
                hand.push(mm);
            }
        }
    }
    let mut rows = Vec::new();
    for r in Region::ALL {
        rows.push(RegionRow {
            region: r.name(),
            label: r.label(),
            stats: Stats::of(&per[r as usize]),
        });
        if r == Region::Wrist {
            rows.push(RegionRow {
                region: "hand",
                label: "hand (palm and digits)",
                stats: Stats::of(&hand),
            });
        }
    }
    let mut sections = Vec::new();
    let mut section_rows = Vec::new();
    for kind in SectionKind::ALL {
        let Some(plane) = section::place(kind, keypoints) else {
            continue;
        };
        let s = section::section(kind, plane, mesh, points);
        let values: Vec<f64> = s.points.iter().map(|p| p.deviation_m * 1e3).collect();
        let contour = s.contour();
        let mm3 = |v: DVec3| [v.x * 1e3, v.y * 1e3, v.z * 1e3];
        section_rows.push(SectionRow {
            section: kind.name(),
            label: kind.label(),
            origin_mm: mm3(plane.origin),
            normal: plane.normal.to_array(),
            e1: plane.e1.to_array(),
            e2: plane.e2.to_array(),
            contour_length_mm: contour.map(|c| c.length() * 1e3),
            hull_perimeter_mm: contour.map(|c| section::hull_perimeter(&c.points) * 1e3),
            loops: s.contours.len(),
            stats: Stats::of(&values),
        });
        sections.push(s);
    }
    let vertex_mm = deviation::vertex_deviations(mesh, &devs)
        .into_iter()
        .map(|d| d * 1e3)
        .collect();
    Measured {
        comparison: Comparison {
            tester,
            points: points.len(),
            points_beyond_model_end: 0,
            whole,
            regions: rows,
            sections: section_rows,
        },
        vertex_mm,
        sections,
        point_mm,
        point_region,
    }
}

fn ms(t: Instant) -> serde_json::Value {
    serde_json::json!((t.elapsed().as_secs_f64() * 1e4).round() / 10.0)
}

fn keypoint_facts(k: &Keypoints) -> Vec<KeypointFact> {
    (0..limbrig_geometry::keypoints::KEYPOINT_COUNT)
        .map(|i| KeypointFact {
            name: limbrig_geometry::keypoints::KEYPOINT_NAMES[i],
            source: k.sources.get(i).cloned().unwrap_or_default(),
            position_mm: k.get(i).map(|p| (p.as_dvec3() * 1e3).to_array()),
        })
        .collect()
}

fn scan_facts(scan: &ScanDir) -> ScanFacts {
    let reg = scan.registration.as_ref();
    let acquisitions = reg
        .and_then(|r| r.get("acquisitions"))
        .and_then(|a| a.as_array())
        .map(|a| {
            a.iter()
                .map(|acq| match acq {
                    serde_json::Value::Object(o) => serde_json::Value::Object(
                        o.iter()
                            .filter(|(_, v)| !v.is_array() && !v.is_object())
                            .map(|(k, v)| (k.clone(), v.clone()))
                            .collect(),
                    ),
                    other => other.clone(),
                })
                .collect()
        })
        .unwrap_or_default();
    ScanFacts {
        dir: scan.dir.display().to_string(),
        points: scan.cloud.len(),
        session: reg
            .and_then(|r| r.get("session"))
            .and_then(|s| s.as_str())
            .map(str::to_owned),
        acquisitions,
    }
}

/// The model's proximal end: its elbow, the unit axis elbow -> arm start (its keypoints) and
/// the farthest model vertex along it, metres. A `limbrig fit` model ends there in a flat cap
/// square to that axis through the arm start; the scan goes on (the simulated upper arm ends
/// in a hemisphere past the arm start, ~10 mm of which the scan sees). `None` without both
/// keypoints.
#[must_use]
pub fn model_end(mesh: &TriangleMesh, k: &Keypoints) -> Option<(Vec3, Vec3, f32)> {
    use limbrig_geometry::keypoints::{ARM_START, ELBOW};
    let (e, a) = (k.get(ELBOW)?, k.get(ARM_START)?);
    let up = (a - e).try_normalize()?;
    let l = mesh
        .vertices()
        .iter()
        .map(|p| (*p - e).dot(up))
        .filter(|d| d.is_finite())
        .fold(f32::MIN, f32::max);
    (l > f32::MIN).then_some((e, up, l))
}

/// `points` within the model's proximal end (all of them without one), and how many were
/// left out.
fn within_model_end(points: &[Vec3], end: Option<(Vec3, Vec3, f32)>) -> (Vec<Vec3>, usize) {
    match end {
        Some((e, up, l)) => {
            let kept: Vec<Vec3> = points
                .iter()
                .copied()
                .filter(|p| (*p - e).dot(up) <= l)
                .collect();
            let beyond = points.len() - kept.len();
            (kept, beyond)
        }
        None => (points.to_vec(), 0),
    }
}

/// How far past the true elbow, along the true upper arm (elbow -> arm start), the tester
/// reaches: the 99.9th percentile of `reach`'s points along that axis (a few stray points do not
/// move it). `None` without both keypoints. Returns (elbow, unit axis, limit in metres).
fn proximal_limit(k: &Keypoints, reach: &[Vec3]) -> Option<(Vec3, Vec3, f32)> {
    use limbrig_geometry::keypoints::{ARM_START, ELBOW};
    let (e, a) = (k.get(ELBOW)?, k.get(ARM_START)?);
    let up = (a - e).try_normalize()?;
    let mut along: Vec<f32> = reach
        .iter()
        .map(|p| (*p - e).dot(up))
        .filter(|d| d.is_finite())
        .collect();
    if along.is_empty() {
        return None;
    }
    let i = ((along.len() - 1) as f64 * 0.999).round() as usize;
    let (_, l, _) = along.select_nth_unstable_by(i, f32::total_cmp);
    Some((e, up, *l))
}

/// The truth comparison's parts that do not depend on the model's measurements.
struct TruthParts {
    dir: String,
    proximal_limit_mm: Option<f64>,
    points_beyond_limit: usize,
    coverage: Option<Coverage>,
    patient: serde_json::Value,
    scan_deviation: Option<Stats>,
    measurements: Vec<Measure>,
    at_true_keypoints: Vec<Measure>,
    timings: Vec<(&'static str, serde_json::Value)>,
}

/// The model against the true surface (points sampled on it), beside the true surface's own
/// figures: its index, its measurements with the true keypoints, and the scan's deviation from
/// it. The two halves run side by side.
fn truth_comparison(
    truth: &TruthDir,
    scan: Option<&ScanDir>,
    surface: &ModelSurface,
    mesh: &TriangleMesh,
    regions: &[Option<Region>],
    keypoints: &Keypoints,
    side: Side,
) -> Result<(TruthParts, Measured), ReportError> {
    let (model_vs_truth, own) = rayon::join(
        || {
            let t = Instant::now();
            let all = fixture::sample_surface(&truth.surface, TRUTH_SAMPLE_SPACING_M, 1);
            let reach = match scan {
                Some(s) => s.cloud.positions(),
                None => mesh.vertices(),
            };
            let limit = proximal_limit(&truth.keypoints, reach);
            let sample: Vec<Vec3> = match limit {
                Some((elbow, up, l)) => all
                    .iter()
                    .copied()
                    .filter(|p| (*p - elbow).dot(up) <= l)
                    .collect(),
                None => all.clone(),
            };
            let beyond = all.len() - sample.len();
            let (sample, beyond_model) = within_model_end(&sample, model_end(mesh, keypoints));
            let t_sample = ms(t);
            let t = Instant::now();
            let mut m = compare_with("truth", &sample, surface, mesh, regions, keypoints);
            m.comparison.points_beyond_model_end = beyond_model;
            let coverage = scan.and_then(|s| {
                let tree = limbrig_geometry::KdTree::build(s.cloud.positions()).ok()?;
                let seen: Vec<bool> = sample
                    .par_iter()
                    .map(|p| tree.nearest_within(*p, UNSEEN_GAP_M).is_some())
                    .collect();
                Some(Coverage::of(
                    &m.point_mm,
                    &m.point_region,
                    &seen,
                    UNSEEN_GAP_M,
                ))
            });
            let at_true = measure::measure(mesh, surface.bvh(), &truth.keypoints, side);
            (
                m,
                at_true,
                limit.map(|l| f64::from(l.2) * 1e3),
                beyond,
                coverage,
                t_sample,
                ms(t),
            )
        },
        || -> Result<_, ReportError> {
            let t = Instant::now();
            let truth_surface = ModelSurface::new(&truth.surface)?;
            let t_index = ms(t);
            let (measures, scan_deviation) = rayon::join(
                || {
                    let t = Instant::now();
                    let m = measure::measure(
                        &truth.surface,
                        truth_surface.bvh(),
                        &truth.keypoints,
                        side,
                    );
                    (m, ms(t))
                },
                || {
                    let t = Instant::now();
                    let s = scan.map(|s| {
                        let d: Vec<f64> = truth_surface
                            .deviations(s.cloud.positions())
                            .into_iter()
                            .map(|d| d.map_or(f64::NAN, |d| f64::from(d.deviation_m) * 1e3))
                            .collect();
                        Stats::of(&d)
                    });
                    (s, ms(t))
                },
            );
            Ok((t_index, measures, scan_deviation))
        },
    );
    let (m, at_true, proximal_limit_mm, points_beyond_limit, coverage, t_sample, t_deviation) =
        model_vs_truth;
    let (t_index, (measurements, t_measure), (scan_deviation, t_scan)) = own?;
    let patient = serde_json::json!({
        "name": truth
            .json
            .get("patient_name")
            .or_else(|| truth.json.get("patient").and_then(|p| p.get("name"))),
        "preset": truth.json.get("preset"),
        "size": truth.json.get("size"),
        "side": truth.json.get("side"),
        "seed": truth.json.get("seed"),
    });
    Ok((
        TruthParts {
            dir: truth.dir.display().to_string(),
            proximal_limit_mm,
            points_beyond_limit,
            coverage,
            at_true_keypoints: at_true,
            patient,
            scan_deviation,
            measurements,
            timings: vec![
                ("sample", t_sample),
                ("deviation", t_deviation),
                ("index", t_index),
                ("measurements", t_measure),
                ("scan_deviation", t_scan),
            ],
        },
        m,
    ))
}

/// Make the report (the library step `limbrig fit` calls).
///
/// # Errors
/// [`ReportError`] when the model cannot be indexed or a picture cannot be made.
pub fn build(inputs: &ReportInputs, options: &ReportOptions) -> Result<Report, ReportError> {
    let t_all = Instant::now();
    let mut timings = serde_json::Map::new();
    let model = &inputs.model;
    let side = model
        .side()
        .or_else(|| {
            inputs
                .scan
                .as_ref()
                .and_then(|s| s.registration.as_ref())
                .and_then(|r| r.get("side"))
                .and_then(|s| s.as_str())
                .and_then(|s| s.parse().ok())
        })
        .ok_or(ReportError::NoSide)?;
    let t = Instant::now();
    let surface = ModelSurface::new(&model.model.mesh)?;
    timings.insert("index_model".into(), ms(t));
    let mesh = &model.model.mesh;
    let regions = &model.model.vertex_region;
    let keypoints = &model.keypoints;

    // Three independent pieces side by side (rayon): the scan's deviations, the model's
    // measurements, and the truth comparison (whose heavy half, the true surface's own index,
    // measurements and the scan's deviation from it, does not depend on the model at all).
    // Each step's time is its own wall time; steps overlap, so they add up to more than "total".
    let ((scan, measurements), truth) = rayon::join(
        || {
            rayon::join(
                || {
                    let t = Instant::now();
                    let scan = inputs.scan.as_ref().map(|s| {
                        let (points, beyond) =
                            within_model_end(s.cloud.positions(), model_end(mesh, keypoints));
                        let mut m =
                            compare_with("scan", &points, &surface, mesh, regions, keypoints);
                        m.comparison.points_beyond_model_end = beyond;
                        m
                    });
                    (scan, ms(t))
                },
                || {
                    let t = Instant::now();
                    let m = measure::measure(mesh, surface.bvh(), keypoints, side);
                    (m, ms(t))
                },
            )
        },
        || {
            let t = Instant::now();
            let truth = inputs
                .truth
                .as_ref()
                .map(|truth| {
                    truth_comparison(
                        truth,
                        inputs.scan.as_ref(),
                        &surface,
                        mesh,
                        regions,
                        keypoints,
                        side,
                    )
                })
                .transpose();
            (truth, ms(t))
        },
    );
    let (scan, t_scan) = scan;
    let (measurements, t_measure) = measurements;
    let (truth, t_truth) = truth;
    timings.insert("scan_deviation".into(), t_scan);
    timings.insert("measurements".into(), t_measure);
    timings.insert("truth".into(), t_truth);
    let truth = match truth? {
        Some((parts, m)) => {
            for (k, v) in parts.timings {
                timings.insert(format!("truth_{k}"), v);
            }
            Some((
                TruthReport {
                    dir: parts.dir,
                    patient: parts.patient,
                    deviation: m.comparison.clone(),
                    scan_deviation: parts.scan_deviation,
                    measurements: measure::compare_split(
                        &measurements,
                        &parts.at_true_keypoints,
                        &parts.measurements,
                    ),
                    proximal_limit_mm: parts.proximal_limit_mm,
                    points_beyond_limit: parts.points_beyond_limit,
                    coverage: parts.coverage,
                },
                m,
            ))
        }
        None => None,
    };

    let t = Instant::now();
    let range = options.colour_range_mm;
    let colour_of = |v: &[f32]| -> Vec<[u8; 3]> {
        v.iter()
            .map(|&d| render::colour(f64::from(d), range))
            .collect()
    };
    let scan_colours = scan.as_ref().map(|s| colour_of(&s.vertex_mm));
    let truth_colours = truth.as_ref().map(|(_, m)| colour_of(&m.vertex_mm));
    let picture =
        |c: &Option<Vec<[u8; 3]>>| c.as_ref().map(|c| render::model_views(mesh, c)).transpose();
    let (scan_png, truth_png) = rayon::join(|| picture(&scan_colours), || picture(&truth_colours));
    let (scan_png, truth_png) = (scan_png?, truth_png?);
    timings.insert("pictures".into(), ms(t));

    let nan = vec![f32::NAN; mesh.vertex_count()];
    let ply_colours = scan_colours
        .clone()
        .or_else(|| truth_colours.clone())
        .unwrap_or_else(|| colour_of(&nan));
    let mut scalars: Vec<(&str, &[f32])> = Vec::new();
    if let Some(s) = &scan {
        scalars.push(("deviation_mm", &s.vertex_mm));
    }
    if let Some((_, m)) = &truth {
        scalars.push(("truth_deviation_mm", &m.vertex_mm));
    }
    let deviation_ply =
        ply_out::encode(mesh, &ply_colours, &scalars).map_err(ReportError::DeviationPly)?;

    let json = ReportJson {
        format: REPORT_FORMAT,
        units: serde_json::json!({"length": "mm", "angle": "deg", "positions": "scan frame, mm"}),
        sign_rule: SignRuleJson::current(),
        colour_range_mm: range,
        model: ModelFacts {
            dir: model.dir.display().to_string(),
            vertices: mesh.vertex_count(),
            triangles: mesh.triangle_count(),
            sign_method: surface.sign_method,
            welded_vertices: surface.welded_vertices,
            side: side.name(),
            bones: model.model.bone_names.len(),
            vertices_without_region: regions.iter().filter(|r| r.is_none()).count(),
            keypoints: keypoint_facts(keypoints),
        },
        scan: inputs.scan.as_ref().map(scan_facts),
        deviation: scan.as_ref().map(|s| s.comparison.clone()),
        measurements,
        truth: truth.as_ref().map(|(t, _)| t.clone()),
        timings_ms: timings,
    };
    let t = Instant::now();
    let page = html::Page {
        json: &json,
        scan_views_png: scan_png.as_deref(),
        truth_views_png: truth_png.as_deref(),
        scan_sections: scan.as_ref().map(|s| s.sections.as_slice()),
        truth_sections: truth.as_ref().map(|(_, m)| m.sections.as_slice()),
        range_mm: range,
    };
    let html = page.render();
    let mut json = json;
    json.timings_ms.insert("page".into(), ms(t));
    json.timings_ms.insert("total".into(), ms(t_all));
    Ok(Report {
        json,
        html,
        deviation_ply,
    })
}

impl Report {
    /// A few lines for a terminal: Table 1, Table 2, the truth's Table 1.
    #[must_use]
    pub fn summary_text(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let j = &self.json;
        let table = |s: &mut String, c: &Comparison| {
            let _ = writeln!(
                s,
                "  Table 1, whole model: {} points, Avg (+avg/-avg), Std = {} mm; mean |d| {:.2}, RMS {:.2}, p95 |d| {:.2}",
                c.whole.count,
                c.whole.paper_cell(),
                c.whole.mean_abs_mm,
                c.whole.rms_mm,
                c.whole.p95_abs_mm
            );
            for r in &c.sections {
                let _ = writeln!(
                    s,
                    "  Table 2, {:<20} {:5} points, Avg {:+.2} mm, Std {:.2} mm",
                    r.label, r.stats.count, r.stats.mean_mm, r.stats.std_mm
                );
            }
        };
        let _ = writeln!(s, "sign: {}", j.sign_rule.text);
        if let Some(d) = &j.deviation {
            let _ = writeln!(s, "model against the scan:");
            table(&mut s, d);
        }
        if let Some(t) = &j.truth {
            let _ = writeln!(s, "model against the true surface ({}):", t.dir);
            table(&mut s, &t.deviation);
        }
        let shown: Vec<String> = j
            .measurements
            .iter()
            .filter(|m| {
                m.name.ends_with("circumference")
                    || m.name == "forearm_length"
                    || m.name == "hand_length"
            })
            .map(|m| {
                format!(
                    "{} {}",
                    m.label,
                    m.value.map_or("-".into(), |v| format!("{v:.1} {}", m.unit))
                )
            })
            .collect();
        let _ = writeln!(s, "measurements: {}", shown.join("; "));
        s
    }

    /// Write `report.html`, `report.json` and `deviation.ply` into the new directory `out`
    /// (made beside it under a temporary name and renamed into place, so `out` appears whole
    /// or not at all; an existing `out` is refused).
    ///
    /// # Errors
    /// [`ReportError::OutExists`], [`ReportError::Write`].
    pub fn write(&self, out: &Path) -> Result<(), ReportError> {
        if out.symlink_metadata().is_ok() {
            return Err(ReportError::OutExists(out.to_owned()));
        }
        let name = out
            .file_name()
            .ok_or_else(|| ReportError::BadOut(out.to_owned()))?;
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
            _ => PathBuf::from("."),
        };
        let tmp = parent.join(format!(
            ".{}.partial-{}",
            name.to_string_lossy(),
            std::process::id()
        ));
        let werr = |path: &Path| {
            let path = path.to_owned();
            move |source| ReportError::Write { path, source }
        };
        std::fs::create_dir_all(&parent).map_err(werr(&parent))?;
        std::fs::create_dir(&tmp).map_err(werr(&tmp))?;
        let result = (|| {
            let text = serde_json::to_string_pretty(&self.json)
                .map_err(|e| ReportError::Json(e.to_string()))?;
            for (file, bytes) in [
                ("report.json", text.as_bytes()),
                ("report.html", self.html.as_bytes()),
                ("deviation.ply", self.deviation_ply.as_slice()),
            ] {
                let p = tmp.join(file);
                limbrig_geometry::fsio::write_atomic(&p, bytes).map_err(werr(&p))?;
            }
            limbrig_geometry::fsio::rename_dir_new(&tmp, out).map_err(|source| {
                if source.kind() == std::io::ErrorKind::AlreadyExists {
                    ReportError::OutExists(out.to_owned())
                } else {
                    ReportError::Write {
                        path: out.to_owned(),
                        source,
                    }
                }
            })
        })();
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        result
    }
}

/// Where the inputs are.
#[derive(Debug, Clone, Default)]
pub struct ReportPaths {
    /// The model directory.
    pub model: PathBuf,
    /// The scan directory (default: the one fit.json names).
    pub scan: Option<PathBuf>,
    /// The truth directory (default: a `truth/` beside the model or scan, if any).
    pub truth: Option<PathBuf>,
    /// Leave the scan out (measurements and truth only).
    pub no_scan: bool,
    /// Leave the truth out even if one is found.
    pub no_truth: bool,
}

/// Read the inputs named by `paths`.
///
/// # Errors
/// [`ReportError`] for unreadable inputs or a scan that cannot be found.
pub fn read_inputs(paths: &ReportPaths) -> Result<ReportInputs, ReportError> {
    let model = ModelDir::read(&paths.model)?;
    let scan_dir = match (&paths.scan, paths.no_scan) {
        (_, true) => None,
        (Some(s), false) => Some(s.clone()),
        (None, false) => {
            let hint = model.scan_dir_hint();
            let found = hint.as_ref().and_then(|h| {
                [
                    h.clone(),
                    paths.model.join(h),
                    paths.model.parent().map_or(h.clone(), |p| p.join(h)),
                ]
                .into_iter()
                .find(|c| c.join("scan.ply").is_file())
            });
            Some(found.ok_or(ReportError::NoScan { hint })?)
        }
    };
    let scan = match &scan_dir {
        Some(d) => Some(ScanDir::read(d)?),
        None => None,
    };
    let truth_dir = if paths.no_truth {
        None
    } else {
        paths
            .truth
            .clone()
            .or_else(|| TruthDir::find(&paths.model, scan_dir.as_deref()))
    };
    let truth = match &truth_dir {
        Some(d) => Some(TruthDir::read(d)?),
        None => None,
    };
    Ok(ReportInputs { model, scan, truth })
}

/// `limbrig report`: read the inputs, make the report and write it into the new directory `out`.
///
/// # Errors
/// [`ReportError`].
pub fn run(
    paths: &ReportPaths,
    out: &Path,
    options: &ReportOptions,
) -> Result<Report, ReportError> {
    let inputs = read_inputs(paths)?;
    let report = build(&inputs, options)?;
    report.write(out)?;
    Ok(report)
}

#[cfg(test)]
mod model_end_tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// A box from z = 0 to 0.3 m (a limb with a flat end), keypoints elbow -> arm start along +z.
    #[test]
    fn points_beyond_the_model_end_are_left_out_and_counted() {
        let (a, h) = (0.05f32, 0.3f32);
        let (v, t) =
            limbrig_geometry::synthetic::cuboid(Vec3::new(-a, -a, 0.0), Vec3::new(a, a, h));
        let mesh = TriangleMesh::new(v, t).unwrap();
        let mut kp =
            Keypoints::from_positions([Vec3::ZERO; limbrig_geometry::keypoints::KEYPOINT_COUNT]);
        kp.positions[limbrig_geometry::keypoints::ELBOW] = Some(Vec3::new(0.0, 0.0, 0.05));
        kp.positions[limbrig_geometry::keypoints::ARM_START] = Some(Vec3::new(0.0, 0.0, 0.29));
        let end = model_end(&mesh, &kp).unwrap();
        assert!((end.2 - 0.25).abs() < 1e-6, "{end:?}");
        let points = [0.1f32, 0.299, 0.301, 0.4].map(|z| Vec3::new(0.01, 0.0, z));
        let (kept, beyond) = within_model_end(&points, Some(end));
        assert_eq!(beyond, 2);
        assert_eq!(kept, points[..2].to_vec());
        // Without an elbow there is no end: nothing is left out.
        kp.positions[limbrig_geometry::keypoints::ELBOW] = None;
        assert!(model_end(&mesh, &kp).is_none());
        assert_eq!(within_model_end(&points, None).1, 0);
    }
}
