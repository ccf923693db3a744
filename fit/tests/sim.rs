//! The fit on the simulator's patients, scored against their true surface and the scan.
//!
//! Each fixture renders a six-acquisition session of a sim patient (see `common::simscan`) and
//! fits it once; the tests share the fits. Seeds: the fit was tuned on healthy right seed 1;
//! these use other seeds (healthy right 3, sports-injury left 4, stroke right 5).

#![allow(clippy::unwrap_used, clippy::print_stderr)]

mod common;

use std::collections::HashMap;
use std::sync::OnceLock;

use common::score::{Score, score};
use common::simscan::{SimScan, keypoint_model, sim_scan};
use glam::{Mat4, Quat, Vec3};
use limbrig_fit::{FitInput, FitResult, FitSettings, KeypointSource, fit};
use limbrig_sim::patient::{Preset, Side};

struct Case {
    scan: SimScan,
    input: FitInput,
    fit: FitResult,
    score: Score,
}

fn side_of(s: Side) -> limbrig_template::Side {
    match s {
        Side::Left => limbrig_template::Side::Left,
        Side::Right => limbrig_template::Side::Right,
    }
}

fn make(preset: Preset, side: Side, seed: u64) -> Case {
    let scan = sim_scan(preset, side, seed, keypoint_model(preset));
    let input = FitInput {
        points: scan.cloud.positions().to_vec(),
        normals: scan.cloud.normals().unwrap().to_vec(),
        keypoints: scan.keypoints,
        sources: std::array::from_fn(|i| {
            if scan.keypoints[i].is_some() {
                KeypointSource::Measured
            } else {
                KeypointSource::Missing
            }
        }),
        side: side_of(side),
        forearm_axis: None,
    };
    let fit = fit(&input, &FitSettings::default()).unwrap();
    let score = score(&fit, &scan.truth, &input.points, &input.keypoints);
    eprintln!("{preset:?} {side:?} seed {seed}: {score}");
    Case {
        scan,
        input,
        fit,
        score,
    }
}

fn healthy() -> &'static Case {
    static C: OnceLock<Case> = OnceLock::new();
    C.get_or_init(|| make(Preset::Healthy, Side::Right, 3))
}

fn sports() -> &'static Case {
    static C: OnceLock<Case> = OnceLock::new();
    C.get_or_init(|| make(Preset::SportsInjury, Side::Left, 4))
}

fn stroke() -> &'static Case {
    static C: OnceLock<Case> = OnceLock::new();
    C.get_or_init(|| make(Preset::Stroke, Side::Right, 5))
}

fn cases() -> [&'static Case; 3] {
    [healthy(), sports(), stroke()]
}

#[test]
fn every_model_is_watertight_oriented_one_piece_and_weighted() {
    for c in cases() {
        let k = limbrig_fit::check::check(&c.fit.model);
        assert!(k.ok(), "{:?}: {k:?}", c.scan.preset);
        assert!(k.vertices > 20_000, "{k:?}");
        for (j, w) in &c.fit.model.skin {
            let s: f32 = w.iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "{w:?}");
            assert!(
                j.iter()
                    .all(|&b| usize::from(b) < c.fit.template.bones().len())
            );
        }
    }
}

#[test]
fn the_shoulder_cap_is_closed_and_flat() {
    for c in cases() {
        let cap: Vec<Vec3> = c
            .fit
            .model
            .positions
            .iter()
            .zip(&c.fit.model.cap)
            .filter(|(_, k)| **k)
            .map(|(p, _)| *p)
            .collect();
        assert!(cap.len() > 50, "{}", cap.len());
        let centre = cap.iter().sum::<Vec3>() / cap.len() as f32;
        let axis = (c.fit.pose.keypoints[22] - c.fit.pose.keypoints[21]).normalize();
        let worst = cap
            .iter()
            .map(|p| (*p - centre).dot(axis).abs())
            .fold(0.0, f32::max);
        assert!(worst < 2e-4, "cap off its plane by {} mm", worst * 1e3);
    }
}

