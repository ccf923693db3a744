//! What the cameras look at: the patient, any extra objects (a calibration target, clutter) and a
//! room (floor, walls, ceiling, a table), all in the world frame.
//!
//! World frame: z up; the patient's elbow is near the origin with the forearm along +x.

use glam::Vec3;
use limbrig_geometry::{RigidTransform, TriangleMesh};

use crate::patient::Patient;

/// Errors from building a scene.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SceneError {
    /// Per-vertex colours were given with the wrong count.
    #[error("object {name:?} has {vertices} vertices but {colours} colours; give one per vertex")]
    ColourCount {
        /// Object name.
        name: String,
        /// Vertices.
        vertices: usize,
        /// Colours.
        colours: usize,
    },
    /// The scene holds more triangles than the renderer's ids address.
    #[error("the scene has {0} triangles; at most 2^31 are supported")]
    TooManyTriangles(usize),
}

/// What an object is (used for truth masks and reports).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectKind {
    /// The patient's arm.
    Patient,
    /// A calibration target.
    Target,
    /// Anything else in the scene (clutter, the operator's hand...).
    Clutter,
    /// The room.
    Background,
}

/// Surface colour of an object.
#[derive(Debug, Clone, PartialEq)]
pub enum Albedo {
    /// One sRGB colour.
    Uniform([u8; 3]),
    /// One sRGB colour per vertex.
    PerVertex(Vec<[u8; 3]>),
}

/// One object in the scene, in the world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneObject {
    /// Name for reports.
    pub name: String,
    /// What it is.
    pub kind: ObjectKind,
    /// Its surface in the world frame (outward-facing triangles; normals optional).
    pub mesh: TriangleMesh,
    /// Its colour.
    pub albedo: Albedo,
    /// Specular strength (0 = matte; skin ~0.08).
    pub specular: f32,
    /// Drawn from both sides (for open surfaces such as a sheet).
    pub two_sided: bool,
}

impl SceneObject {
    /// An object; checks the colour count.
    ///
    /// # Errors
    /// [`SceneError::ColourCount`].
    pub fn new(
        name: &str,
        kind: ObjectKind,
        mesh: TriangleMesh,
        albedo: Albedo,
        specular: f32,
    ) -> Result<Self, SceneError> {
        if let Albedo::PerVertex(c) = &albedo {
            if c.len() != mesh.vertex_count() {
                return Err(SceneError::ColourCount {
                    name: name.to_owned(),
                    vertices: mesh.vertex_count(),
                    colours: c.len(),
                });
            }
        }
        Ok(Self {
            name: name.to_owned(),
            kind,
            mesh,
            albedo,
            specular,
            two_sided: false,
        })
    }
}

/// Everything visible, in the world frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scene {
    /// The objects.
    pub objects: Vec<SceneObject>,
}

impl Scene {
    /// An empty scene (no room: pixels that see nothing stay black / invalid).
    #[must_use]
    pub fn empty() -> Self {
        Self::default()
    }

    /// The default room with a table.
    #[must_use]
    pub fn room() -> Self {
        Self {
            objects: room_objects(),
        }
    }

    /// Add an object.
    pub fn add(&mut self, object: SceneObject) {
        self.objects.push(object);
    }

    /// Add a patient (its render mesh) placed by `world_from_patient`.
    ///
    /// # Errors
    /// [`SceneError::ColourCount`] (cannot happen for a built patient).
    pub fn add_patient(
        &mut self,
        patient: &Patient,
        world_from_patient: &RigidTransform,
    ) -> Result<(), SceneError> {
        let mut mesh = patient.render_mesh.clone();
        mesh.transform(world_from_patient);
        self.add(SceneObject::new(
            &patient.params.name,
            ObjectKind::Patient,
            mesh,
            Albedo::PerVertex(patient.render_rgb.clone()),
            0.06,
        )?);
        Ok(())
    }

