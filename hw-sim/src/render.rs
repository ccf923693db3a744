//! Rendering one camera's depth and colour images from a [`PreparedScene`], with the D415 depth
//! error model.
//!
//! Depth: the scene is rasterised with the pinhole depth intrinsics (exact `z` per pixel), then
//! per pixel: out of the working range -> 0; grazing view -> 0 (with a soft onset); the stereo
//! occlusion shadow (surface not seen by the right imager, 55 mm along +x) -> 0; Gaussian
//! disparity noise (RMS `subpixel` px, i.e. depth RMS `z^2 subpixel / (fx baseline)`); flying
//! pixels (a random mix of the two depths) along depth edges; small random holes; quantisation
//! to the depth units.
//!
//! Colour: the lens distortion is applied to the vertices (triangles are small, and the room is
//! tessellated finely, so straight edges between distorted vertices are accurate), the scene is
//! rasterised with barycentrics, then shaded per pixel in linear light (Lambert with a wrapped
//! term for skin, a sky/ground ambient, a little Blinn-Phong specular), softened by a 3x3
//! binomial filter (lens and demosaicing blur, which also removes stair-step aliasing) and given
//! sensor noise.

use glam::{DVec2, Vec2, Vec3};
use limbrig_calibration::{DistortionModel, Intrinsics};
use limbrig_geometry::raster::{
    Cull, Framebuffer, NO_TRIANGLE, VertexCache, draw_triangles_cached,
};
use limbrig_geometry::{DepthImage, RgbImage, RigidTransform};

use crate::camera::DepthErrorModel;
use crate::scene::{ObjectKind, PreparedScene};

/// Near clipping distance, metres.
const NEAR: f32 = 0.02;

