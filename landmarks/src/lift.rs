//! Landmarks to 3D: depth mapped into the colour image through the extrinsics, a robust depth
//! at each landmark, deprojection with the colour intrinsics, the step from the skin to the
//! joint centre, and the transform to the ring frame.

use glam::{DVec2, DVec3};
use limbrig_calibration::Intrinsics;
use limbrig_geometry::{DepthImage, RigidTransform};

use crate::backend::NUM_LANDMARKS;
use crate::landmarker::{Hand2d, Handedness};

/// How far (metres) the joint centre lies behind the skin the camera sees, per landmark:
/// about half the thickness of an adult hand at that point (thumb base ~24 mm, finger MCPs
/// ~20 mm, PIPs ~16 mm, DIPs ~14 mm, tips ~12 mm). The wrist's cross-section is an oval about
/// 55 x 38 mm, and the ring's cameras look at it from round the arm, so a ray through its
/// centre meets the skin 19-27 mm from the joint: on the simulated ring the wrist lifted with
/// half the thickness (17.5 mm) lay 6 mm (back) to 10 mm (palm) in front of the joint centre,
/// and with 25.5 mm within 2 mm along the ray (medians over seeds 1-6). (On `limbrig demo`
/// sessions the same depth lies -15..+8 mm off along the ray by session, deeper on the sports
/// preset's swollen wrist: the host puts the merged wrist on the forearm's centreline.)
pub const JOINT_DEPTH_M: [f32; NUM_LANDMARKS] = [
    0.0255, // 0 wrist (see above)
    0.012, 0.0105, 0.008, 0.006, // thumb CMC, MCP, IP, tip
    0.010, 0.008, 0.007, 0.006, // index MCP, PIP, DIP, tip
    0.010, 0.008, 0.007, 0.006, // middle
    0.010, 0.008, 0.007, 0.006, // ring
    0.009, 0.007, 0.006, 0.0055, // pinky
];

/// The fingertips (thumb, index, middle, ring, pinky): a tip's landmark is the end of the
/// finger, where the skin round it is a cap, not a cylinder.
pub const TIPS: [usize; 5] = [4, 8, 12, 16, 20];

/// Thumb metacarpal over thumb proximal phalanx length, from typical adult bone lengths
/// (first metacarpal ~46 mm, proximal phalanx ~32 mm, joint centre to joint centre).
pub const THUMB_METACARPAL_OVER_PROXIMAL: f64 = 46.0 / 32.0;

/// How far (metres) MediaPipe's MCP landmarks (thumb, index, middle, ring, pinky) lie distal of
/// the MCP joint centres along the metacarpal, by the side of the hand the camera sees: the
/// palm, edge on, the back (the facing cosine of [`back_facing_camera`] at -0.6, 0 and +0.6,
/// linear between, constant beyond; see [`by_facing`]). The network marks where the finger
/// leaves the palm in the image: from the back that is the knuckle, near the joint; from the palm
/// the base crease, farther; edge on, the web between the fingers, farthest; and farther for the
/// border digits (index, pinky). Calibrated on the simulated ring (healthy preset, both arms,
/// all sizes: sim_ring's seeds 1-6, 21 sessions; see the crate README): the network's pixel lay
/// distal of the true joint's projection along the metacarpal by (median, mm at the joint)
/// 6.3-9.8 from the palm (facing cosine below -0.6), 10-13 edge on (|c| < 0.3) and 3.4-6.4 from
/// the back (above 0.6); the values were then adjusted per digit until the fused MCPs' mean
/// error along the finger there was within 1 mm, and the edge-on values (and the thumb's and
/// pinky's palm values) raised by 3 and 1.5-3 mm after `limbrig demo` sessions (seeds 71-82),
/// whose fused MCPs come more often from edge-on views, stayed 2 mm distal. On unseen demo seeds
/// 91-98 the MCPs' mean error along the finger is +1.1 mm (thumb +2.6, index +2.1).
pub const MCP_DISTAL_M: [[f64; 3]; 5] = [
    [0.012, 0.013, 0.004], // thumb (along the first metacarpal, after the CMC's move)
    [0.0115, 0.016, 0.005], // index
    [0.008, 0.012, 0.0033], // middle
    [0.0083, 0.014, 0.005], // ring
    [0.012, 0.015, 0.0055], // pinky
];

/// How deep (metres, across the metacarpal) the finger MCP joint centres lie behind the skin the
/// camera sees, from the palm, edge on and from the back (interpolated as [`MCP_DISTAL_M`]):
/// replaces [`JOINT_DEPTH_M`] at the four finger MCPs. From the back the ray meets the knuckle
/// (the metacarpal head's bump), from the palm the palmar pad, thicker. Measured as
/// [`MCP_DISTAL_M`] where the 2D position was within 6 mm of the joint: 12.3 mm from the back
/// (quartiles 11.3-13.6), 19 mm from the palm (15-28), 24-27 edge on.
pub const MCP_JOINT_DEPTH_M: [f64; 3] = [0.019, 0.019, 0.0123];

