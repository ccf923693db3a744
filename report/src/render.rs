//! Pictures for the page: the blue-green-red deviation colour map, the model drawn from two
//! sides with it (PNG), and SVG plots (legend, histogram, sections). No fonts or network: SVG
//! text uses the browser's own sans-serif font.

use std::fmt::Write as _;

use glam::{DVec2, DVec3, Vec3};
use limbrig_geometry::TriangleMesh;

use crate::section::Section;
use crate::stats::Histogram;

/// Errors from drawing.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// PNG encoding failed.
    #[error("cannot encode the picture as PNG: {0}")]
    Png(String),
    /// Nothing to draw.
    #[error("the model has no vertices to draw")]
    Empty,
}

/// Colour of "no data" (no tester point near the vertex: a hole in the scan).
pub const NO_DATA: [u8; 3] = [150, 150, 150];

/// The deviation colour map: blue (-range) - cyan - green (0) - yellow - red (+range), as
/// CloudCompare and Geomagic show it; clamped beyond the range; grey for NaN.
#[must_use]
pub fn colour(deviation_mm: f64, range_mm: f64) -> [u8; 3] {
    if !deviation_mm.is_finite() {
        return NO_DATA;
    }
    let t = (deviation_mm / range_mm.max(1e-9)).clamp(-1.0, 1.0);
    const STOPS: [[f64; 3]; 5] = [
        [0.0, 0.0, 255.0],
        [0.0, 255.0, 255.0],
        [0.0, 230.0, 0.0],
        [255.0, 255.0, 0.0],
        [255.0, 0.0, 0.0],
    ];
    let x = (t + 1.0) * 2.0;
    let i = (x.floor() as usize).min(3);
    let f = x - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    [0, 1, 2].map(|c| (a[c] + (b[c] - a[c]) * f).round().clamp(0.0, 255.0) as u8)
}

fn hex(c: [u8; 3]) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// The mesh's principal axes (most, middle, least spread), right-handed.
fn principal_axes(points: &[Vec3]) -> (DVec3, [DVec3; 3]) {
    let n = points.len().max(1) as f64;
    let c = points.iter().map(|p| p.as_dvec3()).sum::<DVec3>() / n;
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = p.as_dvec3() - c;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        m += v * v.transpose();
    }
    let eig = m.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let axis = |i: usize| {
        let v = eig.eigenvectors.column(order[i]);
        DVec3::new(v[0], v[1], v[2])
    };
    let (a, b) = (axis(0), axis(1));
    match (a.try_normalize(), b.try_normalize()) {
        (Some(a), Some(b)) => {
            let n = a.cross(b).normalize_or_zero();
            if n == DVec3::ZERO {
                (c, [DVec3::X, DVec3::Y, DVec3::Z])
            } else {
                (c, [a, n.cross(a), n])
            }
        }
        _ => (c, [DVec3::X, DVec3::Y, DVec3::Z]),
    }
}

/// An RGB image, row-major.
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize, bg: [u8; 3]) -> Self {
        let mut rgb = Vec::with_capacity(w * h * 3);
        for _ in 0..w * h {
            rgb.extend_from_slice(&bg);
        }
        Self { w, h, rgb }
    }

    fn png(&self) -> Result<Vec<u8>, RenderError> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.w as u32, self.h as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_compression(png::Compression::Fast);
            let mut wr = enc
                .write_header()
                .map_err(|e| RenderError::Png(e.to_string()))?;
            wr.write_image_data(&self.rgb)
                .map_err(|e| RenderError::Png(e.to_string()))?;
        }
        Ok(out)
    }
}

/// Width of each view of the model, pixels.
pub const VIEW_WIDTH: usize = 900;

