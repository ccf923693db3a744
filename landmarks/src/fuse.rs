//! Fusing the ring's cameras' 3D landmarks into one set per acquisition.

use crate::backend::NUM_LANDMARKS;
use crate::lift::{Hand3d, Landmark3d};

/// Fusion settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FuseConfig {
    /// A camera's landmark farther than this (metres) from the cameras' median is an outlier.
    pub outlier_m: f32,
}

impl Default for FuseConfig {
    fn default() -> Self {
        Self { outlier_m: 0.010 }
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
/// `outlier_m` of the component-wise median; NaN when the cameras disagree with no majority
/// (two views farther apart than `2 * outlier_m`, or three all apart), and NaN for a landmark
/// implausibly far from its parent joint (a bone longer than a hand's).
#[must_use]
pub fn fuse_with(hands: &[Hand3d], config: &FuseConfig) -> FusedHand {
    let mut out = FusedHand {
        landmarks: [Landmark3d::MISSING; NUM_LANDMARKS],
        cameras: [0; NUM_LANDMARKS],
    };
    for i in 0..NUM_LANDMARKS {
        let seen: Vec<Landmark3d> = hands
            .iter()
            .map(|h| h.landmarks[i])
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
        if kept.is_empty() {
            // The cameras disagree and no majority says which is right: better unknown than
            // wrong by centimetres.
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
    reject_implausible_bones(&mut out);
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
fn reject_implausible_bones(hand: &mut FusedHand) {
    for (i, &parent) in PARENT.iter().enumerate().skip(1) {
        if !hand.landmarks[i].is_found() {
            continue;
        }
        let (mut reach, mut a) = (max_bone_m(i), parent);
        while !hand.landmarks[a].is_found() && a != 0 {
            reach += max_bone_m(a);
            a = PARENT[a];
        }
        let anc = hand.landmarks[a];
        if anc.is_found() && distance(hand.landmarks[i].position, anc.position) > reach {
            hand.landmarks[i] = Landmark3d::MISSING;
            hand.cameras[i] = 0;
        }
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
        let f = fuse(&[a, b, c]);
        let x = f.landmarks[0].position[0];
        assert!((x - (0.100 + 0.104 * 0.5) / 1.5).abs() < 1e-6, "{x}");
        assert_eq!(f.cameras[0], 2);
        // Landmark 3: a is missing; b and c disagree by 10 cm with no majority: unknown.
        assert!(!f.landmarks[3].is_found());
        assert_eq!(f.cameras[3], 0);
        // One camera's landmark 8 lands 30 cm from its parent 7: not a hand, dropped.
        let mut e = hand([0.1, 0.0, 0.0], 1.0);
        e.landmarks[8].position = [0.4, 0.0, 0.0];
        let f = fuse(&[e]);
        assert!(!f.landmarks[8].is_found());
        assert_eq!(f.found(), NUM_LANDMARKS - 1);
        let none = fuse(&[Hand3d::missing(), Hand3d::missing()]);
        assert_eq!(none.found(), 0);
        assert!(none.landmarks.iter().all(|l| l.position[0].is_nan()));
        assert_eq!(none.landmarks.len(), NUM_LANDMARKS);
    }
}