/// How far (metres) MediaPipe's wrist landmark lies distal of the wrist joint centre along the
/// hand's axis (wrist towards the middle MCP), seen from the palm and from the back of the
/// hand. The network marks the wrist at the heel of the hand in the image, where the palm
/// meets the forearm, not at the radiocarpal joint. Measured on the simulated ring against
/// the true joint centres (healthy and stroke presets, seeds 1-6, per camera): medians along
/// the axis 19.1 mm from the palm and 17.2 mm from the back, quartiles 14-22 mm. On
/// `limbrig demo` sessions (issue 14 round 4: seeds 71-82 and 101-108, per camera against the
/// truth in the ring frame) the back views' wrists lay a median +6 mm distal along the forearm
/// (palm views +0.1..+1.3); a 23 mm back step (20 from the palm) brought those to +1 mm but
/// moved sim_ring's back views 6 mm proximal, where they stopped agreeing with its palm views
/// (a session lost its only wrist) and a camera's skeleton that had failed the anatomy checks
/// passed them with a thumb tip 15.6 mm off; 20 mm from the back still lost that wrist. The
/// two beds disagree (the demo's ring sees the wrist more obliquely along the arm), so the
/// steps stay at the sim_ring values; the host checks the merged wrist
/// (`limbrig_register::keypoints::check_wrist`).
pub const WRIST_DISTAL_M: [f64; 2] = [0.019, 0.017];

/// Off by default (0): with it at 0.3, a camera that sees the hand edge on (the network's facing
/// cosine, [`back_facing_camera`], within this of zero) gives no wrist to fusion (its wrist keeps
/// score 0, so the camera's own bone checks still have it; dropped outright, a thumb tip 13 mm
/// off passed them on sim_ring). Edge on (true facing |c| < 0.3) the network's wrist lay a median
/// 18.6 mm distal of the joint (quartiles +7..+31 mm) and 10 mm off across the forearm on the
/// demo sessions above (28 views), against 0-6 mm along and 4-5 across from the palm or the
/// back; but the network's facing is not the true one, and on the demo seeds 101-108 the
/// setting lost two merged wrists (0.7 and 5.9 mm off with the host's check; one fit then
/// failed its self-intersection check) and helped none; on sim_ring it found one more (7 of 18).
pub const WRIST_MIN_FACING: f64 = 0.0;

/// The finger-base landmarks [`MCP_DISTAL_M`] moves: thumb MCP, index, middle, ring, pinky MCP.
pub const MCPS: [usize; 5] = [2, 5, 9, 13, 17];

/// Errors from lifting one camera's landmarks.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LiftError {
    /// The depth image does not have the size its intrinsics say.
    #[error(
        "depth image is {got_w}x{got_h} but the depth intrinsics are for {want_w}x{want_h}; \
         pass the intrinsics of the stream the image came from"
    )]
    DepthSize {
        /// Image width.
        got_w: u32,
        /// Image height.
        got_h: u32,
        /// Intrinsics width.
        want_w: u32,
        /// Intrinsics height.
        want_h: u32,
    },
    /// The landmarks were found in an image of another size than the colour intrinsics.
    #[error(
        "landmarks come from a {got_w}x{got_h} colour image but the colour intrinsics are for \
         {want_w}x{want_h}"
    )]
    ColourSize {
        /// Image width.
        got_w: u32,
        /// Image height.
        got_h: u32,
        /// Intrinsics width.
        want_w: u32,
        /// Intrinsics height.
        want_h: u32,
    },
}

/// One camera's geometry: both streams' intrinsics and where they sit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraGeometry {
    /// Depth stream intrinsics.
    pub depth: Intrinsics,
    /// Colour stream intrinsics.
    pub colour: Intrinsics,
    /// Colour camera frame -> depth camera frame (RealSense's colour-to-depth extrinsics).
    pub depth_from_colour: RigidTransform,
    /// Depth camera frame -> ring frame (the ring calibration).
    pub ring_from_depth: RigidTransform,
}

