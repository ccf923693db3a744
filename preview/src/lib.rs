//! Pictures of a scan for people who have no 3D viewer at hand: a point cloud and its hand
//! landmarks drawn from three directions side by side in one PNG.
//!
//! The views follow the cloud's own principal axes, so an arm lies along the picture whatever
//! frame it is in: "front" looks along the axis of least spread (for an open hand, through the
//! palm), "back" from the opposite side, "edge" along the middle axis. Each view is orthographic
//! and scaled to fit its tile with a margin. Points are splatted into a depth buffer (nearest
//! wins) and shaded by their normal when the cloud has normals, else by depth; a one-pixel
//! nearest-depth fill closes the gaps between points. Landmarks are drawn on top as discs
//! coloured by digit, since they lie inside the hand where the surface would hide them.

use glam::{DVec3, Vec3};
use limbrig_geometry::RgbImage;

/// Errors from drawing a preview.
#[derive(Debug, thiserror::Error)]
pub enum PreviewError {
    /// Nothing to draw.
    #[error("the cloud has no finite points to draw; check that the capture holds a scan")]
    Empty,
    /// A per-point attribute does not match the points.
    #[error("{what} has {got} entries for {points} points")]
    Attribute {
        /// Which attribute.
        what: &'static str,
        /// Its length.
        got: usize,
        /// Points.
        points: usize,
    },
    /// The tile size is unusable.
    #[error("preview tiles must be 64 to 4096 pixels a side, not {width}x{height}")]
    TileSize {
        /// Width asked for.
        width: u32,
        /// Height asked for.
        height: u32,
    },
    /// Encoding or writing the PNG failed.
    #[error("{path}: {message}")]
    Write {
        /// The file.
        path: std::path::PathBuf,
        /// What failed.
        message: String,
    },
}

/// What to draw.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    /// Points, metres (non-finite ones are skipped).
    pub points: &'a [Vec3],
    /// Colour per point, or `None` for skin grey.
    pub colours: Option<&'a [[u8; 3]]>,
    /// Unit normal per point, or `None` to shade by depth.
    pub normals: Option<&'a [Vec3]>,
    /// Markers drawn on top (landmarks), position and colour.
    pub markers: &'a [(Vec3, [u8; 3])],
}

/// A colour per digit for hand landmark `i` (MediaPipe order): the wrist grey, then thumb,
/// index, middle, ring and pinky in red, orange, green, blue and violet.
#[must_use]
pub fn digit_colour(i: usize) -> [u8; 3] {
    const COLOURS: [[u8; 3]; 6] = [
        [200, 200, 200],
        [230, 60, 60],
        [240, 160, 40],
        [60, 190, 80],
        [60, 130, 230],
        [170, 80, 220],
    ];
    COLOURS[if i == 0 { 0 } else { ((i - 1) / 4 + 1).min(5) }]
}

/// Size of each of the three tiles, pixels.
pub const DEFAULT_TILE: [u32; 2] = [640, 480];

const BACKGROUND: [u8; 3] = [32, 34, 40];
const DEFAULT_POINT: [u8; 3] = [205, 170, 150];
const MARGIN: f64 = 0.06;
const MARKER_RADIUS_PX: i64 = 5;

/// The cloud's principal axes (columns: most, middle, least spread), unit vectors; the axes
/// of the frame when the spread is degenerate.
fn principal_axes(points: &[DVec3], centre: DVec3) -> [DVec3; 3] {
    let mut c = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = *p - centre;
        let v = nalgebra::Vector3::new(d.x, d.y, d.z);
        c += v * v.transpose();
    }
    let eig = c.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let axis = |i: usize| {
        let v = eig.eigenvectors.column(order[i]);
        DVec3::new(v[0], v[1], v[2]).try_normalize()
    };
    match (axis(0), axis(1)) {
        (Some(a), Some(b)) => {
            let n = a.cross(b).normalize_or_zero();
            if n == DVec3::ZERO {
                [DVec3::X, DVec3::Y, DVec3::Z]
            } else {
                [a, n.cross(a), n]
            }
        }
        _ => [DVec3::X, DVec3::Y, DVec3::Z],
    }
}