    /// Flatten into render buffers.
    ///
    /// # Errors
    /// [`SceneError::TooManyTriangles`].
    pub fn prepare(&self) -> Result<PreparedScene, SceneError> {
        let mut p = PreparedScene::default();
        for (oi, o) in self.objects.iter().enumerate() {
            let base = p.positions.len() as u32;
            let normals = match o.mesh.normals() {
                Some(n) => n.to_vec(),
                None => o.mesh.compute_vertex_normals(),
            };
            p.positions.extend_from_slice(o.mesh.vertices());
            p.vertex_specular
                .extend(std::iter::repeat_n(o.specular, o.mesh.vertex_count()));
            p.normals.extend(normals);
            match &o.albedo {
                Albedo::Uniform(c) => p.albedo.extend(std::iter::repeat_n(
                    srgb_to_linear3(*c),
                    o.mesh.vertex_count(),
                )),
                Albedo::PerVertex(c) => p.albedo.extend(c.iter().map(|&c| srgb_to_linear3(c))),
            }
            let first = p.triangles.len() as u32;
            p.triangles
                .extend(o.mesh.triangles().iter().map(|t| t.map(|i| i + base)));
            if o.two_sided {
                p.triangles.extend(
                    o.mesh
                        .triangles()
                        .iter()
                        .map(|t| [t[0] + base, t[2] + base, t[1] + base]),
                );
            }
            p.object_ranges.push((first, p.triangles.len() as u32));
            p.kinds.push(o.kind);
            p.specular.push(o.specular);
            let _ = oi;
        }
        if p.triangles.len() >= (1 << 31) {
            return Err(SceneError::TooManyTriangles(p.triangles.len()));
        }
        p.triangle_object = vec![0; p.triangles.len()];
        for (oi, &(a, b)) in p.object_ranges.iter().enumerate() {
            for t in a..b {
                p.triangle_object[t as usize] = oi as u16;
            }
        }
        p.clusters = clusters(&p);
        Ok(p)
    }
}

/// A scene flattened for rendering: one vertex and triangle list, linear-light albedo.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PreparedScene {
    /// World positions.
    pub positions: Vec<Vec3>,
    /// World unit normals.
    pub normals: Vec<Vec3>,
    /// Linear-light albedo per vertex.
    pub albedo: Vec<Vec3>,
    /// Triangles over all objects.
    pub triangles: Vec<[u32; 3]>,
    /// Object index per triangle.
    pub triangle_object: Vec<u16>,
    /// Triangle range per object.
    pub object_ranges: Vec<(u32, u32)>,
    /// Kind per object.
    pub kinds: Vec<ObjectKind>,
    /// Specular strength per object.
    pub specular: Vec<f32>,
    /// Specular strength per vertex (that of its object).
    pub vertex_specular: Vec<f32>,
    /// Runs of consecutive triangles with bounds, for culling whole runs per view.
    pub clusters: Vec<Cluster>,
}

/// A run of consecutive triangles of one object, bounded by a sphere and a cone of face normals,
/// so that a renderer can skip it whole when it is out of view or faces away.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cluster {
    /// Object index.
    pub object: u16,
    /// First triangle.
    pub first: u32,
    /// One past the last triangle.
    pub end: u32,
    /// Bounding sphere centre, world frame.
    pub centre: Vec3,
    /// Bounding sphere radius, metres.
    pub radius: f32,
    /// Mean face normal (unit; zero when the normals do not fit a cone under 90 degrees).
    pub axis: Vec3,
    /// Cosine of the largest angle between `axis` and a face normal (<= 0: no cone).
    pub cos_half: f32,
    /// Sine of that angle.
    pub sin_half: f32,
}

/// Triangles per cluster: small enough to cull tightly on a finely tessellated arm, large enough
/// that the per-view cluster tests cost nothing.
const CLUSTER_TRIANGLES: u32 = 64;

fn clusters(p: &PreparedScene) -> Vec<Cluster> {
    let mut out = Vec::new();
    for (oi, &(a, b)) in p.object_ranges.iter().enumerate() {
        let mut first = a;
        while first < b {
            let end = (first + CLUSTER_TRIANGLES).min(b);
            let tris = &p.triangles[first as usize..end as usize];
            let (mut lo, mut hi) = (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN));
            let mut sum = Vec3::ZERO;
            for t in tris {
                let [x, y, z] = t.map(|i| p.positions[i as usize]);
                lo = lo.min(x).min(y).min(z);
                hi = hi.max(x).max(y).max(z);
                sum += (y - x).cross(z - x).normalize_or_zero();
            }
            let centre = (lo + hi) * 0.5;
            let mut radius = 0.0_f32;
            for t in tris {
                for &i in t {
                    radius = radius.max(p.positions[i as usize].distance(centre));
                }
            }
            let axis = sum.normalize_or_zero();
            let mut cos_half = if axis == Vec3::ZERO { -1.0 } else { 1.0_f32 };
            for t in tris {
                let [x, y, z] = t.map(|i| p.positions[i as usize]);
                let n = (y - x).cross(z - x).normalize_or_zero();
                if n != Vec3::ZERO {
                    cos_half = cos_half.min(axis.dot(n));
                }
            }
            let (axis, cos_half) = if cos_half > 0.0 {
                (axis, cos_half)
            } else {
                (Vec3::ZERO, -1.0)
            };
            out.push(Cluster {
                object: oi as u16,
                first,
                end,
                centre,
                // A hair more, for rounding in the view transform.
                radius: radius * (1.0 + 1e-5) + 1e-6,
                axis,
                cos_half,
                sin_half: (1.0 - cos_half * cos_half).max(0.0).sqrt(),
            });
            first = end;
        }
    }
    out
}

