//! What the scan says where keypoints are missing.

use glam::Vec3;
use limbrig_geometry::keypoints::KEYPOINT_COUNT;
use limbrig_template::{Shape, TemplateArm};

use crate::pose::{PoseOverrides, Rig};
use crate::scan::ScanIndex;

/// Poses for the bones whose keypoints are missing, found on the scan.
#[must_use]
pub fn overrides(
    _arm: &TemplateArm,
    _rig: &Rig,
    _shape: &Shape,
    _keypoints: &[Option<Vec3>; KEYPOINT_COUNT],
    _scan: &ScanIndex,
) -> PoseOverrides {
    PoseOverrides::default()
}