/// Errors from rendering.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RenderError {
    /// The intrinsics are unusable.
    #[error("camera intrinsics are invalid: {0}")]
    Intrinsics(#[from] limbrig_calibration::IntrinsicsError),
    /// The depth image could not be built (bad depth units).
    #[error("depth image: {0}")]
    Image(#[from] limbrig_geometry::ImageError),
    /// The error model is invalid.
    #[error("depth error model: {0}")]
    Model(#[from] crate::camera::CameraError),
}

/// Counter-based deterministic random numbers (SplitMix64 over a key), so that every pixel's
/// noise depends only on the seed and its position: same seed, same bytes, in any order.
#[derive(Debug, Clone, Copy)]
pub struct Noise {
    key: u64,
}

impl Noise {
    /// A stream for `seed`, separated by `salt` (camera, stream, frame).
    #[must_use]
    pub fn new(seed: u64, salt: u64) -> Self {
        Self {
            key: mix64(seed ^ mix64(salt.wrapping_add(0x9E37_79B9_7F4A_7C15))),
        }
    }

    /// 64 random bits for index `i`.
    #[must_use]
    #[inline]
    pub fn bits(&self, i: u64) -> u64 {
        mix64(self.key ^ i.wrapping_mul(0xD1B5_4A32_D192_ED03))
    }

    /// Uniform in [0, 1).
    #[must_use]
    #[inline]
    pub fn uniform(&self, i: u64) -> f32 {
        (self.bits(i) >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Approximately standard normal (sum of four uniforms, scaled; tails cut at 3.5 sigma).
    #[must_use]
    #[inline]
    pub fn normal(&self, i: u64) -> f32 {
        let b = self.bits(i);
        let s = (b & 0xffff) + ((b >> 16) & 0xffff) + ((b >> 32) & 0xffff) + (b >> 48);
        // Sum of 4 U(0,1): mean 2, variance 1/3.
        (s as f32 / 65536.0 - 2.0) * 1.732_050_8
    }
}

#[inline]
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Reusable buffers for rendering (avoids reallocating per frame).
#[derive(Debug, Default)]
pub struct RenderScratch {
    cache: VertexCache,
    depth_fb: Option<Framebuffer>,
    color_fb: Option<Framebuffer>,
    depth_z: Vec<f32>,
    depth_out: Vec<f32>,
    rows: [Vec<Vec3>; 3],
    shaded: Vec<Vec3>,
}

/// What a depth render produced besides the image.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DepthStats {
    /// Pixels where the ideal render saw a surface in range.
    pub in_range: usize,
    /// Pixels dropped for a grazing view.
    pub grazing: usize,
    /// Pixels dropped in the stereo occlusion shadow.
    pub shadow: usize,
    /// Pixels turned into flying pixels.
    pub flying: usize,
    /// Pixels dropped in random holes.
    pub holes: usize,
}

/// The ideal (noise-free) depth buffer of a view: per pixel `z` in metres (0 = nothing) and the
/// triangle id.
///
/// # Errors
/// [`RenderError::Intrinsics`].
pub fn render_ideal_depth(
    scene: &PreparedScene,
    k: &Intrinsics,
    world_from_depth: &RigidTransform,
    scratch: &mut RenderScratch,
) -> Result<(Vec<f32>, Vec<u32>), RenderError> {
    k.validate()?;
    raster_view(
        scene,
        k,
        world_from_depth,
        false,
        f32::INFINITY,
        scratch,
        |_| true,
    );
    let Some(fb) = scratch.depth_fb.as_ref() else {
        return Ok((Vec::new(), Vec::new()));
    };
    let z = fb
        .inv_depth()
        .iter()
        .map(|&w| if w > 0.0 { 1.0 / w } else { 0.0 })
        .collect();
    Ok((z, fb.triangle_ids().to_vec()))
}

/// Rasterise the scene from `world_from_cam` into the depth (`bary = false`) or colour buffer.
///
/// Whole clusters are skipped when their bounding sphere is outside the (slightly widened) view
/// frustum, behind the near plane, entirely beyond `far` (nothing there can be measured, and it
/// hides only what is even farther), or when every face in them faces away from the camera (the
/// rasteriser would cull each of them); the vertices of the rest are transformed and projected
/// once, on first use.
fn raster_view<F: Fn(ObjectKind) -> bool>(
    scene: &PreparedScene,
    k: &Intrinsics,
    world_from_cam: &RigidTransform,
    bary: bool,
    far: f32,
    scratch: &mut RenderScratch,
    include: F,
) {
    let cam_from_world = world_from_cam.inverse().to_f32();
    let camera_centre = world_from_cam.translation().as_vec3();
    let slot = if bary {
        &mut scratch.color_fb
    } else {
        &mut scratch.depth_fb
    };
    let reusable = slot.as_ref().is_some_and(|fb| {
        fb.width() == k.width && fb.height() == k.height && fb.barycentrics().is_some() == bary
    });
    if !reusable {
        *slot = Some(Framebuffer::new(k.width, k.height, bary));
    }
    let Some(fb) = slot.as_mut() else {
        return;
    };
    if reusable {
        fb.clear();
    }
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.ppx as f32, k.ppy as f32);
    let distort = k.model == DistortionModel::BrownConrady;
    let [k1, k2, p1, p2, k3] = k.coeffs.map(|c| c as f32);
    let project = move |v: Vec3| -> Option<Vec2> {
        let (x, y) = (v.x / v.z, v.y / v.z);
        if !distort {
            return Some(Vec2::new(fx * x + cx, fy * y + cy));
        }
        let r2 = x * x + y * y;
        // Beyond ~56 degrees off axis the polynomial is not a lens model any more.
        if r2 > 2.25 {
            return None;
        }
        let f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * f + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y);
        Some(Vec2::new(fx * xd + cx, fy * yd + cy))
    };
    // Frustum side planes through the optical centre (inward unit normals), widened by a few
    // pixels, and by a tenth of the image where lens distortion moves the edges.
    let (w, h) = (k.width as f32, k.height as f32);
    let (mx, my) = if distort {
        (0.1 * w, 0.1 * h)
    } else {
        (2.0, 2.0)
    };
    let (x_lo, x_hi) = ((-0.5 - mx - cx) / fx, (w - 0.5 + mx - cx) / fx);
    let (y_lo, y_hi) = ((-0.5 - my - cy) / fy, (h - 0.5 + my - cy) / fy);
    let planes = [
        Vec3::new(1.0, 0.0, -x_lo).normalize(),
        Vec3::new(-1.0, 0.0, x_hi).normalize(),
        Vec3::new(0.0, 1.0, -y_lo).normalize(),
        Vec3::new(0.0, -1.0, y_hi).normalize(),
    ];
    let cache = &mut scratch.cache;
    cache.begin(scene.positions.len());
    let to_camera = |p: Vec3| cam_from_world.transform_point(p);
    if scene.clusters.is_empty() {
        // A scene assembled by hand, without clusters: draw every object whole.
        for (oi, &(a, b)) in scene.object_ranges.iter().enumerate() {
            if include(scene.kinds[oi]) {
                draw_triangles_cached(
                    fb,
                    &scene.positions,
                    to_camera,
                    project,
                    &scene.triangles[a as usize..b as usize],
                    a,
                    NEAR,
                    Cull::Back,
                    cache,
                );
            }
        }
        return;
    }
    // Foreground first, so that the room behind the patient mostly fails the depth test.
    let foreground = scene
        .clusters
        .iter()
        .filter(|cl| scene.kinds[cl.object as usize] != ObjectKind::Background);
    let background = scene
        .clusters
        .iter()
        .filter(|cl| scene.kinds[cl.object as usize] == ObjectKind::Background);
    for cl in foreground.chain(background) {
        if !include(scene.kinds[cl.object as usize]) {
            continue;
        }
        let c = to_camera(cl.centre);
        let r = cl.radius;
        if c.z + r < NEAR || c.z - r > far || planes.iter().any(|n| n.dot(c) < -r) {
            continue;
        }
        if cl.cos_half > 0.0 {
            // Back-facing throughout: n . (p - camera) > 0 for every face normal n in the cone
            // and point p in the sphere, i.e. |d| cos(beta + alpha) > r.
            let d = cl.centre - camera_centre;
            let dd = d.length();
            if dd > r {
                let cb = cl.axis.dot(d) / dd;
                let sb = (1.0 - cb * cb).max(0.0).sqrt();
                let cos_sum = cb * cl.cos_half - sb * cl.sin_half;
                if cos_sum > 0.0 && dd * cos_sum > r + 1e-5 {
                    continue;
                }
            }
        }
        draw_triangles_cached(
            fb,
            &scene.positions,
            to_camera,
            project,
            &scene.triangles[cl.first as usize..cl.end as usize],
            cl.first,
            NEAR,
            Cull::Back,
            cache,
        );
    }
}

/// Render a depth frame with the error model.
///
/// `noise` seeds this frame's randomness. Returns the Z16 image and what the artefacts removed.
///
/// # Errors
/// [`RenderError`] for invalid intrinsics, depth units or model.
pub fn render_depth(
    scene: &PreparedScene,
    k: &Intrinsics,
    world_from_depth: &RigidTransform,
    model: &DepthErrorModel,
    depth_units: f32,
    noise: Noise,
    scratch: &mut RenderScratch,
) -> Result<(DepthImage, DepthStats), RenderError> {
    k.validate()?;
    model.validate()?;
    let mut image = DepthImage::zeros(k.width, k.height, depth_units)?;
    // Nothing beyond the far end of the disparity window can be measured (a little margin for
    // the disparity noise is not needed: noise is added to in-range pixels only).
    let far = model.max_z(k.fx) as f32 * 1.001;
    raster_view(scene, k, world_from_depth, false, far, scratch, |_| true);
    let RenderScratch {
        depth_fb,
        depth_z,
        depth_out,
        ..
    } = scratch;
    let Some(fb) = depth_fb.as_ref() else {
        return Ok((image, DepthStats::default()));
    };
    let (w, h) = (k.width as usize, k.height as usize);
    let fx = k.fx as f32;
    let fb_baseline = (k.fx * model.baseline_m) as f32;
    let d_min = model.disparity_shift as f32;
    let d_max = (model.disparity_shift + model.disparity_range) as f32;
    let cos_max = (model.grazing_max_deg.to_radians().cos()) as f32;
    let cos_start = (model.grazing_start_deg.to_radians().cos()) as f32;
    // Face normals are taken in the world frame; view rays are turned into it.
    let world_rot = world_from_depth.rotation_matrix().as_mat3();
    let positions = &scene.positions;
    let mut stats = DepthStats::default();
    // Metres per pixel, 0 = invalid.
    let z = depth_z;
    z.clear();
    z.resize(w * h, 0.0);
    let inv = fb.inv_depth();
    let ids = fb.triangle_ids();
    let (cx, cy) = (k.ppx as f32, k.ppy as f32);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if inv[i] <= 0.0 {
                continue;
            }
            let zi = 1.0 / inv[i];
            let disparity = fb_baseline / zi;
            if disparity < d_min || disparity > d_max {
                continue;
            }
            stats.in_range += 1;
            let t = ids[i];
            if t == NO_TRIANGLE {
                continue;
            }
            let [a, b, c] = scene.triangles[t as usize].map(|j| positions[j as usize]);
            let n = (b - a).cross(c - a);
            let ray = world_rot * Vec3::new((x as f32 - cx) / fx, (y as f32 - cy) / fx, 1.0);
            let nr = n.length_squared() * ray.length_squared();
            let cos = if nr > 0.0 {
                n.dot(ray).abs() / nr.sqrt()
            } else {
                0.0
            };
            if cos < cos_max {
                stats.grazing += 1;
                continue;
            }
            if cos < cos_start {
                let p = (cos_start - cos) / (cos_start - cos_max);
                if noise.uniform(i as u64 * 4 + 1) < p {
                    stats.grazing += 1;
                    continue;
                }
            }
            z[i] = zi;
        }
    }
    // Stereo occlusion shadow: the right imager sits `baseline` along +x, so a point at column u
    // with disparity d appears at u - d there; it is hidden when a point to its right lands at
    // or left of that position (closer, by construction).
    if model.occlusion_shadow {
        for y in 0..h {
            let row = &mut z[y * w..(y + 1) * w];
            let mut min_r = f32::INFINITY;
            for x in (0..w).rev() {
                let zi = row[x];
                if zi <= 0.0 {
                    continue;
                }
                let r = x as f32 - fb_baseline / zi;
                if r > min_r + 0.5 {
                    row[x] = 0.0;
                    stats.shadow += 1;
                } else {
                    min_r = min_r.min(r);
                }
            }
        }
    }
    // Flying pixels: at a depth edge the matcher mixes the two sides.
    let step = model.edge_step_m as f32;
    let out = depth_out;
    out.clear();
    out.extend_from_slice(z);
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let zi = z[i];
            if zi <= 0.0 {
                continue;
            }
            let mut far = 0.0_f32;
            for j in [i - 1, i + 1, i - w, i + w] {
                let zj = z[j];
                if zj > zi + step && zj > far {
                    far = zj;
                }
            }
            if far > 0.0 && noise.uniform(i as u64 * 4 + 2) < model.flying_probability as f32 {
                let t = 0.15 + 0.7 * noise.uniform(i as u64 * 4 + 3);
                out[i] = zi + (far - zi) * t;
                stats.flying += 1;
            }
        }
    }
    // Random small holes.
    let n_holes = {
        // Poisson by inversion (means are small).
        let mean = model.holes_per_image;
        let u = f64::from(noise.uniform(u64::MAX - 1));
        let (mut kk, mut p, mut cdf) = (0u32, (-mean).exp(), (-mean).exp());
        while u > cdf && kk < 200 {
            kk += 1;
            p *= mean / f64::from(kk);
            cdf += p;
        }
        kk
    };
    for hole in 0..n_holes {
        let base = u64::MAX / 2 + u64::from(hole) * 8;
        let hx = noise.uniform(base) * w as f32;
        let hy = noise.uniform(base + 1) * h as f32;
        let [r0, r1] = model.hole_radius_px.map(|v| v as f32);
        let rx = r0 + (r1 - r0) * noise.uniform(base + 2);
        let ry = rx * (0.5 + noise.uniform(base + 3));
        let (xa, xb) = ((hx - rx).max(0.0) as usize, ((hx + rx) as usize).min(w - 1));
        let (ya, yb) = ((hy - ry).max(0.0) as usize, ((hy + ry) as usize).min(h - 1));
        for y in ya..=yb {
            for x in xa..=xb {
                let (dx, dy) = ((x as f32 - hx) / rx, (y as f32 - hy) / ry);
                let i = y * w + x;
                if dx * dx + dy * dy <= 1.0 && out[i] > 0.0 {
                    out[i] = 0.0;
                    stats.holes += 1;
                }
            }
        }
    }
    // Disparity noise and quantisation.
    let sigma = model.subpixel as f32;
    let units = depth_units;
    let data = image.data_mut();
    for (i, &zi) in out.iter().enumerate() {
        if zi <= 0.0 {
            continue;
        }
        let d = fb_baseline / zi + sigma * noise.normal(i as u64 * 4);
        if d <= 0.0 {
            continue;
        }
        let zn = fb_baseline / d;
        let q = (zn / units).round();
        if q >= 1.0 && q <= f32::from(u16::MAX) {
            data[i] = q as u16;
        }
    }
    Ok((image, stats))
}