/// Lift settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LiftConfig {
    /// Radius of the depth window around each landmark, millimetres of hand (converted to
    /// pixels from the hand's size in the image, assuming a ~90 mm wrist-to-middle-MCP span).
    pub window_radius_mm: f64,
    /// Smallest window radius, colour pixels.
    pub min_window_px: f64,
    /// Depths within this far (metres) of the nearest well-supported depth form the near
    /// cluster (the finger); farther ones are background.
    pub cluster_m: f64,
    /// Smallest number of depth samples in the near cluster for a landmark to count.
    pub min_samples: usize,
    /// Depth range accepted, metres.
    pub depth_range_m: [f64; 2],
    /// Skin-to-joint depth per landmark, metres ([`JOINT_DEPTH_M`]).
    pub joint_depth_m: [f32; NUM_LANDMARKS],
    /// The landmark's own pixel must have depth on the hand: a sample within this many colour
    /// pixels of it must belong to the near cluster, else the landmark sits off the hand
    /// (background, a depth edge, a hole) and is dropped.
    pub on_hand_px: f64,
    /// Smallest angle between the view ray and the bone at a joint, degrees: the skin-to-joint
    /// step along the ray is `r / sin(angle)` (a cylinder of radius `r` seen at that angle);
    /// a ray closer to the bone than this grazes it and the landmark is dropped.
    pub min_ray_bone_deg: f64,
    /// MediaPipe's landmark 1 lies about halfway along the thumb metacarpal, not at the
    /// trapeziometacarpal joint: move it proximally along the metacarpal to the joint, using
    /// [`THUMB_METACARPAL_OVER_PROXIMAL`] and the network's own 3D thumb.
    pub anatomical_thumb_cmc: bool,
    /// Move each digit's MCP landmark (thumb to pinky) proximally along its metacarpal by this
    /// much (metres) when the camera sees the palm, the hand edge on, or its back, to the joint
    /// centre ([`MCP_DISTAL_M`]; interpolated in the facing cosine); zeros turn it off.
    pub mcp_distal_m: [[f64; 3]; 5],
    /// Skin-to-joint depth at the four finger MCPs from the palm, edge on, the back
    /// ([`MCP_JOINT_DEPTH_M`]), in place of `joint_depth_m` there.
    pub mcp_joint_depth_m: [f64; 3],
    /// Move the wrist landmark proximally along the hand's axis by this much (metres) when the
    /// camera sees the palm (first) or the back of the hand (second), to the wrist joint centre
    /// ([`WRIST_DISTAL_M`]); zeros turn it off.
    pub wrist_distal_m: [f64; 2],
    /// Give the wrist no weight (score 0: kept for the anatomy checks, never fused) when the
    /// network's facing cosine is within this of zero (edge on, or a degenerate 3D hand),
    /// [`WRIST_MIN_FACING`]; 0 keeps every view's wrist.
    pub wrist_min_facing: f64,
}

impl Default for LiftConfig {
    fn default() -> Self {
        Self {
            window_radius_mm: 3.0,
            min_window_px: 2.0,
            cluster_m: 0.012,
            min_samples: 3,
            depth_range_m: [0.1, 3.0],
            joint_depth_m: JOINT_DEPTH_M,
            on_hand_px: 1.5,
            min_ray_bone_deg: 25.0,
            anatomical_thumb_cmc: true,
            mcp_distal_m: MCP_DISTAL_M,
            mcp_joint_depth_m: MCP_JOINT_DEPTH_M,
            wrist_distal_m: WRIST_DISTAL_M,
            wrist_min_facing: WRIST_MIN_FACING,
        }
    }
}

/// One landmark in 3D.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Landmark3d {
    /// Joint centre in the ring frame, metres; NaN when there was no usable depth.
    pub position: [f32; 3],
    /// Confidence 0..1 (hand presence x depth support); 0 when NaN, and 0 for a landmark kept
    /// only as part of the camera's skeleton (an edge-on view's wrist, [`WRIST_MIN_FACING`]):
    /// fusion checks bones with it but never averages it in.
    pub score: f32,
}

impl Landmark3d {
    /// A landmark that was not found.
    pub const MISSING: Self = Self {
        position: [f32::NAN; 3],
        score: 0.0,
    };

    /// Whether the position is known.
    #[must_use]
    pub fn is_found(&self) -> bool {
        self.position.iter().all(|v| v.is_finite())
    }
}

/// One camera's hand in 3D (ring frame).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Hand3d {
    /// The 21 landmarks in MediaPipe order; never dropped, NaN where not found.
    pub landmarks: [Landmark3d; NUM_LANDMARKS],
}

impl Hand3d {
    /// A hand with no landmark found (a camera that saw no hand).
    #[must_use]
    pub fn missing() -> Self {
        Self {
            landmarks: [Landmark3d::MISSING; NUM_LANDMARKS],
        }
    }

    /// How many landmarks have a position.
    #[must_use]
    pub fn found(&self) -> usize {
        self.landmarks.iter().filter(|l| l.is_found()).count()
    }
}

/// Depth resampled into a window of the colour image: nearest depth (colour-frame z) per
/// colour pixel, 0 where none.
struct AlignedDepth {
    x0: i64,
    y0: i64,
    width: usize,
    height: usize,
    z: Vec<f32>,
}

impl AlignedDepth {
    fn get(&self, x: i64, y: i64) -> Option<f32> {
        let (dx, dy) = (x - self.x0, y - self.y0);
        if dx < 0 || dy < 0 || dx >= self.width as i64 || dy >= self.height as i64 {
            return None;
        }
        let v = self.z[dy as usize * self.width + dx as usize];
        (v > 0.0).then_some(v)
    }
}

