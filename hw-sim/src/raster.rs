//! The simulated cameras' own rasteriser: depth plus `N` shaded attributes per pixel in one pass.
//!
//! `limbrig_geometry::raster` keeps a triangle id and barycentrics per pixel for deferred
//! shading, which is general but costs 16 bytes a pixel written, cleared and read back, and a
//! random gather of triangle, vertex and material data per pixel afterwards. The simulated D415
//! needs only a few smooth per-vertex quantities (the colour camera: radiance; the depth camera:
//! the cosine of the view angle for the grazing test), so they are computed once per visible
//! vertex and interpolated perspective-correctly while rasterising, as planes in screen space
//! (`a w` and `w = 1/z` are affine in pixel coordinates). Stored attributes are 16-bit fixed
//! point over [0, 1].
//!
//! Conventions match `limbrig_geometry::raster`: pixel `(i, j)` is sampled at `(i, j)`; a
//! triangle facing the camera (counter-clockwise seen from it) has negative signed area with y
//! down, and back faces are dropped; edge functions are normalised so that a sample on an edge
//! shared by two triangles is covered by at least one of them (no cracks); triangles crossing the
//! near plane are clipped in camera space.

use glam::{Vec2, Vec3};

/// Samples this far outside an edge (in normalised edge-function units) still count as inside,
/// so that shared edges never crack.
const EDGE_EPS: f32 = -1e-6;

/// Depth (`1/z`, 0 = empty) and `N` attributes (16-bit fixed point over [0, 1]) per pixel.
#[derive(Debug, Clone, Default)]
pub(crate) struct Buffer<const N: usize> {
    width: usize,
    height: usize,
    inv_z: Vec<f32>,
    attr: Vec<[u16; N]>,
    /// Inclusive bounds `[x0, x1, y0, y1]` of every pixel drawn since the last reset (empty
    /// when `x0 > x1`).
    drawn: [i32; 4],
}

/// No pixel drawn.
const NOTHING_DRAWN: [i32; 4] = [i32::MAX, i32::MIN, i32::MAX, i32::MIN];

impl<const N: usize> Buffer<N> {
    /// Size the buffer to `width x height` and clear the depth; the attributes are cleared to
    /// 0 only with `clear_attributes` (otherwise those of empty pixels are stale: read them
    /// only where `1/z > 0`).
    pub(crate) fn reset(&mut self, width: u32, height: u32, clear_attributes: bool) {
        let (w, h) = (width as usize, height as usize);
        let n = w * h;
        let same_size = self.width == w && self.height == h && self.inv_z.len() == n;
        self.width = w;
        self.height = h;
        if same_size && !clear_attributes {
            // Only what the last view drew (a patient covers a fraction of the image).
            if let Some([x0, x1, y0, y1]) = self.drawn_rect() {
                for row in self.inv_z.chunks_exact_mut(w).take(y1 + 1).skip(y0) {
                    row[x0..=x1].fill(0.0);
                }
            }
        } else {
            self.inv_z.clear();
            self.inv_z.resize(n, 0.0);
            if clear_attributes {
                self.attr.clear();
            }
            self.attr.resize(n, [0; N]);
        }
        self.drawn = NOTHING_DRAWN;
    }

    /// Inclusive bounds `[x0, x1, y0, y1]` of what was drawn since the last reset (`None`:
    /// nothing); every pixel outside them is empty.
    pub(crate) fn drawn_rect(&self) -> Option<[usize; 4]> {
        let [x0, x1, y0, y1] = self.drawn;
        (x0 <= x1 && y0 <= y1 && x0 >= 0 && y0 >= 0)
            .then(|| [x0, x1, y0, y1].map(|v| v as usize))
            .filter(|&[_, x1, _, y1]| x1 < self.width && y1 < self.height)
    }

    /// Width, pixels.
    pub(crate) fn width(&self) -> usize {
        self.width
    }

    /// Height, pixels.
    pub(crate) fn height(&self) -> usize {
        self.height
    }

    /// `1/z` per pixel, row-major (0 = nothing drawn).
    pub(crate) fn inv_depth(&self) -> &[f32] {
        &self.inv_z
    }