/// Lights of the room, in the world frame (z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Direction towards the key light (unit).
    pub key_dir: Vec3,
    /// Key light colour and intensity (linear).
    pub key: Vec3,
    /// Direction towards the fill light (unit).
    pub fill_dir: Vec3,
    /// Fill light (linear).
    pub fill: Vec3,
    /// Ambient from above (linear).
    pub sky: Vec3,
    /// Ambient from below (linear).
    pub ground: Vec3,
}

impl Default for Lighting {
    fn default() -> Self {
        Self {
            key_dir: Vec3::new(0.3, -0.35, 1.0).normalize(),
            key: Vec3::new(1.05, 1.0, 0.93),
            fill_dir: Vec3::new(-0.5, 0.8, 0.3).normalize(),
            fill: Vec3::new(0.28, 0.30, 0.34),
            sky: Vec3::new(0.36, 0.37, 0.39),
            ground: Vec3::new(0.26, 0.25, 0.23),
        }
    }
}

fn linear_to_srgb_lut() -> [u8; 4096] {
    std::array::from_fn(|i| {
        let c = i as f32 / 4095.0;
        let s = if c <= 0.003_130_8 {
            c * 12.92
        } else {
            1.055 * c.powf(1.0 / 2.4) - 0.055
        };
        (s * 255.0 + 0.5).clamp(0.0, 255.0) as u8
    })
}

