//! The template arm: the committed assets' topology, skin, modifiers and keypoints; the loader's
//! errors; the glTF round trip; and (with the wheel that scripts/setup fetches) that building
//! again gives the committed bytes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use glam::{DMat4, DVec3, DVec4, Mat4, Vec3};
use limbrig_geometry::topology::MeshTopology;
use limbrig_template::{
    self as template, AssetError, KEYPOINT_COUNT, Shape, Side, TemplateArm,
    asset::keypoint_positions,
};

const SIDES: [Side; 2] = [Side::Left, Side::Right];

fn committed(side: Side) -> TemplateArm {
    let path = template::committed_asset_path(side);
    TemplateArm::load(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn assert_closed_oriented_manifold(arm: &TemplateArm, shape: &Shape, what: &str) {
    let mesh = arm.mesh(shape).expect("valid mesh");
    let t = MeshTopology::new(&mesh).report();
    assert_eq!(t.referenced_vertices, t.vertices, "{what}: unused vertices");
    assert_eq!(t.boundary_edges, 0, "{what}: boundary edges");
    assert_eq!(t.non_manifold_edges, 0, "{what}: non-manifold edges");
    assert_eq!(t.non_manifold_vertices, 0, "{what}: non-manifold vertices");
    assert_eq!(
        t.inconsistent_edges, 0,
        "{what}: inconsistently oriented edges"
    );
    assert_eq!(t.components, 1, "{what}: components");
    assert_eq!(t.degenerate_faces, 0, "{what}: degenerate faces");
    assert_eq!(t.duplicate_faces, 0, "{what}: duplicate faces");
    assert_eq!(t.euler_characteristic, 2, "{what}: Euler characteristic");
    assert!(t.watertight && t.consistently_oriented, "{what}: {t:?}");
}

fn signed_volume(positions: &[Vec3], triangles: &[[u32; 3]]) -> f32 {
    triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| positions[i as usize]);
            a.dot(b.cross(c)) / 6.0
        })
        .sum()
}

/// Generalised winding number of `p` with respect to the closed mesh (1 inside, 0 outside).
fn winding_number(p: Vec3, positions: &[Vec3], triangles: &[[u32; 3]]) -> f64 {
    let mut total = 0.0f64;
    for t in triangles {
        let [a, b, c] = t.map(|i| (positions[i as usize] - p).as_dvec3());
        let (la, lb, lc) = (a.length(), b.length(), c.length());
        let num = a.dot(b.cross(c));
        let den = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
        total += 2.0 * num.atan2(den);
    }
    total / (4.0 * std::f64::consts::PI)
}

#[test]
fn committed_templates_are_closed_consistently_oriented_manifolds() {
    for side in SIDES {
        let arm = committed(side);
        let shape = arm.default_shape();
        assert_closed_oriented_manifold(&arm, &shape, side.name());
        let v = signed_volume(&shape.positions, arm.triangles());
        // An adult arm from the shoulder cut down: between 1 and 5 litres, outward facing.
        assert!(v > 1.0e-3 && v < 5.0e-3, "{}: volume {v} m^3", side.name());
        assert_eq!(arm.bones().len(), 24);
        assert_eq!(arm.keypoints().len(), KEYPOINT_COUNT);
    }
}

#[test]
fn skin_weights_sum_to_one_on_at_most_four_bones() {
    for side in SIDES {
        let arm = committed(side);
        let nb = arm.bones().len() as u8;
        for (v, (j, w)) in arm.joints().iter().zip(arm.weights()).enumerate() {
            let sum: f32 = w.iter().sum();
            assert!((sum - 1.0).abs() < 1e-6, "vertex {v}: sum {sum}");
            assert!(w.iter().all(|&x| x >= 0.0), "vertex {v}: {w:?}");
            assert!(j.iter().all(|&b| b < nb));
            // Used slots name distinct bones, heaviest first.
            let used: Vec<u8> = (0..4).filter(|&s| w[s] > 0.0).map(|s| j[s]).collect();
            let mut dedup = used.clone();
            dedup.sort_unstable();
            dedup.dedup();
            assert_eq!(dedup.len(), used.len(), "vertex {v}: repeated bone {j:?}");
            assert!(w.windows(2).all(|p| p[0] >= p[1]), "vertex {v}: {w:?}");
        }
    }
}