    /// Give every pixel nothing was drawn at the attributes of the nearest drawn pixel before
    /// it in its row (after it, for the first), leaving its depth empty: for a backdrop that
    /// encloses the camera, where an empty pixel is a crack along a seam between two meshes
    /// (the room's walls meet the floor in T-junctions). A row where nothing was drawn gets
    /// zero attributes.
    pub(crate) fn fill_holes(&mut self) {
        if self.width == 0 {
            return;
        }
        for (zs, ats) in self
            .inv_z
            .chunks_exact(self.width)
            .zip(self.attr.chunks_exact_mut(self.width))
        {
            let Some(first) = zs.iter().position(|&z| z > 0.0) else {
                ats.fill([0; N]);
                continue;
            };
            let mut last = ats[first];
            for (&z, a) in zs.iter().zip(ats.iter_mut()) {
                if z > 0.0 {
                    last = *a;
                } else {
                    *a = last;
                }
            }
        }
    }

    /// Attributes per pixel, row-major, `65535` = 1.0.
    pub(crate) fn attributes(&self) -> &[[u16; N]] {
        &self.attr
    }
}

/// Camera-frame position, projection and attributes of each vertex used in the current view,
/// computed on first use and reused by every later triangle sharing the vertex (one record per
/// vertex, so that a triangle touches one cache line per corner).
#[derive(Debug, Clone, Default)]
pub(crate) struct VertexStage<const N: usize> {
    generation: u32,
    verts: Vec<StagedVertex<N>>,
}

#[derive(Debug, Clone, Copy)]
struct StagedVertex<const N: usize> {
    /// The view this record belongs to.
    stamp: u32,
    /// Whether `screen` holds a projection (in front of the near plane, inside the lens model).
    valid: bool,
    camera: Vec3,
    screen: Vec2,
    attr: [f32; N],
}

impl<const N: usize> Default for StagedVertex<N> {
    fn default() -> Self {
        Self {
            stamp: 0,
            valid: false,
            camera: Vec3::ZERO,
            screen: Vec2::ZERO,
            attr: [0.0; N],
        }
    }
}

impl<const N: usize> VertexStage<N> {
    /// Start a new view over a vertex array of `n` vertices: every cached value is forgotten.
    pub(crate) fn begin(&mut self, n: usize) {
        if self.verts.len() != n || self.generation == u32::MAX {
            self.verts.clear();
            self.verts.resize(n, StagedVertex::default());
            self.generation = 0;
        }
        self.generation += 1;
    }
}

/// One view's vertex pipeline: world to camera, camera to pixels (`None` where the lens model
/// is not valid), and the per-vertex attributes (vertex index, camera-frame position).
#[derive(Clone, Copy)]
pub(crate) struct View<T, P, A> {
    /// World to camera frame.
    pub to_camera: T,
    /// Camera frame to pixel position.
    pub project: P,
    /// Attributes of a vertex.
    pub attributes: A,
    /// Near clipping distance, metres.
    pub near: f32,
    /// Triangles entirely beyond this distance (metres; infinity: none) are not drawn: where
    /// nothing that far can be measured, neither can what they hide.
    pub far: f32,
}

/// A projected corner: pixel position, `1/z`, attributes.
#[derive(Debug, Clone, Copy)]
struct Corner<const N: usize> {
    p: Vec2,
    w: f32,
    a: [f32; N],
}

/// Draw `triangles` (indices into `positions`, world frame) into `buf` through `stage` (call
/// [`VertexStage::begin`] once per view first). Out-of-range indices are skipped.
pub(crate) fn draw<const N: usize, T, P, A>(
    buf: &mut Buffer<N>,
    positions: &[Vec3],
    view: &View<T, P, A>,
    triangles: &[[u32; 3]],
    stage: &mut VertexStage<N>,
) where
    T: Fn(Vec3) -> Vec3,
    P: Fn(Vec3) -> Option<Vec2>,
    A: Fn(usize, Vec3) -> [f32; N],
{
    if stage.verts.len() != positions.len() {
        stage.begin(positions.len());
    }
    let generation = stage.generation;
    let verts = &mut stage.verts;
    for tri in triangles {
        let [a, b, c] = tri.map(|i| i as usize);
        if a >= positions.len() || b >= positions.len() || c >= positions.len() {
            continue;
        }
        for v in [a, b, c] {
            let s = &mut verts[v];
            if s.stamp != generation {
                s.stamp = generation;
                let cam = (view.to_camera)(positions[v]);
                s.camera = cam;
                let screen = if cam.z >= view.near {
                    (view.project)(cam)
                } else {
                    None
                };
                s.valid = screen.is_some();
                s.screen = screen.unwrap_or(Vec2::ZERO);
                s.attr = (view.attributes)(v, cam);
            }
        }
        let (sa, sb, sc) = (&verts[a], &verts[b], &verts[c]);
        if sa.camera.z > view.far && sb.camera.z > view.far && sc.camera.z > view.far {
            continue;
        }
        if sa.valid && sb.valid && sc.valid {
            // Cheap rejection before any per-triangle set-up: back faces and triangles that
            // cover no pixel centre (most of a finely tessellated patient at sensor scale).
            let area = (sb.screen - sa.screen).perp_dot(sc.screen - sa.screen);
            if area >= 0.0 || area.is_nan() {
                continue;
            }
            let corner = |s: &StagedVertex<N>| {
                let w = 1.0 / s.camera.z;
                Corner {
                    p: s.screen,
                    w,
                    a: s.attr,
                }
            };
            triangle(buf, [corner(sa), corner(sb), corner(sc)], area);
        } else {
            let corner = |s: &StagedVertex<N>| (s.camera, s.attr);
            clipped(buf, [corner(sa), corner(sb), corner(sc)], view);
        }
    }
}