/// Bounds asserted per case, mm: arm, forearm, hand, hidden, |scan mean|, scan std. Issue 15's
/// targets are 0.5, 0.5, 1.0, 1.5, 0.3, 0.6; where a bound here is looser, the closing note says
/// what is measured and why (the sim's upper arm and elbow, the stroke fist).
fn bounds(preset: Preset) -> [f64; 6] {
    match preset {
        // Round 2 (upper-arm prior): arm 1.5-1.6, hidden 2.35-2.6 measured; were 3.5 / 4.5.
        // Round 4 (the elbow's prior): arm 0.95, hidden 2.02 measured (without it 1.52 / 2.46);
        // were 2.2 / 3.0.
        // Round 5 (the cone's hinge and taper pulls): arm 0.95, hidden 1.64 measured; were
        // 1.3 / 2.3.
        // Round 6 (the cone's centre along the hinge, the elbow's back bridged): arm 0.76,
        // hidden 1.50 measured; were 1.05 / 1.8.
        Preset::Stroke => [0.9, 1.0, 3.5, 1.65, 0.6, 3.0],
        // Round 3 (the fingertip convention): hand 0.16 / 0.19, scan std 0.14 / 0.16 measured
        // (healthy right 3, sports-injury left 4); were 0.80 / 0.95 and 0.39 / 0.50 with the
        // tips mapped onto the template's joint cubes, bounds 1.0 and 0.6.
        // Round 4 (the elbow's prior): arm 1.13 / 0.95, hidden 1.62 / 1.43 measured; without
        // it (`FitSettings::elbow_prior` false) arm 1.65 / 1.52, hidden 2.36 / 2.29; were 2.2 / 3.0.
        // Round 5 (the cone's hinge and taper pulls): arm 1.12 / 0.95, hidden 1.60 / 1.44
        // measured (the fixtures' cones were close already: round 4 1.13 / 0.95, 1.62 / 1.43);
        // were 1.3 / 1.8.
        // Round 6 (the cone's centre along the hinge, the elbow's back bridged): arm 0.99 /
        // 0.73, hidden 1.41 / 1.14 measured; were 1.2 / 1.7.
        _ => [1.1, 1.0, 0.4, 1.55, 0.3, 0.3],
    }
}

#[test]
fn the_model_is_close_to_the_true_surface() {
    for c in cases() {
        let s = &c.score;
        let b = bounds(c.scan.preset);
        let name = format!("{:?} {:?} seed {}", c.scan.preset, c.scan.side, c.scan.seed);
        for (r, region) in common::score::REGIONS.iter().enumerate() {
            assert!(s.rms_mm[r] <= b[r], "{name}: {region} {s}");
        }
    }
}

#[test]
fn the_model_matches_the_scan_as_the_paper_measures() {
    for c in cases() {
        let s = &c.score;
        let b = bounds(c.scan.preset);
        assert!(s.scan_mean_mm.abs() <= b[4], "{:?}: {s}", c.scan.preset);
        assert!(s.scan_std_mm <= b[5], "{:?}: {s}", c.scan.preset);
    }
}

#[test]
fn joints_sit_on_the_keypoints_they_were_fitted_to() {
    for c in cases() {
        assert!(
            c.score.joint_max_mm <= 3.0,
            "{:?}: {}",
            c.scan.preset,
            c.score
        );
        // And the bone ends written to the rig are those joints.
        let arm = &c.fit.template;
        let sfx = arm.side().bone_suffix();
        let joint =
            |bone: &str| c.fit.pose.joints[arm.bone_index(&format!("{bone}{sfx}")).unwrap()];
        for (k, p) in c.input.keypoints.iter().enumerate() {
            let Some(p) = p else { continue };
            let at = match k {
                21 => joint("lowerarm01").0,
                22 => joint("upperarm01").0,
                0 => joint("wrist").0,
                _ => continue,
            };
            assert!(at.distance(*p) < 3e-3, "keypoint {k}");
        }
    }
}

