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
//! tessellated finely, so straight edges between distorted vertices are accurate); per visible
//! vertex the linear-light radiance (Lambert with a wrapped term for skin, a sky/ground
//! ambient, a little Blinn-Phong specular) is computed once and interpolated while
//! rasterising (`crate::raster`); the patient and objects are drawn at full resolution, the
//! room at half; then composition, a 3x3 binomial filter (lens and demosaicing blur, which
//! also removes stair-step aliasing) and sensor noise.

use std::time::{Duration, Instant};

use glam::{DVec2, Vec2, Vec3};
use limbrig_calibration::{DistortionModel, Intrinsics};
use limbrig_geometry::raster::{Cull, Framebuffer, VertexCache, draw_triangles_cached};
use limbrig_geometry::{DepthImage, RgbImage, RigidTransform};

use crate::camera::DepthErrorModel;
use crate::raster;
use crate::scene::{Cluster, ObjectKind, PreparedScene};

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
    /// For [`render_ideal_depth`] (the general rasteriser, with triangle ids).
    cache: VertexCache,
    depth_fb: Option<Framebuffer>,
    /// Depth camera: `1/z` and the cosine of the view angle.
    depth_buf: raster::Buffer<1>,
    depth_stage: raster::VertexStage<1>,
    /// Colour camera: `1/z` and linear radiance of the objects (full resolution) and of the
    /// room (half resolution).
    color_buf: raster::Buffer<3>,
    color_stage: raster::VertexStage<3>,
    room_buf: raster::Buffer<3>,
    room_stage: raster::VertexStage<3>,
    ranges: Vec<(u32, u32)>,
    /// Depth post-processing: three rows of metric depth.
    depth_rows: [Vec<f32>; 3],
    rows: ColorRows,
    times: StageTimes,
}

impl RenderScratch {
    /// Wall-clock time of the stages of the last [`render_depth`] and [`render_color`] with
    /// this scratch (for profiling).
    #[must_use]
    pub fn stage_times(&self) -> StageTimes {
        self.times
    }
}

/// Wall-clock time of the stages of one depth and one colour render.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StageTimes {
    /// Depth: culling, vertex stage and rasterisation.
    pub depth_raster: Duration,
    /// Depth: the error model (range, grazing, shadow, flying pixels, noise, holes).
    pub depth_model: Duration,
    /// Colour: the patient and objects at full resolution.
    pub color_objects: Duration,
    /// Colour: the room at half resolution.
    pub color_room: Duration,
    /// Colour: composition, blur, sensor noise and sRGB encoding.
    pub color_finish: Duration,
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
    raster_view(scene, k, world_from_depth, scratch);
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

/// The lens of `k` as a projection from the camera frame to pixels: pinhole, plus the
/// Brown-Conrady polynomial where the intrinsics carry it (`None` beyond ~56 degrees off axis,
/// where the polynomial is not a lens model any more).
fn lens(k: &Intrinsics) -> impl Fn(Vec3) -> Option<Vec2> + Copy {
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.ppx as f32, k.ppy as f32);
    let distort = k.model == DistortionModel::BrownConrady;
    let [k1, k2, p1, p2, k3] = k.coeffs.map(|c| c as f32);
    move |v: Vec3| -> Option<Vec2> {
        let (x, y) = (v.x / v.z, v.y / v.z);
        if !distort {
            return Some(Vec2::new(fx * x + cx, fy * y + cy));
        }
        let r2 = x * x + y * y;
        if r2 > 2.25 {
            return None;
        }
        let f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * f + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y);
        Some(Vec2::new(fx * xd + cx, fy * yd + cy))
    }
}