/// The model from two opposite sides (along its axis of least spread: through the palm for an
/// open hand), stacked, orthographic, shaded, coloured per vertex. Returns PNG bytes.
///
/// # Errors
/// [`RenderError`] for an empty mesh or a PNG failure.
pub fn model_views(mesh: &TriangleMesh, vertex_rgb: &[[u8; 3]]) -> Result<Vec<u8>, RenderError> {
    let verts = mesh.vertices();
    if verts.is_empty() || vertex_rgb.len() != verts.len() {
        return Err(RenderError::Empty);
    }
    let (c, [long, mid, least]) = principal_axes(verts);
    let (mut u0, mut u1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in verts {
        let d = p.as_dvec3() - c;
        u0 = u0.min(d.dot(long));
        u1 = u1.max(d.dot(long));
        v0 = v0.min(d.dot(mid));
        v1 = v1.max(d.dot(mid));
    }
    let margin = 12.0;
    let scale = (VIEW_WIDTH as f64 - 2.0 * margin) / (u1 - u0).max(1e-6);
    let vh = ((v1 - v0) * scale + 2.0 * margin).ceil().clamp(64.0, 900.0) as usize;
    let bg = [255, 255, 255];
    let normals = mesh.compute_vertex_normals();
    // One view into its own rows (the two views are drawn side by side on the rayon pool).
    let view = |k: usize, (right, down, forward): (DVec3, DVec3, DVec3)| -> Vec<u8> {
        let mut canvas = Canvas::new(VIEW_WIDTH, vh, bg);
        let (cu, cv) = ((u0 + u1) / 2.0, (v0 + v1) / 2.0);
        // For the back view the image's right is -long, so the centre flips with it.
        let cu = if k == 0 { cu } else { -cu };
        let cv = -cv;
        let proj: Vec<[f64; 3]> = verts
            .iter()
            .map(|p| {
                let d = p.as_dvec3() - c;
                [
                    (d.dot(right) - cu) * scale + VIEW_WIDTH as f64 / 2.0,
                    (d.dot(down) - cv) * scale + vh as f64 / 2.0,
                    d.dot(forward),
                ]
            })
            .collect();
        // Depth pass: the nearest triangle and its barycentric weights per pixel; shading
        // afterwards, once per pixel.
        let mut depth = vec![f64::INFINITY; VIEW_WIDTH * vh];
        let mut owner = vec![(u32::MAX, 0.0f32, 0.0f32); VIEW_WIDTH * vh];
        for (ti, t) in mesh.triangles().iter().enumerate() {
            let [a, b, cc] = t.map(|i| proj[i as usize]);
            let area = (b[0] - a[0]) * (cc[1] - a[1]) - (b[1] - a[1]) * (cc[0] - a[0]);
            if area.abs() < 1e-12 {
                continue;
            }
            let inv = 1.0 / area;
            let xmin = (a[0].min(b[0]).min(cc[0]) - 0.5).ceil().max(0.0) as usize;
            let xmax = ((a[0].max(b[0]).max(cc[0]) - 0.5).floor().max(-1.0) as isize)
                .min(VIEW_WIDTH as isize - 1);
            let ymin = (a[1].min(b[1]).min(cc[1]) - 0.5).ceil().max(0.0) as usize;
            let ymax =
                ((a[1].max(b[1]).max(cc[1]) - 0.5).floor().max(-1.0) as isize).min(vh as isize - 1);
            if xmax < 0 || ymax < 0 {
                continue;
            }
            for y in ymin..=ymax as usize {
                let py = y as f64 + 0.5;
                for x in xmin..=xmax as usize {
                    let px = x as f64 + 0.5;
                    let w0 = ((b[0] - px) * (cc[1] - py) - (b[1] - py) * (cc[0] - px)) * inv;
                    let w1 = ((cc[0] - px) * (a[1] - py) - (cc[1] - py) * (a[0] - px)) * inv;
                    let w2 = 1.0 - w0 - w1;
                    if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                        continue;
                    }
                    let z = w0 * a[2] + w1 * b[2] + w2 * cc[2];
                    let cell = y * VIEW_WIDTH + x;
                    if z < depth[cell] {
                        depth[cell] = z;
                        owner[cell] = (ti as u32, w0 as f32, w1 as f32);
                    }
                }
            }
        }
        let tris = mesh.triangles();
        for (cell, &(ti, w0, w1)) in owner.iter().enumerate() {
            if ti == u32::MAX {
                continue;
            }
            let t = tris[ti as usize];
            let w = [w0, w1, 1.0 - w0 - w1];
            let mut rgb = [0.0f32; 3];
            let mut n = Vec3::ZERO;
            for (j, &vi) in t.iter().enumerate() {
                let col = vertex_rgb[vi as usize];
                for (acc, c) in rgb.iter_mut().zip(col) {
                    *acc += w[j] * f32::from(c);
                }
                n += normals[vi as usize] * w[j];
            }
            let lambert = f64::from(n.normalize_or_zero().dot(-forward.as_vec3()).abs());
            let shade = (0.35 + 0.65 * lambert) as f32;
            let o = cell * 3;
            for (px, c) in canvas.rgb[o..o + 3].iter_mut().zip(rgb) {
                *px = (c * shade).round().clamp(0.0, 255.0) as u8;
            }
        }
        canvas.rgb
    };
    let (front, back) = rayon::join(
        || view(0, (long, -mid, least)),
        || view(1, (-long, -mid, -least)),
    );
    let mut rgb = front;
    rgb.extend_from_slice(&back);
    let mut canvas = Canvas {
        w: VIEW_WIDTH,
        h: vh * 2,
        rgb,
    };
    // A thin line between the two views.
    for x in 0..VIEW_WIDTH {
        let o = (vh * VIEW_WIDTH + x) * 3;
        canvas.rgb[o..o + 3].copy_from_slice(&[200, 200, 200]);
    }
    canvas.png()
}