/// Where the surface around `p` carries `p`: the least-squares affine map from the `k` default
/// vertices nearest `p` to their moved positions, applied to `p`.
fn carried_by_surface(default: &Shape, moved: &Shape, p: Vec3, k: usize) -> Vec3 {
    let mut near: Vec<(f32, usize)> = default
        .positions
        .iter()
        .enumerate()
        .map(|(i, q)| (q.distance_squared(p), i))
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0));
    let c = p.as_dvec3();
    let mut a = DMat4::ZERO;
    let mut b = [DVec4::ZERO; 3];
    for &(_, i) in &near[..k] {
        let x = (default.positions[i].as_dvec3() - c).extend(1.0);
        let q = moved.positions[i].as_dvec3() - c;
        a += DMat4::from_cols(x * x.x, x * x.y, x * x.z, x * x.w);
        for (bj, qj) in b.iter_mut().zip(q.to_array()) {
            *bj += x * qj;
        }
    }
    let inv = a.inverse();
    // In coordinates centred on p, the map's value at p is its constant term.
    let t = b.map(|bj| (inv * bj).w);
    (c + DVec3::from_array(t)).as_vec3()
}

#[test]
fn every_modifier_extreme_keeps_the_mesh_sound_and_moves_the_joints_with_it() {
    for side in SIDES {
        let arm = committed(side);
        let default = arm.default_shape();
        let tri_normal = |s: &Shape, t: &[u32; 3]| {
            let [a, b, c] = t.map(|i| s.positions[i as usize]);
            (b - a).cross(c - a)
        };
        let mut joints_moved = 0;
        for (m, modifier) in arm.modifiers().iter().enumerate() {
            for value in [modifier.min, modifier.max] {
                let what = format!("{} {}={value}", side.name(), modifier.name);
                let shape = arm.shape(&[(m, value)]).expect("in range");
                assert_closed_oriented_manifold(&arm, &shape, &what);
                // The topology is shared by construction; check the shape stays geometrically
                // sound too: no triangle collapses or flips, and the volume stays plausible.
                for (i, t) in arm.triangles().iter().enumerate() {
                    let n0 = tri_normal(&default, t);
                    let n1 = tri_normal(&shape, t);
                    assert!(n1.length() > 1e-10, "{what}: triangle {i} collapses");
                    assert!(n0.dot(n1) > 0.0, "{what}: triangle {i} flips");
                }
                let v = signed_volume(&shape.positions, arm.triangles());
                assert!(v > 0.5e-3, "{what}: volume {v}");
                // Joints inside the arm move with the surface around them. The shoulder joint
                // lies proximal of the cut, so it is left out.
                let kp0 = keypoint_positions(&arm, &default);
                let kp1 = keypoint_positions(&arm, &shape);
                for k in 0..22 {
                    let joint = kp1[k] - kp0[k];
                    let carried = carried_by_surface(&default, &shape, kp0[k], 60) - kp0[k];
                    let err = (joint - carried).length();
                    assert!(
                        err < 0.004 + 0.05 * carried.length(),
                        "{what}: keypoint {k} moved {:.1} mm, the surface around it would carry it {:.1} mm (difference {:.1} mm)",
                        joint.length() * 1e3,
                        carried.length() * 1e3,
                        err * 1e3
                    );
                    if joint.length() > 0.01 {
                        joints_moved += 1;
                    }
                }
            }
        }
        // The length, scale and translation modifiers move joints by centimetres.
        assert!(
            joints_moved > 100,
            "modifiers hardly move the joints: {joints_moved}"
        );
    }
}