/// The triangle ranges of `scene` worth drawing from `world_from_cam`, foreground first (so
/// that the room behind the patient mostly fails the depth test), into `out`.
///
/// Whole clusters are skipped when their bounding sphere is outside the (slightly widened) view
/// frustum, behind the near plane, entirely beyond `far` (nothing there can be measured, and it
/// hides only what is even farther), or when every face in them faces away from the camera (the
/// rasteriser would cull each of them). A scene assembled by hand, without clusters, is drawn
/// object by object.
fn visible_ranges<F: Fn(ObjectKind) -> bool>(
    scene: &PreparedScene,
    k: &Intrinsics,
    world_from_cam: &RigidTransform,
    far: f32,
    include: F,
    out: &mut Vec<(u32, u32)>,
) {
    out.clear();
    if scene.clusters.is_empty() {
        out.extend(
            scene
                .object_ranges
                .iter()
                .zip(&scene.kinds)
                .filter(|&(_, &kind)| include(kind))
                .map(|(&r, _)| r),
        );
        return;
    }
    let cam_from_world = world_from_cam.inverse().to_f32();
    let camera_centre = world_from_cam.translation().as_vec3();
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.ppx as f32, k.ppy as f32);
    // Frustum side planes through the optical centre (inward unit normals), widened by a few
    // pixels, and by a tenth of the image where lens distortion moves the edges.
    let (w, h) = (k.width as f32, k.height as f32);
    let (mx, my) = if k.model == DistortionModel::BrownConrady {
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
    let visible = |cl: &Cluster| {
        let c = cam_from_world.transform_point(cl.centre);
        let r = cl.radius;
        if c.z + r < NEAR || c.z - r > far || planes.iter().any(|n| n.dot(c) < -r) {
            return false;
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
                    return false;
                }
            }
        }
        true
    };
    let is_background = |cl: &Cluster| scene.kinds[cl.object as usize] == ObjectKind::Background;
    let mut push = |cl: &Cluster| match out.last_mut() {
        // Neighbouring clusters merge into one range.
        Some(last) if last.1 == cl.first => last.1 = cl.end,
        _ => out.push((cl.first, cl.end)),
    };
    for cl in &scene.clusters {
        if !is_background(cl) && include(scene.kinds[cl.object as usize]) && visible(cl) {
            push(cl);
        }
    }
    // The room near to far (the table before the floor under it), so that little of it is
    // shaded twice.
    let mut room: Vec<(f32, &Cluster)> = scene
        .clusters
        .iter()
        .filter(|cl| is_background(cl) && include(scene.kinds[cl.object as usize]) && visible(cl))
        .map(|cl| (cl.centre.distance(camera_centre) - cl.radius, cl))
        .collect();
    room.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (_, cl) in room {
        push(cl);
    }
}

/// Rasterise the scene from `world_from_cam` into the depth buffer with triangle ids (the
/// general rasteriser, for truth).
fn raster_view(
    scene: &PreparedScene,
    k: &Intrinsics,
    world_from_cam: &RigidTransform,
    scratch: &mut RenderScratch,
) {
    let cam_from_world = world_from_cam.inverse().to_f32();
    let reusable = scratch
        .depth_fb
        .as_ref()
        .is_some_and(|fb| fb.width() == k.width && fb.height() == k.height);
    if !reusable {
        scratch.depth_fb = Some(Framebuffer::new(k.width, k.height, false));
    }
    let Some(fb) = scratch.depth_fb.as_mut() else {
        return;
    };
    if reusable {
        fb.clear();
    }
    visible_ranges(
        scene,
        k,
        world_from_cam,
        f32::INFINITY,
        |_| true,
        &mut scratch.ranges,
    );
    let cache = &mut scratch.cache;
    cache.begin(scene.positions.len());
    let project = lens(k);
    for &(a, b) in &scratch.ranges {
        draw_triangles_cached(
            fb,
            &scene.positions,
            |p| cam_from_world.transform_point(p),
            project,
            &scene.triangles[a as usize..b as usize],
            a,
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
    // The units are checked before any work (an empty image costs nothing).
    DepthImage::new(0, 0, depth_units, Vec::new())?;
    // Nothing beyond the far end of the disparity window can be measured (a little margin for
    // the disparity noise is not needed: noise is added to in-range pixels only).
    let far = model.max_z(k.fx) as f32 * 1.001;
    let t0 = Instant::now();
    depth_raster(scene, k, world_from_depth, far, scratch);
    let t1 = Instant::now();
    let post = DepthPost::new(k, model, depth_units);
    let (w, h) = (k.width as usize, k.height as usize);
    let mut stats = DepthStats::default();
    let mut data = Vec::with_capacity(w * h);
    post.run(
        &scratch.depth_buf,
        noise,
        &mut scratch.depth_rows,
        &mut data,
        &mut stats,
    );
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
                if dx * dx + dy * dy <= 1.0 && data[i] > 0 {
                    data[i] = 0;
                    stats.holes += 1;
                }
            }
        }
    }
    let image = DepthImage::new(k.width, k.height, depth_units, data)?;
    scratch.times.depth_raster = t1 - t0;
    scratch.times.depth_model = t1.elapsed();
    Ok((image, stats))
}

