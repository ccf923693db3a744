//! Regions of the model, from the rig's skin weights: each vertex belongs to the region whose
//! bones carry most of its weight. Bones are matched by the template's names
//! (`limbrig_template`: `upperarm01.R`, `lowerarm02.L`, `metacarpal3.R`, `finger2-1.L`, ...).

use serde::Serialize;

/// A region of the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Region {
    /// `upperarm01`, `upperarm02`.
    UpperArm,
    /// `lowerarm01`, `lowerarm02`.
    Forearm,
    /// `wrist`.
    Wrist,
    /// `metacarpal1` to `metacarpal4`.
    Palm,
    /// `finger1-*`.
    Thumb,
    /// `finger2-*`.
    Index,
    /// `finger3-*`.
    Middle,
    /// `finger4-*`.
    Ring,
    /// `finger5-*`.
    Little,
}

impl Region {
    /// Every region, proximal to distal.
    pub const ALL: [Region; 9] = [
        Region::UpperArm,
        Region::Forearm,
        Region::Wrist,
        Region::Palm,
        Region::Thumb,
        Region::Index,
        Region::Middle,
        Region::Ring,
        Region::Little,
    ];

    /// The name used in `report.json`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Region::UpperArm => "upper_arm",
            Region::Forearm => "forearm",
            Region::Wrist => "wrist",
            Region::Palm => "palm",
            Region::Thumb => "thumb",
            Region::Index => "index",
            Region::Middle => "middle",
            Region::Ring => "ring",
            Region::Little => "little",
        }
    }

    /// The name for people.
    #[must_use]
    pub fn label(self) -> &'static str {
        match self {
            Region::UpperArm => "upper arm",
            Region::Forearm => "forearm",
            Region::Wrist => "wrist",
            Region::Palm => "palm",
            Region::Thumb => "thumb",
            Region::Index => "index finger",
            Region::Middle => "middle finger",
            Region::Ring => "ring finger",
            Region::Little => "little finger",
        }
    }

    /// Whether the region is part of the hand (palm and digits; the "hand" row of the tables).
    #[must_use]
    pub fn is_hand(self) -> bool {
        !matches!(self, Region::UpperArm | Region::Forearm | Region::Wrist)
    }

    /// The region of a template bone name (with or without its `.L`/`.R` suffix), `None` for a
    /// bone limbrig does not know.
    #[must_use]
    pub fn of_bone(name: &str) -> Option<Region> {
        let base = name
            .strip_suffix(".R")
            .or_else(|| name.strip_suffix(".L"))
            .unwrap_or(name);
        if base.starts_with("upperarm") || base.starts_with("shoulder") {
            Some(Region::UpperArm)
        } else if base.starts_with("lowerarm") {
            Some(Region::Forearm)
        } else if base.starts_with("wrist") {
            Some(Region::Wrist)
        } else if base.starts_with("metacarpal") {
            Some(Region::Palm)
        } else if let Some(rest) = base.strip_prefix("finger") {
            match rest.split('-').next() {
                Some("1") => Some(Region::Thumb),
                Some("2") => Some(Region::Index),
                Some("3") => Some(Region::Middle),
                Some("4") => Some(Region::Ring),
                Some("5") => Some(Region::Little),
                _ => None,
            }
        } else {
            None
        }
    }
}

/// The dominant region of each vertex: the region whose bones' weights sum highest.
///
/// `bone_regions[j]` is joint `j`'s region (`None`: unknown, its weight is ignored). A vertex
/// with no weight on a known bone gets `None`.
#[must_use]
pub fn vertex_regions(
    joints: &[[u16; 4]],
    weights: &[[f32; 4]],
    bone_regions: &[Option<Region>],
) -> Vec<Option<Region>> {
    joints
        .iter()
        .zip(weights)
        .map(|(j, w)| {
            let mut acc = [0.0f32; Region::ALL.len()];
            for k in 0..4 {
                if let Some(Some(r)) = bone_regions.get(usize::from(j[k])) {
                    acc[*r as usize] += w[k].max(0.0);
                }
            }
            let (best, &wmax) = acc
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .unwrap_or((0, &0.0));
            (wmax > 0.0).then(|| Region::ALL[best])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_template_bone_has_a_region() {
        for side in [limbrig_template::Side::Left, limbrig_template::Side::Right] {
            let arm = limbrig_template::builtin(side).unwrap();
            for b in arm.bones() {
                assert!(Region::of_bone(&b.name).is_some(), "{}", b.name);
            }
            assert_eq!(Region::of_bone("finger3-2.L"), Some(Region::Middle));
            assert_eq!(Region::of_bone("metacarpal4.R"), Some(Region::Palm));
            assert_eq!(Region::of_bone("spine01"), None);
        }
    }

    #[test]
    fn dominant_weight_wins() {
        let regions = [Some(Region::Forearm), Some(Region::Wrist), None];
        let r = vertex_regions(
            &[[0, 1, 2, 0], [2, 2, 2, 2]],
            &[[0.3, 0.4, 0.3, 0.0], [1.0, 0.0, 0.0, 0.0]],
            &regions,
        );
        assert_eq!(r, vec![Some(Region::Wrist), None]);
    }
}