#[test]
fn length_modifiers_change_the_segment_they_name() {
    for side in SIDES {
        let arm = committed(side);
        let base = template::segment_lengths(&arm, &arm.default_shape());
        let at = |name: &str, v: f32| {
            let m = arm.modifier_index(name).expect("modifier exists");
            template::segment_lengths(&arm, &arm.shape(&[(m, v)]).expect("in range"))
        };
        let fore = at("measure-lowerarm-length", 1.0);
        assert!(
            fore.forearm > base.forearm + 0.02,
            "{} -> {}",
            base.forearm,
            fore.forearm
        );
        let upper = at("measure-upperarm-length", 1.0);
        assert!(upper.upper_arm > base.upper_arm + 0.02);
        let fingers = at("hand-fingers-length", 1.0);
        for f in 0..5 {
            assert!(fingers.fingers[f] > base.fingers[f], "finger {f}");
        }
        let small = at("hand-scale", -1.0);
        assert!(small.hand < base.hand - 0.01);
    }
}

#[test]
fn keypoints_lie_in_anatomical_order_inside_the_arm_on_their_bones() {
    for side in SIDES {
        let arm = committed(side);
        let shape = arm.default_shape();
        let kp = keypoint_positions(&arm, &shape);
        // Each finger's joints farther from the wrist in turn.
        for (f, row) in template::finger_joint_distances(&arm, &shape)
            .iter()
            .enumerate()
        {
            assert!(
                row.windows(2).all(|w| w[1] > w[0] + 0.005),
                "finger {f}: {row:?}"
            );
        }
        // The elbow is farther from the wrist than any hand joint, the shoulder farther still.
        let d = |a: usize, b: usize| kp[a].distance(kp[b]);
        assert!((1..=20).all(|k| d(0, 21) > d(0, k)));
        assert!(d(0, 22) > d(0, 21));
        // Index to little finger MCPs run in order across the hand.
        for k in [5, 9, 13] {
            assert!(d(k, k + 4) < d(5, 17) + 1e-6);
        }
        // Every joint keypoint is inside the closed arm; fingertips (MakeHuman's last finger
        // cube, MediaPipe's TIP) sit on the skin at the tip, within a few mm of a vertex.
        for (k, &p) in kp.iter().enumerate().take(22) {
            let tip = (1..=20).contains(&k) && k % 4 == 0;
            if tip {
                let d = shape
                    .positions
                    .iter()
                    .map(|q| q.distance(p))
                    .fold(f32::MAX, f32::min);
                assert!(
                    d < 0.004,
                    "{} fingertip {k} is {:.1} mm off the skin",
                    side.name(),
                    d * 1e3
                );
            } else {
                let w = winding_number(p, &shape.positions, arm.triangles());
                assert!(
                    (w - 1.0).abs() < 0.01,
                    "{} keypoint {k}: winding {w}",
                    side.name()
                );
            }
        }
        let w = winding_number(kp[22], &shape.positions, arm.triangles());
        assert!(
            w.abs() < 0.01,
            "the shoulder joint should be beyond the cut: {w}"
        );
        // Checking the mapping on the mesh: the skin nearest each finger joint is weighted
        // mostly to a bone that meets at that joint.
        for (k, (&point, &p)) in arm.keypoints().iter().zip(&kp).enumerate().take(21).skip(1) {
            // The bones meeting at a joint: those starting or ending there, and the parent of
            // one starting there (the thumb's CMC joins finger1-1 to the wrist bone).
            let mut touching: Vec<usize> = Vec::new();
            for (i, b) in arm.bones().iter().enumerate() {
                if b.head == point || b.tail == point {
                    touching.push(i);
                }
                if b.head == point {
                    touching.extend(b.parent.map(usize::from));
                }
            }
            assert!(!touching.is_empty(), "keypoint {k} is on no bone");
            let mut near: Vec<(f32, usize)> = shape
                .positions
                .iter()
                .enumerate()
                .map(|(i, q)| (q.distance_squared(p), i))
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0));
            for &(_, v) in &near[..6] {
                let dominant = usize::from(arm.joints()[v][0]);
                assert!(
                    touching.contains(&dominant),
                    "{} keypoint {k}: nearest skin is weighted to {}",
                    side.name(),
                    arm.bones()[dominant].name
                );
            }
        }
    }
}

