//! Hand landmarks for limbrig: MediaPipe Hands' palm detector and 21-landmark network on ONNX
//! Runtime, the 2D pipeline (letterbox, SSD anchors, weighted NMS, rotated ROI, affine crop), the
//! lift of each landmark into 3D with the depth image, and the fusion of the ring's cameras.
//!
//! ```no_run
//! # use limbrig_landmarks::{HandLandmarker, LandmarkerConfig};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let mut landmarker = HandLandmarker::new(LandmarkerConfig::default())?; // loads runtime + models
//! # let image = limbrig_geometry::RgbImage::black(640, 480);
//! if let Some(hand) = landmarker.detect_2d(&image)? {
//!     println!("wrist at {:?}", hand.landmarks[0]);
//! }
//! # Ok(()) }
//! ```
//!
//! Landmark order is MediaPipe's: 0 wrist; 1-4 thumb CMC, MCP, IP, tip; 5-8 index MCP, PIP,
//! DIP, tip; 9-12 middle; 13-16 ring; 17-20 pinky. A landmark not found is NaN, never dropped.

pub mod backend;
pub mod crop;
pub mod draw;
pub mod fuse;
pub mod install;
pub mod landmarker;
pub mod lift;
pub mod palm;

pub use backend::{BackendError, HandNet, NUM_LANDMARKS, OrtConfig, OrtHandNet};
pub use crop::RotatedRect;
pub use draw::draw_hand;
pub use fuse::{FuseConfig, FusedHand, check_anatomy, fuse, fuse_with};
pub use landmarker::{
    Hand2d, HandLandmarker, Handedness, Landmark2d, LandmarkError, LandmarkerConfig,
};
pub use lift::{
    CameraGeometry, Hand3d, JOINT_DEPTH_M, Landmark3d, LiftConfig, LiftError, MCP_DISTAL_M,
    MCP_JOINT_DEPTH_M, MCPS, WRIST_DISTAL_M, back_facing_camera, by_facing, lift, lift_with,
};
pub use palm::PalmDetection;

/// Landmark names in MediaPipe order (the shared keypoint table's first 21 names).
pub const LANDMARK_NAMES: [&str; NUM_LANDMARKS] = limbrig_geometry::keypoints::HAND_LANDMARK_NAMES;