/// Sensor noise and sRGB encoding in one table: entry `(idx << 4) | u` is the sRGB byte of the
/// linear value `idx / 4095` after adding shot-like noise (amplitude growing with brightness,
/// `0.004 + 0.02 sqrt(v)`, read noise included) at uniform level `u` of 16 in `[-0.5, 0.5)`.
fn sensor_noise_table() -> &'static [u8; 65536] {
    static TABLE: std::sync::OnceLock<Box<[u8; 65536]>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let lut = linear_to_srgb_lut();
        let mut t = Box::new([0_u8; 65536]);
        for (i, e) in t.iter_mut().enumerate() {
            let v = (i >> 4) as f32 / 4095.0;
            let u = ((i & 15) as f32 + 0.5) / 16.0 - 0.5;
            let amp = 0.004 + 0.02 * v.sqrt();
            let nv = (v + u * amp).clamp(0.0, 1.0);
            *e = lut[(nv * 4095.0) as usize & 4095];
        }
        t
    })
}

/// Per-vertex diffuse radiance (albedo times the view-independent lighting), linear light.
///
/// Triangles are far smaller than a colour pixel's footprint on the patient's 0.7 mm mesh, so
/// Gouraud shading of the diffuse term is indistinguishable from per-pixel shading there; the
/// room's planes have constant normals. The view-dependent specular term is added per pixel.
#[must_use]
pub fn vertex_radiance(scene: &PreparedScene, lighting: &Lighting) -> Vec<Vec3> {
    let mut skin_vertex = vec![false; scene.positions.len()];
    for (oi, &(a, b)) in scene.object_ranges.iter().enumerate() {
        if scene.kinds[oi] == ObjectKind::Patient {
            for t in &scene.triangles[a as usize..b as usize] {
                for &v in t {
                    skin_vertex[v as usize] = true;
                }
            }
        }
    }
    scene
        .normals
        .iter()
        .zip(&scene.albedo)
        .zip(skin_vertex)
        .map(|((&n, &albedo), skin)| {
            // Wrapped diffuse softens the terminator, as light scattering under skin does.
            let wrap = if skin { 0.35 } else { 0.0 };
            let diffuse = |l: Vec3| ((n.dot(l) + wrap) / (1.0 + wrap)).max(0.0);
            let hemi = n.z * 0.5 + 0.5;
            let mut light = lighting.sky * hemi + lighting.ground * (1.0 - hemi);
            light += lighting.key * diffuse(lighting.key_dir)
                + lighting.fill * diffuse(lighting.fill_dir);
            albedo * light
        })
        .collect()
}