/// Clip a camera-frame triangle (with its attributes) by the near plane, project and draw the
/// rest as a fan; drops it if a corner cannot be projected.
fn clipped<const N: usize, T, P, A>(
    buf: &mut Buffer<N>,
    corners: [(Vec3, [f32; N]); 3],
    view: &View<T, P, A>,
) where
    P: Fn(Vec3) -> Option<Vec2>,
{
    let near = view.near;
    if corners.iter().all(|(v, _)| v.z < near) {
        return;
    }
    // At most four corners after clipping a triangle by one plane.
    let mut poly = [(Vec3::ZERO, [0.0; N]); 4];
    let mut n = 0;
    for i in 0..3 {
        let ((p, pa), (q, qa)) = (corners[i], corners[(i + 1) % 3]);
        if p.z >= near {
            poly[n] = (p, pa);
            n += 1;
        }
        if (p.z >= near) != (q.z >= near) {
            let s = (near - p.z) / (q.z - p.z);
            poly[n] = (
                p.lerp(q, s),
                std::array::from_fn(|k| pa[k] + (qa[k] - pa[k]) * s),
            );
            n += 1;
        }
    }
    let mut projected = [Corner {
        p: Vec2::ZERO,
        w: 0.0,
        a: [0.0; N],
    }; 4];
    for k in 0..n {
        let (v, a) = poly[k];
        let Some(p) = (view.project)(v) else {
            return;
        };
        let w = 1.0 / v.z.max(near);
        projected[k] = Corner { p, w, a };
    }
    for k in 1..n.saturating_sub(1) {
        let s = [projected[0], projected[k], projected[k + 1]];
        let area = (s[1].p - s[0].p).perp_dot(s[2].p - s[0].p);
        if area < 0.0 {
            triangle(buf, s, area);
        }
    }
}

/// `ceil` for finite values well inside the `i32` range, without a libm call.
#[inline]
fn ceil_i(x: f32) -> i32 {
    let t = x as i32;
    t + i32::from(x > t as f32)
}

/// `floor` for finite values well inside the `i32` range, without a libm call.
#[inline]
fn floor_i(x: f32) -> i32 {
    let t = x as i32;
    t - i32::from(x < t as f32)
}