/// The colour legend as SVG: the bar from -range to +range with ticks, and "no data".
#[must_use]
pub fn legend_svg(range_mm: f64) -> String {
    let (w, h) = (520.0, 58.0);
    let mut s = format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" aria-label="deviation colour legend"><defs><linearGradient id="dev-grad" x1="0" x2="1" y1="0" y2="0">"#
    );
    for i in 0..=8 {
        let t = f64::from(i) / 8.0;
        let _ = write!(
            s,
            r#"<stop offset="{t}" stop-color="{}"/>"#,
            hex(colour((t * 2.0 - 1.0) * range_mm, range_mm))
        );
    }
    let _ = write!(
        s,
        r##"</linearGradient></defs><rect x="20" y="8" width="400" height="18" fill="url(#dev-grad)" stroke="#444"/>"##
    );
    for i in 0..=4 {
        let t = f64::from(i) / 4.0;
        let x = 20.0 + 400.0 * t;
        let v = (t * 2.0 - 1.0) * range_mm;
        let _ = write!(
            s,
            r##"<line x1="{x}" y1="26" x2="{x}" y2="31" stroke="#444"/><text x="{x}" y="44" font-size="12" text-anchor="middle" font-family="sans-serif">{v:+.1}</text>"##
        );
    }
    let _ = write!(
        s,
        r##"<rect x="440" y="8" width="18" height="18" fill="{}" stroke="#444"/><text x="462" y="21" font-size="12" font-family="sans-serif">no data</text><text x="220" y="56" font-size="11" text-anchor="middle" font-family="sans-serif">mm (blue: model inside the scan, red: model outside)</text></svg>"##,
        hex(NO_DATA)
    );
    s
}

/// The histogram as SVG bars (percent of points per 0.25 mm bin), coloured by deviation.
#[must_use]
pub fn histogram_svg(h: &Histogram, range_mm: f64) -> String {
    let (w, ht) = (640.0, 260.0);
    let (x0, x1, y0, y1) = (50.0, 620.0, 20.0, 220.0);
    let total: u64 = h.counts.iter().sum::<u64>() + h.below + h.above;
    let total = total.max(1) as f64;
    let peak = h.counts.iter().copied().max().unwrap_or(0).max(1) as f64 / total * 100.0;
    // Four ticks of a round step (1, 2, 5, 10, 20, 25, 50 %) that reach the peak.
    let step = [1.0, 2.0, 5.0, 10.0, 20.0, 25.0]
        .into_iter()
        .find(|s| 4.0 * s >= peak)
        .unwrap_or(25.0);
    let top = 4.0 * step;
    let n = h.counts.len().max(1) as f64;
    let bw = (x1 - x0) / n;
    let mut s = format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{ht}" viewBox="0 0 {w} {ht}" role="img" aria-label="deviation histogram" font-family="sans-serif">"#
    );
    for (i, &c) in h.counts.iter().enumerate() {
        let pct = c as f64 / total * 100.0;
        let bh = pct / top * (y1 - y0);
        let centre = h.from_mm + (i as f64 + 0.5) * h.bin_mm;
        let _ = write!(
            s,
            r##"<rect x="{:.2}" y="{:.2}" width="{:.2}" height="{:.2}" fill="{}" stroke="#555" stroke-width="0.5"><title>{:+.2} to {:+.2} mm: {c} points ({pct:.1} %)</title></rect>"##,
            x0 + i as f64 * bw,
            y1 - bh,
            bw,
            bh,
            hex(colour(centre, range_mm)),
            h.from_mm + i as f64 * h.bin_mm,
            h.from_mm + (i as f64 + 1.0) * h.bin_mm
        );
    }
    let _ = write!(
        s,
        r##"<line x1="{x0}" y1="{y1}" x2="{x1}" y2="{y1}" stroke="#222"/><line x1="{x0}" y1="{y0}" x2="{x0}" y2="{y1}" stroke="#222"/>"##
    );
    let span = h.to_mm - h.from_mm;
    for i in 0..=10 {
        let v = h.from_mm + span * f64::from(i) / 10.0;
        let x = x0 + (x1 - x0) * f64::from(i) / 10.0;
        let _ = write!(
            s,
            r##"<line x1="{x}" y1="{y1}" x2="{x}" y2="{}" stroke="#222"/><text x="{x}" y="{}" font-size="11" text-anchor="middle">{v:+.0}</text>"##,
            y1 + 4.0,
            y1 + 16.0
        );
    }
    for i in 0..=4 {
        let v = top * f64::from(i) / 4.0;
        let y = y1 - (y1 - y0) * f64::from(i) / 4.0;
        let _ = write!(
            s,
            r##"<text x="{}" y="{}" font-size="11" text-anchor="end">{v:.0} %</text>"##,
            x0 - 4.0,
            y + 4.0
        );
    }
    let _ = write!(
        s,
        r##"<text x="{}" y="{}" font-size="12" text-anchor="middle">deviation, mm ({} below -5, {} above +5)</text></svg>"##,
        (x0 + x1) / 2.0,
        ht - 8.0,
        h.below,
        h.above
    );
    s
}