/// One view: image right, image down and the viewing direction (into the picture).
struct View {
    right: DVec3,
    down: DVec3,
    forward: DVec3,
}

/// Draw `scene` from three directions into one image of three `tile`-sized tiles.
///
/// # Errors
/// [`PreviewError`] for an empty cloud, mismatched attributes or an unusable tile size.
pub fn render(scene: &Scene<'_>, tile: [u32; 2]) -> Result<RgbImage, PreviewError> {
    let [tw, th] = tile;
    if !(64..=4096).contains(&tw) || !(64..=4096).contains(&th) {
        return Err(PreviewError::TileSize {
            width: tw,
            height: th,
        });
    }
    let n = scene.points.len();
    for (what, got) in [
        ("colours", scene.colours.map(<[_]>::len)),
        ("normals", scene.normals.map(<[_]>::len)),
    ] {
        if let Some(got) = got.filter(|&g| g != n) {
            return Err(PreviewError::Attribute {
                what,
                got,
                points: n,
            });
        }
    }
    let finite: Vec<usize> = (0..n).filter(|&i| scene.points[i].is_finite()).collect();
    if finite.is_empty() {
        return Err(PreviewError::Empty);
    }
    let pts: Vec<DVec3> = finite.iter().map(|&i| scene.points[i].as_dvec3()).collect();
    let centre = pts.iter().copied().sum::<DVec3>() / pts.len() as f64;
    let [long, middle, least] = principal_axes(&pts, centre);
    let views = [
        View {
            right: long,
            down: -middle,
            forward: least,
        },
        View {
            right: -long,
            down: -middle,
            forward: -least,
        },
        View {
            right: long,
            down: least,
            forward: middle,
        },
    ];
    let mut image = RgbImage::black(tw * 3, th);
    for px in image.data_mut().chunks_exact_mut(3) {
        px.copy_from_slice(&BACKGROUND);
    }
    for (k, view) in views.iter().enumerate() {
        draw_view(
            scene,
            &finite,
            &pts,
            centre,
            view,
            &mut image,
            k as u32 * tw,
            tile,
        );
    }
    Ok(image)
}