#[test]
fn missing_keypoints_say_where_they_came_from() {
    let c = stroke();
    // The stroke fist has no hand landmarks: the wrist comes from the scan, the rest from the
    // scan's ICP or the template, and the output says which.
    for k in 0..21 {
        assert_ne!(
            c.fit.pose.sources[k],
            limbrig_fit::KeypointUse::Measured,
            "{k}"
        );
    }
    assert_eq!(c.fit.pose.sources[21], limbrig_fit::KeypointUse::Measured);
    // ... and the model says so in its warnings; a hand with its landmarks does not.
    let no_landmarks = limbrig_fit::NO_HAND_LANDMARKS_WARNING;
    assert!(c.fit.warnings.iter().any(|w| w == no_landmarks));
    let h = healthy();
    assert!(h.fit.warnings.iter().all(|w| w != no_landmarks));
    assert!(
        h.fit
            .pose
            .sources
            .iter()
            .all(|s| *s == limbrig_fit::KeypointUse::Measured)
    );
    // The stroke hand comes out posed as scanned: the fingertips near the truth's.
    let worst = [8usize, 12, 16]
        .iter()
        .map(|&k| c.fit.pose.keypoints[k].distance(c.scan.true_keypoints[k]))
        .fold(0.0, f32::max);
    eprintln!(
        "stroke fingertips within {:.1} mm of the truth",
        worst * 1e3
    );
    assert!(worst < 0.025, "{} mm", worst * 1e3);
}

fn read_glb(bytes: &[u8]) -> (gltf::Document, Vec<u8>) {
    let g = gltf::Gltf::from_slice(bytes).unwrap();
    let blob = g.blob.clone().unwrap();
    (g.document, blob)
}

