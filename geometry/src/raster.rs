//! A z-buffer triangle rasteriser for simulated cameras: perspective-correct depth, and a
//! triangle-id + barycentric buffer for deferred shading.
//!
//! The caller supplies camera-frame vertices (x right, y down, z forward) and a projection to
//! pixel coordinates (pinhole, or pinhole plus lens distortion: vertices are projected
//! individually and triangles drawn straight between them, which is exact for a pinhole and
//! accurate for distortion when triangles are small). Depth is interpolated as `1/z`, linear in
//! screen space, so it is exact for a pinhole. Triangles crossing the near plane are clipped in
//! camera space. Pixel `(i, j)` is sampled at its centre `(u, v) = (i, j)` (librealsense's
//! convention), and a sample on an edge shared by two triangles is covered by at least one of them
//! (no cracks).

use glam::{Vec2, Vec3};

/// "No triangle" in the id buffer.
pub const NO_TRIANGLE: u32 = u32::MAX;

/// Which faces to drop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cull {
    /// Draw every triangle.
    None,
    /// Drop triangles whose front (counter-clockwise) side faces away from the camera.
    Back,
}

/// Depth, triangle id and (optionally) barycentric buffers of one view.
#[derive(Debug, Clone, PartialEq)]
pub struct Framebuffer {
    width: u32,
    height: u32,
    inv_z: Vec<f32>,
    tri: Vec<u32>,
    bary: Option<Vec<[f32; 2]>>,
}

impl Framebuffer {
    /// An empty buffer; `with_barycentrics` keeps perspective-correct barycentric weights per pixel.
    #[must_use]
    pub fn new(width: u32, height: u32, with_barycentrics: bool) -> Self {
        let n = width as usize * height as usize;
        Self {
            width,
            height,
            inv_z: vec![0.0; n],
            tri: vec![NO_TRIANGLE; n],
            bary: with_barycentrics.then(|| vec![[0.0; 2]; n]),
        }
    }

    /// Reset to empty.
    pub fn clear(&mut self) {
        self.inv_z.fill(0.0);
        self.tri.fill(NO_TRIANGLE);
        if let Some(b) = &mut self.bary {
            b.fill([0.0; 2]);
        }
    }

    /// Width, pixels.
    #[must_use]
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height, pixels.
    #[must_use]
    pub fn height(&self) -> u32 {
        self.height
    }

    /// `1/z` per pixel (0 = empty), row-major.
    #[must_use]
    pub fn inv_depth(&self) -> &[f32] {
        &self.inv_z
    }

    /// Triangle id per pixel ([`NO_TRIANGLE`] = empty), row-major.
    #[must_use]
    pub fn triangle_ids(&self) -> &[u32] {
        &self.tri
    }

    /// Barycentric weights `(b1, b2)` of the second and third corners per pixel, if kept.
    #[must_use]
    pub fn barycentrics(&self) -> Option<&[[f32; 2]]> {
        self.bary.as_deref()
    }

    /// Depth (metres along z) at a pixel, `None` if empty or outside.
    #[must_use]
    pub fn depth(&self, x: u32, y: u32) -> Option<f32> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let w = self.inv_z[y as usize * self.width as usize + x as usize];
        (w > 0.0).then(|| 1.0 / w)
    }

    /// Triangle id at a pixel, `None` if empty or outside.
    #[must_use]
    pub fn triangle(&self, x: u32, y: u32) -> Option<u32> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let t = self.tri[y as usize * self.width as usize + x as usize];
        (t != NO_TRIANGLE).then_some(t)
    }
}

/// A projected vertex: pixel position and `1/z`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Screen {
    p: Vec2,
    w: f32,
}

/// Draw counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DrawStats {
    /// Triangles rasterised (after culling).
    pub drawn: u64,
    /// Triangles culled (back-facing, behind the camera, off-screen or unprojectable).
    pub culled: u64,
    /// Pixel samples that passed the depth test.
    pub written: u64,
}

