//! The fit: the template arm shaped, posed and deformed onto a registered scan, with its rig
//! carried through, and exported as the model directory (`model.glb`, `model.stl`, `model.ply`,
//! `keypoints.json`, `fit.json`, `model.png`).
//!
//! Stages, each a plain function over plain data:
//! - [`shape`]: the template's linear modifiers against the scan (girths), bone lengths by the
//!   pose's stretch;
//! - [`pose`]: bones swung (and stretched) onto the keypoints, linear blend skinning;
//! - [`icp`]: what the scan says where keypoints are missing (the wrist and hand of the stroke
//!   fist, a finger the landmarks lost);
//! - [`subdiv`]: Loop subdivision to the scan's resolution, carrying the skin;
//! - [`surface`]: limbrig's regularised non-rigid fit, and the paper's shrinkwrap baseline;
//! - [`repair`]: self-intersections left after `untangle` moved back toward the posed
//!   template (a model is always written; what was done is a warning);
//! - [`check`]: watertight, oriented, one component, no self-intersection, weights;
//! - [`export`], [`model_dir`]: glTF 2.0 with skin, STL, PLY, JSON, picture; written atomically.
//!
//! The entry point is [`fit`] over a [`FitInput`] (points, normals, keypoints, side), which
//! [`input::read_scan_dir`] makes from a scan directory; [`model_dir::write`] writes the result.
//! Everything is in the scan frame, metres.

pub mod check;
pub mod export;
mod fasthash;
pub mod icp;
pub mod input;
pub mod model_dir;
pub mod pose;
pub mod prior;
pub mod repair;
pub mod scan;
pub mod shape;
pub mod subdiv;
pub mod surface;

use std::time::Instant;

use glam::Vec3;
use limbrig_geometry::keypoints::{ARM_START, ELBOW, KEYPOINT_COUNT};
use limbrig_template::{Shape, Side, TemplateArm};

pub use input::{FitInput, InputError, KeypointSource};
pub use pose::{KeypointUse, Pose, PoseError};
pub use subdiv::RigMesh;

/// Which surface method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// limbrig's: subdivide, then the regularised non-rigid fit.
    Limbrig,
    /// The paper's: weighted nearest-surface shrinkwrap, then subdivide.
    Shrinkwrap,
}

/// Settings of the whole fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitSettings {
    /// Surface method.
    pub method: Method,
    /// Modifier solve.
    pub shape: shape::ShapeSettings,
    /// Shape/pose alternations.
    pub shape_rounds: usize,
    /// Non-rigid fit.
    pub surface: surface::SurfaceSettings,
    /// Longest edge after subdivision, metres.
    pub max_edge: f32,
    /// Loop subdivision levels before the long edges are split.
    pub max_levels: usize,
    /// Schedule rows run before the long edges are split ([`surface::COARSE_ROWS`]).
    pub coarse_rows: usize,
    /// The scan is averaged over cubes of this side before fitting, metres.
    pub scan_cell: f32,
    /// Weight-map value on the hand (1 on the arm; a smooth transition at the wrist follows
    /// the skin weights): limbrig's data weight.
    pub hand_weight: f32,
    /// The same for the paper's shrinkwrap.
    pub shrinkwrap_hand_weight: f32,
    /// Map the posed template's upper arm onto the elliptic cone fitted through the scanned
    /// part of the upper arm before the surface fit ([`prior`]).
    pub upper_arm_prior: bool,
    /// With [`FitSettings::upper_arm_prior`]: the elbow's prior near the joint too
    /// ([`prior::Elbow`]: the forearm's and the upper arm's cones' union with the widening the
    /// scan sees on the seen arc, on the elbow's back and sides).
    pub elbow_prior: bool,
    /// Which hand search to keep where the hand's pose comes from the scan
    /// ([`icp::HandChoice::Auto`]: [`fit_with`] fits with both and keeps the model closer to
    /// the scan).
    pub hand_choice: icp::HandChoice,
}

impl Default for FitSettings {
    fn default() -> Self {
        Self {
            method: Method::Limbrig,
            shape: shape::ShapeSettings::default(),
            shape_rounds: 3,
            surface: surface::SurfaceSettings::default(),
            max_edge: 0.003,
            max_levels: 1,
            coarse_rows: surface::COARSE_ROWS,
            scan_cell: 0.001,
            hand_weight: 0.6,
            shrinkwrap_hand_weight: 0.2,
            upper_arm_prior: true,
            elbow_prior: true,
            hand_choice: icp::HandChoice::Auto,
        }
    }
}

/// The cap's rim: cap vertices on a triangle with a wall vertex. `untangle` holds these and
/// lets the cap's inner vertices move (their neighbours' mean stays on the cap plane), so a cap
/// whose rim the fit moved can unfold within its plane.
fn cap_rim(m: &RigMesh) -> Vec<bool> {
    let mut rim = vec![false; m.positions.len()];
    for t in &m.triangles {
        if t.iter().any(|&v| !m.cap[v as usize]) {
            for &v in t {
                if m.cap[v as usize] {
                    rim[v as usize] = true;
                }
            }
        }
    }
    rim
}

