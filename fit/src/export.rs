//! Export of a fitted model: rigged glTF 2.0 binary, binary STL (millimetres), PLY (metres).
//!
//! The glTF is in the scan frame, metres, with identity node transforms above the skeleton (the
//! asset's `extras` says so). Each bone is a node at its posed head with +Y along the bone and
//! the template's roll carried through the pose; the scanned pose is the bind pose, so each
//! inverse bind matrix is the inverse of its bone's world matrix and the mesh is stored as
//! fitted. Bone names and parents are the template's.

use glam::{Quat, Vec3};
use limbrig_template::{TemplateArm, gltf};

use crate::subdiv::RigMesh;

/// Errors from the export.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The glTF writer failed.
    #[error(transparent)]
    Gltf(#[from] limbrig_template::GltfError),
    /// Bones and frames disagree.
    #[error("{bones} bones but {frames} bone frames")]
    Bones {
        /// Bones.
        bones: usize,
        /// Frames.
        frames: usize,
    },
}

/// The model as a rigged glTF 2.0 binary: `joints[b]` the posed (head, tail) of bone `b`,
/// `frames[b]` its rotation (+Y along the bone). Written by the template's skin writer
/// ([`limbrig_template::gltf::skinned_glb`]), the one glTF writer of limbrig.
///
/// # Errors
/// [`ExportError`].
pub fn glb(
    arm: &TemplateArm,
    mesh: &RigMesh,
    joints: &[(Vec3, Vec3)],
    frames: &[Quat],
    name: &str,
) -> Result<Vec<u8>, ExportError> {
    let nb = arm.bones().len();
    if frames.len() != nb || joints.len() != nb {
        return Err(ExportError::Bones {
            bones: nb,
            frames: frames.len(),
        });
    }
    let normals = crate::surface::vertex_normals(&mesh.positions, &mesh.triangles);
    let jnt: Vec<[u8; 4]> = mesh.skin.iter().map(|s| s.0).collect();
    let wts: Vec<[f32; 4]> = mesh.skin.iter().map(|s| s.1).collect();
    let world: Vec<(Quat, Vec3)> = frames
        .iter()
        .zip(joints)
        .map(|(q, (h, _))| (*q, *h))
        .collect();
    let extras = serde_json::json!({
        "frame": "the scan frame of the registration (metres); no axis change: every node above the skeleton is the identity",
        "side": arm.side().name(),
    });
    Ok(gltf::skinned_glb(
        arm,
        &gltf::SkinnedMesh {
            positions: &mesh.positions,
            normals: &normals,
            triangles: &mesh.triangles,
            joints: &jnt,
            weights: &wts,
            bones: &world,
        },
        &gltf::GlbInfo {
            name: name.to_owned(),
            scene: "limbrig model".into(),
            generator: format!("limbrig fit {}", env!("CARGO_PKG_VERSION")),
            copyright: "Template mesh, rig and skin weights: MakeHuman / MPFB2 assets, CC0 1.0"
                .into(),
            extras: Some(extras),
        },
    )?)
}

/// Binary STL in millimetres.
#[must_use]
pub fn stl_mm(positions: &[Vec3], triangles: &[[u32; 3]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(84 + 50 * triangles.len());
    let mut header = [b' '; 80];
    let text = b"limbrig model, binary STL, millimetres";
    header[..text.len()].copy_from_slice(text);
    out.extend_from_slice(&header);
    out.extend_from_slice(&(triangles.len() as u32).to_le_bytes());
    for t in triangles {
        let [a, b, c] = t.map(|i| positions[i as usize] * 1000.0);
        let n = (b - a).cross(c - a).normalize_or_zero();
        for v in [n, a, b, c] {
            for x in v.to_array() {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        out.extend_from_slice(&0u16.to_le_bytes());
    }
    out
}