/// Draw an indexed mesh into `fb`.
///
/// `vertices` are in the camera frame; `project` maps a camera-frame point with `z >= near` to a
/// pixel position, or `None` where the lens model is not valid (such triangles are skipped).
/// Triangle `t` is recorded as id `first_id + t`. `scratch` is reused between calls to avoid
/// allocation.
pub fn draw_mesh<P>(
    fb: &mut Framebuffer,
    vertices: &[Vec3],
    triangles: &[[u32; 3]],
    first_id: u32,
    near: f32,
    cull: Cull,
    project: P,
    scratch: &mut Vec<Option<Vec2>>,
) -> DrawStats
where
    P: Fn(Vec3) -> Option<Vec2>,
{
    scratch.clear();
    scratch.extend(
        vertices
            .iter()
            .map(|&v| if v.z >= near { project(v) } else { None }),
    );
    let mut stats = DrawStats::default();
    for (t, tri) in triangles.iter().enumerate() {
        let id = first_id.wrapping_add(t as u32);
        let [a, b, c] = tri.map(|i| i as usize);
        let (Some(&va), Some(&vb), Some(&vc)) = (vertices.get(a), vertices.get(b), vertices.get(c))
        else {
            stats.culled += 1;
            continue;
        };
        match (scratch[a], scratch[b], scratch[c]) {
            (Some(pa), Some(pb), Some(pc)) => {
                let s = [
                    Screen {
                        p: pa,
                        w: 1.0 / va.z,
                    },
                    Screen {
                        p: pb,
                        w: 1.0 / vb.z,
                    },
                    Screen {
                        p: pc,
                        w: 1.0 / vc.z,
                    },
                ];
                draw_triangle(fb, s, UNIT_BARY, id, cull, &mut stats);
            }
            _ => draw_clipped(fb, [va, vb, vc], id, near, cull, &project, &mut stats),
        }
    }
    stats
}

/// Camera-frame positions and projections of a vertex array, computed on first use within a
/// view and reused by every later triangle of that view (see [`draw_triangles_cached`]).
///
/// Drawing only the triangles that survive a coarse cull then transforms and projects only the
/// vertices those triangles use, instead of the whole vertex array.
#[derive(Debug, Clone, Default)]
pub struct VertexCache {
    generation: u32,
    stamp: Vec<u32>,
    camera: Vec<Vec3>,
    screen: Vec<Vec2>,
    valid: Vec<bool>,
}

impl VertexCache {
    /// Start a new view of a vertex array with `n` vertices: every cached value is forgotten.
    pub fn begin(&mut self, n: usize) {
        if self.stamp.len() != n || self.generation == u32::MAX {
            self.stamp.clear();
            self.stamp.resize(n, 0);
            self.camera.resize(n, Vec3::ZERO);
            self.screen.resize(n, Vec2::ZERO);
            self.valid.resize(n, false);
            self.generation = 0;
        }
        self.generation += 1;
    }
}