/// Wall vertices are kept at least this far inside the cap plane, metres.
const CAP_MARGIN_M: f32 = 1e-4;

/// Per vertex: the summed skin weight of the upper-arm bones.
fn upper_weights(skin: &[subdiv::Skin], rig: &pose::Rig) -> Vec<f32> {
    skin.iter()
        .map(|(j, w)| {
            (0..4)
                .filter(|&k| rig.upper.contains(&usize::from(j[k])))
                .map(|k| w[k])
                .sum()
        })
        .collect()
}

/// Errors from the fit.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// The input is unusable.
    #[error(transparent)]
    Input(#[from] InputError),
    /// The template could not be loaded.
    #[error("the built-in template: {0}")]
    Template(#[from] limbrig_template::AssetError),
    /// Posing failed.
    #[error(transparent)]
    Pose(#[from] PoseError),
    /// Shaping failed.
    #[error("shaping the template: {0}")]
    Shape(#[from] limbrig_template::ShapeError),
    /// The scan could not be indexed.
    #[error(transparent)]
    Index(#[from] scan::ScanIndexError),
    /// The result failed a check it must pass (a bug; the message says which).
    #[error("the fitted model fails a check: {0}; please report it with the scan")]
    Check(String),
}

/// One stage's record for `fit.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StageRecord {
    /// Stage name.
    pub stage: String,
    /// RMS point-to-plane residual to the scan of the matched model vertices, mm.
    pub rms_mm: f32,
    /// Model vertices matched.
    pub matched: usize,
    /// Wall time, milliseconds.
    pub ms: f64,
}

/// The fitted model.
#[derive(Debug, Clone)]
pub struct FitResult {
    /// The side.
    pub side: Side,
    /// The template used.
    pub template: TemplateArm,
    /// The shaped template (rest).
    pub shape: Shape,
    /// Net modifier values, by modifier index.
    pub modifiers: Vec<(String, f32)>,
    /// The pose (bones, keypoints, joints).
    pub pose: Pose,
    /// The shaped and posed template before the surface step (template topology).
    pub posed: RigMesh,
    /// The final model.
    pub model: RigMesh,
    /// Per-stage records.
    pub stages: Vec<StageRecord>,
    /// The surface fit's rounds.
    pub rounds: Vec<surface::Round>,
    /// Method used.
    pub method: Method,
    /// What the repair of self-intersections did ([`repair`]).
    pub repair: repair::Repair,
    /// Which search placed the hand where its keypoints were missing (`"blob"`: the hand
    /// blob's principal axes and the fingers' curl; `"grid"`: round 2's rotation grid), `None`
    /// when the keypoints placed it ([`icp::search`]).
    pub hand_search: Option<&'static str>,
    /// Warnings for the user (the repair's, ...), also in `fit.json`.
    pub warnings: Vec<String>,
}

/// The weight map: 1 on the arm, `hand` on the hand, blended by the hand bones' skin weights
/// (which fall off smoothly across the wrist).
#[must_use]
pub fn weight_map(arm: &TemplateArm, rig: &pose::Rig, hand: f32) -> Vec<f32> {
    let hand_bones: Vec<usize> = std::iter::once(rig.wrist)
        .chain(rig.metacarpal)
        .chain(rig.digit.iter().flatten().copied())
        .collect();
    arm.joints()
        .iter()
        .zip(arm.weights())
        .map(|(j, w)| {
            let h: f32 = (0..4)
                .filter(|&k| hand_bones.contains(&usize::from(j[k])))
                .map(|k| w[k])
                .sum();
            1.0 - (1.0 - hand) * h.clamp(0.0, 1.0)
        })
        .collect()
}

pub(crate) fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Fit the template to `input` (see the crate docs).
///
/// # Errors
/// [`FitError`]: bad input (named), a pose that cannot be made, a failed check.
pub fn fit(input: &FitInput, settings: &FitSettings) -> Result<FitResult, FitError> {
    fit_with(input, limbrig_template::builtin(input.side)?, settings)
}

/// [`fit`] with a given template (which must be of the scan's side).
///
/// # Errors
/// As [`fit`]; [`InputError::TemplateSide`] for a template of the other arm.
pub fn fit_with(
    input: &FitInput,
    arm: TemplateArm,
    settings: &FitSettings,
) -> Result<FitResult, FitError> {
    let mut result = fit_searched(input, arm, settings)?;
    // Keypoints 1..21 are the thumb's and the fingers' landmarks (0 is the wrist).
    let hand = 1..limbrig_geometry::keypoints::HAND_LANDMARK_COUNT;
    if input.keypoints[hand].iter().all(Option::is_none) {
        result.warnings.push(NO_HAND_LANDMARKS_WARNING.to_owned());
    }
    Ok(result)
}

/// The warning on a model whose scan carried no hand landmark at all.
pub const NO_HAND_LANDMARKS_WARNING: &str = "no landmark of the thumb or the fingers was measured: the hand is posed from the scan alone (expected for a closed fist; for an open hand check that the ring's landmark network ran: the daemon's log says why it did not), so its joints are estimates: check the hand before using the model";

/// [`fit_with`]'s body: one fit, or, where the hand is searched from the scan, the two searches'
/// fits and the last fallback.
fn fit_searched(
    input: &FitInput,
    arm: TemplateArm,
    settings: &FitSettings,
) -> Result<FitResult, FitError> {
    if settings.hand_choice != icp::HandChoice::Auto || settings.method != Method::Limbrig {
        return fit_once(input, arm, settings, &mut SearchMemo::default());
    }
    let mut memo = SearchMemo::default();
    let first = pose_stages(input, arm.clone(), settings, &mut memo)?;
    // A hand posed by the scan's search (no hand landmarks: the stroke fist): the two searches'
    // scores on the posed template cannot tell a fist turned over from one the right way round
    // (stroke right small seed 7: 10.5 vs 11.6 mm, and the one kept lay 11.5 mm from the truth,
    // the other 7.9), so the whole fit runs with the other one too, and the model that passes
    // its checks and lies closer to the scan is kept.
    let other = match first.hand_search {
        Some("grid") => icp::HandChoice::Blob,
        Some("blob") => icp::HandChoice::Grid,
        _ => return surface_stages(input, first, settings),
    };
    let second_settings = FitSettings {
        hand_choice: other,
        ..settings.clone()
    };
    // The other choice picks the same answer at every search (round 2's fingers bent past the
    // limits, or the same side of the margin): the second fit would be the first again.
    if memo.same_picks(other) {
        tracing::debug!("hand searches: the other choice picks the same answers; one fit");
        let first = surface_stages(input, first, settings)?;
        // Only whether it fails matters with one fit.
        let a = (!check::check(&first.model).ok(), 0.0);
        return match choose_fit(a, None) {
            Choice::Keep(_) => Ok(first),
            Choice::Fallback(_) => fallback(input, arm, settings, first, &mut memo),
        };
    }
    // Every search of the second fit is made (or reused) before either surface fit runs, so
    // the two surface fits, which share nothing, run side by side.
    let second = pose_stages(input, arm.clone(), &second_settings, &mut memo)?;
    let finish = |posed: PosedFit, settings: &FitSettings| {
        surface_stages(input, posed, settings).map(|f| {
            let c = closeness(&f, input);
            (f, c)
        })
    };
    let (first, second) = rayon::join(
        || finish(first, settings),
        || finish(second, &second_settings),
    );
    let ((first, a), (second, b)) = (first?, second?);
    let choice = choose_fit(a, Some(b));
    tracing::debug!(
        "hand searches: first {:?} {a:?}, second {:?} {b:?}; {choice:?}",
        first.hand_search,
        second.hand_search,
    );
    let (Choice::Keep(which) | Choice::Fallback(which)) = choice;
    let kept = match which {
        Which::First => first,
        Which::Second => second,
    };
    match choice {
        Choice::Keep(_) => Ok(kept),
        Choice::Fallback(_) => fallback(input, arm, settings, kept, &mut memo),
    }
}

/// One of [`fit_searched`]'s two fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Which {
    First,
    Second,
}

/// [`fit_searched`]'s choice between its fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Choice {
    /// This model: it passes its checks.
    Keep(Which),
    /// Neither passes: try the last fallback ([`fallback`]), else this model.
    Fallback(Which),
}

/// Which of the fits to keep from their [`closeness`] (fails its checks, RMS to the scan):
/// one that passes its checks before one that fails, then the closer to the scan (the first
/// on a tie); the last fallback when the one kept fails. `second`: `None` when only one fit
/// ran.
fn choose_fit(first: (bool, f64), second: Option<(bool, f64)>) -> Choice {
    let (which, fails) = match second {
        Some(b) if b < first => (Which::Second, b.0),
        _ => (Which::First, first.0),
    };
    if fails {
        Choice::Fallback(which)
    } else {
        Choice::Keep(which)
    }
}

/// Whether the last fallback's model (its [`closeness`]) replaces the one kept: when it passes
/// its checks.
fn fallback_replaces(fallback: (bool, f64)) -> bool {
    !fallback.0
}

/// [`fit_searched`]'s last resort when neither model passes its checks.
fn fallback(
    input: &FitInput,
    arm_for_fallback: TemplateArm,
    settings: &FitSettings,
    kept: FitResult,
    memo: &mut SearchMemo,
) -> Result<FitResult, FitError> {
    // Neither model passes its checks (a fist whose fingers the repair cannot free: stroke left
    // large seed 510, 53 pairs left at the index finger even in the template's angles): round
    // 2's grid answer, its bent fingers allowed, if its model passes. (The blob's other
    // placements were tried on that seed and came to the same repaired model.)
    let settings = FitSettings {
        hand_choice: icp::HandChoice::GridAnyBend,
        ..settings.clone()
    };
    if let Ok(mut next) = fit_once(input, arm_for_fallback, &settings, memo) {
        let c = closeness(&next, input);
        tracing::debug!("hand fallback, round 2's grid with any bend: {c:?}");
        if fallback_replaces(c) {
            next.warnings.push(FALLBACK_WARNING.to_owned());
            return Ok(next);
        }
    }
    Ok(kept)
}

/// The warning on a model from [`fit_with`]'s last fallback.
pub const FALLBACK_WARNING: &str = "the hand's best placement on the scan gave a model that fails its checks (self-intersections the repair could not remove); the hand is posed by the second search instead, with finger joints bent past a hand's limits: check the hand before using the model";

/// How a fit ranks: a model failing its checks last, then by the RMS distance of the scan's
/// points (every 4th, inside the cap plane) to the model's surface.
fn closeness(fit: &FitResult, input: &FitInput) -> (bool, f64) {
    let fails = !check::check(&fit.model).ok();
    let Ok(mesh) = limbrig_geometry::TriangleMesh::new(
        fit.model.positions.clone(),
        fit.model.triangles.clone(),
    ) else {
        return (true, f64::INFINITY);
    };
    let Ok(bvh) = limbrig_geometry::Bvh::build(&mesh) else {
        return (true, f64::INFINITY);
    };
    let (e, a) = (fit.pose.keypoints[ELBOW], fit.pose.keypoints[ARM_START]);
    let axis = (a - e).normalize_or(Vec3::X);
    let pts: Vec<Vec3> = input
        .points
        .iter()
        .step_by(4)
        .filter(|p| (**p - a).dot(axis) < 0.0)
        .copied()
        .collect();
    let d: Vec<f64> = bvh
        .closest_points(&pts)
        .into_iter()
        .flatten()
        .map(|c| f64::from(c.distance()).powi(2))
        .collect();
    let rms = (d.iter().sum::<f64>() / d.len().max(1) as f64).sqrt();
    (fails, rms)
}

/// The hand searches of a fit (both answers, [`icp::HandSearches`]) and what it picked, search
/// by search: a later fit on the same input reuses a search while every earlier pick agreed
/// (then its inputs are the same: the shape rounds before it saw the same poses).
#[derive(Debug, Default)]
struct SearchMemo {
    searches: Vec<(icp::HandSearches, Option<&'static str>)>,
    /// How many of `searches` the current fit has reused or recomputed (its next search's
    /// index) and whether its picks so far agree with the memo's.
    at: usize,
    agree: bool,
}

impl SearchMemo {
    /// The next search: the memo's while the picks agree, else computed (and remembered).
    fn next(
        &mut self,
        choice: icp::HandChoice,
        compute: impl FnOnce() -> icp::HandSearches,
    ) -> icp::HandSearch {
        if self.at == 0 {
            self.agree = true;
        }
        let i = self.at;
        self.at += 1;
        if self.agree
            && let Some((all, pick)) = self.searches.get_mut(i)
        {
            let h = all.choose(choice);
            if h.source != *pick {
                // From here on the memo holds this fit's searches.
                *pick = h.source;
                self.agree = false;
                self.searches.truncate(i + 1);
            }
            return h;
        }
        self.agree = false;
        let all = compute();
        let h = all.choose(choice);
        self.searches.truncate(i);
        self.searches.push((all, h.source));
        h
    }

    /// Whether `choice` picks what the fit before picked at every one of its searches.
    fn same_picks(&self, choice: icp::HandChoice) -> bool {
        !self.searches.is_empty()
            && self
                .searches
                .iter()
                .all(|(all, pick)| all.choose(choice).source == *pick)
    }
}

/// One fit with the settings' hand search ([`fit_with`] may run two), its searches reused from
/// `memo` where they can be (and remembered there).
fn fit_once(
    input: &FitInput,
    arm: TemplateArm,
    settings: &FitSettings,
    memo: &mut SearchMemo,
) -> Result<FitResult, FitError> {
    let posed = pose_stages(input, arm, settings, memo)?;
    surface_stages(input, posed, settings)
}

/// A fit up to its posed template ([`pose_stages`]): what [`surface_stages`] goes on from. The
/// hand searches (and so the memo) are all in the first part, so two fits' surface stages can
/// run side by side.
struct PosedFit {
    arm: TemplateArm,
    rig: pose::Rig,
    stages: Vec<StageRecord>,
    scan: scan::ScanIndex,
    cap_plane: surface::CapPlane,
    coeffs: shape::Coefficients,
    shaped: Shape,
    overrides: pose::PoseOverrides,
    pose: pose::Pose,
    posed_positions: Vec<Vec3>,
    hand_search: Option<&'static str>,
}

/// [`fit_once`]'s first part: the scan's index, the missing keypoints (the hand searches),
/// shape and pose.
fn pose_stages(
    input: &FitInput,
    arm: TemplateArm,
    settings: &FitSettings,
    memo: &mut SearchMemo,
) -> Result<PosedFit, FitError> {
    let t_all = Instant::now();
    memo.at = 0;
    input.validate()?;
    if arm.side() != input.side {
        return Err(InputError::TemplateSide {
            template: arm.side().name(),
            scan: input.side.name(),
        }
        .into());
    }
    let rig = pose::Rig::new(&arm)?;
    let mut stages = Vec::new();

    // The scan, cropped at the plane of the posed template's cap (the model ends there, flat).
    let t = Instant::now();
    // The posed cap is square to elbow -> arm start with its centre on the arm start (see
    // `pose`), so that plane crops the scan.
    let (Some(elbow), Some(arm_start)) = (input.keypoints[ELBOW], input.keypoints[ARM_START])
    else {
        return Err(PoseError::Missing(ELBOW, "elbow").into());
    };
    let cap_plane0 = surface::CapPlane {
        origin: arm_start,
        normal: (arm_start - elbow).normalize_or(Vec3::X),
    };
    let (points, normals): (Vec<Vec3>, Vec<Vec3>) = input
        .points
        .iter()
        .zip(&input.normals)
        .filter(|(p, _)| (**p - cap_plane0.origin).dot(cap_plane0.normal) < 0.0)
        .map(|(p, n)| (*p, *n))
        .unzip();
    let scan = scan::ScanIndex::averaged(&points, &normals, settings.scan_cell)?
        .with_forearm_axis(input.forearm_axis);
    stages.push(StageRecord {
        stage: "index".into(),
        rms_mm: 0.0,
        matched: scan.points().len(),
        ms: ms(t),
    });

    // Missing arm keypoints from the scan.
    let t = Instant::now();
    let mut coeffs = shape::Coefficients::zero(&arm);
    let mut shaped = arm.default_shape();
    let mut hand_search = memo.next(settings.hand_choice, || {
        icp::search_all(&arm, &rig, &shaped, &input.keypoints, &scan, None)
    });
    let overrides = hand_search.overrides.clone();
    stages.push(StageRecord {
        stage: "keypoints".into(),
        rms_mm: 0.0,
        matched: 0,
        ms: ms(t),
    });

    // Shape and pose, alternated.
    let t = Instant::now();
    let shape_weight: Vec<f32> = (0..arm.positions().len())
        .map(|v| {
            if rig.cap.contains(&(v as u32)) {
                0.0
            } else {
                1.0
            }
        })
        .collect();
    let mut last_rms = 0.0;
    let mut overrides = overrides;
    for round in 0..settings.shape_rounds {
        let p = pose::pose(&arm, &rig, &shaped, &input.keypoints, &overrides)?;
        let posed = pose::skin(&arm, &p, &shaped.positions);
        let nrm = surface::vertex_normals(&posed, arm.triangles());
        let lin = pose::skin_linear(&arm, &p);
        let (c, rms) = shape::solve(
            &arm,
            &coeffs,
            &posed,
            &nrm,
            &lin,
            &shape_weight,
            &scan,
            &settings.shape,
        );
        last_rms = rms;
        coeffs = c;
        shaped = coeffs.shape(&arm)?;
        if round + 1 == settings.shape_rounds / 2 + 1 {
            hand_search = memo.next(settings.hand_choice, || {
                icp::search_all(
                    &arm,
                    &rig,
                    &shaped,
                    &input.keypoints,
                    &scan,
                    Some(&hand_search),
                )
            });
            overrides = hand_search.overrides.clone();
        }
    }
    let p = pose::pose(&arm, &rig, &shaped, &input.keypoints, &overrides)?;
    let posed_positions = pose::skin(&arm, &p, &shaped.positions);
    stages.push(StageRecord {
        stage: "shape+pose".into(),
        rms_mm: (last_rms * 1e3) as f32,
        matched: 0,
        ms: ms(t),
    });
    tracing::debug!(
        "fit ({:?}): index, searches, shape and pose {:.0} ms",
        settings.hand_choice,
        ms(t_all)
    );
    Ok(PosedFit {
        arm,
        rig,
        stages,
        scan,
        cap_plane: cap_plane0,
        coeffs,
        shaped,
        overrides,
        pose: p,
        posed_positions,
        hand_search: hand_search.source,
    })
}

/// [`fit_once`]'s second part: the surface fit, the repair and the result.
fn surface_stages(
    input: &FitInput,
    posed: PosedFit,
    settings: &FitSettings,
) -> Result<FitResult, FitError> {
    let t_all = Instant::now();
    let PosedFit {
        arm,
        rig,
        mut stages,
        scan,
        cap_plane: cap_plane0,
        coeffs,
        shaped,
        overrides,
        pose: p,
        posed_positions,
        hand_search,
    } = posed;

    let cap_set: std::collections::HashSet<u32> = rig.cap.iter().copied().collect();
    let skin: Vec<subdiv::Skin> = arm
        .joints()
        .iter()
        .zip(arm.weights())
        .map(|(j, w)| (*j, *w))
        .collect();
    let hand_w = match settings.method {
        Method::Limbrig => settings.hand_weight,
        Method::Shrinkwrap => settings.shrinkwrap_hand_weight,
    };
    let mut posed_positions = posed_positions;
    surface::untangle(&mut posed_positions, arm.triangles(), &[], 1, 12);
    let posed = RigMesh {
        positions: posed_positions,
        triangles: arm.triangles().to_vec(),
        skin,
        data_weight: weight_map(&arm, &rig, hand_w),
        cap: (0..arm.positions().len() as u32)
            .map(|v| cap_set.contains(&v))
            .collect(),
    };
    let cap_plane = cap_plane0;
    // The cap onto its plane, and every other vertex kept inside it (the scan's rounded end
    // past the arm start can pull the wall across the flat cap: 1-6 folded pairs at the cap on
    // the small healthy preset, seed 24), so no wall triangle can cross the cap.
    let flatten = |m: &mut RigMesh| {
        for (x, &c) in m.positions.iter_mut().zip(&m.cap) {
            if c {
                *x = cap_plane.project(*x);
            } else {
                let out = (*x - cap_plane.origin).dot(cap_plane.normal) + CAP_MARGIN_M;
                if out > 0.0 {
                    *x -= cap_plane.normal * out;
                }
            }
        }
    };

    let t = Instant::now();
    // One Loop level for smoothness, then long edges split until none exceeds max_edge.
    let subdivide = |m: RigMesh| {
        let mut m = m;
        for _ in 0..settings.max_levels {
            m = subdiv::loop_once(&m);
        }
        subdiv::split_long_edges(&m, settings.max_edge, 12)
    };
    let (model, rounds, reference) = match settings.method {
        Method::Limbrig => {
            // Coarse to fine: the stiff, far-reaching rows on one Loop level, then the long
            // edges split and the supple, close rows on the final mesh.
            let mut m = posed.clone();
            let mut record = None;
            if settings.upper_arm_prior {
                let t = Instant::now();
                let upper = upper_weights(&m.skin, &rig);
                record = prior::apply_with(
                    &mut m.positions,
                    &upper,
                    &m.cap,
                    scan.points(),
                    p.keypoints[ELBOW],
                    p.keypoints[ARM_START],
                    p.keypoints[0],
                    settings.elbow_prior,
                );
                tracing::debug!("upper-arm prior: {record:?}");
                stages.push(StageRecord {
                    stage: "upper-arm prior".into(),
                    rms_mm: record.map_or(0.0, |r| r.rms_mm),
                    matched: record.map_or(0, |r| r.points),
                    ms: ms(t),
                });
            }
            let ts = Instant::now();
            for _ in 0..settings.max_levels {
                m = subdiv::loop_once(&m);
            }
            let mut reference: Option<Vec<Vec3>> = None;
            tracing::debug!("loop subdivision: {:.0} ms", ms(ts));
            let split = settings.coarse_rows.min(settings.surface.schedule.len());
            let mut rounds = Vec::new();
            for (i, rows) in [
                &settings.surface.schedule[..split],
                &settings.surface.schedule[split..],
            ]
            .into_iter()
            .enumerate()
            {
                if i == 1 {
                    let ts = Instant::now();
                    m = subdiv::split_long_edges(&m, settings.max_edge, 12);
                    reference = Some(m.positions.clone());
                    tracing::debug!("split long edges: {:.0} ms", ms(ts));
                }
                let s = surface::SurfaceSettings {
                    schedule: rows.to_vec(),
                    ..settings.surface.clone()
                };
                let cone = record.and_then(|r: prior::PriorRecord| r.cone);
                let elbow = record.and_then(|r: prior::PriorRecord| r.elbow);
                let weights = cone.map(|c| {
                    let upper = upper_weights(&m.skin, &rig);
                    prior::vertex_weights_with(&c, elbow.as_ref(), &m.positions, &upper, &m.cap)
                });
                let sp = cone
                    .zip(weights.as_deref())
                    .map(|(cone, weight)| surface::SurfacePrior {
                        cone,
                        elbow,
                        weight,
                    });
                let (fitted, r) = surface::nonrigid_with_prior(
                    &m.positions,
                    &m.triangles,
                    &m.data_weight,
                    &m.cap,
                    Some(cap_plane),
                    &scan,
                    &s,
                    sp.as_ref(),
                );
                m.positions = fitted;
                rounds.extend(r);
            }
            let ts = Instant::now();
            flatten(&mut m);
            let rim = cap_rim(&m);
            surface::untangle(&mut m.positions, &m.triangles, &rim, 2, 12);
            tracing::debug!("untangle: {:.0} ms", ms(ts));
            let reference = reference.unwrap_or_else(|| smoothed(&m));
            (m, rounds, reference)
        }
        Method::Shrinkwrap => {
            let mut m = posed.clone();
            m.positions = surface::shrinkwrap(&m.positions, &m.data_weight, &scan, 0.05);
            let mut m = subdivide(m);
            flatten(&mut m);
            let rim = cap_rim(&m);
            surface::untangle(&mut m.positions, &m.triangles, &rim, 2, 12);
            let reference = smoothed(&m);
            (m, Vec::new(), reference)
        }
    };
    let (mut model, rounds, mut reference) = (model, rounds, reference);
    let ts = Instant::now();
    // The reference keeps the cap's flatness too.
    let mut refmesh = RigMesh {
        positions: std::mem::take(&mut reference),
        ..model.clone()
    };
    flatten(&mut refmesh);
    let rim = cap_rim(&model);
    let dominant: Vec<usize> = model
        .skin
        .iter()
        .map(|(j, w)| pose::dominant_bone(j, w))
        .collect();
    let names: Vec<String> = arm.bones().iter().map(|b| b.name.clone()).collect();
    let hand_bones: Vec<usize> = std::iter::once(rig.wrist)
        .chain(rig.metacarpal)
        .chain(rig.digit.iter().flatten().copied())
        .collect();
    // The safe pose: the fitted one with every finger in the template's own angles.
    let mut safe_overrides = overrides.clone();
    safe_overrides.digit_rotations = Default::default();
    let p_safe = pose::pose(&arm, &rig, &shaped, &input.keypoints, &safe_overrides)
        .unwrap_or_else(|_| p.clone());
    let safe = |v: usize, x: Vec3| -> Vec3 {
        let (j, w) = model.skin[v];
        let mut out = Vec3::ZERO;
        let mut total = 0.0;
        for k in 0..4 {
            if w[k] > 0.0 {
                let b = usize::from(j[k]);
                let (cur, to) = (&p.bones[b], &p_safe.bones[b]);
                let rest = cur.rest_head
                    + cur.stretch.inverse() * (cur.rotation.inverse() * (x - cur.head));
                out += w[k] * to.apply(rest);
                total += w[k];
            }
        }
        if total > 0.0 && out.is_finite() {
            out / total
        } else {
            x
        }
    };
    let repair = repair::repair(
        &mut model.positions,
        &model.triangles,
        &refmesh.positions,
        &rim,
        &dominant,
        &names,
        &safe,
        &hand_bones,
    );
    if repair.pairs_before > 0 {
        tracing::warn!("self-intersections repaired: {repair:?}");
        stages.push(StageRecord {
            stage: "repair".into(),
            rms_mm: 0.0,
            matched: repair.relaxed_vertices + repair.replaced_vertices,
            ms: ms(ts),
        });
    }
    let warnings = repair.warnings();
    stages.push(StageRecord {
        stage: "surface".into(),
        rms_mm: rounds.last().map_or(0.0, |r| r.rms_mm),
        matched: rounds.last().map_or(0, |r| r.matched),
        ms: ms(t),
    });
    let modifiers = arm
        .modifiers()
        .iter()
        .zip(coeffs.values(&arm))
        .map(|(m, v)| (m.name.clone(), v))
        .collect();
    Ok(FitResult {
        side: input.side,
        shape: shaped,
        modifiers,
        pose: p,
        posed,
        model,
        stages,
        rounds,
        method: settings.method,
        template: arm,
        repair,
        warnings,
        hand_search,
    })
    .inspect(|_| {
        tracing::debug!(
            "fit ({:?}): surface and repair {:.0} ms",
            settings.hand_choice,
            ms(t_all)
        );
    })
}

/// A Laplacian-smoothed copy of `m`'s positions (the repair's reference where the posed
/// template on the model's topology is not at hand).
fn smoothed(m: &RigMesh) -> Vec<Vec3> {
    let adj = surface::Adjacency::new(m.positions.len(), &m.triangles);
    let mut x = m.positions.clone();
    for _ in 0..10 {
        x = (0..x.len())
            .map(|v| {
                let nb = adj.of(v);
                let mean = nb.iter().map(|&u| x[u as usize]).sum::<Vec3>() / nb.len().max(1) as f32;
                0.5 * (x[v] + mean)
            })
            .collect();
    }
    x
}

/// Number of keypoints (re-exported for callers).
pub const KEYPOINTS: usize = KEYPOINT_COUNT;

/// Errors of [`fit_scan_dir`].
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Reading or checking the input.
    #[error(transparent)]
    Input(#[from] InputError),
    /// The template file.
    #[error(transparent)]
    Template(#[from] limbrig_template::AssetError),
    /// The fit.
    #[error(transparent)]
    Fit(#[from] FitError),
    /// Writing the model directory.
    #[error(transparent)]
    Write(#[from] model_dir::ModelDirError),
}

/// What [`fit_scan_dir`] did.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// The model directory and its `fit.json`.
    pub written: model_dir::Written,
    /// Wall time of the fit (after reading), milliseconds.
    pub fit_ms: f64,
    /// Wall time of reading the scan directory, milliseconds.
    pub read_ms: f64,
    /// Wall time of writing the model directory, milliseconds.
    pub write_ms: f64,
    /// Names of the keypoints the fit posed from the template (neither measured nor found on
    /// the scan).
    pub from_template: Vec<String>,
    /// What the fit had to do that the user should know (e.g. a repaired self-intersection:
    /// part of the model follows the posed template there, not the scan); also in `fit.json`.
    pub warnings: Vec<String>,
}

/// `limbrig fit SCAN_DIR --out DIR`: read a scan directory, fit, write the model directory
/// (atomically, never over anything). `template`: a template asset to use instead of the
/// built-in one of the scan's side. The entry point for callers that already hold a scan
/// directory; a session is registered first by the caller.
///
/// # Errors
/// [`RunError`]; nothing is written on any error.
pub fn fit_scan_dir(
    scan_dir: &std::path::Path,
    out: &std::path::Path,
    stages: bool,
    template: Option<&std::path::Path>,
    settings: &FitSettings,
) -> Result<RunReport, RunError> {
    fit_scan_dir_as(
        scan_dir,
        &scan_dir.display().to_string(),
        out,
        stages,
        template,
        settings,
    )
}

/// As [`fit_scan_dir`], with `scan_label` recorded in fit.json as the scan (e.g. a path
/// relative to the model directory, so a result directory can be moved).
///
/// # Errors
/// [`RunError`]; nothing is written on any error.
pub fn fit_scan_dir_as(
    scan_dir: &std::path::Path,
    scan_label: &str,
    out: &std::path::Path,
    stages: bool,
    template: Option<&std::path::Path>,
    settings: &FitSettings,
) -> Result<RunReport, RunError> {
    if std::fs::symlink_metadata(out).is_ok() {
        return Err(model_dir::ModelDirError::Exists(out.to_owned()).into());
    }
    let t = Instant::now();
    let input = input::read_scan_dir(scan_dir)?;
    let read_ms = ms(t);
    let arm = match template {
        Some(p) => TemplateArm::load(p)?,
        None => limbrig_template::builtin(input.side)?,
    };
    let t = Instant::now();
    let result = fit_with(&input, arm, settings)?;
    let fit_ms = ms(t);
    let t = Instant::now();
    let mut timings: Vec<(String, f64)> = vec![("read".into(), read_ms)];
    timings.extend(result.stages.iter().map(|s| (s.stage.clone(), s.ms)));
    timings.push(("fit".into(), fit_ms));
    let written = model_dir::write(&result, &input, scan_label, out, stages, &timings)?;
    let from_template = (0..KEYPOINT_COUNT)
        .filter(|&i| result.pose.sources[i] == KeypointUse::Template)
        .map(|i| limbrig_geometry::keypoints::KEYPOINT_NAMES[i].to_owned())
        .collect();
    Ok(RunReport {
        written,
        fit_ms,
        read_ms,
        write_ms: ms(t),
        from_template,
        warnings: result.warnings.clone(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const PASS: bool = false;
    const FAIL: bool = true;

    #[test]
    fn the_closer_passing_fit_is_kept() {
        assert_eq!(
            choose_fit((PASS, 0.3e-3), Some((PASS, 0.2e-3))),
            Choice::Keep(Which::Second)
        );
        assert_eq!(
            choose_fit((PASS, 0.2e-3), Some((PASS, 0.8e-3))),
            Choice::Keep(Which::First)
        );
        // A tie keeps the first.
        assert_eq!(
            choose_fit((PASS, 0.2e-3), Some((PASS, 0.2e-3))),
            Choice::Keep(Which::First)
        );
    }

    #[test]
    fn a_passing_fit_beats_a_closer_failing_one() {
        assert_eq!(
            choose_fit((FAIL, 0.1e-3), Some((PASS, 0.9e-3))),
            Choice::Keep(Which::Second)
        );
        assert_eq!(
            choose_fit((PASS, 0.9e-3), Some((FAIL, 0.1e-3))),
            Choice::Keep(Which::First)
        );
        // A model whose mesh could not be measured (infinite RMS) but passes still wins.
        assert_eq!(
            choose_fit((FAIL, 0.1e-3), Some((PASS, f64::INFINITY))),
            Choice::Keep(Which::Second)
        );
    }

    #[test]
    fn the_fallback_runs_only_when_the_kept_fit_fails() {
        // Both fail: the closer is the one kept should the fallback fail too.
        assert_eq!(
            choose_fit((FAIL, 0.5e-3), Some((FAIL, 0.4e-3))),
            Choice::Fallback(Which::Second)
        );
        assert_eq!(
            choose_fit((FAIL, 0.4e-3), Some((FAIL, 0.5e-3))),
            Choice::Fallback(Which::First)
        );
        // One fit only.
        assert_eq!(
            choose_fit((FAIL, 0.0), None),
            Choice::Fallback(Which::First)
        );
        assert_eq!(choose_fit((PASS, 0.0), None), Choice::Keep(Which::First));
        // The fallback's model replaces the kept one only when it passes, however close.
        assert!(fallback_replaces((PASS, 2e-3)));
        assert!(!fallback_replaces((FAIL, 0.1e-3)));
    }
}