/// Rasterise one front-facing projected triangle (`area` < 0 is its doubled signed area).
///
/// A triangle whose bounding box holds at most 3 x 3 pixel centres gets its mean attributes
/// (flat): across a few pixels of a smooth surface they differ by less than the 16-bit step
/// matters after the camera's blur, and it saves the attribute planes and a division per pixel.
#[inline]
fn triangle<const N: usize>(buf: &mut Buffer<N>, s: [Corner<N>; 3], area: f32) {
    let [p0, p1, p2] = [s[0].p, s[1].p, s[2].p];
    let (w, h) = (buf.width as f32, buf.height as f32);
    let lo = |a: f32, b: f32| if a < b { a } else { b };
    let hi = |a: f32, b: f32| if a > b { a } else { b };
    let min = Vec2::new(lo(lo(p0.x, p1.x), p2.x), lo(lo(p0.y, p1.y), p2.y));
    let max = Vec2::new(hi(hi(p0.x, p1.x), p2.x), hi(hi(p0.y, p1.y), p2.y));
    // Also rejects NaN positions (every comparison with NaN is false).
    if !(max.x >= 0.0 && max.y >= 0.0 && min.x <= w - 1.0 && min.y <= h - 1.0) {
        return;
    }
    let x0 = ceil_i(min.x.max(0.0));
    let y0 = ceil_i(min.y.max(0.0));
    let x1 = floor_i(max.x.min(w - 1.0));
    let y1 = floor_i(max.y.min(h - 1.0));
    if x0 > x1 || y0 > y1 {
        return;
    }
    let d = &mut buf.drawn;
    *d = [d[0].min(x0), d[1].max(x1), d[2].min(y0), d[3].max(y1)];
    // Edge functions normalised so that l0 + l1 + l2 = 1 inside: li is the weight of corner i,
    // li(x, y) = ex * x + ey * y + e0.
    let inv_area = 1.0 / area;
    let edge = |a: Vec2, b: Vec2| {
        let d = b - a;
        (-d.y * inv_area, d.x * inv_area, d.perp_dot(-a) * inv_area)
    };
    let e = [edge(p1, p2), edge(p2, p0), edge(p0, p1)];
    // Planes of w and of each attribute times w.
    let plane = |q: [f32; 3]| {
        (
            e[0].0 * q[0] + e[1].0 * q[1] + e[2].0 * q[2],
            e[0].1 * q[0] + e[1].1 * q[1] + e[2].1 * q[2],
            e[0].2 * q[0] + e[1].2 * q[1] + e[2].2 * q[2],
        )
    };
    let wz = plane([s[0].w, s[1].w, s[2].w]);
    if x1 - x0 < 3 && y1 - y0 < 3 {
        let flat: [u16; N] =
            std::array::from_fn(|k| to_u16((s[0].a[k] + s[1].a[k] + s[2].a[k]) * (65535.0 / 3.0)));
        small_triangle(buf, &e, wz, flat, [x0, x1, y0, y1]);
        return;
    }
    // Up to a couple of dozen pixels across (all of a patient's triangles at sensor scale), the
    // attributes are interpolated affinely in screen space: the depth varies by under 2 % over
    // such a triangle, and so would the perspective correction (no division per pixel).
    if x1 - x0 < 24 && y1 - y0 < 24 {
        let attr: [(f32, f32, f32); N] = std::array::from_fn(|k| {
            let (a, b, c) = plane([s[0].a[k], s[1].a[k], s[2].a[k]]);
            (a * 65535.0, b * 65535.0, c * 65535.0)
        });
        spans::<N, false>(buf, &e, wz, &attr, [x0, x1, y0, y1]);
    } else {
        let attr: [(f32, f32, f32); N] = std::array::from_fn(|k| {
            plane([s[0].a[k] * s[0].w, s[1].a[k] * s[1].w, s[2].a[k] * s[2].w])
        });
        spans::<N, true>(buf, &e, wz, &attr, [x0, x1, y0, y1]);
    }
}

/// Pixel centres this far (pixels, Euclidean) outside a triangle's edges are drawn by
/// [`spans`] as inside: hundreds of times the rounding of its span bounds (~1e-4 px at 2000 px
/// from the origin), so that an edge shared by two triangles never cracks, and far too little
/// to see (the samples concerned are on the other triangle's surface, a hair away).
const SPAN_MARGIN_PX: f32 = 0.01;

