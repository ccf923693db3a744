//! Fusing the ring's cameras' 3D landmarks into one set per acquisition.

use crate::backend::NUM_LANDMARKS;
use crate::lift::{Hand3d, Landmark3d};

/// The thumb CMC's index in MediaPipe order.
const THUMB_CMC: usize = 1;

/// Fusion settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FuseConfig {
    /// A camera's landmark farther than this (metres) from the cameras' median is an outlier,
    /// so two views must lie within twice this of each other. On the simulated ring (healthy
    /// preset, seeds 1-6), two views of a landmark both within 6 mm of the truth lie 5 mm apart
    /// (median) and 8.5 mm (95th percentile); pairs farther apart hold a misplaced landmark
    /// three times in four. With 12 mm allowed, a few pairs that were both wrong by 11-18 mm
    /// got through; 10 mm keeps 85 % as many landmarks and lets none of them through.
    pub outlier_m: f32,
    /// Fewest cameras that must agree on a landmark (within `outlier_m` of their median) for it
    /// to count. A landmark only one camera saw cannot be cross-checked; on the simulated ring
    /// such landmarks are wrong by more than 10 mm about half the time (a finger the network
    /// put on the wrong digit, a hidden joint guessed), so by default they are NaN.
    pub min_cameras: usize,
    /// Fewest cameras that must agree on the thumb CMC. MediaPipe reads it distal of the
    /// trapeziometacarpal joint by a view-dependent amount (on the simulated ring 2 mm from one
    /// side and 12 mm from the other after [`crate::LiftConfig::anatomical_thumb_cmc`]), so two
    /// views that agree can both be wrong by more than 10 mm: by default all three cameras must
    /// agree. (The wrist, read distal too, is moved to its joint centre by
    /// [`crate::LiftConfig::wrist_distal_m`] and needs only [`Self::min_cameras`].)
    pub min_cameras_thumb_cmc: usize,
    /// Check each camera's hand and the fused hand against anatomy ([`check_anatomy`]) and
    /// drop what does not fit. Checking each camera first matters: a camera that read the hand
    /// wrongly can agree with another by chance on one landmark that its own skeleton shows to
    /// be out of place (a pinky PIP 52 mm from its MCP).
    pub anatomy: bool,
}

impl Default for FuseConfig {
    fn default() -> Self {
        Self {
            outlier_m: 0.005,
            min_cameras: 2,
            min_cameras_thumb_cmc: 3,
            anatomy: true,
        }
    }
}

/// One acquisition's landmarks, ring frame, fused across cameras.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FusedHand {
    /// The 21 landmarks in MediaPipe order; NaN where no camera saw the landmark.
    pub landmarks: [Landmark3d; NUM_LANDMARKS],
    /// How many cameras' values were averaged into each landmark (0 = not found).
    pub cameras: [u8; NUM_LANDMARKS],
}

impl FusedHand {
    /// How many landmarks have a position.
    #[must_use]
    pub fn found(&self) -> usize {
        self.landmarks.iter().filter(|l| l.is_found()).count()
    }
}