/// The depth camera's rasterisation: `1/z` and the cosine of the view angle per pixel into
/// `scratch.depth_buf`, for what lies nearer than `far`.
#[inline(never)]
fn depth_raster(
    scene: &PreparedScene,
    k: &Intrinsics,
    world_from_depth: &RigidTransform,
    far: f32,
    scratch: &mut RenderScratch,
) {
    let cam_from_world = world_from_depth.inverse().to_f32();
    let cam_from_world_rot = world_from_depth.rotation_matrix().as_mat3().transpose();
    let normals = &scene.normals;
    // Per vertex: the cosine between its normal and the view ray (smooth vertex normals, so the
    // drop-out follows the surface rather than its facets).
    let view = raster::View {
        to_camera: |p: Vec3| cam_from_world.transform_point(p),
        project: lens(k),
        attributes: |v: usize, cam: Vec3| {
            let n = normals
                .get(v)
                .map_or(Vec3::ZERO, |&n| cam_from_world_rot * n);
            let nr = n.length_squared() * cam.length_squared();
            [if nr > 0.0 {
                n.dot(cam).abs() / nr.sqrt()
            } else {
                0.0
            }]
        },
        near: NEAR,
        far,
    };
    visible_ranges(
        scene,
        k,
        world_from_depth,
        far,
        |_| true,
        &mut scratch.ranges,
    );
    let RenderScratch {
        depth_buf,
        depth_stage,
        ranges,
        ..
    } = scratch;
    depth_buf.reset(k.width, k.height, false);
    depth_stage.begin(scene.positions.len());
    for &(a, b) in ranges.iter() {
        raster::draw(
            depth_buf,
            &scene.positions,
            &view,
            &scene.triangles[a as usize..b as usize],
            depth_stage,
        );
    }
}

/// The D415 error model after rasterisation, per pixel, in one pass over the image with three
/// rows of metric depth in flight: working range, grazing drop-out and the stereo shadow for
/// row `y + 1` (right to left, as the shadow is cast), then flying pixels (which look at the
/// four neighbours), disparity noise and quantisation for row `y`.
struct DepthPost {
    /// `fx * baseline`: disparity (pixels) times depth (metres).
    fb_baseline: f32,
    /// Disparity window, pixels.
    d_min: f32,
    d_max: f32,
    /// Cosine of the view angle below which nothing is measured, and where drop-out starts.
    cos_max: f32,
    cos_start: f32,
    shadow: bool,
    /// Depth step that makes an edge, metres.
    step: f32,
    flying_p: f32,
    /// Disparity noise RMS, pixels.
    sigma: f32,
    /// `fx * baseline / depth units`: disparity times depth in units.
    fb_units: f32,
}

impl DepthPost {
    fn new(k: &Intrinsics, model: &DepthErrorModel, depth_units: f32) -> Self {
        Self {
            fb_baseline: (k.fx * model.baseline_m) as f32,
            d_min: model.disparity_shift as f32,
            d_max: (model.disparity_shift + model.disparity_range) as f32,
            cos_max: (model.grazing_max_deg.to_radians().cos()) as f32,
            cos_start: (model.grazing_start_deg.to_radians().cos()) as f32,
            shadow: model.occlusion_shadow,
            step: model.edge_step_m as f32,
            flying_p: model.flying_probability as f32,
            sigma: model.subpixel as f32,
            fb_units: (k.fx * model.baseline_m / f64::from(depth_units)) as f32,
        }
    }