/// Map the depth pixels that can land in colour window `[x0, x1) x [y0, y1)` into it.
fn align_window(
    depth: &DepthImage,
    geometry: &CameraGeometry,
    window: [i64; 4],
    range: [f64; 2],
) -> AlignedDepth {
    let [x0, y0, x1, y1] = window;
    let (width, height) = ((x1 - x0).max(0) as usize, (y1 - y0).max(0) as usize);
    let mut out = AlignedDepth {
        x0,
        y0,
        width,
        height,
        z: vec![0.0; width * height],
    };
    if width == 0 || height == 0 {
        return out;
    }
    let colour_from_depth = geometry.depth_from_colour.inverse();
    // The depth pixels that can reach the window lie inside the projection of the window's
    // frustum between the nearest and farthest accepted depths (a convex body: its projection
    // is the hull of its 8 projected corners).
    let (mut du0, mut dv0, mut du1, mut dv1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for &(cx, cy) in &[(x0, y0), (x1, y0), (x0, y1), (x1, y1)] {
        for z in range {
            let p = geometry
                .colour
                .deproject(DVec2::new(cx as f64, cy as f64), z);
            if let Some(q) = geometry
                .depth
                .project(geometry.depth_from_colour.transform_point(p))
            {
                du0 = du0.min(q.x);
                dv0 = dv0.min(q.y);
                du1 = du1.max(q.x);
                dv1 = dv1.max(q.y);
            }
        }
    }
    if du0 > du1 {
        return out;
    }
    let (dw, dh) = (i64::from(depth.width()), i64::from(depth.height()));
    let u0 = (du0.floor() as i64 - 2).clamp(0, dw);
    let u1 = (du1.ceil() as i64 + 3).clamp(0, dw);
    let v0 = (dv0.floor() as i64 - 2).clamp(0, dh);
    let v1 = (dv1.ceil() as i64 + 3).clamp(0, dh);
    // A depth pixel covers about this many colour pixels across: splat that footprint so the
    // aligned image has no holes where the depth has none.
    let ratio = (geometry.colour.fx / geometry.depth.fx).max(1.0);
    let foot = ratio.ceil() as i64;
    let units = f64::from(depth.depth_units());
    let data = depth.data();
    for v in v0..v1 {
        for u in u0..u1 {
            let raw = data[v as usize * dw as usize + u as usize];
            if raw == 0 {
                continue;
            }
            let z = f64::from(raw) * units;
            if z < range[0] || z > range[1] {
                continue;
            }
            let p = geometry.depth.deproject(DVec2::new(u as f64, v as f64), z);
            let pc = colour_from_depth.transform_point(p);
            let Some(px) = geometry.colour.project(pc) else {
                continue;
            };
            let zc = pc.z as f32;
            let bx = (px.x - (foot as f64 - 1.0) / 2.0).round() as i64;
            let by = (px.y - (foot as f64 - 1.0) / 2.0).round() as i64;
            for y in by..by + foot {
                let dy = y - y0;
                if dy < 0 || dy >= height as i64 {
                    continue;
                }
                for x in bx..bx + foot {
                    let dx = x - x0;
                    if dx < 0 || dx >= width as i64 {
                        continue;
                    }
                    let cell = &mut out.z[dy as usize * width + dx as usize];
                    if *cell == 0.0 || zc < *cell {
                        *cell = zc;
                    }
                }
            }
        }
    }
    out
}

/// The median depth of the near cluster of `samples` (sorted in place), and the cluster size.
fn near_cluster_depth(
    samples: &mut [f32],
    cluster: f32,
    min_samples: usize,
) -> Option<(f32, usize)> {
    if samples.len() < min_samples {
        return None;
    }
    samples.sort_by(f32::total_cmp);
    let need = min_samples.max(samples.len() / 4);
    // The nearest start whose cluster window holds enough samples: isolated near outliers
    // (flying pixels) cannot start a cluster, and background beyond the window is ignored.
    let mut end = 0;
    for start in 0..samples.len() {
        end = end.max(start);
        while end < samples.len() && samples[end] <= samples[start] + cluster {
            end += 1;
        }
        if end - start >= need {
            let c = &samples[start..end];
            return Some((c[c.len() / 2], c.len()));
        }
    }
    None
}

/// Lift one camera's 2D landmarks into the ring frame with the default [`LiftConfig`].
///
/// # Errors
/// [`LiftError`] when the images do not match the intrinsics.
pub fn lift(
    hand: &Hand2d,
    depth: &DepthImage,
    geometry: &CameraGeometry,
) -> Result<Hand3d, LiftError> {
    lift_with(hand, depth, geometry, &LiftConfig::default())
}

/// Lift one camera's 2D landmarks into the ring frame.
///
/// # Errors
/// [`LiftError`] when the images do not match the intrinsics.
pub fn lift_with(
    hand: &Hand2d,
    depth: &DepthImage,
    geometry: &CameraGeometry,
    config: &LiftConfig,
) -> Result<Hand3d, LiftError> {
    if depth.width() != geometry.depth.width || depth.height() != geometry.depth.height {
        return Err(LiftError::DepthSize {
            got_w: depth.width(),
            got_h: depth.height(),
            want_w: geometry.depth.width,
            want_h: geometry.depth.height,
        });
    }
    let [cw, ch] = hand.image_size;
    if cw != geometry.colour.width || ch != geometry.colour.height {
        return Err(LiftError::ColourSize {
            got_w: cw,
            got_h: ch,
            want_w: geometry.colour.width,
            want_h: geometry.colour.height,
        });
    }
    let mut px = pixels(hand);
    let mut world = hand.world;
    let facing = back_facing_camera(hand, &geometry.colour);
    let drop_wrist = !keeps_wrist(facing, config.wrist_min_facing);
    if config.anatomical_thumb_cmc {
        anatomical_thumb_cmc(&mut px, &mut world);
    }
    // Which side of the hand faces the camera picks the palm or the back offsets (the MCPs'
    // change gradually through edge on; a degenerate 3D hand counts as edge on).
    let palm_side = facing.is_some_and(|c| c < 0.0);
    let by_side = |pair: [f64; 2]| if palm_side { pair[0] } else { pair[1] };
    let c = facing.unwrap_or(0.0);
    // Both steps below take their directions from the network's pixels, so neither moves the
    // other's base (the MCPs step toward the network's wrist, the wrist away from the network's
    // middle MCP).
    let network = px.clone();
    if config.wrist_distal_m != [0.0, 0.0] {
        wrist_to_joint_centre(&mut px, &network, &world, by_side(config.wrist_distal_m));
    }
    let shifts = config.mcp_distal_m.map(|d| by_facing(d, c));
    if shifts.iter().any(|&s| s != 0.0) {
        mcps_to_joint_centres(&mut px, &network, &world, shifts);
    }
    let mcp_depth = by_facing(config.mcp_joint_depth_m, c);
    // Hand scale in the image: the network's wrist to the middle MCP at its joint centre, ~90 mm
    // on an adult hand (the window radius was tuned with this span).
    let span_px = (px[9] - network[0]).length().max(1.0);
    let radius = (span_px / 90.0 * config.window_radius_mm).max(config.min_window_px);
    let r = radius.ceil() as i64;
    let (mut bx0, mut by0, mut bx1, mut by1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for p in &px {
        if p.is_finite() {
            bx0 = bx0.min(p.x.floor() as i64 - r);
            by0 = by0.min(p.y.floor() as i64 - r);
            bx1 = bx1.max(p.x.ceil() as i64 + r + 1);
            by1 = by1.max(p.y.ceil() as i64 + r + 1);
        }
    }
    let mut out = Hand3d::missing();
    if bx0 >= bx1 {
        return Ok(out);
    }
    let window = [
        bx0.max(0),
        by0.max(0),
        bx1.min(i64::from(cw)),
        by1.min(i64::from(ch)),
    ];
    let aligned = align_window(depth, geometry, window, config.depth_range_m);
    let ring_from_colour = geometry.ring_from_depth * geometry.depth_from_colour;
    let world: Vec<DVec3> = world
        .iter()
        .map(|w| DVec3::from_array(w.map(f64::from)))
        .collect();
    let mut samples = Vec::new();
    let r2 = radius * radius;
    let on_hand2 = config.on_hand_px * config.on_hand_px;
    // Joint centres in the colour camera frame, with their depth support.
    let mut joints: [Option<(DVec3, f32)>; NUM_LANDMARKS] = [None; NUM_LANDMARKS];
    for (i, p) in px.iter().enumerate() {
        if !p.is_finite() {
            continue;
        }
        samples.clear();
        let mut centre = Vec::new();
        let (cx, cy) = (p.x.round() as i64, p.y.round() as i64);
        for y in cy - r..=cy + r {
            for x in cx - r..=cx + r {
                let d2 = (DVec2::new(x as f64, y as f64) - *p).length_squared();
                if d2 <= r2 {
                    if let Some(z) = aligned.get(x, y) {
                        samples.push(z);
                        if d2 <= on_hand2 {
                            centre.push(z);
                        }
                    }
                }
            }
        }
        let total = samples.len();
        let Some((z, support)) =
            near_cluster_depth(&mut samples, config.cluster_m as f32, config.min_samples)
        else {
            continue;
        };
        // Off the hand: the landmark's own pixel sees background or a farther surface.
        let half = config.cluster_m as f32 * 0.5;
        if !centre.iter().any(|&c| (c - z).abs() <= half) {
            continue;
        }
        let skin = geometry.colour.deproject(*p, f64::from(z));
        let ray = skin.normalize_or_zero();
        let step = if MCPS[1..].contains(&i) {
            mcp_depth
        } else {
            f64::from(config.joint_depth_m[i])
        };
        let step = if TIPS.contains(&i) {
            step
        } else {
            let sin = ray.cross(bone_axis(&world, i)).length();
            if sin < config.min_ray_bone_deg.to_radians().sin() {
                continue;
            }
            step / sin
        };
        let support_fraction = support as f32 / total.max(1) as f32;
        joints[i] = Some((
            skin + ray * step,
            hand.presence * (0.5 + 0.5 * support_fraction),
        ));
    }
    for (i, j) in joints.iter().enumerate() {
        if let Some((joint, score)) = j {
            let ring = ring_from_colour.transform_point(*joint);
            out.landmarks[i] = Landmark3d {
                position: [ring.x as f32, ring.y as f32, ring.z as f32],
                // Edge on, the wrist stays in the camera's skeleton (fusion checks each
                // camera's bones against anatomy with it) but with no weight: never fused.
                score: if i == 0 && drop_wrist { 0.0 } else { *score },
            };
        }
    }
    Ok(out)
}

/// The bone direction at landmark `i` in the network's 3D hand (camera axes): the forearm's
/// continuation (wrist -> middle MCP) at the wrist, the metacarpal at a CMC/MCP, the bisector of
/// the two phalanges at a finger joint.
fn bone_axis(world: &[DVec3], i: usize) -> DVec3 {
    let dir = |a: usize, b: usize| (world[b] - world[a]).normalize_or_zero();
    let axis = match i {
        0 => dir(0, 9),
        1 => dir(1, 2),
        5 | 9 | 13 | 17 => dir(0, i),
        _ => dir(i - 1, i) + dir(i, i + 1),
    };
    axis.normalize_or_zero()
}

/// Which side of the hand faces the camera, from the network's own 3D hand: the cosine between
/// the back of the hand's normal and the direction to the camera (positive: the camera sees
/// the back of the hand, negative: the palm; near zero: edge on). `None` for a degenerate hand.
/// MediaPipe's handedness label assumes a mirrored image, so on the ring's unmirrored images
/// "Left" is the patient's right hand.
#[must_use]
pub fn back_facing_camera(hand: &Hand2d, colour: &Intrinsics) -> Option<f64> {
    let w = |k: usize| DVec3::from_array(hand.world[k].map(f64::from));
    let l = &hand.landmarks[9];
    // x distal, y radial: x cross y points out of the back of a right hand.
    let mut back = (w(9) - w(0)).cross(w(5) - w(17));
    if hand.handedness == Handedness::Right {
        back = -back;
    }
    let to_camera = -colour
        .deproject(DVec2::new(f64::from(l.x), f64::from(l.y)), 1.0)
        .normalize_or_zero();
    let back = back.try_normalize()?;
    let c = back.dot(to_camera);
    c.is_finite().then_some(c)
}

/// Whether a view with facing cosine `facing` ([`back_facing_camera`]) gives a wrist: not edge
/// on (|cosine| below `min_facing`) and not from a degenerate 3D hand; `min_facing` 0 keeps all.
#[must_use]
pub fn keeps_wrist(facing: Option<f64>, min_facing: f64) -> bool {
    min_facing <= 0.0 || facing.is_some_and(|c| c.abs() >= min_facing)
}

/// A value given from the palm, edge on and from the back (facing cosine -0.6, 0, +0.6), at
/// facing cosine `c`: linear between, constant beyond.
#[must_use]
pub fn by_facing([palm, edge, back]: [f64; 3], c: f64) -> f64 {
    let t = (c / 0.6).clamp(-1.0, 1.0);
    if t < 0.0 {
        edge + (palm - edge) * -t
    } else {
        edge + (back - edge) * t
    }
}

/// Move each digit's MCP ([`MCPS`], thumb to pinky) `shifts[digit]` metres proximally along its
/// metacarpal (toward the wrist; the thumb's toward its CMC), in the image: the pixel moves
/// along the image of the metacarpal by the shift over the metacarpal's length in the network's
/// 3D hand, so a metacarpal seen end on barely moves.
fn mcps_to_joint_centres(
    px: &mut [DVec2],
    network: &[DVec2],
    world: &[[f32; 3]; NUM_LANDMARKS],
    shifts: [f64; 5],
) {
    for (&i, shift) in MCPS.iter().zip(shifts) {
        let base = if i == 2 { 1 } else { 0 };
        step_along(px, network, world, i, [i, base], shift, 0.01, 0.5);
    }
}

/// Move landmark `i` by `shift` metres along the image of the network's line `from -> to`:
/// the pixel step is `shift` over that line's length in the network's 3D hand (so a line
/// seen end on barely moves), at most `max_fraction` of the line. Nothing moves when the 3D
/// line is shorter than `min_length_m` or either end has no pixel.
fn step_along(
    px: &mut [DVec2],
    network: &[DVec2],
    world: &[[f32; 3]; NUM_LANDMARKS],
    i: usize,
    [from, to]: [usize; 2],
    shift: f64,
    min_length_m: f64,
    max_fraction: f64,
) {
    let w = |k: usize| DVec3::from_array(world[k].map(f64::from));
    let length = (w(to) - w(from)).length();
    if !(length > min_length_m && network[from].is_finite() && network[to].is_finite()) {
        return;
    }
    px[i] = network[i] + (network[to] - network[from]) * (shift / length).min(max_fraction);
}

/// The landmarks' image positions, colour pixels.
fn pixels(hand: &Hand2d) -> Vec<DVec2> {
    hand.landmarks
        .iter()
        .map(|l| DVec2::new(f64::from(l.x), f64::from(l.y)))
        .collect()
}

/// Move the wrist landmark proximally by `shift` metres along the image of the hand's axis
/// (middle MCP -> wrist), converted to pixels with the network's own 3D wrist-to-middle-MCP
/// length; at most a third of that span.
fn wrist_to_joint_centre(
    px: &mut [DVec2],
    network: &[DVec2],
    world: &[[f32; 3]; NUM_LANDMARKS],
    shift: f64,
) {
    step_along(px, network, world, 0, [9, 0], shift, 0.02, 1.0 / 3.0);
}

/// Move MediaPipe's thumb "CMC" (about halfway along the first metacarpal) proximally along
/// the metacarpal to the trapeziometacarpal joint: the metacarpal is
/// [`THUMB_METACARPAL_OVER_PROXIMAL`] times the proximal phalanx, measured in the network's own
/// 3D thumb; the same factor moves the pixel along the image of the same line.
fn anatomical_thumb_cmc(px: &mut [DVec2], world: &mut [[f32; 3]; NUM_LANDMARKS]) {
    let w = |k: usize| DVec3::from_array(world[k].map(f64::from));
    let proximal = (w(3) - w(2)).length();
    let shown = (w(1) - w(2)).length();
    if !(proximal > 1e-4 && shown > 1e-4) {
        return;
    }
    // A thumb the network draws with a metacarpal already longer than anatomy, or a degenerate
    // one, is left alone.
    let k = THUMB_METACARPAL_OVER_PROXIMAL * proximal / shown;
    if !(1.0..=3.0).contains(&k) {
        return;
    }
    px[1] = px[2] + (px[1] - px[2]) * k;
    let moved = w(2) + (w(1) - w(2)) * k;
    world[1] = [moved.x as f32, moved.y as f32, moved.z as f32];
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_cluster_ignores_background_and_lone_flying_pixels() {
        // 2 flying pixels in front, 6 finger samples, 10 background.
        let mut s = vec![0.20, 0.22, 0.301, 0.300, 0.302, 0.299, 0.303, 0.300];
        s.extend(std::iter::repeat_n(0.55, 10));
        let (z, n) = near_cluster_depth(&mut s, 0.012, 3).unwrap();
        assert!((z - 0.301).abs() < 0.0015, "{z}");
        assert_eq!(n, 6);
        assert!(near_cluster_depth(&mut [0.3, 0.31], 0.012, 3).is_none());
    }

    /// A right hand seen from the back, fingers up the image, thumb to the left, as MediaPipe
    /// labels it on an unmirrored image ("Left").
    fn back_of_right_hand() -> Hand2d {
        use crate::landmarker::Landmark2d;
        let mut world = [[0.0f32; 3]; NUM_LANDMARKS];
        world[5] = [-0.02, -0.085, 0.0];
        world[9] = [0.0, -0.09, 0.0];
        world[13] = [0.015, -0.087, 0.0];
        world[17] = [0.03, -0.075, 0.0];
        world[1] = [-0.03, -0.02, 0.0];
        world[2] = [-0.05, -0.05, 0.0];
        // 2000 px per metre, wrist at the image centre.
        let landmarks = world.map(|w| Landmark2d {
            x: 959.5 + w[0] * 2000.0,
            y: 539.5 + w[1] * 2000.0,
            z: 0.0,
        });
        Hand2d {
            landmarks,
            presence: 0.9,
            palm_score: 0.9,
            handedness: Handedness::Left,
            handedness_score: 0.95,
            roi: crate::crop::RotatedRect {
                cx: 960.0,
                cy: 500.0,
                width: 400.0,
                height: 400.0,
                rotation: 0.0,
            },
            world,
            image_size: [1920, 1080],
        }
    }

    #[test]
    fn the_side_facing_the_camera_follows_the_palm_and_the_handedness() {
        let colour = Intrinsics::pinhole(1920, 1080, 1380.0, 1380.0);
        let mut hand = back_of_right_hand();
        let c = back_facing_camera(&hand, &colour).unwrap();
        assert!(c > 0.9, "{c}");
        // The same pixels and 3D labelled as the other hand: a left hand showing its palm.
        hand.handedness = Handedness::Right;
        assert!(back_facing_camera(&hand, &colour).unwrap() < -0.9);
        // Mirrored in depth (the palm toward the camera) flips it back.
        for w in &mut hand.world {
            w[2] = -w[2];
        }
        hand.world[9][2] = 0.01;
        assert!(back_facing_camera(&hand, &colour).unwrap() < -0.0);
        hand.world = [[0.0; 3]; NUM_LANDMARKS];
        assert!(back_facing_camera(&hand, &colour).is_none());
    }

    #[test]
    fn mcps_move_toward_their_metacarpal_base_by_the_shift() {
        let hand = back_of_right_hand();
        let mut px = pixels(&hand);
        let before = px.clone();
        mcps_to_joint_centres(&mut px, &before, &hand.world, [0.007; 5]);
        // 2000 px/m: 7 mm is 14 px toward the wrist (the thumb's: toward its CMC).
        for (i, base) in [(5, 0), (9, 0), (13, 0), (17, 0), (2, 1)] {
            let moved = px[i] - before[i];
            let toward = (before[base] - before[i]).normalize();
            assert!((moved.length() - 14.0).abs() < 0.05, "{i}: {moved}");
            assert!(moved.normalize().dot(toward) > 0.9999, "{i}");
        }
        for i in [0, 1, 3, 4, 6, 8, 20] {
            assert_eq!(px[i], before[i]);
        }
    }

    #[test]
    fn the_wrist_and_mcp_steps_do_not_move_each_others_base() {
        let hand = back_of_right_hand();
        let network = pixels(&hand);
        let mut px = network.clone();
        wrist_to_joint_centre(&mut px, &network, &hand.world, 0.018);
        mcps_to_joint_centres(&mut px, &network, &hand.world, [0.007; 5]);
        // Each step moves by its own shift along the network's own lines: the middle MCP 7 mm
        // (14 px at 2000 px/m) toward the network's wrist, not toward the moved one.
        let moved = px[9] - network[9];
        assert!((moved.length() - 14.0).abs() < 0.05, "{moved}");
        let toward = (network[0] - network[9]).normalize();
        assert!(moved.normalize().dot(toward) > 0.9999);
        assert!(((px[0] - network[0]).length() - 36.0).abs() < 0.05);
        // Either order gives the same pixels.
        let mut other = network.clone();
        mcps_to_joint_centres(&mut other, &network, &hand.world, [0.007; 5]);
        wrist_to_joint_centre(&mut other, &network, &hand.world, 0.018);
        assert_eq!(px, other);
    }

    #[test]
    fn the_wrist_moves_away_from_the_middle_mcp_by_the_shift() {
        let hand = back_of_right_hand();
        let mut px = pixels(&hand);
        let before = px.clone();
        wrist_to_joint_centre(&mut px, &before, &hand.world, 0.018);
        // 2000 px/m: 18 mm is 36 px, straight away from the middle MCP (at -y).
        let moved = px[0] - before[0];
        assert!((moved - DVec2::new(0.0, 36.0)).length() < 0.05, "{moved}");
        assert!(px[1..].iter().zip(&before[1..]).all(|(a, b)| a == b));
        // Never more than a third of the hand's span, and nothing without a 3D hand.
        let mut far = before.clone();
        wrist_to_joint_centre(&mut far, &before, &hand.world, 0.5);
        assert!(((far[0] - before[0]).length() - 60.0).abs() < 0.05);
        let mut flat = before.clone();
        wrist_to_joint_centre(&mut flat, &before, &[[0.0; 3]; NUM_LANDMARKS], 0.018);
        assert_eq!(flat, before);
    }

    /// With the edge-on rule on (0.3): the back of the hand seen face on keeps its wrist; the
    /// same hand turned edge on to the camera (its back's normal square to the view) loses it,
    /// as does a degenerate 3D hand; off (the default, 0) every view keeps it.
    #[test]
    fn an_edge_on_view_gives_no_wrist() {
        let colour = Intrinsics::pinhole(1920, 1080, 1380.0, 1380.0);
        let mut hand = back_of_right_hand();
        assert!(keeps_wrist(back_facing_camera(&hand, &colour), 0.3));
        // Turn the 3D hand 80 degrees about its own long axis (image y): edge on.
        let (s, c) = 80f32.to_radians().sin_cos();
        for w in &mut hand.world {
            *w = [w[0] * c + w[2] * s, w[1], -w[0] * s + w[2] * c];
        }
        let f = back_facing_camera(&hand, &colour).expect("a hand");
        assert!(f.abs() < 0.3, "{f}");
        assert!(!keeps_wrist(Some(f), 0.3));
        assert!(keeps_wrist(Some(f), 0.0));
        assert!(!keeps_wrist(None, 0.3));
        assert!(keeps_wrist(None, WRIST_MIN_FACING));
    }

    #[test]
    fn by_facing_runs_from_the_palm_through_edge_on_to_the_back() {
        let v = [8.0, 11.0, 4.0];
        assert_eq!(by_facing(v, -1.0), 8.0);
        assert_eq!(by_facing(v, -0.6), 8.0);
        assert!((by_facing(v, -0.3) - 9.5).abs() < 1e-12);
        assert_eq!(by_facing(v, 0.0), 11.0);
        assert!((by_facing(v, 0.3) - 7.5).abs() < 1e-12);
        assert_eq!(by_facing(v, 0.9), 4.0);
    }

    #[test]
    fn each_digit_mcp_moves_by_its_own_shift() {
        let hand = back_of_right_hand();
        let network = pixels(&hand);
        let mut px = network.clone();
        mcps_to_joint_centres(
            &mut px,
            &network,
            &hand.world,
            [0.001, 0.002, 0.003, 0.004, 0.005],
        );
        // 2000 px/m: 1..5 mm are 2..10 px.
        for (k, i) in MCPS.iter().enumerate() {
            let moved = (px[*i] - network[*i]).length();
            assert!((moved - 2.0 * (k + 1) as f64).abs() < 0.05, "{i}: {moved}");
        }
    }
}