fn median(values: &mut [f32]) -> f32 {
    values.sort_by(f32::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Fuse with the default [`FuseConfig`].
#[must_use]
pub fn fuse(hands: &[Hand3d]) -> FusedHand {
    fuse_with(hands, &FuseConfig::default())
}

/// Fuse the cameras' landmarks: per landmark, the score-weighted mean of the cameras within
/// `outlier_m` of the component-wise median; NaN when fewer than `min_cameras` agree (one view
/// alone, two views farther apart than `2 * outlier_m`, three all apart), NaN for a landmark
/// implausibly far from its parent joint (a bone longer than a hand's), and NaN for landmarks
/// the anatomy check rejects.
#[must_use]
pub fn fuse_with(hands: &[Hand3d], config: &FuseConfig) -> FusedHand {
    let mut out = FusedHand {
        landmarks: [Landmark3d::MISSING; NUM_LANDMARKS],
        cameras: [0; NUM_LANDMARKS],
    };
    let checked: Vec<[Landmark3d; NUM_LANDMARKS]> = hands
        .iter()
        .map(|h| {
            let mut l = h.landmarks;
            reject_implausible_bones(&mut l);
            if config.anatomy {
                check_anatomy(&mut l);
            }
            l
        })
        .collect();
    for i in 0..NUM_LANDMARKS {
        let seen: Vec<Landmark3d> = checked
            .iter()
            .map(|h| h[i])
            .filter(|l| l.is_found() && l.score > 0.0)
            .collect();
        if seen.is_empty() {
            continue;
        }
        let mut med = [0.0f32; 3];
        for (axis, m) in med.iter_mut().enumerate() {
            let mut v: Vec<f32> = seen.iter().map(|l| l.position[axis]).collect();
            *m = median(&mut v);
        }
        let kept: Vec<Landmark3d> = seen
            .iter()
            .copied()
            .filter(|l| distance(l.position, med) <= config.outlier_m)
            .collect();
        let need = if i == THUMB_CMC {
            config.min_cameras_thumb_cmc
        } else {
            config.min_cameras
        };
        if kept.is_empty() || kept.len() < need {
            // The cameras disagree and no majority says which is right, or no second camera
            // confirms it: better unknown than wrong by centimetres.
            continue;
        }
        let total: f32 = kept.iter().map(|l| l.score).sum();
        let mut p = [0.0f32; 3];
        for l in &kept {
            for (pa, la) in p.iter_mut().zip(&l.position) {
                *pa += la * l.score / total;
            }
        }
        out.landmarks[i] = Landmark3d {
            position: p,
            score: kept.iter().map(|l| l.score).fold(0.0, f32::max),
        };
        out.cameras[i] = kept.len() as u8;
    }
    reject_implausible_bones(&mut out.landmarks);
    if config.anatomy {
        check_anatomy(&mut out.landmarks);
    }
    for (l, c) in out.landmarks.iter().zip(&mut out.cameras) {
        if !l.is_found() {
            *c = 0;
        }
    }
    out
}

/// The landmark each landmark hangs from in the hand skeleton (the wrist for the CMC/MCPs).
pub const PARENT: [usize; NUM_LANDMARKS] = [
    0, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19,
];

/// Longest plausible distance from a landmark to its parent, metres: a large adult hand's
/// wrist -> MCP reaches ~110 mm, its longest phalanx (joint centre to joint centre, or to the
/// tip) ~55 mm.
fn max_bone_m(i: usize) -> f32 {
    if PARENT[i] == 0 { 0.13 } else { 0.06 }
}

/// A landmark seen by one camera cannot be cross-checked; one farther from its nearest found
/// ancestor than the bones between them can reach is a wrong detection: drop it. Landmarks are
/// checked root first, so a dropped one is not used to judge its children.
fn reject_implausible_bones(hand: &mut [Landmark3d; NUM_LANDMARKS]) {
    for (i, &parent) in PARENT.iter().enumerate().skip(1) {
        if !hand[i].is_found() {
            continue;
        }
        let (mut reach, mut a) = (max_bone_m(i), parent);
        while !hand[a].is_found() && a != 0 {
            reach += max_bone_m(a);
            a = PARENT[a];
        }
        let anc = hand[a];
        if anc.is_found() && distance(hand[i].position, anc.position) > reach {
            hand[i] = Landmark3d::MISSING;
        }
    }
}

/// Typical adult bone lengths, joint centre to joint centre (to the tip for a distal phalanx),
/// millimetres, for the bone from [`PARENT`]`[i]` to `i`: wrist to the thumb CMC, the finger
/// MCPs (carpus + metacarpal); thumb metacarpal, proximal and distal phalanges; each finger's
/// proximal, middle and distal phalanges. Only the proportions are used.
const TYPICAL_BONE_MM: [f32; NUM_LANDMARKS] = [
    0.0, // wrist (root)
    30.0, 46.0, 32.0, 27.0, // thumb: wrist-CMC, metacarpal, proximal, distal
    88.0, 40.0, 23.0, 20.0, // index: wrist-MCP, proximal, middle, distal
    88.0, 45.0, 28.0, 21.0, // middle
    85.0, 42.0, 26.0, 20.0, // ring
    78.0, 33.0, 19.0, 18.0, // pinky
];

/// A bone this much shorter or longer than typical (after scaling to the hand) is wrong:
/// individual proportions vary by ~10-15%, a misplaced landmark by far more. The lower bound
/// catches a fingertip the network draws short in every view (a thumb tip 15-17 mm from its
/// IP against a true 26 mm, 13 mm off in all three cameras of one simulated acquisition); on
/// nine simulated sessions it costs 5 % of the landmarks found, none of them wrong.
const BONE_RATIO_RANGE: [f32; 2] = [0.75, 1.4];

/// Largest bend at a finger joint between one bone and the next, degrees: anatomical flexion
/// reaches ~90 deg at the MCP, ~110 at the PIP and ~90 at the DIP; a landmark that folds the
/// chain back on itself is out of order.
const MAX_BEND_DEG: f32 = 120.0;

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// The pose-consistency check on one hand (a camera's or the fused one): bones must have anatomical proportions (each
/// bone's length over its typical length within [`BONE_RATIO_RANGE`] of the hand's median
/// ratio) and each digit's joints must follow one another along the chain (no bend beyond
/// [`MAX_BEND_DEG`]). While any bone fails, the landmark touching the most failing bones
/// (the distal one on a tie) is dropped to NaN, and the hand is checked again. Needs at least
/// four found bones to know the hand's scale; with fewer it leaves the hand as it is.
pub fn check_anatomy(hand: &mut [Landmark3d; NUM_LANDMARKS]) {
    loop {
        let found = |i: usize| hand[i].is_found();
        let pos = |i: usize| hand[i].position;
        let bones: Vec<(usize, f32)> = (1..NUM_LANDMARKS)
            .filter(|&i| found(i) && found(PARENT[i]))
            .map(|i| {
                (
                    i,
                    distance(pos(i), pos(PARENT[i])) * 1e3 / TYPICAL_BONE_MM[i],
                )
            })
            .collect();
        if bones.len() < 4 {
            return;
        }
        let mut ratios: Vec<f32> = bones.iter().map(|b| b.1).collect();
        let scale = median(&mut ratios);
        if !(scale.is_finite() && scale > 0.0) {
            return;
        }
        let mut bad = [0u32; NUM_LANDMARKS];
        for &(i, r) in &bones {
            let r = r / scale;
            if !(BONE_RATIO_RANGE[0]..=BONE_RATIO_RANGE[1]).contains(&r) {
                bad[i] += 1;
                bad[PARENT[i]] += 1;
            }
        }
        // Joint order along each digit: parent -> joint -> child must not fold back.
        let cos_max = MAX_BEND_DEG.to_radians().cos();
        for digit in 0..5 {
            let base = 1 + digit * 4;
            for b in base + 1..base + 3 {
                let (a, c) = (b - 1, b + 1);
                if !(found(a) && found(b) && found(c)) {
                    continue;
                }
                let (u, v) = (sub(pos(b), pos(a)), sub(pos(c), pos(b)));
                let dot = u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
                let norms = distance(pos(b), pos(a)) * distance(pos(c), pos(b));
                if norms > 0.0 && dot / norms < cos_max {
                    bad[c] += 1;
                    bad[b] += 1;
                }
            }
        }
        let worst = (0..NUM_LANDMARKS)
            .filter(|&i| bad[i] > 0)
            .max_by_key(|&i| (bad[i], i));
        let Some(worst) = worst else {
            return;
        };
        hand[worst] = Landmark3d::MISSING;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hand(p: [f32; 3], score: f32) -> Hand3d {
        Hand3d {
            landmarks: [Landmark3d { position: p, score }; NUM_LANDMARKS],
        }
    }

    #[test]
    fn weighted_mean_rejects_the_outlier_and_keeps_nan_for_unseen() {
        let mut a = hand([0.100, 0.0, 0.0], 1.0);
        let b = hand([0.104, 0.0, 0.0], 0.5);
        let c = hand([0.200, 0.0, 0.0], 1.0); // 10 cm off
        a.landmarks[3] = Landmark3d::MISSING;
        let f = fuse(&[a.clone(), b.clone(), c]);
        let x = f.landmarks[5].position[0];
        assert!((x - (0.100 + 0.104 * 0.5) / 1.5).abs() < 1e-6, "{x}");
        assert_eq!(f.cameras[5], 2);
        // The thumb CMC needs all three cameras to agree: two are not enough. The wrist needs two.
        assert!(f.landmarks[0].is_found() && !f.landmarks[1].is_found());
        assert_eq!(f.cameras[0], 2);
        let all = fuse(&[a, b.clone(), b]);
        assert!(all.landmarks[1].is_found());
        assert_eq!(all.cameras[1], 3);
        // Landmark 3: a is missing; b and c disagree by 10 cm with no majority: unknown.
        assert!(!f.landmarks[3].is_found());
        assert_eq!(f.cameras[3], 0);
        // By default a landmark needs two cameras: one camera alone gives nothing.
        assert_eq!(fuse(&[hand([0.1, 0.0, 0.0], 1.0)]).found(), 0);
        // One camera's landmark 8 lands 30 cm from its parent 7: not a hand, dropped.
        let mut e = hand([0.1, 0.0, 0.0], 1.0);
        e.landmarks[8].position = [0.4, 0.0, 0.0];
        let single = FuseConfig {
            min_cameras: 1,
            min_cameras_thumb_cmc: 1,
            anatomy: false,
            ..FuseConfig::default()
        };
        let f = fuse_with(&[e], &single);
        assert!(!f.landmarks[8].is_found());
        assert_eq!(f.found(), NUM_LANDMARKS - 1);
        let none = fuse(&[Hand3d::missing(), Hand3d::missing()]);
        assert_eq!(fuse_with(&[Hand3d::missing()], &single).found(), 0);
        assert_eq!(none.found(), 0);
        assert!(none.landmarks.iter().all(|l| l.position[0].is_nan()));
        assert_eq!(none.landmarks.len(), NUM_LANDMARKS);
    }

    /// A flat open hand (palm in the x-y plane, fingers along +x) with the typical bone
    /// lengths scaled by `scale`, as a fused hand.
    fn open_hand(scale: f32) -> FusedHand {
        let mut p = [[0.0f32; 3]; NUM_LANDMARKS];
        let spread = [0.5f32, 0.15, 0.0, -0.15, -0.3]; // radians from +x, thumb first
        for (digit, angle) in spread.iter().enumerate() {
            let dir = [angle.cos(), angle.sin(), 0.0];
            let mut at = [0.0f32; 3];
            for j in 0..4 {
                let i = 1 + digit * 4 + j;
                let len = TYPICAL_BONE_MM[i] * 1e-3 * scale;
                at = [at[0] + dir[0] * len, at[1] + dir[1] * len, at[2]];
                p[i] = at;
            }
        }
        FusedHand {
            landmarks: p.map(|position| Landmark3d {
                position,
                score: 0.9,
            }),
            cameras: [2; NUM_LANDMARKS],
        }
    }

    #[test]
    fn anatomy_keeps_plausible_hands_of_any_size_and_drops_what_does_not_fit() {
        for scale in [0.75, 1.0, 1.25] {
            let mut h = open_hand(scale);
            check_anatomy(&mut h.landmarks);
            assert_eq!(h.found(), NUM_LANDMARKS, "scale {scale}");
        }
        // The ring DIP put 40 mm beyond its PIP (a middle phalanx of 26 mm): dropped, the
        // rest kept (the ring tip then hangs 26+20 mm from the PIP, within range).
        let mut h = open_hand(1.0);
        h.landmarks[15].position[0] += 0.040;
        check_anatomy(&mut h.landmarks);
        assert!(!h.landmarks[15].is_found());
        assert_eq!(h.found(), NUM_LANDMARKS - 1);
        // The index tip folded back onto the middle phalanx (the chain out of order): dropped.
        let mut h = open_hand(1.0);
        let (dip, pip) = (h.landmarks[7].position, h.landmarks[6].position);
        h.landmarks[8].position = [
            dip[0] - 0.8 * (dip[0] - pip[0]),
            dip[1] - 0.8 * (dip[1] - pip[1]) + 0.004,
            0.0,
        ];
        check_anatomy(&mut h.landmarks);
        assert!(!h.landmarks[8].is_found());
        assert_eq!(h.found(), NUM_LANDMARKS - 1);
        // A thumb tip 5 mm from its IP (a 27 mm phalanx): dropped.
        let mut h = open_hand(1.0);
        let ip = h.landmarks[3].position;
        h.landmarks[4].position = [ip[0] + 0.005, ip[1], ip[2]];
        check_anatomy(&mut h.landmarks);
        assert!(!h.landmarks[4].is_found());
        assert_eq!(h.found(), NUM_LANDMARKS - 1);
        // Too few bones to know the scale: left alone.
        let mut h = open_hand(1.0);
        for l in &mut h.landmarks[4..] {
            *l = Landmark3d::MISSING;
        }
        h.landmarks[3].position[0] += 0.1;
        check_anatomy(&mut h.landmarks);
        assert_eq!(h.found(), 4);
    }

    #[test]
    fn each_camera_is_checked_before_two_cameras_confirm_a_landmark() {
        // Camera A put the pinky PIP 25 mm too far along the finger (its proximal phalanx
        // 58 mm long); camera B agrees on that spot but did not see the pinky MCP, so its own
        // skeleton cannot tell (it saw neither the MCP nor the DIP). A's check drops it, B
        // alone cannot confirm it: NaN.
        let mut a = open_hand(1.0);
        let mcp = a.landmarks[17].position;
        let pip = a.landmarks[18].position;
        let far = [
            pip[0] + (pip[0] - mcp[0]) * 25.0 / 33.0,
            pip[1] + (pip[1] - mcp[1]) * 25.0 / 33.0,
            pip[2],
        ];
        a.landmarks[18].position = far;
        let mut b = open_hand(1.0);
        b.landmarks[17] = Landmark3d::MISSING;
        b.landmarks[19] = Landmark3d::MISSING;
        b.landmarks[18].position = [far[0] + 0.001, far[1], far[2]];
        let cams = [
            Hand3d {
                landmarks: a.landmarks,
            },
            Hand3d {
                landmarks: b.landmarks,
            },
        ];
        let f = fuse(&cams);
        assert!(!f.landmarks[18].is_found(), "{:?}", f.landmarks[18]);
        assert_eq!(f.cameras[18], 0);
        // The pinky MCP and DIP only A saw, the thumb CMC needs a third camera; everything else
        // both confirm.
        assert!(!f.landmarks[17].is_found() && !f.landmarks[19].is_found());
        assert!(f.landmarks[0].is_found() && !f.landmarks[1].is_found());
        assert_eq!(f.found(), NUM_LANDMARKS - 4);
        // Without the anatomy check the wrong PIP is confirmed.
        let unchecked = fuse_with(
            &cams,
            &FuseConfig {
                anatomy: false,
                ..FuseConfig::default()
            },
        );
        assert!(unchecked.landmarks[18].is_found());
    }
}