    /// Row `y` of metric depth (0 = invalid) after the range, grazing and shadow tests.
    fn measurable_row(
        &self,
        buf: &raster::Buffer<1>,
        y: usize,
        noise: Noise,
        row: &mut Vec<f32>,
        stats: &mut DepthStats,
    ) {
        let w = buf.width();
        let span = y * w..(y + 1) * w;
        let (inv, cosines) = (&buf.inv_depth()[span.clone()], &buf.attributes()[span]);
        row.clear();
        row.resize(w, 0.0);
        // Stereo occlusion shadow: the right imager sits `baseline` along +x, so a point at
        // column u with disparity d appears at u - d there; it is hidden when a point to its
        // right lands at or left of that position (closer, by construction).
        let mut min_r = f32::INFINITY;
        for x in (0..w).rev() {
            let iz = inv[x];
            if iz <= 0.0 {
                continue;
            }
            // Disparity is fx B / z = fx B iz.
            let disparity = self.fb_baseline * iz;
            if disparity < self.d_min || disparity > self.d_max {
                continue;
            }
            stats.in_range += 1;
            let cos = f32::from(cosines[x][0]) * (1.0 / 65535.0);
            if cos < self.cos_max {
                stats.grazing += 1;
                continue;
            }
            if cos < self.cos_start {
                let p = (self.cos_start - cos) / (self.cos_start - self.cos_max);
                if noise.uniform((y * w + x) as u64 * 4 + 1) < p {
                    stats.grazing += 1;
                    continue;
                }
            }
            if self.shadow {
                let r = x as f32 - disparity;
                if r > min_r + 0.5 {
                    stats.shadow += 1;
                    continue;
                }
                min_r = min_r.min(r);
            }
            row[x] = 1.0 / iz;
        }
    }

    /// The Z16 value of pixel `i` at depth `zi` (0 = invalid): a flying pixel towards `far` (if
    /// > 0) by chance, then disparity noise and quantisation.
    #[inline(always)]
    fn measure(&self, zi: f32, far: f32, i: usize, noise: Noise, stats: &mut DepthStats) -> u16 {
        if zi <= 0.0 {
            return 0;
        }
        let mut zo = zi;
        if far > 0.0 && noise.uniform(i as u64 * 4 + 2) < self.flying_p {
            let t = 0.15 + 0.7 * noise.uniform(i as u64 * 4 + 3);
            zo = zi + (far - zi) * t;
            stats.flying += 1;
        }
        let d = self.fb_baseline / zo + self.sigma * noise.normal(i as u64 * 4);
        if d <= 0.0 {
            return 0;
        }
        // Round to the nearest unit (values are positive; no libm call).
        let q = self.fb_units / d + 0.5;
        if (1.0..65536.0).contains(&q) {
            q as u16
        } else {
            0
        }
    }

