//! Rigged glTF 2.0 binary (`.glb`) export of the template arm.
//!
//! Frame: glTF's own (metres, +Y up, right-handed, the asset's front facing +Z), which is the
//! template's frame (MakeHuman's OBJ frame scaled from decimetres to metres), so no axis change
//! is needed. Each bone is a node at its head, its +Y axis along the bone (Blender's bone
//! convention) by the shortest rotation from +Y; inverse bind matrices are the inverses of the
//! bones' world matrices in this unposed shape.

use std::collections::BTreeMap;

use glam::{Mat4, Quat, Vec3};
use gltf_json as json;
use json::validation::{Checked, USize64};

use crate::asset::{Shape, TemplateArm};

/// Errors from the glTF export.
#[derive(Debug, thiserror::Error)]
pub enum GltfError {
    /// The document could not be serialised.
    #[error("cannot serialise the glTF document: {0}")]
    Json(String),
    /// A bone has zero length in this shape.
    #[error("bone {0} has zero length in this shape; check the modifier values")]
    DegenerateBone(String),
    /// The arrays of a skinned mesh disagree in length.
    #[error("the skinned mesh's arrays disagree: {0}")]
    Counts(String),
    /// Too big for a 32-bit GLB.
    #[error("the model is too large for a GLB file ({0} bytes; GLB's limit is 4 GiB)")]
    TooLarge(usize),
    /// The shape does not match the template.
    #[error("the shape has {found} vertices but the template has {expected}")]
    ShapeMismatch {
        /// Template vertex count.
        expected: usize,
        /// Shape vertex count.
        found: usize,
    },
}

/// World transform of each bone in `shape`: at the head, +Y along the bone.
///
/// # Errors
/// [`GltfError::DegenerateBone`] if a bone's head and tail coincide.
pub fn bone_world_transforms(
    arm: &TemplateArm,
    shape: &Shape,
) -> Result<Vec<(Quat, Vec3)>, GltfError> {
    arm.bones()
        .iter()
        .map(|b| {
            let head = shape.points[usize::from(b.head)];
            let tail = shape.points[usize::from(b.tail)];
            let dir = (tail - head).try_normalize();
            let dir = dir.ok_or_else(|| GltfError::DegenerateBone(b.name.clone()))?;
            Ok((Quat::from_rotation_arc(Vec3::Y, dir), head))
        })
        .collect()
}

/// Area-weighted vertex normals.
#[must_use]
pub fn vertex_normals(positions: &[Vec3], triangles: &[[u32; 3]]) -> Vec<Vec3> {
    let mut n = vec![Vec3::ZERO; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| positions[i as usize]);
        let face = (b - a).cross(c - a);
        for &i in t {
            n[i as usize] += face;
        }
    }
    n.into_iter()
        .map(|v| v.try_normalize().unwrap_or(Vec3::Y))
        .collect()
}

struct BinBuilder {
    data: Vec<u8>,
    views: Vec<json::buffer::View>,
}

impl BinBuilder {
    fn push(
        &mut self,
        bytes: &[u8],
        target: Option<json::buffer::Target>,
    ) -> json::Index<json::buffer::View> {
        while self.data.len() % 4 != 0 {
            self.data.push(0);
        }
        let offset = self.data.len();
        self.data.extend_from_slice(bytes);
        self.views.push(json::buffer::View {
            buffer: json::Index::new(0),
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: None,
            name: None,
            target: target.map(Checked::Valid),
            extensions: None,
            extras: json::Extras::default(),
        });
        json::Index::new(self.views.len() as u32 - 1)
    }
}

fn accessor(
    view: json::Index<json::buffer::View>,
    count: usize,
    component: json::accessor::ComponentType,
    type_: json::accessor::Type,
    min_max: Option<(Vec3, Vec3)>,
) -> json::Accessor {
    json::Accessor {
        buffer_view: Some(view),
        byte_offset: Some(USize64(0)),
        count: USize64::from(count),
        component_type: Checked::Valid(json::accessor::GenericComponentType(component)),
        extensions: None,
        extras: json::Extras::default(),
        type_: Checked::Valid(type_),
        min: min_max.map(|(lo, _)| json::Value::from(lo.to_array().to_vec())),
        max: min_max.map(|(_, hi)| json::Value::from(hi.to_array().to_vec())),
        name: None,
        normalized: false,
        sparse: None,
    }
}

/// A skinned mesh and its skeleton, as [`skinned_glb`] writes it: the one glTF skin writer
/// of limbrig (the template's export and the fit's model both go through it).
#[derive(Debug, Clone, Copy)]
pub struct SkinnedMesh<'a> {
    /// Vertex positions, metres.
    pub positions: &'a [Vec3],
    /// Unit vertex normals, one per position.
    pub normals: &'a [Vec3],
    /// Triangles (counter-clockwise seen from outside).
    pub triangles: &'a [[u32; 3]],
    /// Per vertex: up to 4 bone indices (into the template's bones).
    pub joints: &'a [[u8; 4]],
    /// Per vertex: the weights of `joints`, summing to 1.
    pub weights: &'a [[f32; 4]],
    /// Per bone (the template's order): its world rotation (+Y along the bone) and its head.
    /// The inverse bind matrices are the inverses of these: this pose is the bind pose.
    pub bones: &'a [(Quat, Vec3)],
}

