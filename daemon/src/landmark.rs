//! The hook where hand landmarks plug in (the `limbrig-landmarks` crate implements it). Given the
//! frameset and the calibrated cameras it returns, per camera and fused across cameras, the 21
//! hand landmarks in MediaPipe order as ring-frame points with a score. A landmark that was not
//! found is NaN in every coordinate, never dropped, so index `i` always names the same joint.

use crate::camera::Frame;
use crate::process::CameraModel;

/// Hand landmarks per hand (MediaPipe order: 0 wrist, 1-4 thumb, 5-8 index, ... 17-20 pinky).
pub const HAND_LANDMARKS: usize = 21;

/// One landmark: a ring-frame point (metres) and a confidence in `[0, 1]`; NaN when not found.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Landmark {
    /// Position in the ring frame, metres (NaN when not found).
    pub position: [f32; 3],
    /// Confidence, 0..1 (NaN when not found).
    pub score: f32,
}

impl Landmark {
    /// A landmark that was not found.
    pub const MISSING: Self = Self {
        position: [f32::NAN; 3],
        score: f32::NAN,
    };

    /// Whether it was found.
    #[must_use]
    pub fn is_found(&self) -> bool {
        self.position.iter().all(|v| v.is_finite())
    }
}

/// One landmark in a camera's colour image: pixels (pixel centres at integers) and a
/// confidence in `[0, 1]`; NaN when not found.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PixelLandmark {
    /// Column, pixels.
    pub u: f32,
    /// Row, pixels.
    pub v: f32,
    /// Confidence, 0..1 (NaN when not found).
    pub score: f32,
}

impl PixelLandmark {
    /// A landmark that was not found.
    pub const MISSING: Self = Self {
        u: f32::NAN,
        v: f32::NAN,
        score: f32::NAN,
    };

    /// Whether it was found.
    #[must_use]
    pub fn is_found(&self) -> bool {
        self.u.is_finite() && self.v.is_finite()
    }
}

/// One camera's landmarks.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraLandmarks {
    /// The camera's serial.
    pub serial: String,
    /// Lifted to 3D with this camera alone, ring frame.
    pub landmarks: [Landmark; HAND_LANDMARKS],
    /// Found in this camera's colour image, pixels (found even where the lift to 3D failed).
    pub pixels: [PixelLandmark; HAND_LANDMARKS],
}

impl CameraLandmarks {
    /// A camera that found nothing.
    #[must_use]
    pub fn missing(serial: &str) -> Self {
        Self {
            serial: serial.to_owned(),
            landmarks: [Landmark::MISSING; HAND_LANDMARKS],
            pixels: [PixelLandmark::MISSING; HAND_LANDMARKS],
        }
    }
}

/// Landmarks of one acquisition.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Landmarks {
    /// Per camera that delivered a frame, in frame order.
    pub per_camera: Vec<CameraLandmarks>,
    /// Fused across cameras.
    pub fused: [Landmark; HAND_LANDMARKS],
    /// Why landmarks are missing, when they are (shown on the host).
    pub note: Option<String>,
}

impl Landmarks {
    /// No landmarks for these frames (every one NaN), with the reason.
    #[must_use]
    pub fn missing(frames: &[Frame], note: String) -> Self {
        Self {
            per_camera: frames
                .iter()
                .map(|f| CameraLandmarks::missing(&f.serial))
                .collect(),
            fused: [Landmark::MISSING; HAND_LANDMARKS],
            note: Some(note),
        }
    }

    /// How many fused landmarks were found.
    #[must_use]
    pub fn found(&self) -> usize {
        self.fused.iter().filter(|l| l.is_found()).count()
    }
}

/// Finds hand landmarks in a frameset. Called on the capture thread after the frameset is taken;
/// it must not block for long (a capture waits for it).
pub trait LandmarkHook: Send + Sync + std::fmt::Debug {
    /// Landmarks for these frames; `cameras` holds the calibrated cameras (find a frame's by
    /// serial).
    fn landmarks(&self, frames: &[Frame], cameras: &[CameraModel]) -> Landmarks;
}

/// The hook used until a landmark model is configured: every landmark NaN, with a note.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoLandmarks;

impl LandmarkHook for NoLandmarks {
    fn landmarks(&self, frames: &[Frame], _cameras: &[CameraModel]) -> Landmarks {
        Landmarks::missing(
            frames,
            "hand landmarks are not enabled in this daemon (no landmark model configured)".into(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use limbrig_geometry::{DepthImage, RgbImage};

    #[test]
    fn default_hook_returns_nan_for_every_camera_with_a_note() {
        let frame = Frame {
            serial: "S1".into(),
            depth: DepthImage::zeros(4, 4, 0.001).expect("depth"),
            color: RgbImage::black(4, 4),
            depth_timestamp_us: 0,
            color_timestamp_us: 0,
            depth_frame_number: 0,
            color_frame_number: 0,
            exposure_us: None,
        };
        let l = NoLandmarks.landmarks(
            &[
                frame.clone(),
                Frame {
                    serial: "S2".into(),
                    ..frame
                },
            ],
            &[],
        );
        assert_eq!(l.per_camera.len(), 2);
        assert_eq!(l.per_camera[1].serial, "S2");
        assert!(l.per_camera[1].pixels.iter().all(|p| !p.is_found()));
        assert_eq!(l.found(), 0);
        assert!(
            l.fused
                .iter()
                .all(|p| p.position.iter().all(|v| v.is_nan()) && p.score.is_nan())
        );
        assert!(l.note.as_deref().is_some_and(|n| n.contains("not enabled")));
    }
}