/// The pixels of a triangle (`bounds` = `[x0, x1, y0, y1]`, inclusive, inside the image) with
/// edge functions `e`, the plane of `1/z` and attribute planes: of `a w` when `PERSPECTIVE`
/// (divided by `1/z` per pixel and scaled to 16 bits), else of `65535 a`.
///
/// Each row is one span, solved from the edges, so no pixel outside the triangle is visited
/// and none inside is tested: an edge `l = a x + b y + c >= EDGE_EPS` bounds the row as
/// `x >= p - q y` (`a > 0`) or `x <= p - q y` (`a < 0`), with the margin applied in the edge's
/// own distance units; an edge (almost) parallel to the rows bounds the rows instead.
#[inline]
fn spans<const N: usize, const PERSPECTIVE: bool>(
    buf: &mut Buffer<N>,
    e: &[(f32, f32, f32); 3],
    wz: (f32, f32, f32),
    attr: &[(f32, f32, f32); N],
    [x0, x1, y0, y1]: [i32; 4],
) {
    let width = buf.width;
    // Left and right bounds `(p, q)`: the barycentric gradients sum to zero, so at most two
    // edges bound each side (a third, possible only for a degenerate sliver, is dropped,
    // which only widens its spans); unused slots are `(-inf, 0)` / `(inf, 0)`.
    let mut left = [(f32::NEG_INFINITY, 0.0_f32); 2];
    let mut right = [(f32::INFINITY, 0.0_f32); 2];
    let (mut n_left, mut n_right) = (0, 0);
    let (mut ya, mut yb) = (y0, y1);
    let (fy0, fy1) = ((y0 - 1) as f32, (y1 + 1) as f32);
    for &(a, b, c) in e {
        // l >= EDGE_EPS - margin  <=>  a x + b y >= t.
        let t = EDGE_EPS - SPAN_MARGIN_PX * (a * a + b * b).sqrt() - c;
        if a.abs() > 1e-6 * b.abs() {
            let bound = (t / a, b / a);
            if a > 0.0 {
                if let Some(slot) = left.get_mut(n_left) {
                    *slot = bound;
                    n_left += 1;
                }
            } else if let Some(slot) = right.get_mut(n_right) {
                *slot = bound;
                n_right += 1;
            }
        } else if b > 0.0 {
            // Within 1e-6 of parallel to the rows: over the image's width the edge moves
            // less than the margin, so it bounds rows: y >= t / b.
            ya = ya.max(ceil_i((t / b).max(fy0).min(fy1)));
        } else if b < 0.0 {
            yb = yb.min(floor_i((t / b).max(fy0).min(fy1)));
        } else if t > 0.0 {
            // No gradient (a degenerate edge) and outside: nothing is inside.
            return;
        }
    }
    let (bx0, bx1) = (x0 as f32, x1 as f32);
    for y in ya..=yb {
        let fy = y as f32;
        // Plain comparisons (`maxss`/`minss`): a NaN bound is ignored, so `lo` and `hi` stay
        // inside the bounding box.
        let (l0, l1) = (left[0].0 - left[0].1 * fy, left[1].0 - left[1].1 * fy);
        let (r0, r1) = (right[0].0 - right[0].1 * fy, right[1].0 - right[1].1 * fy);
        let lo = if l0 > bx0 { l0 } else { bx0 };
        let lo = if l1 > lo { l1 } else { lo };
        let hi = if r0 < bx1 { r0 } else { bx1 };
        let hi = if r1 < hi { r1 } else { hi };
        let (xs, xe) = (ceil_i(lo), floor_i(hi));
        if xs > xe {
            continue;
        }
        let row = y as usize * width;
        let span = row + xs as usize..row + xe as usize + 1;
        let (Some(zs), Some(as_)) = (buf.inv_z.get_mut(span.clone()), buf.attr.get_mut(span))
        else {
            continue;
        };
        let fxs = xs as f32;
        if PERSPECTIVE {
            // Spans up to the image's width: every pixel evaluated from the planes.
            let wr = wz.1 * fy + wz.2;
            let ar: [f32; N] = std::array::from_fn(|k| attr[k].1 * fy + attr[k].2);
            for (j, (zp, ap)) in zs.iter_mut().zip(as_.iter_mut()).enumerate() {
                let fx = fxs + j as f32;
                let iz = wz.0 * fx + wr;
                if iz > *zp {
                    *zp = iz;
                    let scale = 65535.0 / iz;
                    for k in 0..N {
                        ap[k] = to_u16((attr[k].0 * fx + ar[k]) * scale);
                    }
                }
            }
        } else {
            // Under 24 pixels: stepped along the row (24 additions round off ~1e-6 of 1/z).
            let mut iz = wz.0 * fxs + wz.1 * fy + wz.2;
            let mut av: [f32; N] =
                std::array::from_fn(|k| attr[k].0 * fxs + attr[k].1 * fy + attr[k].2);
            for (zp, ap) in zs.iter_mut().zip(as_.iter_mut()) {
                if iz > *zp {
                    *zp = iz;
                    for k in 0..N {
                        ap[k] = to_u16(av[k]);
                    }
                }
                iz += wz.0;
                for k in 0..N {
                    av[k] += attr[k].0;
                }
            }
        }
    }
}

/// The smallest of three values (one `minss` each; no NaN special case, a NaN sample is
/// simply not inside).
#[inline]
fn min3(a: f32, b: f32, c: f32) -> f32 {
    let m = if a < b { a } else { b };
    if m < c { m } else { c }
}

