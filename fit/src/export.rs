//! Export of a fitted model: rigged glTF 2.0 binary, binary STL (millimetres), PLY (metres).
//!
//! The glTF is in the scan frame, metres, with identity node transforms above the skeleton (the
//! asset's `extras` says so). Each bone is a node at its posed head with +Y along the bone and
//! the template's roll carried through the pose; the scanned pose is the bind pose, so each
//! inverse bind matrix is the inverse of its bone's world matrix and the mesh is stored as
//! fitted. Bone names and parents are the template's.

use std::collections::BTreeMap;

use glam::{Mat4, Quat, Vec3};
use gltf_json as json;
use json::validation::{Checked, USize64};
use limbrig_template::TemplateArm;

use crate::subdiv::RigMesh;

/// Errors from the export.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The document could not be serialised.
    #[error("cannot serialise the glTF document: {0}")]
    Json(String),
    /// Bones and frames disagree.
    #[error("{bones} bones but {frames} bone frames")]
    Bones {
        /// Bones.
        bones: usize,
        /// Frames.
        frames: usize,
    },
    /// Too big for a 32-bit GLB.
    #[error("the model is too large for a GLB file ({0} bytes)")]
    TooLarge(usize),
}

struct Bin {
    data: Vec<u8>,
    views: Vec<json::buffer::View>,
}

impl Bin {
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

/// The model as a rigged glTF 2.0 binary: `joints[b]` the posed (head, tail) of bone `b`,
/// `frames[b]` its rotation (+Y along the bone).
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
    use json::accessor::{ComponentType, Type};
    let bones = arm.bones();
    if frames.len() != bones.len() || joints.len() != bones.len() {
        return Err(ExportError::Bones {
            bones: bones.len(),
            frames: frames.len(),
        });
    }
    let normals = crate::surface::vertex_normals(&mesh.positions, &mesh.triangles);
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for &p in &mesh.positions {
        lo = lo.min(p);
        hi = hi.max(p);
    }
    let positions: Vec<[f32; 3]> = mesh.positions.iter().map(|p| p.to_array()).collect();
    let normals: Vec<[f32; 3]> = normals.iter().map(|p| p.to_array()).collect();
    let jnt: Vec<[u8; 4]> = mesh.skin.iter().map(|s| s.0).collect();
    let wts: Vec<[f32; 4]> = mesh.skin.iter().map(|s| s.1).collect();
    let world: Vec<(Quat, Vec3)> = frames
        .iter()
        .zip(joints)
        .map(|(q, (h, _))| (q.normalize(), *h))
        .collect();
    let ibm: Vec<[f32; 16]> = world
        .iter()
        .map(|&(r, t)| {
            let inv = r.inverse();
            Mat4::from_rotation_translation(inv, -(inv * t)).to_cols_array()
        })
        .collect();
    let n = positions.len();
    let mut bin = Bin {
        data: Vec::new(),
        views: Vec::new(),
    };
    let array = Some(json::buffer::Target::ArrayBuffer);
    let v_pos = bin.push(bytemuck::cast_slice(&positions), array);
    let v_nor = bin.push(bytemuck::cast_slice(&normals), array);
    let v_joi = bin.push(bytemuck::cast_slice(&jnt), array);
    let v_wei = bin.push(bytemuck::cast_slice(&wts), array);
    let v_ibm = bin.push(bytemuck::cast_slice(&ibm), None);
    let v_idx = bin.push(
        bytemuck::cast_slice(&mesh.triangles),
        Some(json::buffer::Target::ElementArrayBuffer),
    );
    while bin.data.len() % 4 != 0 {
        bin.data.push(0);
    }
    let mut extras = serde_json::Map::new();
    extras.insert(
        "frame".into(),
        "the scan frame of the registration (metres); no axis change: every node above the skeleton is the identity".into(),
    );
    extras.insert("side".into(), arm.side().name().into());
    let extras = serde_json::value::to_raw_value(&serde_json::Value::Object(extras))
        .map_err(|e| ExportError::Json(e.to_string()))?;
    let mut root = json::Root {
        asset: json::Asset {
            copyright: Some(
                "Template mesh, rig and skin weights: MakeHuman / MPFB2 assets, CC0 1.0".into(),
            ),
            generator: Some(format!("limbrig fit {}", env!("CARGO_PKG_VERSION"))),
            version: "2.0".into(),
            extras: Some(extras),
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
        name: Some(name.to_owned()),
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
        name: Some(format!("{name}-rig")),
        skeleton: Some(json::Index::new(0)),
    });
    let mesh_node = root.push(json::Node {
        mesh: Some(gl_mesh),
        skin: Some(skin),
        name: Some(name.to_owned()),
        ..Default::default()
    });
    let scene = root.push(json::Scene {
        extensions: None,
        extras: json::Extras::default(),
        name: Some("limbrig model".into()),
        nodes: vec![json::Index::new(0), mesh_node],
    });
    root.scene = Some(scene);
    let mut text = root
        .to_vec()
        .map_err(|e| ExportError::Json(e.to_string()))?;
    while text.len() % 4 != 0 {
        text.push(b' ');
    }
    let total = 12 + 8 + text.len() + 8 + bin.data.len();
    if u32::try_from(total).is_err() {
        return Err(ExportError::TooLarge(total));
    }
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(text.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&text);
    out.extend_from_slice(&(bin.data.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin.data);
    Ok(out)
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