/// Draw `triangles` (indices into `positions`, any frame) into `fb`, transforming vertices with
/// `to_camera` and projecting them with `project` on first use, through `cache` (call
/// [`VertexCache::begin`] once per view, with `positions.len()`, before the first draw).
///
/// Same conventions and results as [`draw_mesh`] on the transformed vertices: triangle `t` is
/// recorded as id `first_id + t`, triangles crossing `near` are clipped, out-of-range indices are
/// counted as culled.
#[allow(clippy::too_many_arguments)]
pub fn draw_triangles_cached<T, P>(
    fb: &mut Framebuffer,
    positions: &[Vec3],
    to_camera: T,
    project: P,
    triangles: &[[u32; 3]],
    first_id: u32,
    near: f32,
    cull: Cull,
    cache: &mut VertexCache,
) -> DrawStats
where
    T: Fn(Vec3) -> Vec3,
    P: Fn(Vec3) -> Option<Vec2>,
{
    let mut stats = DrawStats::default();
    if cache.stamp.len() != positions.len() {
        cache.begin(positions.len());
    }
    let generation = cache.generation;
    for (t, tri) in triangles.iter().enumerate() {
        let id = first_id.wrapping_add(t as u32);
        let [a, b, c] = tri.map(|i| i as usize);
        if a >= positions.len() || b >= positions.len() || c >= positions.len() {
            stats.culled += 1;
            continue;
        }
        for v in [a, b, c] {
            if cache.stamp[v] != generation {
                cache.stamp[v] = generation;
                let cam = to_camera(positions[v]);
                cache.camera[v] = cam;
                let s = if cam.z >= near { project(cam) } else { None };
                cache.valid[v] = s.is_some();
                cache.screen[v] = s.unwrap_or(Vec2::ZERO);
            }
        }
        let (va, vb, vc) = (cache.camera[a], cache.camera[b], cache.camera[c]);
        if cache.valid[a] && cache.valid[b] && cache.valid[c] {
            let s = [
                Screen {
                    p: cache.screen[a],
                    w: 1.0 / va.z,
                },
                Screen {
                    p: cache.screen[b],
                    w: 1.0 / vb.z,
                },
                Screen {
                    p: cache.screen[c],
                    w: 1.0 / vc.z,
                },
            ];
            draw_triangle(fb, s, UNIT_BARY, id, cull, &mut stats);
        } else {
            draw_clipped(fb, [va, vb, vc], id, near, cull, &project, &mut stats);
        }
    }
    stats
}

/// Barycentrics of the corners of an unclipped triangle.
const UNIT_BARY: [[f32; 2]; 3] = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]];

/// Clip a camera-frame triangle against the near plane, project and fan-triangulate the rest
/// (also drops a triangle that has a corner the lens model cannot project).
fn draw_clipped<P: Fn(Vec3) -> Option<Vec2>>(
    fb: &mut Framebuffer,
    corners: [Vec3; 3],
    id: u32,
    near: f32,
    cull: Cull,
    project: &P,
    stats: &mut DrawStats,
) {
    if corners.iter().all(|v| v.z < near) {
        stats.culled += 1;
        return;
    }
    let bc = [Vec2::ZERO, Vec2::X, Vec2::Y];
    // At most four corners after clipping one triangle by one plane.
    let mut poly = [(Vec3::ZERO, Vec2::ZERO); 4];
    let mut n = 0;
    for i in 0..3 {
        let (p, q) = (corners[i], corners[(i + 1) % 3]);
        let (bp, bq) = (bc[i], bc[(i + 1) % 3]);
        if p.z >= near {
            poly[n] = (p, bp);
            n += 1;
        }
        if (p.z >= near) != (q.z >= near) {
            let s = (near - p.z) / (q.z - p.z);
            poly[n] = (p.lerp(q, s), bp.lerp(bq, s));
            n += 1;
        }
    }
    let mut projected = [Screen::default(); 4];
    for k in 0..n {
        let (v, _) = poly[k];
        let Some(p) = project(v) else {
            stats.culled += 1;
            return;
        };
        projected[k] = Screen {
            p,
            w: 1.0 / v.z.max(near),
        };
    }
    for k in 1..n.saturating_sub(1) {
        let s = [projected[0], projected[k], projected[k + 1]];
        let b = [poly[0].1, poly[k].1, poly[k + 1].1].map(|v| [v.x, v.y]);
        draw_triangle(fb, s, b, id, cull, stats);
    }
}