    /// Every pixel of `buf` through the model into `out` (Z16, row-major).
    fn run(
        &self,
        buf: &raster::Buffer<1>,
        noise: Noise,
        rows: &mut [Vec<f32>; 3],
        out: &mut Vec<u16>,
        stats: &mut DepthStats,
    ) {
        let (w, h) = (buf.width(), buf.height());
        out.clear();
        if w == 0 || h == 0 {
            return;
        }
        // rows[0], rows[1], rows[2]: rows y - 1, y, y + 1.
        self.measurable_row(buf, 0, noise, &mut rows[1], stats);
        if h > 1 {
            self.measurable_row(buf, 1, noise, &mut rows[2], stats);
        }
        for y in 0..h {
            let [above, here, below] = &*rows;
            let base = y * w;
            if y == 0 || y + 1 == h || w < 3 {
                // No four neighbours: no flying pixels.
                out.extend(
                    here.iter()
                        .enumerate()
                        .map(|(x, &zi)| self.measure(zi, 0.0, base + x, noise, stats)),
                );
            } else {
                out.push(self.measure(here[0], 0.0, base, noise, stats));
                // Flying pixels: at a depth edge the matcher mixes the two sides; the farther
                // side is the farthest neighbour more than a step behind.
                out.extend(
                    here.windows(3)
                        .zip(above[1..].iter().zip(&below[1..]))
                        .enumerate()
                        .map(|(x, (lmr, (&up, &down)))| {
                            let zi = lmr[1];
                            let t = zi + self.step;
                            let behind = |zj: f32| if zj > t { zj } else { 0.0 };
                            let far = behind(lmr[0])
                                .max(behind(lmr[2]))
                                .max(behind(up))
                                .max(behind(down));
                            self.measure(zi, far, base + x + 1, noise, stats)
                        }),
                );
                out.push(self.measure(here[w - 1], 0.0, base + w - 1, noise, stats));
            }
            rows.rotate_left(1);
            if y + 2 < h {
                self.measurable_row(buf, y + 2, noise, &mut rows[2], stats);
            }
        }
    }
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
/// The patient's render mesh bends by ~10 degrees between neighbouring triangles (1.5 mm
/// edges on a finger of 8 mm radius), so Gouraud shading of its smooth vertex normals is
/// indistinguishable from per-pixel shading at sensor noise; the room's planes have constant
/// normals. The view-dependent specular term is added per view and vertex by
/// [`render_color`].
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
/// Per visible vertex, the diffuse radiance plus the view-dependent specular term (Blinn-Phong
/// towards the key light, per vertex: the patient's triangles are smaller than a colour pixel's
/// footprint, and the room's highlights are broad) is interpolated while rasterising; then a
/// 3x3 binomial blur (lens and demosaicing softness, which also removes stair-step aliasing) in
/// linear light, sensor noise and sRGB encoding, row by row.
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
    let (w, h) = (k.width as usize, k.height as usize);
    if radiance.len() != scene.positions.len() || w == 0 || h == 0 {
        return Ok(RgbImage::black(k.width, k.height));
    }
    let camera_centre = world_from_color.translation().as_vec3();
    let cam_from_world = world_from_color.inverse().to_f32();
    let (key_dir, key) = (lighting.key_dir, lighting.key);
    let view = raster::View {
        to_camera: |p: Vec3| cam_from_world.transform_point(p),
        project: lens(k),
        attributes: |v: usize, _cam: Vec3| {
            let mut col = radiance[v];
            let spec_k = scene.vertex_specular.get(v).copied().unwrap_or(0.0);
            if spec_k > 0.0 {
                let n = scene.normals[v];
                let view_dir = (camera_centre - scene.positions[v]).normalize_or_zero();
                // cos of the normal to the half vector, one square root for both norms.
                let hv = view_dir + key_dir;
                let nh = n.dot(hv);
                if nh > 0.0 {
                    let cos2 = nh * nh / (n.length_squared() * hv.length_squared()).max(1e-12);
                    if cos2 > 0.25 {
                        let s4 = cos2 * cos2;
                        let s8 = s4 * s4;
                        col += key * (spec_k * s8 * s8 * s8);
                    }
                }
            }
            col.to_array()
        },
        near: NEAR,
        far: f32::INFINITY,
    };
    let t0 = Instant::now();
    color_objects(scene, k, world_from_color, &view, scratch);
    let t1 = Instant::now();
    color_room(scene, k, world_from_color, &view, scratch);
    let t2 = Instant::now();
    let data = compose_and_finish(
        &scratch.color_buf,
        &scratch.room_buf,
        noise,
        &mut scratch.rows,
    );
    scratch.times.color_objects = t1 - t0;
    scratch.times.color_room = t2 - t1;
    scratch.times.color_finish = t2.elapsed();
    Ok(RgbImage::new(k.width, k.height, data)?)
}

/// The patient and any objects at full resolution into `scratch.color_buf`.
#[inline(never)]
fn color_objects<T, P, A>(
    scene: &PreparedScene,
    k: &Intrinsics,
    world_from_color: &RigidTransform,
    view: &raster::View<T, P, A>,
    scratch: &mut RenderScratch,
) where
    T: Fn(Vec3) -> Vec3,
    P: Fn(Vec3) -> Option<Vec2>,
    A: Fn(usize, Vec3) -> [f32; 3],
{
    let RenderScratch {
        color_buf,
        color_stage,
        ranges,
        ..
    } = scratch;
    visible_ranges(
        scene,
        k,
        world_from_color,
        f32::INFINITY,
        |kind| kind != ObjectKind::Background,
        ranges,
    );
    color_buf.reset(k.width, k.height, false);
    color_stage.begin(scene.positions.len());
    for &(a, b) in ranges.iter() {
        raster::draw(
            color_buf,
            &scene.positions,
            view,
            &scene.triangles[a as usize..b as usize],
            color_stage,
        );
    }
}