#[test]
fn left_and_right_templates_are_mirror_images() {
    let (l, r) = (committed(Side::Left), committed(Side::Right));
    assert_eq!(l.positions().len(), r.positions().len());
    assert_eq!(l.triangles().len(), r.triangles().len());
    let kl = keypoint_positions(&l, &l.default_shape());
    let kr = keypoint_positions(&r, &r.default_shape());
    for (a, b) in kl.iter().zip(&kr) {
        let mirrored = Vec3::new(-b.x, b.y, b.z);
        assert!(a.distance(mirrored) < 1e-4, "{a} vs mirrored {mirrored}");
    }
}

fn temp_file(dir: &tempfile::TempDir, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.path().join(name);
    std::fs::write(&p, bytes).expect("write temp");
    p
}

#[test]
fn loader_rejects_damaged_files_and_names_them() {
    let dir = tempfile::tempdir().expect("tempdir");
    let good = std::fs::read(template::committed_asset_path(Side::Left)).expect("asset");
    let arm = TemplateArm::from_bytes(&good, Path::new("x")).expect("valid");
    assert_eq!(
        arm.to_bytes().expect("encode"),
        good,
        "decode + encode is not the identity"
    );

    let p = temp_file(&dir, "bad-magic.lbtpl", b"PLY\n not a template at all");
    let e = TemplateArm::load(&p).expect_err("bad magic");
    assert!(matches!(e, AssetError::NotATemplate { .. }));
    assert!(e.to_string().contains("bad-magic.lbtpl"), "{e}");

    let mut v = good.clone();
    v[8..12].copy_from_slice(&99u32.to_le_bytes());
    let p = temp_file(&dir, "future.lbtpl", &v);
    let e = TemplateArm::load(&p).expect_err("version");
    assert!(
        matches!(
            e,
            AssetError::VersionMismatch {
                found: 99,
                expected: 1,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("future.lbtpl"));

    let p = temp_file(&dir, "short.lbtpl", &good[..good.len() / 2]);
    let e = TemplateArm::load(&p).expect_err("truncated");
    assert!(matches!(e, AssetError::Corrupt { .. }), "{e}");
    assert!(e.to_string().contains("short.lbtpl"));

    let mut v = good.clone();
    let mid = v.len() / 2;
    v[mid] ^= 0x40;
    let p = temp_file(&dir, "flipped.lbtpl", &v);
    let e = TemplateArm::load(&p).expect_err("checksum");
    assert!(e.to_string().contains("checksum"), "{e}");

    let mut v = good.clone();
    v[12..20].copy_from_slice(&u64::MAX.to_le_bytes());
    let e = TemplateArm::from_bytes(&v, Path::new("huge.lbtpl")).expect_err("length");
    assert!(matches!(e, AssetError::Corrupt { .. }));

    let e = TemplateArm::load(&dir.path().join("missing.lbtpl")).expect_err("missing");
    assert!(matches!(e, AssetError::Io { .. }) && e.to_string().contains("missing.lbtpl"));
}

#[test]
fn modifier_settings_are_checked() {
    let arm = committed(Side::Right);
    assert!(
        arm.parse_settings(&["hand-scale=0.5", "lowerarm-fat=-1"])
            .is_ok()
    );
    assert!(arm.parse_settings(&["no-such=0.5"]).is_err());
    assert!(arm.parse_settings(&["hand-scale"]).is_err());
    assert!(arm.parse_settings(&["hand-scale=big"]).is_err());
    let v = arm.parse_settings(&["hand-scale=1.5"]).expect("parses");
    assert!(arm.shape(&v).is_err(), "out of range accepted");
    let v = arm.parse_settings(&["hand-scale=NaN"]).expect("parses");
    assert!(arm.shape(&v).is_err(), "NaN accepted");
}

fn read_glb(bytes: &[u8]) -> (gltf::Document, Vec<u8>) {
    let g = gltf::Gltf::from_slice(bytes).expect("valid glb");
    let blob = g.blob.clone().expect("glb has a BIN chunk");
    (g.document, blob)
}

#[test]
fn gltf_export_round_trips_mesh_skin_and_skeleton() {
    for (side, settings) in [
        (Side::Left, vec![]),
        (
            Side::Right,
            vec!["hand-scale=0.7", "measure-lowerarm-length=-0.4"],
        ),
    ] {
        let arm = committed(side);
        let values = arm.parse_settings(&settings).expect("valid settings");
        let shape = arm.shape(&values).expect("in range");
        let glb = template::gltf::export_glb(&arm, &shape).expect("export");
        let (doc, blob) = read_glb(&glb);
        let get = |b: gltf::Buffer<'_>| (b.index() == 0).then_some(blob.as_slice());

        let mesh = doc.meshes().next().expect("a mesh");
        let prim = mesh.primitives().next().expect("a primitive");
        let reader = prim.reader(get);
        let pos: Vec<[f32; 3]> = reader.read_positions().expect("positions").collect();
        assert_eq!(pos.len(), shape.positions.len());
        for (a, b) in pos.iter().zip(&shape.positions) {
            assert_eq!(Vec3::from(*a), *b);
        }
        let idx: Vec<u32> = reader.read_indices().expect("indices").into_u32().collect();
        let tris: Vec<u32> = arm.triangles().iter().flatten().copied().collect();
        assert_eq!(idx, tris);
        let normals: Vec<[f32; 3]> = reader.read_normals().expect("normals").collect();
        assert!(
            normals
                .iter()
                .all(|n| (Vec3::from(*n).length() - 1.0).abs() < 1e-4)
        );
        let joints: Vec<[u16; 4]> = reader.read_joints(0).expect("joints").into_u16().collect();
        let weights: Vec<[f32; 4]> = reader
            .read_weights(0)
            .expect("weights")
            .into_f32()
            .collect();
        for v in 0..joints.len() {
            assert_eq!(joints[v], arm.joints()[v].map(u16::from));
            assert_eq!(weights[v], arm.weights()[v]);
        }

        // Skeleton: one joint node per bone, named and parented as the rig.
        let node = doc
            .nodes()
            .find(|n| n.skin().is_some())
            .expect("skinned node");
        let skin = node.skin().expect("skin");
        let joint_nodes: Vec<gltf::Node<'_>> = skin.joints().collect();
        assert_eq!(joint_nodes.len(), arm.bones().len());
        let mut parent_of: HashMap<usize, usize> = HashMap::new();
        for n in doc.nodes() {
            for c in n.children() {
                parent_of.insert(c.index(), n.index());
            }
        }
        for (b, (bone, jn)) in arm.bones().iter().zip(&joint_nodes).enumerate() {
            assert_eq!(jn.name(), Some(bone.name.as_str()));
            let expect_parent = bone.parent.map(|p| joint_nodes[usize::from(p)].index());
            assert_eq!(
                parent_of.get(&jn.index()).copied(),
                expect_parent,
                "bone {b}"
            );
        }
        // Inverse bind matrices undo each joint's world transform, which sits at the bone head
        // with +Y along the bone.
        let ibm: Vec<[[f32; 4]; 4]> = skin
            .reader(get)
            .read_inverse_bind_matrices()
            .expect("ibm")
            .collect();
        let mut world: Vec<Mat4> = Vec::new();
        for (b, jn) in joint_nodes.iter().enumerate() {
            // glTF requires the bottom row of an inverse bind matrix to be exactly (0, 0, 0, 1).
            let m = ibm[b];
            assert_eq!(
                [m[0][3], m[1][3], m[2][3], m[3][3]],
                [0.0, 0.0, 0.0, 1.0],
                "bone {b}"
            );
            let local = Mat4::from_cols_array_2d(&jn.transform().matrix());
            let w = match arm.bones()[b].parent {
                Some(p) => world[usize::from(p)] * local,
                None => local,
            };
            world.push(w);
            let id = w * Mat4::from_cols_array_2d(&ibm[b]);
            assert!(id.abs_diff_eq(Mat4::IDENTITY, 1e-4), "bone {b}: {id}");
            let head = shape.points[usize::from(arm.bones()[b].head)];
            let tail = shape.points[usize::from(arm.bones()[b].tail)];
            assert!(w.transform_point3(Vec3::ZERO).distance(head) < 1e-5);
            let along = w.transform_vector3(Vec3::Y);
            assert!(along.dot((tail - head).normalize()) > 0.9999, "bone {b}");
        }
    }
}

#[test]
fn export_command_writes_a_glb_and_refuses_bad_modifiers() {
    let dir = tempfile::tempdir().expect("tempdir");
    let arm = committed(Side::Right);
    let out = dir.path().join("arm.glb");
    let n = template::export_glb_file(&arm, &["hand-scale=1"], &out).expect("export");
    let bytes = std::fs::read(&out).expect("written");
    assert_eq!(bytes.len(), n);
    assert_eq!(&bytes[..4], b"glTF");
    let bad = dir.path().join("bad.glb");
    assert!(template::export_glb_file(&arm, &["hand-scale=3"], &bad).is_err());
    assert!(!bad.exists(), "a failed export left a file");
}

fn wheel_path() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../.cache")
        .join(template::WHEEL_NAME);
    assert!(
        p.exists(),
        "{} is missing: run scripts/setup, which fetches anny==0.6.2 by pinned hash",
        p.display()
    );
    p
}

#[test]
fn building_from_the_wheel_is_deterministic_and_gives_the_committed_assets() {
    let wheel = wheel_path();
    let dir = tempfile::tempdir().expect("tempdir");
    for side in SIDES {
        let a = template::build_from_wheel(&wheel, side, &dir.path().join("a")).expect("build");
        let b = template::build_from_wheel(&wheel, side, &dir.path().join("b")).expect("build");
        let bytes_a = std::fs::read(&a.path).expect("read");
        let bytes_b = std::fs::read(&b.path).expect("read");
        assert_eq!(bytes_a, bytes_b, "two builds differ");
        let committed = std::fs::read(template::committed_asset_path(side)).expect("asset");
        assert!(
            bytes_a == committed,
            "the committed {} asset is stale: rebuild it with `limbrig template build`",
            side.name()
        );
        assert_eq!(a.arm.provenance().wheel_sha256, template::WHEEL_SHA256);
        assert_eq!(
            template::builtin(side).expect("built-in"),
            a.arm,
            "built-in copy is stale"
        );
        assert!(a.report.min_arm_fraction >= template::build::MIN_ARM_FRACTION);
        assert!(a.bytes < 4 << 20, "asset is {} bytes", a.bytes);
    }
}

#[test]
fn building_from_a_file_that_is_not_a_wheel_fails_clearly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = temp_file(&dir, "fake.whl", b"not a zip");
    let e = template::build_from_wheel(&p, Side::Left, dir.path()).expect_err("not a wheel");
    assert!(e.to_string().contains("fake.whl"), "{e}");
    let e = template::build_from_wheel(&dir.path().join("none.whl"), Side::Left, dir.path())
        .expect_err("missing");
    assert!(e.to_string().contains("none.whl"), "{e}");
}