/// Rasterise one projected triangle. `bc` are the barycentric coordinates (of the original
/// triangle's corners 1 and 2) at the three screen vertices, so clipped pieces report weights of
/// the original triangle.
#[inline]
fn draw_triangle(
    fb: &mut Framebuffer,
    s: [Screen; 3],
    bc: [[f32; 2]; 3],
    id: u32,
    cull: Cull,
    stats: &mut DrawStats,
) {
    let [p0, p1, p2] = [s[0].p, s[1].p, s[2].p];
    // Twice the signed area; with y down, a triangle facing the camera has negative area.
    let area = (p1 - p0).perp_dot(p2 - p0);
    if !area.is_finite() || area == 0.0 || (cull == Cull::Back && area > 0.0) {
        stats.culled += 1;
        return;
    }
    let w = fb.width as f32;
    let h = fb.height as f32;
    let min = p0.min(p1).min(p2);
    let max = p0.max(p1).max(p2);
    if max.x < 0.0 || max.y < 0.0 || min.x > w - 1.0 || min.y > h - 1.0 {
        stats.culled += 1;
        return;
    }
    let x0 = min.x.ceil().max(0.0) as u32;
    let y0 = min.y.ceil().max(0.0) as u32;
    let x1 = max.x.floor().min(w - 1.0) as u32;
    let y1 = max.y.floor().min(h - 1.0) as u32;
    stats.drawn += 1;
    if x0 > x1 || y0 > y1 {
        return;
    }
    // Edge functions normalised so that e0 + e1 + e2 = 1 inside: ei is the weight of vertex i.
    let inv_area = 1.0 / area;
    let edge = |a: Vec2, b: Vec2| {
        // Weight of the vertex opposite edge a->b at point q: (b - a) x (q - a) / area.
        let d = b - a;
        let cx = -d.y * inv_area;
        let cy = d.x * inv_area;
        let c0 = (d.perp_dot(-a)) * inv_area;
        (cx, cy, c0)
    };
    let e0 = edge(p1, p2);
    let e1 = edge(p2, p0);
    let e2 = edge(p0, p1);
    let [w0, w1, w2] = [s[0].w, s[1].w, s[2].w];
    let keep_bary = fb.bary.is_some();
    let width = fb.width as usize;
    // A tiny tolerance keeps samples exactly on shared edges covered by both neighbours.
    let eps = -1e-6;
    // Wide triangles: per row, only the span where all three edge functions can be inside is
    // visited (bounds solved per edge, widened by a pixel; the per-pixel test stays exact).
    let wide = x1 - x0 >= 12;
    for y in y0..=y1 {
        let fy = y as f32;
        let row = y as usize * width;
        let (c0, c1, c2) = (e0.1 * fy + e0.2, e1.1 * fy + e1.2, e2.1 * fy + e2.2);
        let (xs, xe) = if wide {
            let (mut lo, mut hi) = (x0 as f32, x1 as f32);
            let mut empty = false;
            for (a, c) in [(e0.0, c0), (e1.0, c1), (e2.0, c2)] {
                if a > 0.0 {
                    lo = lo.max((eps - c) / a);
                } else if a < 0.0 {
                    hi = hi.min((eps - c) / a);
                } else if c < eps {
                    empty = true;
                }
            }
            if empty || lo > hi + 2.0 {
                continue;
            }
            let xs = (lo.floor() - 1.0).max(x0 as f32) as u32;
            let xe = (hi.ceil() + 1.0).min(x1 as f32) as u32;
            (xs, xe)
        } else {
            (x0, x1)
        };
        for x in xs..=xe {
            let fx = x as f32;
            let l0 = e0.0 * fx + c0;
            let l1 = e1.0 * fx + c1;
            let l2 = e2.0 * fx + c2;
            if l0 < eps || l1 < eps || l2 < eps {
                continue;
            }
            let iz = l0 * w0 + l1 * w1 + l2 * w2;
            let i = row + x as usize;
            if iz <= fb.inv_z[i] {
                continue;
            }
            fb.inv_z[i] = iz;
            fb.tri[i] = id;
            stats.written += 1;
            if keep_bary {
                // Perspective-correct weights of the screen vertices, then of the original corners.
                let inv = 1.0 / iz;
                let (q0, q1, q2) = (l0 * w0 * inv, l1 * w1 * inv, l2 * w2 * inv);
                let b1 = q0 * bc[0][0] + q1 * bc[1][0] + q2 * bc[2][0];
                let b2 = q0 * bc[0][1] + q1 * bc[1][1] + q2 * bc[2][1];
                if let Some(b) = &mut fb.bary {
                    b[i] = [b1, b2];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pinhole(f: f32, cx: f32, cy: f32) -> impl Fn(Vec3) -> Option<Vec2> {
        move |v: Vec3| Some(Vec2::new(f * v.x / v.z + cx, f * v.y / v.z + cy))
    }

    /// A square plate at depth z facing the camera (-z normal), two triangles.
    fn plate(z: f32, half: f32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let v = vec![
            Vec3::new(-half, -half, z),
            Vec3::new(half, -half, z),
            Vec3::new(half, half, z),
            Vec3::new(-half, half, z),
        ];
        // Counter-clockwise seen from the camera side (-z) in a right-handed frame.
        (v, vec![[0, 3, 2], [0, 2, 1]])
    }

    #[test]
    fn plate_depth_is_exact_and_crack_free() {
        let mut fb = Framebuffer::new(64, 48, true);
        let (v, t) = plate(0.5, 1.0);
        let mut s = Vec::new();
        let st = draw_mesh(
            &mut fb,
            &v,
            &t,
            10,
            0.01,
            Cull::Back,
            pinhole(50.0, 31.5, 23.5),
            &mut s,
        );
        assert_eq!(st.drawn, 2);
        for y in 0..48 {
            for x in 0..64 {
                let z = fb.depth(x, y).unwrap();
                assert!((z - 0.5).abs() < 1e-6);
                assert!(matches!(fb.triangle(x, y), Some(10 | 11)));
            }
        }
        // Reversed winding is culled as a back face.
        let back: Vec<[u32; 3]> = t.iter().map(|&[a, b, c]| [a, c, b]).collect();
        let mut fb2 = Framebuffer::new(64, 48, false);
        let st = draw_mesh(
            &mut fb2,
            &v,
            &back,
            0,
            0.01,
            Cull::Back,
            pinhole(50.0, 31.5, 23.5),
            &mut s,
        );
        assert_eq!(st.written, 0);
    }

    #[test]
    fn tilted_plane_depth_is_perspective_correct() {
        // A plane z = 0.5 + 0.5 x spanning the view: depth at each pixel must match the ray hit.
        let v = vec![
            Vec3::new(-0.4, -0.4, 0.3),
            Vec3::new(0.4, -0.4, 0.7),
            Vec3::new(0.4, 0.4, 0.7),
            Vec3::new(-0.4, 0.4, 0.3),
        ];
        let t = vec![[0, 3, 2], [0, 2, 1]];
        let mut fb = Framebuffer::new(40, 40, true);
        let f = 30.0;
        let mut s = Vec::new();
        draw_mesh(
            &mut fb,
            &v,
            &t,
            0,
            0.01,
            Cull::None,
            pinhole(f, 19.5, 19.5),
            &mut s,
        );
        let mut checked = 0;
        for y in 0..40 {
            for x in 0..40 {
                if let Some(z) = fb.depth(x, y) {
                    let rx = (x as f32 - 19.5) / f;
                    // z = 0.5 + 0.5 * rx * z  =>  z = 0.5 / (1 - 0.5 rx)
                    let exact = 0.5 / (1.0 - 0.5 * rx);
                    assert!((z - exact).abs() < 1e-5, "{z} vs {exact}");
                    checked += 1;
                }
            }
        }
        assert!(checked > 400);
        // Barycentrics interpolate the corner positions back onto the plane.
        let b = fb.barycentrics().unwrap();
        let i = 20 * 40 + 25;
        let tri = t[fb.triangle_ids()[i] as usize];
        let [b1, b2] = b[i];
        let p = v[tri[0] as usize] * (1.0 - b1 - b2)
            + v[tri[1] as usize] * b1
            + v[tri[2] as usize] * b2;
        assert!((p.z - fb.depth(25, 20).unwrap()).abs() < 1e-5);
    }

    #[test]
    fn cached_drawing_equals_draw_mesh_in_pieces() {
        // A wavy sheet crossing the near plane, in world coordinates offset from the camera.
        let (n, mut v, mut t) = (24_u32, Vec::new(), Vec::new());
        for j in 0..=n {
            for i in 0..=n {
                let (x, y) = (i as f32 / n as f32 - 0.5, j as f32 / n as f32 - 0.5);
                v.push(Vec3::new(
                    x * 1.6,
                    y * 1.2,
                    0.3 + 0.6 * y + 0.05 * (9.0 * x).sin(),
                ));
            }
        }
        for j in 0..n {
            for i in 0..n {
                let a = j * (n + 1) + i;
                t.push([a, a + n + 2, a + 1]);
                t.push([a, a + n + 1, a + n + 2]);
            }
        }
        let offset = Vec3::new(0.1, -0.2, 0.05);
        let world: Vec<Vec3> = v.iter().map(|&p| p + offset).collect();
        let project = pinhole(60.0, 31.5, 23.5);
        let mut a = Framebuffer::new(64, 48, true);
        let mut s = Vec::new();
        let camera: Vec<Vec3> = world.iter().map(|&p| p - offset).collect();
        let sa = draw_mesh(&mut a, &camera, &t, 7, 0.35, Cull::Back, &project, &mut s);
        let mut b = Framebuffer::new(64, 48, true);
        let mut cache = VertexCache::default();
        cache.begin(world.len());
        let mut written = 0;
        // In uneven pieces, as a renderer drawing culled clusters would.
        for (lo, hi) in [(0, 100), (100, 101), (101, 700), (700, t.len())] {
            let st = draw_triangles_cached(
                &mut b,
                &world,
                |p| p - offset,
                &project,
                &t[lo..hi],
                7 + lo as u32,
                0.35,
                Cull::Back,
                &mut cache,
            );
            written += st.written;
        }
        assert!(sa.written > 500, "{sa:?}");
        assert_eq!(written, sa.written);
        assert_eq!(a, b);
        // A new view forgets the cached projections.
        cache.begin(world.len());
        let mut c = Framebuffer::new(64, 48, false);
        let st = draw_triangles_cached(
            &mut c,
            &world,
            |p| p - offset - Vec3::Z * 10.0,
            &project,
            &t,
            0,
            0.35,
            Cull::Back,
            &mut cache,
        );
        assert_eq!(st.written, 0);
    }

    #[test]
    fn nearer_triangle_wins_and_near_plane_clips() {
        let mut fb = Framebuffer::new(32, 32, false);
        let (a, ta) = plate(1.0, 2.0);
        let (b, tb) = plate(0.5, 0.1);
        let mut s = Vec::new();
        draw_mesh(
            &mut fb,
            &b,
            &tb,
            100,
            0.01,
            Cull::Back,
            pinhole(40.0, 15.5, 15.5),
            &mut s,
        );
        draw_mesh(
            &mut fb,
            &a,
            &ta,
            0,
            0.01,
            Cull::Back,
            pinhole(40.0, 15.5, 15.5),
            &mut s,
        );
        assert!(fb.triangle(15, 15).unwrap() >= 100);
        assert!(fb.triangle(0, 0).unwrap() < 100);
        // A floor running from behind the camera to far ahead is clipped, not dropped.
        let floor = vec![
            Vec3::new(-1.0, 0.2, -1.0),
            Vec3::new(1.0, 0.2, -1.0),
            Vec3::new(1.0, 0.2, 3.0),
            Vec3::new(-1.0, 0.2, 3.0),
        ];
        let mut fb = Framebuffer::new(32, 32, false);
        let st = draw_mesh(
            &mut fb,
            &floor,
            &[[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]],
            0,
            0.05,
            Cull::None,
            pinhole(20.0, 15.5, 15.5),
            &mut s,
        );
        assert!(st.written > 100, "{st:?}");
        assert!(fb.depth(15, 31).unwrap() < 0.5);
    }
}