/// Most tester points drawn per section plot (every k-th is drawn beyond that).
pub const MAX_PLOT_POINTS: usize = 1500;

/// A section as SVG: every cut polyline in grey, the section's own contour in dark blue, and
/// the tester points coloured by their in-plane deviation; a 10 mm scale bar.
#[must_use]
pub fn section_svg(s: &Section, range_mm: f64) -> String {
    let size = 300.0;
    let Some(contour) = s.contour() else {
        return format!(
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="60" font-family="sans-serif"><text x="10" y="30" font-size="13">the plane misses the model</text></svg>"#
        );
    };
    let (mut lo, mut hi) = (DVec2::splat(f64::MAX), DVec2::splat(f64::MIN));
    for p in &contour.points {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let pad = 0.006;
    let (lo, hi) = (lo - DVec2::splat(pad), hi + DVec2::splat(pad));
    let scale = (size - 20.0) / (hi - lo).max_element().max(1e-6);
    // SVG y runs down: flip so e2 points up.
    let to = |p: DVec2| {
        (
            10.0 + (p.x - lo.x) * scale,
            size - 10.0 - (p.y - lo.y) * scale,
        )
    };
    let mut out = format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" viewBox="0 0 {size} {size}" role="img" aria-label="section {}" font-family="sans-serif">"#,
        s.kind.name()
    );
    let poly = |c: &crate::section::Contour| {
        let mut d = String::new();
        for (i, p) in c.points.iter().enumerate() {
            let (x, y) = to(*p);
            let _ = write!(d, "{}{x:.1},{y:.1}", if i == 0 { "M" } else { "L" });
        }
        if c.closed {
            d.push('Z');
        }
        d
    };
    for (i, c) in s.contours.iter().enumerate() {
        if Some(i) != s.selected {
            let _ = write!(
                out,
                r##"<path d="{}" fill="none" stroke="#bbb" stroke-width="1"/>"##,
                poly(c)
            );
        }
    }
    let step = s.points.len().div_ceil(MAX_PLOT_POINTS).max(1);
    for p in s.points.iter().step_by(step) {
        let (x, y) = to(p.at);
        let _ = write!(
            out,
            r#"<circle cx="{x:.1}" cy="{y:.1}" r="1.3" fill="{}"/>"#,
            hex(colour(p.deviation_m * 1e3, range_mm))
        );
    }
    let _ = write!(
        out,
        r##"<path d="{}" fill="none" stroke="#123a80" stroke-width="1.6"/>"##,
        poly(contour)
    );
    let bar = 0.010 * scale;
    let _ = write!(
        out,
        r##"<line x1="12" y1="{y}" x2="{}" y2="{y}" stroke="#222" stroke-width="2"/><text x="12" y="{}" font-size="11">10 mm</text></svg>"##,
        12.0 + bar,
        size - 16.0,
        y = size - 8.0
    );
    out
}

/// Standard base64 (RFC 4648, with padding), for inlining pictures as data URIs.
#[must_use]
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let b = [c[0], *c.get(1).unwrap_or(&0), *c.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        s.push(A[(n >> 18) as usize & 63] as char);
        s.push(A[(n >> 12) as usize & 63] as char);
        s.push(if c.len() > 1 {
            A[(n >> 6) as usize & 63] as char
        } else {
            '='
        });
        s.push(if c.len() > 2 {
            A[n as usize & 63] as char
        } else {
            '='
        });
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colour_map_ends_and_middle() {
        assert_eq!(colour(0.0, 3.0), [0, 230, 0]);
        assert_eq!(colour(3.0, 3.0), [255, 0, 0]);
        assert_eq!(colour(10.0, 3.0), [255, 0, 0]);
        assert_eq!(colour(-3.0, 3.0), [0, 0, 255]);
        assert_eq!(colour(f64::NAN, 3.0), NO_DATA);
    }

    #[test]
    fn base64_known_vectors() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foo"), "Zm9v");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
    }
}