/// The room at half resolution into `scratch.room_buf`: it is smooth at that scale (colours
/// vary over centimetres and its edges are out of focus), always behind the objects in it, and
/// most of the image. Half-resolution pixel (i, j) is centred on full-resolution
/// (2i + 0.5, 2j + 0.5).
#[inline(never)]
fn color_room<T, P, A>(
    scene: &PreparedScene,
    k: &Intrinsics,
    world_from_color: &RigidTransform,
    view: &raster::View<T, P, A>,
    scratch: &mut RenderScratch,
) where
    T: Fn(Vec3) -> Vec3 + Copy,
    P: Fn(Vec3) -> Option<Vec2>,
    A: Fn(usize, Vec3) -> [f32; 3] + Copy,
{
    let RenderScratch {
        room_buf,
        room_stage,
        ranges,
        ..
    } = scratch;
    let (hw, hh) = (k.width.div_ceil(2), k.height.div_ceil(2));
    visible_ranges(
        scene,
        k,
        world_from_color,
        f32::INFINITY,
        |kind| kind == ObjectKind::Background,
        ranges,
    );
    let full = lens(k);
    let room_view = raster::View {
        to_camera: view.to_camera,
        project: move |v: Vec3| full(v).map(|p| (p - 0.5) * 0.5),
        attributes: view.attributes,
        near: NEAR,
        far: f32::INFINITY,
    };
    // Every pixel's attributes are written by `fill_holes` below.
    room_buf.reset(hw, hh, false);
    room_stage.begin(scene.positions.len());
    for &(a, b) in ranges.iter() {
        raster::draw(
            room_buf,
            &scene.positions,
            &room_view,
            &scene.triangles[a as usize..b as usize],
            room_stage,
        );
    }
    room_buf.fill_holes();
}

/// Row buffers for [`compose_and_finish`] (interleaved RGB, 16-bit linear).
#[derive(Debug, Default)]
struct ColorRows {
    /// Horizontally upsampled room rows, and the half-resolution row each holds.
    up: [Vec<u16>; 2],
    /// Scratch for the upsampling: even and odd output pixels.
    halves: [Vec<u16>; 2],
    up_rows: [usize; 2],
    /// Composed row (objects over the room).
    composed: Vec<u16>,
    /// Horizontally blurred composed rows y - 1, y, y + 1.
    blurred: [Vec<u16>; 3],
    /// Noise table indices of the output row.
    index: Vec<u16>,
    /// Random bytes for the output row's noise.
    random: Vec<u8>,
}

/// `(a + b + 1) / 2`: one SSE2 `pavgw` per eight lanes when vectorised.
#[inline]
fn avg(a: u16, b: u16) -> u16 {
    ((u32::from(a) + u32::from(b) + 1) >> 1) as u16
}

/// `(3 a + b) / 4` (as two averages): bilinear weight of the nearer and farther sample.
#[inline]
fn mix31(a: u16, b: u16) -> u16 {
    avg(a, avg(a, b))
}

/// `(l + 2 c + r) / 4` (as two averages): the binomial filter.
#[inline]
fn blur121(l: u16, c: u16, r: u16) -> u16 {
    avg(avg(l, r), c)
}