#[test]
fn the_model_directory_round_trips_and_is_never_overwritten() {
    let c = healthy();
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("model");
    let w = limbrig_fit::model_dir::write(&c.fit, &c.input, "scan", &out, true, &[]).unwrap();
    for f in [
        "model.glb",
        "model.stl",
        "model.ply",
        "keypoints.json",
        "fit.json",
        "posed.glb",
        "posed.ply",
        "model.png",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    assert!(w.checks.ok());
    assert!(!root.path().join("model.partial").exists());
    // Never over an existing directory, and the existing one is untouched.
    let before = std::fs::read(out.join("model.glb")).unwrap();
    let e = limbrig_fit::model_dir::write(&c.fit, &c.input, "scan", &out, false, &[]).unwrap_err();
    assert!(e.to_string().contains("exists"), "{e}");
    assert_eq!(std::fs::read(out.join("model.glb")).unwrap(), before);

    // STL: millimetres, one facet per triangle.
    let stl = std::fs::read(out.join("model.stl")).unwrap();
    let n = u32::from_le_bytes([stl[80], stl[81], stl[82], stl[83]]) as usize;
    assert_eq!(n, c.fit.model.triangles.len());
    assert_eq!(stl.len(), 84 + 50 * n);
    let x0 = f32::from_le_bytes([stl[96], stl[97], stl[98], stl[99]]);
    let v0 = c.fit.model.positions[c.fit.model.triangles[0][0] as usize];
    assert!((x0 - v0.x * 1000.0).abs() < 1e-3);
    // PLY: the same mesh in metres.
    let ply = limbrig_geometry::read_ply_mesh(out.join("model.ply")).unwrap();
    assert_eq!(ply.vertices(), c.fit.model.positions.as_slice());
    // keypoints.json in the scan-dir format, every entry marked.
    let kp: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("keypoints.json")).unwrap()).unwrap();
    let (parsed, _) =
        limbrig_fit::input::parse_keypoints(&kp, &out.join("keypoints.json")).unwrap();
    assert!(parsed.iter().all(Option::is_some));
    let fj: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("fit.json")).unwrap()).unwrap();
    assert_eq!(fj["format"], "limbrig-fit/1");
    assert_eq!(
        fj["joints"].as_array().unwrap().len(),
        c.fit.template.bones().len()
    );

    // glTF: the mesh, the template's bones and hierarchy, bind pose = the scanned pose.
    let bytes = std::fs::read(out.join("model.glb")).unwrap();
    let (doc, blob) = read_glb(&bytes);
    let get = |b: gltf::Buffer<'_>| (b.index() == 0).then_some(blob.as_slice());
    let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
    let reader = prim.reader(get);
    let pos: Vec<Vec3> = reader.read_positions().unwrap().map(Vec3::from).collect();
    assert_eq!(pos, c.fit.model.positions);
    let joints: Vec<[u16; 4]> = reader.read_joints(0).unwrap().into_u16().collect();
    let weights: Vec<[f32; 4]> = reader.read_weights(0).unwrap().into_f32().collect();
    let node = doc.nodes().find(|n| n.skin().is_some()).unwrap();
    let skin = node.skin().unwrap();
    let jn: Vec<gltf::Node<'_>> = skin.joints().collect();
    let arm = &c.fit.template;
    let mut parent_of: HashMap<usize, usize> = HashMap::new();
    for n in doc.nodes() {
        for ch in n.children() {
            parent_of.insert(ch.index(), n.index());
        }
    }
    for (b, bone) in arm.bones().iter().enumerate() {
        assert_eq!(jn[b].name(), Some(bone.name.as_str()));
        let expect = bone.parent.map(|p| jn[usize::from(p)].index());
        assert_eq!(
            parent_of.get(&jn[b].index()).copied(),
            expect,
            "{}",
            bone.name
        );
    }
    let ibm: Vec<Mat4> = skin
        .reader(get)
        .read_inverse_bind_matrices()
        .unwrap()
        .map(|m| Mat4::from_cols_array_2d(&m))
        .collect();
    let local: Vec<Mat4> = jn
        .iter()
        .map(|n| Mat4::from_cols_array_2d(&n.transform().matrix()))
        .collect();
    let world = |local: &[Mat4]| {
        let mut w: Vec<Mat4> = Vec::new();
        for (b, bone) in arm.bones().iter().enumerate() {
            w.push(match bone.parent {
                Some(p) => w[usize::from(p)] * local[b],
                None => local[b],
            });
        }
        w
    };
    let skinned = |w: &[Mat4]| -> Vec<Vec3> {
        pos.iter()
            .enumerate()
            .map(|(v, p)| {
                let mut m = Mat4::ZERO;
                for k in 0..4 {
                    let b = usize::from(joints[v][k]);
                    m += (w[b] * ibm[b]) * weights[v][k];
                }
                m.transform_point3(*p)
            })
            .collect()
    };
    // Bind pose: skinning with the rest skeleton gives the mesh back.
    let rest = skinned(&world(&local));
    let worst = rest
        .iter()
        .zip(&pos)
        .map(|(a, b)| a.distance(*b))
        .fold(0.0, f32::max);
    assert!(worst < 1e-5, "bind pose off by {worst} m");
    // Turning the wrist moves the fingers and not the upper arm.
    let wrist = arm
        .bone_index(&format!("wrist{}", arm.side().bone_suffix()))
        .unwrap();
    let mut turned = local.clone();
    turned[wrist] = local[wrist] * Mat4::from_quat(Quat::from_rotation_x(0.5));
    let moved = skinned(&world(&turned));
    let tip = c.fit.pose.keypoints[12];
    let upper = c.fit.pose.keypoints[22];
    let near = |q: Vec3| {
        (0..pos.len())
            .min_by(|&a, &b| pos[a].distance(q).total_cmp(&pos[b].distance(q)))
            .unwrap()
    };
    let (vt, vu) = (
        near(tip),
        near(upper + (c.fit.pose.keypoints[21] - upper) * 0.3),
    );
    assert!(moved[vt].distance(pos[vt]) > 0.02, "the fingertip moved");
    assert!(moved[vu].distance(pos[vu]) < 1e-6, "the upper arm stayed");
}