fn draw_view(
    scene: &Scene<'_>,
    finite: &[usize],
    pts: &[DVec3],
    centre: DVec3,
    view: &View,
    image: &mut RgbImage,
    x0: u32,
    [tw, th]: [u32; 2],
) {
    // Fit the cloud's extent in this view into the tile.
    let (mut u0, mut u1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in pts {
        let d = *p - centre;
        let (u, v) = (d.dot(view.right), d.dot(view.down));
        u0 = u0.min(u);
        u1 = u1.max(u);
        v0 = v0.min(v);
        v1 = v1.max(v);
    }
    let usable = 1.0 - 2.0 * MARGIN;
    let scale = (f64::from(tw) * usable / (u1 - u0).max(1e-6))
        .min(f64::from(th) * usable / (v1 - v0).max(1e-6));
    let (cu, cv) = ((u0 + u1) / 2.0, (v0 + v1) / 2.0);
    let to_px = |p: DVec3| {
        let d = p - centre;
        (
            (d.dot(view.right) - cu) * scale + f64::from(tw) / 2.0,
            (d.dot(view.down) - cv) * scale + f64::from(th) / 2.0,
            d.dot(view.forward),
        )
    };
    let (w, h) = (tw as usize, th as usize);
    let mut depth = vec![f64::INFINITY; w * h];
    let mut owner = vec![usize::MAX; w * h];
    let (mut z0, mut z1) = (f64::MAX, f64::MIN);
    for (&i, p) in finite.iter().zip(pts) {
        let (x, y, z) = to_px(*p);
        if x < 0.0 || y < 0.0 || x >= f64::from(tw) || y >= f64::from(th) {
            continue;
        }
        let cell = y as usize * w + x as usize;
        if z < depth[cell] {
            depth[cell] = z;
            owner[cell] = i;
        }
        z0 = z0.min(z);
        z1 = z1.max(z);
    }
    // Close one-pixel gaps: an empty pixel takes the nearest of its 8 neighbours (read from the
    // splatted buffers, so a fill never spreads further).
    let (mut filled_depth, mut filled_owner) = (depth.clone(), owner.clone());
    for y in 0..h {
        for x in 0..w {
            let cell = y * w + x;
            if owner[cell] != usize::MAX {
                continue;
            }
            for ny in y.saturating_sub(1)..(y + 2).min(h) {
                for nx in x.saturating_sub(1)..(x + 2).min(w) {
                    let nc = ny * w + nx;
                    if owner[nc] != usize::MAX && depth[nc] < filled_depth[cell] {
                        filled_depth[cell] = depth[nc];
                        filled_owner[cell] = owner[nc];
                    }
                }
            }
        }
    }
    let (depth, owner) = (filled_depth, filled_owner);
    let light = -view.forward;
    let span = (z1 - z0).max(1e-6);
    for y in 0..h {
        for x in 0..w {
            let i = owner[y * w + x];
            if i == usize::MAX {
                continue;
            }
            let base = scene.colours.map_or(DEFAULT_POINT, |c| c[i]);
            let shade = match scene.normals {
                Some(nrm) => {
                    let lambert = nrm[i].as_dvec3().dot(light).abs();
                    0.3 + 0.7 * lambert
                }
                None => 1.0 - 0.6 * ((depth[y * w + x] - z0) / span),
            };
            let rgb = base.map(|c| (f64::from(c) * shade).round().clamp(0.0, 255.0) as u8);
            image.put(x0 + x as u32, y as u32, rgb);
        }
    }
    for (p, colour) in scene.markers {
        if !p.is_finite() {
            continue;
        }
        let (x, y, _) = to_px(p.as_dvec3());
        let (cx, cy) = (x.round() as i64, y.round() as i64);
        let r = MARKER_RADIUS_PX;
        for dy in -r - 1..=r + 1 {
            for dx in -r - 1..=r + 1 {
                let d2 = dx * dx + dy * dy;
                if d2 > (r + 1) * (r + 1) {
                    continue;
                }
                let (px, py) = (cx + dx, cy + dy);
                if px < 0 || py < 0 || px >= i64::from(tw) || py >= i64::from(th) {
                    continue;
                }
                let rgb = if d2 > r * r { [0, 0, 0] } else { *colour };
                image.put(x0 + px as u32, py as u32, rgb);
            }
        }
    }
}

/// Encode `image` as PNG and write it atomically (temporary file, synced, renamed).
///
/// # Errors
/// [`PreviewError::Write`].
pub fn write_png(path: &std::path::Path, image: &RgbImage) -> Result<(), PreviewError> {
    let fail = |message: String| PreviewError::Write {
        path: path.to_owned(),
        message,
    };
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut bytes),
        image.data(),
        image.width(),
        image.height(),
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| fail(e.to_string()))?;
    limbrig_geometry::fsio::write_atomic(path, &bytes).map_err(|e| fail(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 100 x 40 mm plate in the x-y plane at 1 mm spacing, red, normals +z.
    fn plate() -> (Vec<Vec3>, Vec<[u8; 3]>, Vec<Vec3>) {
        let mut p = Vec::new();
        for i in 0..=100 {
            for j in 0..=40 {
                p.push(Vec3::new(
                    i as f32 * 1e-3 - 0.05,
                    j as f32 * 1e-3 - 0.02,
                    0.0,
                ));
            }
        }
        let n = p.len();
        (p, vec![[200, 0, 0]; n], vec![Vec3::Z; n])
    }

    #[test]
    fn a_plate_fills_the_front_view_and_the_marker_sits_on_top() {
        let (p, c, n) = plate();
        let markers = [(Vec3::new(0.03, 0.0, -0.01), [0, 255, 0])];
        let scene = Scene {
            points: &p,
            colours: Some(&c),
            normals: Some(&n),
            markers: &markers,
        };
        let img = render(&scene, [320, 240]).expect("renders");
        assert_eq!((img.width(), img.height()), (960, 240));
        // Front tile: the plate (long axis x) spans 88 % of the width, 100 mm -> 281.6 px, so
        // 40 mm is 112.6 px tall; lit face-on, so full red.
        let inside = img.get(160 + 60, 120 + 30).expect("pixel");
        assert_eq!(inside, [200, 0, 0]);
        assert_eq!(img.get(5, 5), Some(BACKGROUND));
        assert_eq!(img.get(160, 120 + 70), Some(BACKGROUND));
        // The marker, 30 mm along the plate from its centre: +-84.5 px depending on the sign
        // the eigen solver picks for the axis, drawn over the plate in the front view.
        let left = img.get(160 - 84, 120).expect("pixel");
        let right = img.get(160 + 84, 120).expect("pixel");
        assert!(
            (left == [0, 255, 0]) != (right == [0, 255, 0]),
            "{left:?} {right:?}"
        );
        // The back view mirrors the front one: the marker is on the other side there.
        let back_left = img.get(320 + 160 - 84, 120).expect("pixel");
        assert_eq!(back_left == [0, 255, 0], right == [0, 255, 0]);
        // The edge view sees the plate as a line.
        let edge_centre = img.get(640 + 160, 120).expect("pixel");
        assert_ne!(edge_centre, BACKGROUND);
        assert_eq!(img.get(640 + 160, 120 + 30), Some(BACKGROUND));
    }

    #[test]
    fn depth_shading_without_normals_and_bad_input_errors() {
        // A half cylinder, radius 20 mm, 100 mm long along x: seen through its open side its
        // middle is 20 mm deeper than its edges.
        let mut p = Vec::new();
        for i in 0..=100 {
            for k in 0..=60 {
                let a = std::f32::consts::PI * k as f32 / 60.0;
                p.push(Vec3::new(
                    i as f32 * 1e-3 - 0.05,
                    0.02 * a.cos(),
                    0.02 * a.sin(),
                ));
            }
        }
        let scene = Scene {
            points: &p,
            colours: None,
            normals: None,
            markers: &[],
        };
        let img = render(&scene, [320, 240]).expect("renders");
        // 2.816 px/mm: the 40 mm wide cylinder spans rows 64-176 of the front tile.
        let middle = img.get(160, 120).expect("pixel");
        let edge = img.get(160, 120 + 52).expect("pixel");
        assert_ne!(middle, BACKGROUND);
        assert_ne!(edge, BACKGROUND);
        assert_ne!(
            middle, edge,
            "depth shading differs across a curved surface"
        );
        assert_eq!(img.get(160, 120 + 62), Some(BACKGROUND));
        let nan = [Vec3::NAN];
        let empty = Scene {
            points: &nan,
            colours: None,
            normals: None,
            markers: &[],
        };
        assert!(matches!(
            render(&empty, [320, 240]),
            Err(PreviewError::Empty)
        ));
        let short = Scene {
            colours: Some(&[[0, 0, 0]]),
            ..scene
        };
        assert!(matches!(
            render(&short, [320, 240]),
            Err(PreviewError::Attribute {
                what: "colours",
                ..
            })
        ));
        assert!(matches!(
            render(&scene, [10, 240]),
            Err(PreviewError::TileSize { .. })
        ));
    }

    #[test]
    fn png_round_trips() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut img = RgbImage::black(64, 64);
        img.put(3, 4, [10, 20, 30]);
        let path = dir.path().join("p.png");
        write_png(&path, &img).expect("writes");
        let back = image::open(&path).expect("reads").to_rgb8();
        assert_eq!(back.get_pixel(3, 4).0, [10, 20, 30]);
        assert_eq!(back.dimensions(), (64, 64));
    }
}