/// Half-resolution RGB row `src` (`rw` pixels) upsampled to `w` pixels: full-resolution pixel
/// `x` is centred a quarter of a half-resolution pixel from `x / 2`, towards its left neighbour
/// for even `x` and its right neighbour for odd `x` (edges repeat). `halves` is scratch.
fn upsample_row(src: &[u16], w: usize, dst: &mut Vec<u16>, halves: &mut [Vec<u16>; 2]) {
    let rw = src.len() / 3;
    // Every element is written below.
    dst.resize(w * 3, 0);
    if rw == 0 {
        return;
    }
    let at = |i: usize, ch: usize| src[i.min(rw - 1) * 3 + ch];
    if w == 2 * rw {
        // The even and the odd output pixels as two rows (channel j against j -+ 3, which
        // vectorises), then interleaved pixel by pixel.
        let n = rw * 3;
        let [even, odd] = halves;
        even.clear();
        even.extend_from_slice(&src[..3]);
        even.extend(src[3..n].iter().zip(src).map(|(&c, &l)| mix31(c, l)));
        odd.clear();
        odd.extend(src[..n].iter().zip(&src[3..n]).map(|(&c, &r)| mix31(c, r)));
        odd.extend_from_slice(&src[n - 3..n]);
        for ((d, e), o) in dst
            .chunks_exact_mut(6)
            .zip(even.chunks_exact(3))
            .zip(odd.chunks_exact(3))
        {
            d[..3].copy_from_slice(e);
            d[3..].copy_from_slice(o);
        }
    } else {
        for x in 0..w {
            let i = x / 2;
            let n = if x % 2 == 0 {
                i.saturating_sub(1)
            } else {
                i + 1
            };
            for ch in 0..3 {
                dst[x * 3 + ch] = mix31(at(i, ch), at(n, ch));
            }
        }
    }
}