/// Render a colour frame. `radiance` is [`vertex_radiance`] of the same scene and lighting.
///
/// # Errors
/// [`RenderError::Intrinsics`].
pub fn render_color(
    scene: &PreparedScene,
    radiance: &[Vec3],
    k: &Intrinsics,
    world_from_color: &RigidTransform,
    lighting: &Lighting,
    noise: Noise,
    scratch: &mut RenderScratch,
) -> Result<RgbImage, RenderError> {
    k.validate()?;
    let camera_centre = world_from_color.translation().as_vec3();
    let (w, h) = (k.width as usize, k.height as usize);
    // Rasterise (fills scratch.color_fb), then shade row by row into a three-row window of the
    // horizontally blurred image, and finish each row (vertical blur, noise, sRGB) as soon as
    // the row below it is shaded.
    raster_view(
        scene,
        k,
        world_from_color,
        true,
        f32::INFINITY,
        scratch,
        |_| true,
    );
    let RenderScratch {
        color_fb,
        rows,
        shaded,
        ..
    } = scratch;
    let Some(fb) = color_fb.as_ref() else {
        return Ok(RgbImage::black(k.width, k.height));
    };
    let ids = fb.triangle_ids();
    let Some(bary) = fb.barycentrics() else {
        return Ok(RgbImage::black(k.width, k.height));
    };
    if radiance.len() != scene.positions.len() || w == 0 || h == 0 {
        return Ok(RgbImage::black(k.width, k.height));
    }
    let key_dir = lighting.key_dir;
    let key = lighting.key;
    let shade_row = |y: usize, out: &mut Vec<Vec3>| {
        out.clear();
        out.extend(
            ids[y * w..(y + 1) * w]
                .iter()
                .zip(&bary[y * w..(y + 1) * w])
                .map(|(&t, &[b1, b2])| {
                    if t == NO_TRIANGLE {
                        return Vec3::ZERO;
                    }
                    let [a, b, c] = scene.triangles[t as usize].map(|j| j as usize);
                    let b0 = 1.0 - b1 - b2;
                    let mut col = radiance[a] * b0 + radiance[b] * b1 + radiance[c] * b2;
                    let spec_k = scene.specular[scene.triangle_object[t as usize] as usize];
                    if spec_k > 0.0 {
                        let n =
                            scene.normals[a] * b0 + scene.normals[b] * b1 + scene.normals[c] * b2;
                        let p = scene.positions[a] * b0
                            + scene.positions[b] * b1
                            + scene.positions[c] * b2;
                        let v = (camera_centre - p).normalize_or_zero();
                        // cos of the normal to the half vector, one square root for both norms.
                        let hv = v + key_dir;
                        let nh = n.dot(hv);
                        if nh > 0.0 {
                            let cos2 =
                                nh * nh / (n.length_squared() * hv.length_squared()).max(1e-12);
                            if cos2 > 0.25 {
                                let s4 = cos2 * cos2;
                                let s8 = s4 * s4;
                                col += key * (spec_k * s8 * s8 * s8);
                            }
                        }
                    }
                    col
                }),
        );
    };
    let hblur = |src: &[Vec3], dst: &mut Vec<Vec3>| {
        dst.clear();
        dst.extend((0..w).map(|x| {
            let l = src[x.saturating_sub(1)];
            let r = src[(x + 1).min(w - 1)];
            (l + r + src[x] * 2.0) * 0.25
        }));
    };
    // 3x3 binomial blur (lens and demosaicing softness) in linear light, then sensor noise and
    // sRGB encoding.
    let table = sensor_noise_table();
    let mut img = RgbImage::black(k.width, k.height);
    let data = img.data_mut();
    shade_row(0, shaded);
    hblur(shaded, &mut rows[1]);
    let [r0, r1, _] = &mut *rows;
    r0.clone_from(r1);
    for y in 0..h {
        let next = (y + 1).min(h - 1);
        if next != y {
            shade_row(next, shaded);
            hblur(shaded, &mut rows[2]);
        } else {
            let [_, r1, r2] = &mut *rows;
            r2.clone_from(r1);
        }
        let row = y * w;
        let out = &mut data[row * 3..(row + w) * 3];
        for (x, (px, ((&above, &here), &below))) in out
            .chunks_exact_mut(3)
            .zip(rows[0].iter().zip(&rows[1]).zip(&rows[2]))
            .enumerate()
        {
            let c = (above + below + here * 2.0) * 0.25;
            let b = noise.bits((row + x) as u64);
            for (ch, (v, o)) in [c.x, c.y, c.z].into_iter().zip(px).enumerate() {
                let idx = (v.clamp(0.0, 1.0) * 4095.0) as usize & 4095;
                let u = ((b >> (ch * 4)) & 15) as usize;
                *o = table[(idx << 4) | u];
            }
        }
        rows.rotate_left(1);
    }
    Ok(img)
}

/// Deproject a depth image to camera-frame points (metres), skipping invalid pixels.
#[must_use]
pub fn deproject(depth: &DepthImage, k: &Intrinsics) -> Vec<Vec3> {
    let mut out = Vec::new();
    for y in 0..depth.height() {
        for x in 0..depth.width() {
            if let Some(z) = depth.depth_m(x, y) {
                let p = k.deproject(DVec2::new(f64::from(x), f64::from(y)), f64::from(z));
                out.push(p.as_vec3());
            }
        }
    }
    out
}