/// Names and notes of a written glTF file.
#[derive(Debug, Clone, Default)]
pub struct GlbInfo {
    /// The mesh and its node's name (the skin is `NAME-rig`).
    pub name: String,
    /// The scene's name.
    pub scene: String,
    /// The asset's generator.
    pub generator: String,
    /// The asset's copyright line.
    pub copyright: String,
    /// The asset's `extras` (e.g. a note on the frame), if any.
    pub extras: Option<serde_json::Value>,
}

/// A rigged glTF 2.0 binary of `mesh` with the template's bone names and hierarchy. Each bone
/// is a node at its head (local transform relative to its parent); the mesh node carries the
/// skin; the inverse bind matrices are the rigid inverses of `mesh.bones`.
///
/// # Errors
/// [`GltfError::Counts`] when the arrays disagree in length (or with the template's bones),
/// [`GltfError::TooLarge`] past 4 GiB, [`GltfError::Json`] if serialisation fails.
pub fn skinned_glb(
    arm: &TemplateArm,
    mesh: &SkinnedMesh<'_>,
    info: &GlbInfo,
) -> Result<Vec<u8>, GltfError> {
    use json::accessor::{ComponentType, Type};
    let n = mesh.positions.len();
    let bones = arm.bones();
    if mesh.normals.len() != n
        || mesh.joints.len() != n
        || mesh.weights.len() != n
        || mesh.bones.len() != bones.len()
    {
        return Err(GltfError::Counts(format!(
            "{n} positions, {} normals, {} joints, {} weights; {} bone transforms for {} bones",
            mesh.normals.len(),
            mesh.joints.len(),
            mesh.weights.len(),
            mesh.bones.len(),
            bones.len()
        )));
    }
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for &p in mesh.positions {
        lo = lo.min(p);
        hi = hi.max(p);
    }
    let positions: Vec<[f32; 3]> = mesh.positions.iter().map(|p| p.to_array()).collect();
    let normals: Vec<[f32; 3]> = mesh.normals.iter().map(|p| p.to_array()).collect();
    let world: Vec<(Quat, Vec3)> = mesh
        .bones
        .iter()
        .map(|&(q, t)| (q.normalize(), t))
        .collect();
    let ibm: Vec<[f32; 16]> = world
        .iter()
        .map(|&(r, t)| {
            // The rigid inverse, built directly so the bottom row is exactly (0, 0, 0, 1) as
            // glTF requires (a general 4x4 inverse leaves rounding there).
            let inv = r.inverse();
            Mat4::from_rotation_translation(inv, -(inv * t)).to_cols_array()
        })
        .collect();

    let mut bin = BinBuilder {
        data: Vec::new(),
        views: Vec::new(),
    };
    let array = Some(json::buffer::Target::ArrayBuffer);
    let v_pos = bin.push(bytemuck::cast_slice(&positions), array);
    let v_nor = bin.push(bytemuck::cast_slice(&normals), array);
    let v_joi = bin.push(bytemuck::cast_slice(mesh.joints), array);
    let v_wei = bin.push(bytemuck::cast_slice(mesh.weights), array);
    let v_ibm = bin.push(bytemuck::cast_slice(&ibm), None);
    let v_idx = bin.push(
        bytemuck::cast_slice(mesh.triangles),
        Some(json::buffer::Target::ElementArrayBuffer),
    );
    while bin.data.len() % 4 != 0 {
        bin.data.push(0);
    }

    let extras = match &info.extras {
        Some(v) => {
            Some(serde_json::value::to_raw_value(v).map_err(|e| GltfError::Json(e.to_string()))?)
        }
        None => None,
    };
    let mut root = json::Root {
        asset: json::Asset {
            copyright: Some(info.copyright.clone()),
            generator: Some(info.generator.clone()),
            version: "2.0".into(),
            extras,
            ..Default::default()
        },
        ..Default::default()
    };
    root.buffers.push(json::Buffer {
        byte_length: USize64::from(bin.data.len()),
        name: None,
        uri: None,
        extensions: None,
        extras: json::Extras::default(),
    });
    root.buffer_views = std::mem::take(&mut bin.views);
    let a_pos = root.push(accessor(
        v_pos,
        n,
        ComponentType::F32,
        Type::Vec3,
        Some((lo, hi)),
    ));
    let a_nor = root.push(accessor(v_nor, n, ComponentType::F32, Type::Vec3, None));
    let a_joi = root.push(accessor(v_joi, n, ComponentType::U8, Type::Vec4, None));
    let a_wei = root.push(accessor(v_wei, n, ComponentType::F32, Type::Vec4, None));
    let a_ibm = root.push(accessor(
        v_ibm,
        ibm.len(),
        ComponentType::F32,
        Type::Mat4,
        None,
    ));
    let a_idx = root.push(accessor(
        v_idx,
        mesh.triangles.len() * 3,
        ComponentType::U32,
        Type::Scalar,
        None,
    ));

    let mut attributes = BTreeMap::new();
    attributes.insert(Checked::Valid(json::mesh::Semantic::Positions), a_pos);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Normals), a_nor);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Joints(0)), a_joi);
    attributes.insert(Checked::Valid(json::mesh::Semantic::Weights(0)), a_wei);
    let gl_mesh = root.push(json::Mesh {
        extensions: None,
        extras: json::Extras::default(),
        name: Some(info.name.clone()),
        primitives: vec![json::mesh::Primitive {
            attributes,
            extensions: None,
            extras: json::Extras::default(),
            indices: Some(a_idx),
            material: None,
            mode: Checked::Valid(json::mesh::Mode::Triangles),
            targets: None,
        }],
        weights: None,
    });

    // Bone nodes, one per bone, in bone order; children listed per parent.
    let mut children: Vec<Vec<json::Index<json::Node>>> = vec![Vec::new(); bones.len()];
    for (i, b) in bones.iter().enumerate() {
        if let Some(p) = b.parent {
            children[usize::from(p)].push(json::Index::new(i as u32));
        }
    }
    for (i, b) in bones.iter().enumerate() {
        let (rot, head) = world[i];
        let (local_rot, local_t) = match b.parent {
            Some(p) => {
                let (prot, phead) = world[usize::from(p)];
                let inv = prot.inverse();
                ((inv * rot).normalize(), inv * (head - phead))
            }
            None => (rot, head),
        };
        let kids = std::mem::take(&mut children[i]);
        root.push(json::Node {
            children: (!kids.is_empty()).then_some(kids),
            name: Some(b.name.clone()),
            rotation: Some(json::scene::UnitQuaternion(local_rot.to_array())),
            translation: Some(local_t.to_array()),
            ..Default::default()
        });
    }
    let skin = root.push(json::Skin {
        extensions: None,
        extras: json::Extras::default(),
        inverse_bind_matrices: Some(a_ibm),
        joints: (0..bones.len() as u32).map(json::Index::new).collect(),
        name: Some(format!("{}-rig", info.name)),
        skeleton: Some(json::Index::new(0)),
    });
    let mesh_node = root.push(json::Node {
        mesh: Some(gl_mesh),
        skin: Some(skin),
        name: Some(info.name.clone()),
        ..Default::default()
    });
    let scene = root.push(json::Scene {
        extensions: None,
        extras: json::Extras::default(),
        name: Some(info.scene.clone()),
        nodes: vec![json::Index::new(0), mesh_node],
    });
    root.scene = Some(scene);

    let mut text = root.to_vec().map_err(|e| GltfError::Json(e.to_string()))?;
    while text.len() % 4 != 0 {
        text.push(b' ');
    }
    glb(&text, &bin.data)
}