#[test]
fn the_hand_keypoints_tell_left_from_right() {
    use limbrig_fit::input::{InputError, hand_side};
    let (h, s) = (healthy(), sports());
    assert_eq!(
        hand_side(&h.input.keypoints),
        Some(limbrig_template::Side::Right)
    );
    assert_eq!(
        hand_side(&s.input.keypoints),
        Some(limbrig_template::Side::Left)
    );
    // A right hand's keypoints said to be a left arm's: a named error, before any fitting.
    let mut wrong = h.input.clone();
    wrong.side = limbrig_template::Side::Left;
    let e = fit(&wrong, &FitSettings::default()).unwrap_err();
    assert!(
        matches!(
            e,
            limbrig_fit::FitError::Input(InputError::WrongHand {
                expected: "left",
                found: "right"
            })
        ),
        "{e}"
    );
}

/// A folded hand (the stroke demos' failure before round 3: the posed fingers pushed into each
/// other, 75-121 self-intersecting pairs, nothing written): the middle finger's distal half
/// moved into the ring finger. The repair moves it back toward the posed template, the model
/// passes every check, is written, and `fit.json` says what was done.
#[test]
fn a_folded_hand_is_repaired_and_written() {
    let c = healthy();
    let mut fit = c.fit.clone();
    let rig = limbrig_fit::pose::Rig::new(&fit.template).unwrap();
    let bones = [rig.digit[2][1], rig.digit[2][2]];
    let shift = fit.pose.keypoints[16] - fit.pose.keypoints[12];
    let mut moved = 0;
    for (x, (j, w)) in fit.model.positions.iter_mut().zip(&fit.model.skin) {
        let on: f32 = (0..4)
            .filter(|&k| bones.contains(&usize::from(j[k])))
            .map(|k| w[k])
            .sum();
        if on > 0.5 {
            *x += shift * 0.8;
            moved += 1;
        }
    }
    assert!(moved > 100, "{moved}");
    let before = limbrig_fit::check::self_intersections(&fit.model.positions, &fit.model.triangles);
    assert!(before > 20, "the fold makes {before} pairs");
    // The reference: the unfolded model (in the fit, the posed template on this topology).
    let reference = c.fit.model.positions.clone();
    let dominant: Vec<usize> = fit
        .model
        .skin
        .iter()
        .map(|(j, w)| usize::from(j[(0..4).max_by(|&a, &b| w[a].total_cmp(&w[b])).unwrap()]))
        .collect();
    let names: Vec<String> = fit
        .template
        .bones()
        .iter()
        .map(|b| b.name.clone())
        .collect();
    let fixed: Vec<bool> = fit.model.cap.clone();
    let rec = limbrig_fit::repair::repair(
        &mut fit.model.positions,
        &fit.model.triangles,
        &reference,
        &fixed,
        &dominant,
        &names,
        &|_, x| x,
        &[],
    );
    eprintln!("{rec:?}");
    assert_eq!(rec.pairs_before, before);
    assert_eq!(rec.pairs_left, 0, "{rec:?}");
    fit.warnings = rec.warnings();
    fit.repair = rec;
    assert!(!fit.warnings.is_empty());
    let k = limbrig_fit::check::check(&fit.model);
    assert!(k.ok(), "{k:?}");
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("model");
    let w = limbrig_fit::model_dir::write(&fit, &c.input, "scan", &out, false, &[]).unwrap();
    assert!(w.checks.ok());
    assert!(out.join("model.glb").is_file());
    assert_eq!(w.fit_json["repair"]["pairs_before"], before);
    assert_eq!(
        w.fit_json["warnings"].as_array().unwrap().len(),
        fit.warnings.len()
    );
    // The repaired finger is back near where the fit had it (not left in the ring finger).
    let worst = fit
        .model
        .positions
        .iter()
        .zip(&reference)
        .map(|(a, b)| a.distance(*b))
        .fold(0.0f32, f32::max);
    assert!(worst < shift.length() * 0.5, "{} mm", worst * 1e3);
}