impl PreparedScene {
    /// The kind of object triangle `t` belongs to.
    #[must_use]
    pub fn kind_of(&self, t: u32) -> Option<ObjectKind> {
        let o = *self.triangle_object.get(t as usize)?;
        self.kinds.get(o as usize).copied()
    }
}

/// sRGB byte to linear light.
#[must_use]
pub fn srgb_to_linear(c: u8) -> f32 {
    let c = f32::from(c) / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

fn srgb_to_linear3(c: [u8; 3]) -> Vec3 {
    Vec3::new(
        srgb_to_linear(c[0]),
        srgb_to_linear(c[1]),
        srgb_to_linear(c[2]),
    )
}

/// Deterministic hash noise in [0, 1) for integer lattice points.
fn lattice(i: i32, j: i32, salt: u32) -> f32 {
    let mut h = (i as u32).wrapping_mul(0x8DA6_B343)
        ^ (j as u32).wrapping_mul(0xD816_3841)
        ^ salt.wrapping_mul(0xCB1A_B31F);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    (h & 0x00ff_ffff) as f32 / 16_777_216.0
}

/// A tessellated rectangle `origin + s * u + t * v` (s, t in [0, 1]), facing `u x v`, with a
/// colour from `paint(s_m, t_m)` (coordinates in metres).
fn quad_grid<F: Fn(f32, f32) -> [u8; 3]>(
    origin: Vec3,
    u: Vec3,
    v: Vec3,
    cell: f32,
    paint: F,
) -> (TriangleMesh, Vec<[u8; 3]>) {
    let nu = ((u.length() / cell).ceil() as u32).max(1);
    let nv = ((v.length() / cell).ceil() as u32).max(1);
    let mut verts = Vec::new();
    let mut cols = Vec::new();
    for j in 0..=nv {
        for i in 0..=nu {
            let (s, t) = (i as f32 / nu as f32, j as f32 / nv as f32);
            verts.push(origin + u * s + v * t);
            cols.push(paint(s * u.length(), t * v.length()));
        }
    }
    let mut tris = Vec::new();
    for j in 0..nv {
        for i in 0..nu {
            let a = j * (nu + 1) + i;
            let (b, c, d) = (a + 1, a + nu + 2, a + nu + 1);
            tris.push([a, b, c]);
            tris.push([a, c, d]);
        }
    }
    let n = u.cross(v).normalize();
    let normals = vec![n; verts.len()];
    // Indices are in range by construction.
    let mesh = TriangleMesh::new(verts, tris)
        .and_then(|m| m.with_normals(normals))
        .unwrap_or_default();
    (mesh, cols)
}

fn mix(a: [u8; 3], b: [u8; 3], t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    [0, 1, 2].map(|i| (f32::from(a[i]) * (1.0 - t) + f32::from(b[i]) * t) as u8)
}

fn room_objects() -> Vec<SceneObject> {
    let mut out = Vec::new();
    let mut push = |name: &str, (mesh, cols): (TriangleMesh, Vec<[u8; 3]>), spec: f32| {
        if let Ok(o) = SceneObject::new(
            name,
            ObjectKind::Background,
            mesh,
            Albedo::PerVertex(cols),
            spec,
        ) {
            out.push(o);
        }
    };
    let (x0, x1, y0, y1, z0, z1) = (-1.6_f32, 2.4_f32, -1.8_f32, 1.8_f32, -0.95_f32, 1.65_f32);
    // Floor: grey-beige vinyl tiles with speckle.
    push(
        "floor",
        quad_grid(
            Vec3::new(x0, y0, z0),
            Vec3::X * (x1 - x0),
            Vec3::Y * (y1 - y0),
            0.1,
            |s, t| {
                let tile = ((s / 0.4).floor() as i32 + (t / 0.4).floor() as i32) & 1;
                let base = if tile == 0 {
                    [150, 146, 138]
                } else {
                    [128, 124, 118]
                };
                mix(
                    base,
                    [90, 88, 84],
                    lattice((s * 10.0) as i32, (t * 10.0) as i32, 1) * 0.4,
                )
            },
        ),
        0.05,
    );
    // Ceiling, facing down.
    push(
        "ceiling",
        quad_grid(
            Vec3::new(x0, y0, z1),
            Vec3::Y * (y1 - y0),
            Vec3::X * (x1 - x0),
            0.2,
            |s, t| {
                mix(
                    [236, 236, 230],
                    [210, 210, 204],
                    lattice((s * 5.0) as i32, (t * 5.0) as i32, 2) * 0.5,
                )
            },
        ),
        0.0,
    );
    // Walls facing inward: pale green-grey paint with a darker skirting band.
    let wall = |seed: u32| {
        move |s: f32, t: f32| {
            if t < 0.12 {
                [96, 92, 88]
            } else {
                mix(
                    [198, 204, 190],
                    [172, 178, 166],
                    lattice((s * 6.0) as i32, (t * 6.0) as i32, seed) * 0.6,
                )
            }
        }
    };
    let h = z1 - z0;
    push(
        "wall_x0",
        quad_grid(
            Vec3::new(x0, y0, z0),
            Vec3::Y * (y1 - y0),
            Vec3::Z * h,
            0.15,
            wall(3),
        ),
        0.0,
    );
    push(
        "wall_x1",
        quad_grid(
            Vec3::new(x1, y1, z0),
            Vec3::Y * -(y1 - y0),
            Vec3::Z * h,
            0.15,
            wall(4),
        ),
        0.0,
    );
    push(
        "wall_y0",
        quad_grid(
            Vec3::new(x1, y0, z0),
            Vec3::X * -(x1 - x0),
            Vec3::Z * h,
            0.15,
            wall(5),
        ),
        0.0,
    );
    push(
        "wall_y1",
        quad_grid(
            Vec3::new(x0, y1, z0),
            Vec3::X * (x1 - x0),
            Vec3::Z * h,
            0.15,
            wall(6),
        ),
        0.0,
    );
    // A table under the forearm (well below the ring): wood-grain top and plain sides.
    let (tx0, tx1, ty0, ty1, tz) = (-0.45_f32, 0.75_f32, -0.55_f32, 0.45_f32, -0.48_f32);
    let wood = |s: f32, t: f32| {
        let wobble = (s * 3.1).sin() * 1.8 + (s * 7.3 + t * 2.0).sin() * 0.6;
        let grain = ((t * 70.0 + wobble).sin() * 0.5 + 0.5) * 0.6
            + ((t * 23.0 - wobble * 0.5).sin() * 0.5 + 0.5) * 0.4;
        mix([176, 132, 92], [128, 88, 56], grain)
    };
    push(
        "table_top",
        quad_grid(
            Vec3::new(tx0, ty0, tz),
            Vec3::X * (tx1 - tx0),
            Vec3::Y * (ty1 - ty0),
            0.02,
            wood,
        ),
        0.15,
    );
    let side = |_: f32, _: f32| [110, 80, 54];
    let th = 0.04;
    push(
        "table_side0",
        quad_grid(
            Vec3::new(tx0, ty0, tz - th),
            Vec3::X * (tx1 - tx0),
            Vec3::Z * th,
            0.05,
            side,
        ),
        0.0,
    );
    push(
        "table_side1",
        quad_grid(
            Vec3::new(tx1, ty1, tz - th),
            Vec3::X * -(tx1 - tx0),
            Vec3::Z * th,
            0.05,
            side,
        ),
        0.0,
    );
    push(
        "table_side2",
        quad_grid(
            Vec3::new(tx0, ty1, tz - th),
            Vec3::Y * -(ty1 - ty0),
            Vec3::Z * th,
            0.05,
            side,
        ),
        0.0,
    );
    push(
        "table_side3",
        quad_grid(
            Vec3::new(tx1, ty0, tz - th),
            Vec3::Y * (ty1 - ty0),
            Vec3::Z * th,
            0.05,
            side,
        ),
        0.0,
    );
    out
}

/// A flat square plate facing `-z` of `world_from_plate` (for noise tests), `size` metres wide.
#[must_use]
pub fn plate(world_from_plate: &RigidTransform, size: f32, rgb: [u8; 3]) -> SceneObject {
    let half = size * 0.5;
    // Facing -z: u x v = -z with u = +y, v = +x.
    let (mut mesh, cols) = quad_grid(
        Vec3::new(-half, -half, 0.0),
        Vec3::Y * size,
        Vec3::X * size,
        size / 16.0,
        |_, _| rgb,
    );
    mesh.transform(world_from_plate);
    SceneObject {
        name: "plate".to_owned(),
        kind: ObjectKind::Clutter,
        mesh,
        albedo: Albedo::PerVertex(cols),
        specular: 0.0,
        two_sided: false,
    }
}