/// The template in `shape` as a rigged glTF 2.0 binary.
///
/// # Errors
/// [`GltfError`] for a shape of the wrong size, a zero-length bone, or a serialisation failure.
pub fn export_glb(arm: &TemplateArm, shape: &Shape) -> Result<Vec<u8>, GltfError> {
    if shape.positions.len() != arm.positions().len() {
        return Err(GltfError::ShapeMismatch {
            expected: arm.positions().len(),
            found: shape.positions.len(),
        });
    }
    let world = bone_world_transforms(arm, shape)?;
    let normals = vertex_normals(&shape.positions, arm.triangles());
    let side = arm.side().name();
    skinned_glb(
        arm,
        &SkinnedMesh {
            positions: &shape.positions,
            normals: &normals,
            triangles: arm.triangles(),
            joints: arm.joints(),
            weights: arm.weights(),
            bones: &world,
        },
        &GlbInfo {
            name: format!("arm-{side}"),
            scene: "limbrig template".into(),
            generator: format!("limbrig {}", env!("CARGO_PKG_VERSION")),
            copyright:
                "Mesh, rig, skin weights and shape targets: MakeHuman / MPFB2 assets, CC0 1.0"
                    .into(),
            extras: None,
        },
    )
}

/// Pack a glTF JSON chunk and binary chunk (both already 4-byte padded) as a GLB file.
fn glb(json_chunk: &[u8], bin_chunk: &[u8]) -> Result<Vec<u8>, GltfError> {
    let total = 12 + 8 + json_chunk.len() + 8 + bin_chunk.len();
    let total32 = u32::try_from(total).map_err(|_| GltfError::TooLarge(total))?;
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&total32.to_le_bytes());
    out.extend_from_slice(&(json_chunk.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(json_chunk);
    out.extend_from_slice(&(bin_chunk.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(bin_chunk);
    Ok(out)
}