/// `x` rounded to the nearest integer and clamped to `0..=65535`, without the checks of a
/// saturating `as` cast: adding 2^23 puts the integer in the low mantissa bits.
#[inline]
fn to_u16(x: f32) -> u16 {
    let c = if x > 0.0 { x } else { 0.0 };
    let c = if c < 65535.0 { c } else { 65535.0 };
    ((c + 8_388_608.0).to_bits() & 0xffff) as u16
}

/// The pixels of a small triangle (`bounds` = `[x0, x1, y0, y1]`, inclusive, inside the
/// image) with edge functions `e`, the plane of `1/z` and flat attributes.
#[inline]
fn small_triangle<const N: usize>(
    buf: &mut Buffer<N>,
    e: &[(f32, f32, f32); 3],
    wz: (f32, f32, f32),
    flat: [u16; N],
    [x0, x1, y0, y1]: [i32; 4],
) {
    let width = buf.width;
    for y in y0..=y1 {
        let fy = y as f32;
        let r = [
            e[0].1 * fy + e[0].2,
            e[1].1 * fy + e[1].2,
            e[2].1 * fy + e[2].2,
        ];
        let wr = wz.1 * fy + wz.2;
        let row = y as usize * width;
        let span = row + x0 as usize..row + x1 as usize + 1;
        let (Some(zs), Some(as_)) = (buf.inv_z.get_mut(span.clone()), buf.attr.get_mut(span))
        else {
            continue;
        };
        for (j, (zp, ap)) in zs.iter_mut().zip(as_.iter_mut()).enumerate() {
            let fx = (x0 + j as i32) as f32;
            let l0 = e[0].0 * fx + r[0];
            let l1 = e[1].0 * fx + r[1];
            let l2 = e[2].0 * fx + r[2];
            let iz = wz.0 * fx + wr;
            let keep = (min3(l0, l1, l2) >= EDGE_EPS) & (iz > *zp);
            *zp = if keep { iz } else { *zp };
            *ap = if keep { flat } else { *ap };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pinhole(f: f32, cx: f32, cy: f32) -> impl Fn(Vec3) -> Option<Vec2> {
        move |v: Vec3| Some(Vec2::new(f * v.x / v.z + cx, f * v.y / v.z + cy))
    }

    /// A grid sheet `z = depth(x, y)` over [-s, s]^2, facing the camera (-z side).
    fn sheet(n: u32, s: f32, depth: impl Fn(f32, f32) -> f32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let mut v = Vec::new();
        for j in 0..=n {
            for i in 0..=n {
                let (x, y) = (
                    (i as f32 / n as f32 * 2.0 - 1.0) * s,
                    (j as f32 / n as f32 * 2.0 - 1.0) * s,
                );
                v.push(Vec3::new(x, y, depth(x, y)));
            }
        }
        let mut t = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let a = j * (n + 1) + i;
                // Counter-clockwise seen from -z with y down: a, a+n+1, a+n+2 then a, a+n+2, a+1.
                t.push([a, a + n + 1, a + n + 2]);
                t.push([a, a + n + 2, a + 1]);
            }
        }
        (v, t)
    }

    /// Draw the plane z = 0.5 + 0.4 x as an `n x n` sheet with the attribute a = x + 0.5
    /// (linear on the surface); return the largest depth and attribute errors over the pixels
    /// inside it, and how many there were. Panics on a crack.
    fn tilted_sheet_errors(n: u32, cull_back: bool) -> (f32, f32, usize) {
        let (v, mut t) = sheet(n, 0.4, |x, _| 0.5 + 0.4 * x);
        if cull_back {
            t = t.iter().map(|&[a, b, c]| [a, c, b]).collect();
        }
        let f = 60.0;
        let view = View {
            to_camera: |p: Vec3| p,
            project: pinhole(f, 39.5, 29.5),
            attributes: |_: usize, p: Vec3| [p.x + 0.5],
            near: 0.01,
            far: f32::INFINITY,
        };
        let mut buf = Buffer::<1>::default();
        buf.reset(80, 60, true);
        let mut stage = VertexStage::default();
        stage.begin(v.len());
        draw(&mut buf, &v, &view, &t, &mut stage);
        let (mut dz, mut da, mut checked) = (0.0_f32, 0.0_f32, 0);
        for y in 0..60 {
            for x in 0..80 {
                let i = y * 80 + x;
                let iz = buf.inv_depth()[i];
                let rx = (x as f32 - 39.5) / f;
                let exact_z = 0.5 / (1.0 - 0.4 * rx);
                let px = rx * exact_z;
                let ry = (y as f32 - 29.5) / f * exact_z;
                if px.abs() > 0.399 || ry.abs() > 0.399 {
                    continue;
                }
                if cull_back {
                    assert_eq!(iz, 0.0, "back face drawn at ({x}, {y})");
                    continue;
                }
                assert!(iz > 0.0, "crack at ({x}, {y})");
                dz = dz.max((1.0 / iz - exact_z).abs());
                let a = f32::from(buf.attributes()[i][0]) / 65535.0;
                da = da.max((a - (px + 0.5)).abs());
                checked += 1;
            }
        }
        (dz, da, checked)
    }

    #[test]
    fn tilted_sheet_depth_and_attributes_are_perspective_correct() {
        // Two big triangles per row (~50 px): perspective-correct attributes.
        let (dz, da, checked) = tilted_sheet_errors(2, false);
        assert!(checked > 2000, "{checked}");
        assert!(dz < 1e-5, "depth error {dz}");
        assert!(da < 2e-4, "attribute error {da}");
        // Small triangles (~14 px): depth still exact, attributes affine within 0.5 %.
        let (dz, da, _) = tilted_sheet_errors(7, false);
        assert!(dz < 1e-5, "depth error {dz}");
        assert!(da < 5e-3, "attribute error {da}");
        // Reversed winding: back faces draw nothing.
        tilted_sheet_errors(7, true);
    }

    #[test]
    fn jittered_sheets_have_no_cracks_at_any_triangle_size() {
        // Sheets of 3..120 px triangles with interior vertices moved off the grid (so that
        // edges run at every slope): every pixel centre inside the sheet is covered, at the
        // depth of its plane, through the flat, affine and perspective paths alike.
        for n in [2_u32, 5, 11, 23, 47, 90] {
            let s = 0.4;
            let (mut v, t) = sheet(n, s, |_, _| 0.0);
            let cell = 2.0 * s / n as f32;
            for (idx, p) in v.iter_mut().enumerate() {
                let (i, j) = (idx as u32 % (n + 1), idx as u32 / (n + 1));
                if i > 0 && i < n && j > 0 && j < n {
                    let h = (idx as u32).wrapping_mul(2_654_435_761);
                    let jx = ((h & 0xff) as f32 / 255.0 - 0.5) * 0.6;
                    let jy = (((h >> 8) & 0xff) as f32 / 255.0 - 0.5) * 0.6;
                    p.x += jx * cell;
                    p.y += jy * cell;
                }
                p.z = 0.5 + 0.3 * p.x;
            }
            let view = View {
                to_camera: |p: Vec3| p,
                project: pinhole(230.0, 149.7, 119.3),
                attributes: |_: usize, p: Vec3| [p.y + 0.5],
                near: 0.01,
                far: f32::INFINITY,
            };
            let mut buf = Buffer::<1>::default();
            buf.reset(300, 240, true);
            let mut stage = VertexStage::default();
            stage.begin(v.len());
            draw(&mut buf, &v, &view, &t, &mut stage);
            let mut checked = 0;
            for y in 0..240 {
                for x in 0..300 {
                    let rx = (x as f32 - 149.7) / 230.0;
                    let ry = (y as f32 - 119.3) / 230.0;
                    let z = 0.5 / (1.0 - 0.3 * rx);
                    if (rx * z).abs() > s * 0.999 || (ry * z).abs() > s * 0.999 {
                        continue;
                    }
                    let iz = buf.inv_depth()[y * 300 + x];
                    assert!(iz > 0.0, "crack at ({x}, {y}) with {n} x {n} cells");
                    // Slivers' planes carry a few 1e-5 of rounding (old and new paths alike).
                    assert!(
                        (1.0 / iz - z).abs() < 1e-4 * z,
                        "depth at ({x}, {y}), {n} cells: {} vs {z}",
                        1.0 / iz
                    );
                    checked += 1;
                }
            }
            assert!(checked > 20_000, "{checked}");
        }
    }

    #[test]
    fn edges_through_pixel_centres_do_not_crack() {
        // A fronto-parallel grid whose vertices and edges (horizontal, vertical, diagonal) run
        // exactly through pixel centres: every centre in the square is drawn.
        for n in [4_u32, 8, 40] {
            let (v, t) = sheet(n, 0.4, |_, _| 0.5);
            let view = View {
                to_camera: |p: Vec3| p,
                project: pinhole(100.0, 100.0, 100.0),
                attributes: |_: usize, _: Vec3| [0.5],
                near: 0.01,
                far: f32::INFINITY,
            };
            let mut buf = Buffer::<1>::default();
            buf.reset(201, 201, true);
            let mut stage = VertexStage::default();
            stage.begin(v.len());
            draw(&mut buf, &v, &view, &t, &mut stage);
            for y in 20..=180 {
                for x in 20..=180 {
                    assert!(
                        buf.inv_depth()[y * 201 + x] > 0.0,
                        "crack at ({x}, {y}) with {n} x {n} cells"
                    );
                }
            }
        }
    }

    #[test]
    fn nearer_surface_wins_and_the_near_plane_clips() {
        let project = pinhole(20.0, 15.5, 15.5);
        let mut buf = Buffer::<1>::default();
        buf.reset(32, 32, true);
        let mut stage = VertexStage::default();
        // A floor from behind the camera to far ahead (attribute 0.25), and a small plate in
        // front of the camera at 0.5 m (attribute 0.75).
        let (mut v, mut t) = (
            vec![
                Vec3::new(-1.0, 0.2, -1.0),
                Vec3::new(1.0, 0.2, -1.0),
                Vec3::new(1.0, 0.2, 3.0),
                Vec3::new(-1.0, 0.2, 3.0),
            ],
            // Both windings: whichever faces the camera is drawn.
            vec![[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]],
        );
        let (pv, pt) = sheet(2, 0.05, |_, _| 0.5);
        let base = v.len() as u32;
        v.extend(pv);
        t.extend(pt.iter().map(|tri| tri.map(|i| i + base)));
        let view = View {
            to_camera: |p: Vec3| p,
            project,
            attributes: |i: usize, _: Vec3| [if i < 4 { 0.25 } else { 0.75 }],
            near: 0.05,
            far: f32::INFINITY,
        };
        stage.begin(v.len());
        // Floor first, then the plate: the plate must win where it is.
        draw(&mut buf, &v, &view, &t, &mut stage);
        let at = |x: usize, y: usize| {
            let i = y * 32 + x;
            (buf.inv_depth()[i], buf.attributes()[i][0])
        };
        let (w, a) = at(15, 15);
        assert!((1.0 / w - 0.5).abs() < 1e-5);
        assert_eq!(a, (0.75_f32 * 65535.0 + 0.5) as u16);
        // The floor is seen in the lower rows, clipped at the near plane rather than dropped.
        let (w, a) = at(15, 31);
        assert!(w > 0.0 && 1.0 / w < 0.5, "{w}");
        assert_eq!(a, (0.25_f32 * 65535.0 + 0.5) as u16);
        assert_eq!(at(15, 0).0, 0.0, "nothing above the horizon");
    }

    #[test]
    fn holes_take_the_nearest_drawn_value_in_their_row() {
        let mut buf = Buffer::<1>::default();
        buf.reset(4, 2, true);
        buf.inv_z[1] = 1.0;
        buf.attr[1] = [7];
        buf.inv_z[3] = 1.0;
        buf.attr[3] = [9];
        buf.attr[5] = [4];
        buf.fill_holes();
        assert_eq!(buf.attr[..4], [[7], [7], [7], [9]]);
        // A row with nothing drawn is black; depths are untouched.
        assert_eq!(buf.attr[4..], [[0]; 4]);
        assert_eq!(buf.inv_z[0], 0.0);
    }

    #[test]
    fn fast_conversion_rounds_and_clamps() {
        for (x, v) in [
            (-3.0, 0),
            (0.0, 0),
            (0.49, 0),
            (0.51, 1),
            (1234.4, 1234),
            (65534.6, 65535),
        ] {
            assert_eq!(to_u16(x), v, "{x}");
        }
        assert_eq!(to_u16(1e9), 65535);
        assert_eq!(to_u16(f32::INFINITY), 65535);
        assert_eq!(min3(3.0, -1.0, 2.0), -1.0);
    }

    #[test]
    fn integer_rounding_helpers_match_libm() {
        for x in [
            -2.5_f32, -2.0, -0.7, -0.0, 0.0, 0.3, 1.0, 1.5, 1919.9, -1e-7, 1e-7,
        ] {
            assert_eq!(ceil_i(x), x.ceil() as i32, "ceil {x}");
            assert_eq!(floor_i(x), x.floor() as i32, "floor {x}");
        }
    }
}