/// Compose the objects (full resolution) over the room (half resolution, upsampled
/// bilinearly), blur by the 3x3 binomial filter (lens and demosaicing softness, which also
/// removes stair-step aliasing) in linear light, add sensor noise and encode sRGB: the RGB8
/// image, row-major (empty if a buffer is empty).
#[inline(never)]
fn compose_and_finish(
    objects: &raster::Buffer<3>,
    room: &raster::Buffer<3>,
    noise: Noise,
    rows: &mut ColorRows,
) -> Vec<u8> {
    let (w, h) = (objects.width(), objects.height());
    let (rw, rh) = (room.width(), room.height());
    let mut out = Vec::new();
    if w == 0 || h == 0 || rw == 0 || rh == 0 {
        return out;
    }
    out.reserve_exact(w * h * 3);
    let room_px = room.attributes().as_flattened();
    let obj_z = objects.inv_depth();
    let obj_px = objects.attributes();
    let drawn = objects.drawn_rect();
    // Row y composed and blurred horizontally into `rows.blurred[dst]`: objects where drawn,
    // else the room, bilinear (3:1 with the nearer half-resolution row).
    let compose = |y: usize, rows: &mut ColorRows, dst: usize| {
        let j = (y / 2).min(rh - 1);
        let n = if y % 2 == 0 {
            j.saturating_sub(1)
        } else {
            (j + 1).min(rh - 1)
        };
        // The two upsampled rows needed, kept between calls (each serves up to four rows).
        let mut slot_of = [0_usize; 2];
        for (k, row) in [j, n].into_iter().enumerate() {
            slot_of[k] = match rows.up_rows.iter().position(|&r| r == row) {
                Some(s) => s,
                None => {
                    // Overwrite the slot the other needed row does not occupy.
                    let other = if k == 0 { n } else { j };
                    let s = usize::from(rows.up_rows[0] == other && other != row);
                    upsample_row(
                        &room_px[row * rw * 3..(row + 1) * rw * 3],
                        w,
                        &mut rows.up[s],
                        &mut rows.halves,
                    );
                    rows.up_rows[s] = row;
                    s
                }
            };
        }
        let (near, far) = (&rows.up[slot_of[0]], &rows.up[slot_of[1]]);
        let composed = &mut rows.composed;
        composed.clear();
        composed.extend(near.iter().zip(far).map(|(&a, &b)| mix31(a, b)));
        // Objects only where they were drawn.
        if let Some([x0, x1, y0, y1]) = drawn {
            if (y0..=y1).contains(&y) {
                let span = y * w + x0..=y * w + x1;
                for ((&z, px), c) in obj_z[span.clone()]
                    .iter()
                    .zip(&obj_px[span])
                    .zip(composed[x0 * 3..].chunks_exact_mut(3))
                {
                    if z > 0.0 {
                        c.copy_from_slice(px);
                    }
                }
            }
        }
        // Horizontal [1 2 1] / 4 (edge pixels repeat).
        let src = &rows.composed;
        let out = &mut rows.blurred[dst];
        // Every element is written below.
        out.resize(w * 3, 0);
        let n3 = w * 3;
        if w == 1 {
            out.copy_from_slice(src);
        } else {
            for ch in 0..3 {
                out[ch] = blur121(src[ch], src[ch], src[ch + 3]);
                out[n3 - 3 + ch] = blur121(src[n3 - 6 + ch], src[n3 - 3 + ch], src[n3 - 3 + ch]);
            }
            for (o, ((&l, &c), &r)) in out[3..n3 - 3]
                .iter_mut()
                .zip(src.iter().zip(&src[3..]).zip(&src[6..]))
            {
                *o = blur121(l, c, r);
            }
        }
    };
    rows.up_rows = [usize::MAX; 2];
    compose(0, rows, 1);
    let [b0, b1, _] = &mut rows.blurred;
    b0.clone_from(b1);
    let table = sensor_noise_table();
    for y in 0..h {
        if y + 1 < h {
            compose(y + 1, rows, 2);
        } else {
            let [_, b1, b2] = &mut rows.blurred;
            b2.clone_from(b1);
        }
        // Vertical [1 2 1] / 4; the top 12 bits of the 16-bit value and 4 random bits index
        // the noise table. The random bits: one 64-bit draw per 8 bytes, the low nibble of
        // byte j for channel j of the row's first half, its high nibble for channel
        // j + half (so that both passes vectorise).
        let [above, here, below] = &rows.blurred;
        let n = w * 3;
        let half = n.div_ceil(2);
        let row_key = (y as u64) << 32;
        let random = &mut rows.random;
        random.resize(half.div_ceil(8) * 8, 0);
        for (q, bytes) in random.chunks_exact_mut(8).enumerate() {
            bytes.copy_from_slice(&noise.bits(row_key | q as u64).to_le_bytes());
        }
        let index = &mut rows.index;
        index.clear();
        let blur = |((&a, &m), &b): ((&u16, &u16), &u16)| (blur121(a, m, b) >> 4) << 4;
        let (a0, a1) = above.split_at(half);
        let (m0, m1) = here.split_at(half);
        let (b0, b1) = below.split_at(half);
        index.extend(
            a0.iter()
                .zip(m0)
                .zip(b0)
                .map(blur)
                .zip(&random[..half])
                .map(|(v, &r)| v | u16::from(r & 15)),
        );
        index.extend(
            a1.iter()
                .zip(m1)
                .zip(b1)
                .map(blur)
                .zip(&random[..half])
                .map(|(v, &r)| v | u16::from(r >> 4)),
        );
        out.extend(index.iter().map(|&i| table[usize::from(i)]));
        rows.blurred.rotate_left(1);
    }
    out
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upsampled_rows_match_the_bilinear_weights() {
        for rw in [1_usize, 2, 3, 7, 960] {
            let src: Vec<u16> = (0..rw * 3)
                .map(|j| ((j as u32).wrapping_mul(2_654_435_761) >> 16) as u16)
                .collect();
            let w = 2 * rw;
            let (mut dst, mut halves) = (Vec::new(), Default::default());
            upsample_row(&src, w, &mut dst, &mut halves);
            assert_eq!(dst.len(), w * 3);
            for x in 0..w {
                let i = x / 2;
                let n = if x % 2 == 0 {
                    i.saturating_sub(1)
                } else {
                    (i + 1).min(rw - 1)
                };
                for ch in 0..3 {
                    let (c, o) = (u32::from(src[i * 3 + ch]), u32::from(src[n * 3 + ch]));
                    // (3 c + o) / 4 within the two roundings of the averages.
                    let exact = (3 * c + o) as f32 / 4.0;
                    let got = f32::from(dst[x * 3 + ch]);
                    assert!((got - exact).abs() <= 1.0, "rw {rw} x {x} ch {ch}");
                    assert_eq!(dst[x * 3 + ch], mix31(src[i * 3 + ch], src[n * 3 + ch]));
                }
            }
        }
    }
}
