//! The upper arm's cross-section prior: an elliptic cone fitted through the part of the upper
//! arm the scan saw, so the side it did not see follows the patient's section instead of the
//! template's.
//!
//! The ring sees a third to a half of the upper arm's circumference. Without a prior, the
//! hidden side keeps the template's section and picks up wrong pulls in the surface fit's early,
//! far-reaching rows (normal-compatible scan points up to 25 mm away on the seen side's edge).
//! Limb sections are close to ellipses (FITTING.md: R^2 0.90-0.98 on forearms), so one elliptic
//! cone about the elbow -> arm start axis (centre and both semi-axes linear along the axis, one
//! orientation) is fitted by Levenberg-damped Gauss-Newton to the scan's upper-arm points (the
//! Sampson distance to the ellipse of each point's section), started from a straight round
//! cylinder about the keypoints' axis (see [`PRIOR_SIGMA`] for why without a pull toward it).
//! The scan's arc (a third of the circumference) lets the section's size, its centre across
//! the hinge and a small turn trade off, so the fit pulls the section's major axis toward the
//! elbow's hinge, its taper toward an arm's and its centre along the hinge at the elbow toward
//! the forearm's centre line ([`ConeShape`], [`HINGE_SIGMA`], [`TAPER`], [`CENTRE_SIGMA`]).
//! Near the joint the elbow's prior ([`Elbow`]) takes over, its back bridged ([`BRIDGE_M`]). Then
//! ([`apply`]) the posed template's upper arm is moved onto the cone (radially within each
//! section, ramped in from the elbow), and the surface
//! fit ([`crate::surface::nonrigid_with_prior`]) holds every upper-arm vertex without a scan
//! point within 3 mm on it.

use glam::{DVec2, Vec3};

/// Where along the upper arm the prior applies: from this share of the elbow -> arm start
/// length on (nearer the elbow the section is the elbow's, not a cone's)...
pub const START: f32 = 0.3;
/// ...reaching full strength at this share.
pub const FULL: f32 = 0.45;
/// Fewest scan points on the upper arm for the prior to be fitted.
pub const MIN_POINTS: usize = 300;
/// Weight of an optional pull toward a start cone, per point: as if each point were off by
/// this much (metres) for a change of one scale unit of a parameter (`prior_scale`). Not used
/// by [`apply`]: RMS of the fitted cone to the true upper arm (demo scans healthy right 1,
/// sports-injury left 2, sports-injury left large 6) was 0.42 / 0.42 / 7.59 mm with this pull
/// toward a round cylinder of the points' mean radius, 0.75 / 1.04 / 0.49 without (the third's
/// axis from registration is 4 mm off, so the mean radius misleads the pull); pulls on the
/// slopes, the centre or all but the radii alone were worse on at least one of the three.
pub const PRIOR_SIGMA: f64 = 3e-5;

/// An elliptic cone about the elbow -> arm start axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cone {
    /// The elbow (the frame's origin).
    pub origin: Vec3,
    /// Unit axis, elbow -> arm start.
    pub axis: Vec3,
    /// Two unit vectors square to the axis and to each other.
    pub e1: Vec3,
    /// See `e1`.
    pub e2: Vec3,
    /// Elbow to arm start, metres (the prior holds from [`START`] to 1 of it).
    pub length: f32,
    /// `cx0, cx1, cy0, cy1, a0, a1, b0, b1, phi`: the centre `(cx0 + cx1 t, cy0 + cy1 t)`, the
    /// semi-axes `a0 + a1 t`, `b0 + b1 t` at `t` metres along the axis, the angle of `a`'s
    /// direction from `e1` (radians).
    pub p: [f64; 9],
}

impl Cone {
    fn frame(origin: Vec3, axis: Vec3) -> Self {
        let e1 = axis.any_orthonormal_vector();
        let e2 = axis.cross(e1);
        Self {
            origin,
            axis,
            e1,
            e2,
            length: 0.0,
            p: [0.0; 9],
        }
    }

    /// A straight round start about `axis` from `origin`, `length` long, with the mean radius of
    /// `sample` (thinned to about 2000 points, which it returns for the fit).
    fn round_start(origin: Vec3, axis: Vec3, length: f32, sample: Vec<Vec3>) -> (Self, Vec<Vec3>) {
        let step = (sample.len() / 2000).max(1);
        let sample: Vec<Vec3> = sample.into_iter().step_by(step).collect();
        let mut c = Self::frame(origin, axis);
        c.length = length;
        let r0 = sample
            .iter()
            .map(|&q| f64::from((q - origin - axis * (q - origin).dot(axis)).length()))
            .sum::<f64>()
            / sample.len().max(1) as f64;
        c.p = [0.0, 0.0, 0.0, 0.0, r0, 0.0, r0 * 0.95, 0.0, 0.0];
        (c, sample)
    }

    /// The direction of the cone's centre line (its axis tilted by the centre's slopes).
    #[must_use]
    pub fn centre_direction(&self) -> Vec3 {
        (self.axis + self.e1 * self.p[1] as f32 + self.e2 * self.p[3] as f32)
            .normalize_or(self.axis)
    }

    /// `(t, x, y)` of a point.
    fn local(&self, q: Vec3) -> (f64, DVec2) {
        let d = q - self.origin;
        (
            f64::from(d.dot(self.axis)),
            DVec2::new(f64::from(d.dot(self.e1)), f64::from(d.dot(self.e2))),
        )
    }

    /// Centre, semi-axes and the direction of `a` at `t`.
    fn section(p: &[f64; 9], t: f64) -> (DVec2, f64, f64, DVec2) {
        let c = DVec2::new(p[0] + p[1] * t, p[2] + p[3] * t);
        let a = (p[4] + p[5] * t).max(1e-3);
        let b = (p[6] + p[7] * t).max(1e-3);
        (c, a, b, DVec2::new(p[8].cos(), p[8].sin()))
    }

    /// Approximate signed distance (Sampson) of a local point to the cone with parameters `p`.
    fn residual(p: &[f64; 9], t: f64, xy: DVec2) -> f64 {
        let (c, a, b, u) = Self::section(p, t);
        let d = xy - c;
        let (qx, qy) = (d.dot(u), d.dot(u.perp()));
        let f = (qx / a).powi(2) + (qy / b).powi(2) - 1.0;
        let g = 2.0 * ((qx / (a * a)).powi(2) + (qy / (b * b)).powi(2)).sqrt();
        f / g.max(1e-6)
    }

    /// Gauss-Newton (Levenberg-damped) from `self.p` on `pts`, pulled toward `prior` when given.
    fn fit(&mut self, pts: &[Vec3], prior: Option<&[f64; 9]>, iterations: usize) -> f64 {
        self.fit_tied(pts, prior, iterations, false)
    }

    /// `p` with the `b` semi-axis' slope tied to `a`'s: both semi-axes taper in proportion
    /// (the section keeps its shape along the segment, only its size changes).
    fn tie(p: &mut [f64; 9]) {
        if p[4].abs() > 1e-6 {
            p[7] = p[5] * p[6] / p[4];
        }
    }

    /// `p` moved by `+h` and `-h` in parameter `k` (re-tied when `tied`), and `h`: one central
    /// difference of the Gauss-Newton Jacobian. `None` for the tied slope, which is not free.
    fn nudged(p: &[f64; 9], k: usize, tied: bool) -> Option<([f64; 9], [f64; 9], f64)> {
        if tied && k == 7 {
            return None;
        }
        let h = if k == 8 { 1e-5 } else { 1e-6 };
        let (mut pp, mut pm) = (*p, *p);
        pp[k] += h;
        pm[k] -= h;
        if tied {
            Self::tie(&mut pp);
            Self::tie(&mut pm);
        }
        Some((pp, pm, h))
    }

    /// [`Cone::fit`], with `tied` the semi-axes tapering in proportion ([`Cone::tie`]): the
    /// ring sees mostly one side of the hinge on the upper arm, and the semi-axis along the
    /// hinge, its slope and the centre along it trade off there.
    fn fit_tied(
        &mut self,
        pts: &[Vec3],
        prior: Option<&[f64; 9]>,
        iterations: usize,
        tied: bool,
    ) -> f64 {
        self.fit_penalised(pts, prior, iterations, tied, &|_| [0.0; PENALTIES])
    }

    /// [`Cone::fit_tied`] with extra residuals `penalty(p)` (metres, as if that many points
    /// were off by that much: already scaled) added to the least squares.
    fn fit_penalised(
        &mut self,
        pts: &[Vec3],
        prior: Option<&[f64; 9]>,
        iterations: usize,
        tied: bool,
        penalty: &dyn Fn(&[f64; 9]) -> [f64; PENALTIES],
    ) -> f64 {
        let local: Vec<(f64, DVec2)> = pts.iter().map(|&q| self.local(q)).collect();
        let mut p = self.p;
        if tied {
            Self::tie(&mut p);
        }
        let mut mu = 1e-6;
        let cost = |p: &[f64; 9], gate: f64| -> f64 {
            let mut s = 0.0;
            for &(t, xy) in &local {
                let r = Self::residual(p, t, xy);
                s += r.abs().min(gate).powi(2);
            }
            if let Some(q) = prior {
                s += PRIOR_SIGMA * PRIOR_SIGMA * local.len() as f64 * prior_term(p, q);
            }
            s + penalty(p).iter().map(|r| r * r).sum::<f64>()
        };
        let mut gate = 0.01;
        for it in 0..iterations {
            if it == iterations / 2 {
                gate = 0.003;
            }
            let mut jtj = [[0.0f64; 9]; 9];
            let mut jtr = [0.0f64; 9];
            for &(t, xy) in &local {
                let r = Self::residual(&p, t, xy);
                if r.abs() > gate {
                    continue;
                }
                let mut j = [0.0f64; 9];
                for (k, jk) in j.iter_mut().enumerate() {
                    if let Some((pp, pm, h)) = Self::nudged(&p, k, tied) {
                        *jk = (Self::residual(&pp, t, xy) - Self::residual(&pm, t, xy)) / (2.0 * h);
                    }
                }
                for a in 0..9 {
                    jtr[a] += j[a] * r;
                    for b in 0..9 {
                        jtj[a][b] += j[a] * j[b];
                    }
                }
            }
            {
                // The penalties' rows, by central differences as the points'.
                let r0 = penalty(&p);
                let mut jp = [[0.0f64; 9]; PENALTIES];
                for k in 0..9 {
                    let Some((pp, pm, h)) = Self::nudged(&p, k, tied) else {
                        continue;
                    };
                    let (rp, rm) = (penalty(&pp), penalty(&pm));
                    for (row, (a, b)) in jp.iter_mut().zip(rp.iter().zip(&rm)) {
                        row[k] = (a - b) / (2.0 * h);
                    }
                }
                for (row, r) in jp.iter().zip(r0) {
                    for a in 0..9 {
                        jtr[a] += row[a] * r;
                        for b in 0..9 {
                            jtj[a][b] += row[a] * row[b];
                        }
                    }
                }
            }
            if let Some(q) = prior {
                let w = PRIOR_SIGMA * PRIOR_SIGMA * local.len() as f64;
                let s = prior_scale();
                for k in 0..9 {
                    jtj[k][k] += w / (s[k] * s[k]);
                    jtr[k] += w * (p[k] - q[k]) / (s[k] * s[k]);
                }
            }
            if tied {
                jtj[7] = [0.0; 9];
                for row in &mut jtj {
                    row[7] = 0.0;
                }
                jtj[7][7] = 1.0;
                jtr[7] = 0.0;
            }
            let before = cost(&p, gate);
            let mut accepted = false;
            for _ in 0..8 {
                let mut m = jtj;
                for (k, row) in m.iter_mut().enumerate() {
                    row[k] += mu * (1.0 + row[k]);
                }
                let Some(step) = solve9(m, jtr) else { break };
                let mut cand = p;
                for k in 0..9 {
                    cand[k] -= step[k];
                }
                if tied {
                    Self::tie(&mut cand);
                }
                if cost(&cand, gate) < before {
                    p = cand;
                    mu = (mu * 0.3).max(1e-9);
                    accepted = true;
                    break;
                }
                mu *= 10.0;
            }
            if !accepted {
                break;
            }
        }
        self.p = p;
        let mut s = 0.0;
        let mut n = 0usize;
        for &(t, xy) in &local {
            let r = Self::residual(&p, t, xy);
            if r.abs() < 0.003 {
                s += r * r;
                n += 1;
            }
        }
        (s / n.max(1) as f64).sqrt()
    }

    /// The symmetric matrix taking the unit circle onto the section at `t`, and the centre.
    fn shape(p: &[f64; 9], t: f64) -> (DVec2, [[f64; 2]; 2]) {
        let (c, a, b, u) = Self::section(p, t);
        let v = u.perp();
        let m = [
            [a * u.x * u.x + b * v.x * v.x, a * u.x * u.y + b * v.x * v.y],
            [a * u.y * u.x + b * v.y * v.x, a * u.y * u.y + b * v.y * v.y],
        ];
        (c, m)
    }

    /// The elliptic radius of `q` in its section (1 on the cone, 0 on its axis).
    #[must_use]
    pub fn rho(&self, q: Vec3) -> f64 {
        let (t, xy) = self.local(q);
        let (c, a, b, u) = Self::section(&self.p, t);
        let d = xy - c;
        ((d.dot(u) / a).powi(2) + (d.dot(u.perp()) / b).powi(2)).sqrt()
    }

    /// `q` moved within its section (same `t`) along the ray from the section's centre onto
    /// the ellipse.
    #[must_use]
    pub fn project(&self, q: Vec3) -> Vec3 {
        let (t, xy) = self.local(q);
        let (c, a, b, u) = Self::section(&self.p, t);
        let d = xy - c;
        let (qx, qy) = (d.dot(u), d.dot(u.perp()));
        let rho = ((qx / a).powi(2) + (qy / b).powi(2)).sqrt();
        if rho < 1e-6 {
            return q;
        }
        let moved = c + d / rho - xy;
        q + self.e1 * moved.x as f32 + self.e2 * moved.y as f32
    }

    /// `q` mapped from this cone's section onto `to`'s at the same `t` (same frame).
    #[must_use]
    pub fn map_onto(&self, to: &Cone, q: Vec3) -> Vec3 {
        let (t, xy) = self.local(q);
        let (c0, m0) = Self::shape(&self.p, t);
        let (c1, m1) = Self::shape(&to.p, t);
        let det = m0[0][0] * m0[1][1] - m0[0][1] * m0[1][0];
        if det.abs() < 1e-12 {
            return q;
        }
        let inv = [
            [m0[1][1] / det, -m0[0][1] / det],
            [-m0[1][0] / det, m0[0][0] / det],
        ];
        let d = xy - c0;
        let u = DVec2::new(
            inv[0][0] * d.x + inv[0][1] * d.y,
            inv[1][0] * d.x + inv[1][1] * d.y,
        );
        let out = c1
            + DVec2::new(
                m1[0][0] * u.x + m1[0][1] * u.y,
                m1[1][0] * u.x + m1[1][1] * u.y,
            );
        let moved = out - xy;
        q + self.e1 * moved.x as f32 + self.e2 * moved.y as f32
    }
}

/// The forearm's proximal part closed behind the joint: an elliptic cone about the elbow ->
/// wrist axis fitted (as [`Cone`]) to the scan's forearm from [`FORE_FROM`] to [`FORE_TO`] of
/// its length, where the ring sees it well, continued to the joint and closed there by half an
/// ellipsoid about the joint centre (the end section's semi-axes, and their mean along the
/// axis). That is the elbow's back: the ulna's posterior surface runs subcutaneously from the
/// forearm up to the olecranon, which lies behind the joint centre, and the elbow is about as
/// wide as the forearm just below it. The hidden back of the upper arm near the elbow follows
/// the union of this and the upper arm's cone ([`Elbow::target`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Elbow {
    /// The forearm's cone (origin the elbow, axis toward the wrist).
    pub fore: Cone,
    /// The scan's mean excess over that union on the seen arc, per [`SLICE_M`] slice of the
    /// upper arm from the elbow (metres; 0 where the slice has too few points): the elbow's
    /// widening (condyles, olecranon, the muscles' origins), which neither cone has, carried
    /// around to the hidden side of its slice.
    pub excess: [f32; SLICES],
    /// Unit vector square to the upper arm's axis toward the forearm (the elbow's inside).
    pub inside: Vec3,
    /// The skin's bridge over the crease between the closed forearm and the arm's cone on the
    /// elbow's back and sides ([`Elbow::bridge`]): per [`BRIDGE_ANGLES`] direction round the
    /// upper arm's section (from its `e1`) and per slice boundary (`k` [`SLICE_M`] from the
    /// elbow), how far (metres) the bridged surface lies outside the widened union.
    pub lift: [[f32; SLICES + 1]; BRIDGE_ANGLES],
}

/// Directions round the upper arm in [`Elbow::lift`].
pub const BRIDGE_ANGLES: usize = 36;
/// The longest crease the skin bridges along the upper arm's back, metres: the stretch from
/// the olecranon's point to where the triceps' tendon meets the arm's section. Over it the
/// profile of the elbow's back (the union widened by the seen excess) is made concave
/// ([`Elbow::bridge`]).
pub const BRIDGE_M: f32 = 0.05;

/// An elbow whose segments' axes make a smaller sine than this (flexed less than about 12
/// degrees) counts as straight: no inside ([`Elbow::angular_weight`]).
pub const STRAIGHT_SIN: f32 = 0.2;

/// Slices of the elbow's excess profile...
pub const SLICES: usize = 12;
/// ...each this long (metres), from the elbow along the upper arm.
pub const SLICE_M: f32 = 0.005;
/// Fewest seen scan points in a slice for its excess to count.
pub const SLICE_MIN_POINTS: usize = 40;

/// The forearm's share (of elbow -> wrist) the elbow's cone is fitted from...
pub const FORE_FROM: f32 = 0.12;
/// ...and to.
pub const FORE_TO: f32 = 0.4;

impl Elbow {
    /// The elliptic radius of `q` in the closed forearm (1 on its surface).
    #[must_use]
    pub fn rho(&self, q: Vec3) -> f64 {
        let (t, xy) = self.fore.local(q);
        let (c, a, b, u) = Cone::section(&self.fore.p, t.max(0.0));
        let d = xy - c;
        let r2 = (d.dot(u) / a).powi(2) + (d.dot(u.perp()) / b).powi(2);
        if t >= 0.0 {
            r2.sqrt()
        } else {
            (r2 + (t / (0.5 * (a + b))).powi(2)).sqrt()
        }
    }

    /// Fit to the scan's forearm near the elbow; `None` with too few points or a fit the
    /// points do not support.
    #[must_use]
    pub fn fit(scan: &[Vec3], elbow: Vec3, wrist: Vec3, arm_start: Vec3) -> Option<Self> {
        let len = elbow.distance(wrist);
        if len < 0.05 {
            return None;
        }
        let axis = (wrist - elbow) / len;
        let up = (arm_start - elbow).normalize_or_zero();
        let sample: Vec<Vec3> = scan
            .iter()
            .copied()
            .filter(|&q| {
                let d = q - elbow;
                let t = d.dot(axis);
                if t < FORE_FROM * len || t > FORE_TO * len {
                    return false;
                }
                let df = (d - axis * t).length();
                let tu = d.dot(up).max(0.0);
                df < (d - up * tu).length() && df < 0.08
            })
            .collect();
        if sample.len() < MIN_POINTS {
            return None;
        }
        let (mut fore, sample) = Cone::round_start(elbow, axis, len, sample);
        let r0 = fore.p[4];
        let rms = fore.fit(&sample, None, 40);
        if !fore.p.iter().all(|v| v.is_finite()) || rms > 0.002 {
            return None;
        }
        let (_, a, b, _) = Cone::section(&fore.p, 0.0);
        if !(0.6 * r0..=1.6 * r0).contains(&a) || !(0.6 * r0..=1.6 * r0).contains(&b) {
            return None;
        }
        Some(Self {
            fore,
            excess: [0.0; SLICES],
            inside: Vec3::ZERO,
            lift: [[0.0; SLICES + 1]; BRIDGE_ANGLES],
        })
    }

    /// The excess at `t` metres from the elbow along the upper arm (linear between slice
    /// centres, fading to 0 over the last slice).
    #[must_use]
    pub fn excess_at(&self, t: f32) -> f32 {
        let x = (t / SLICE_M - 0.5).max(0.0);
        let k = x.floor() as usize;
        let f = x - k as f32;
        let at = |i: usize| self.excess.get(i).copied().unwrap_or(0.0);
        at(k) * (1.0 - f) + at(k + 1) * f
    }

    /// Measure the seen excess per slice over the union of `upper` and the closed forearm;
    /// `pts` the scan's upper-arm points near the elbow.
    fn measure(&mut self, upper: &Cone, pts: &[Vec3]) {
        let mut acc = [(0.0f64, 0usize); SLICES];
        for &q in pts {
            let t = (q - upper.origin).dot(upper.axis);
            if t < 0.0 {
                continue;
            }
            let k = (t / SLICE_M) as usize;
            if k >= SLICES {
                continue;
            }
            let m = self.union_target(upper, q);
            let (_, xy) = upper.local(q);
            let (c, _, _, _) = Cone::section(&upper.p, f64::from(t));
            let r = (xy - c).length();
            let (_, mxy) = upper.local(m);
            let rm = (mxy - c).length();
            let e = r - rm;
            if e.abs() < 0.012 {
                acc[k].0 += e;
                acc[k].1 += 1;
            }
        }
        // A slice with too few points takes its distal neighbour's value (0 past the last).
        let mut next = 0.0;
        for k in (0..SLICES).rev() {
            let (s, n) = acc[k];
            if n >= SLICE_MIN_POINTS {
                next = ((s / n as f64) as f32).clamp(0.0, 0.01);
            }
            self.excess[k] = next;
        }
    }

    /// How much of the elbow prior applies to `q`: 0 on the elbow's inside (within 60 degrees
    /// of the forearm's direction, where the forearm folds against the upper arm), 1 from 100
    /// degrees round; 1 everywhere on a straight elbow (`inside` zero).
    #[must_use]
    pub fn angular_weight(&self, upper: &Cone, q: Vec3) -> f32 {
        if self.inside == Vec3::ZERO {
            // A straight elbow has no inside to fold into.
            return 1.0;
        }
        let d = q - upper.origin;
        let r = (d - upper.axis * d.dot(upper.axis)).normalize_or_zero();
        let c = r.dot(self.inside);
        // cos 60 = 0.5, cos 100 = -0.17
        ((0.5 - c) / (0.5 + 0.17)).clamp(0.0, 1.0)
    }

    /// `q` (near the upper arm's end at the elbow) moved along the ray from its section's
    /// centre on `upper` onto the union of `upper` and this closed forearm (the farther of the
    /// two surfaces along that ray), widened by the seen excess and bridged ([`Elbow::lift`]).
    #[must_use]
    pub fn target(&self, upper: &Cone, q: Vec3) -> Vec3 {
        let m = self.widened_target(upper, q);
        let (t, xy) = upper.local(q);
        let (c, _, _, _) = Cone::section(&upper.p, t);
        let l = self.lift_at(t as f32, (xy - c).to_angle() as f32);
        if l <= 0.0 {
            return m;
        }
        let centre =
            upper.origin + upper.axis * t as f32 + upper.e1 * c.x as f32 + upper.e2 * c.y as f32;
        m + (m - centre).normalize_or_zero() * l
    }

    /// [`Elbow::target`] without the bridge.
    fn widened_target(&self, upper: &Cone, q: Vec3) -> Vec3 {
        let m = self.union_target(upper, q);
        let t = (q - upper.origin).dot(upper.axis);
        let e = self.excess_at(t);
        if e <= 0.0 {
            return m;
        }
        let (t, _) = upper.local(q);
        let (c, _, _, _) = Cone::section(&upper.p, t);
        let centre =
            upper.origin + upper.axis * t as f32 + upper.e1 * c.x as f32 + upper.e2 * c.y as f32;
        m + (m - centre).normalize_or_zero() * e
    }

    /// The bridge's lift at `t` metres from the elbow, `angle` radians from `e1` round the
    /// upper arm (bilinear in [`Elbow::lift`]; 0 beyond its reach).
    #[must_use]
    pub fn lift_at(&self, t: f32, angle: f32) -> f32 {
        let x = t / SLICE_M;
        if !(0.0..SLICES as f32).contains(&x) {
            return 0.0;
        }
        let y =
            angle.rem_euclid(std::f32::consts::TAU) / std::f32::consts::TAU * BRIDGE_ANGLES as f32;
        let (i, j) = (x.floor() as usize, y.floor() as usize % BRIDGE_ANGLES);
        let (fx, fy) = (x - x.floor(), y - y.floor());
        let j1 = (j + 1) % BRIDGE_ANGLES;
        let row = |j: usize| self.lift[j][i] * (1.0 - fx) + self.lift[j][i + 1] * fx;
        row(j) * (1.0 - fy) + row(j1) * fy
    }

    /// Fill [`Elbow::lift`]: per direction round the upper arm, the widened union's radius at
    /// each slice boundary from the elbow to [`SLICES`] slices up, and its concave majorant
    /// over spans of at most [`BRIDGE_M`] (skin stretched over the elbow's back does not
    /// follow a crease between the olecranon and the arm); on the elbow's back and sides only
    /// ([`Elbow::angular_weight`]).
    fn bridge(&mut self, upper: &Cone) {
        // Not past where the cone alone takes over ([`target`]: from [`FULL`] of the length).
        let n = ((FULL * upper.length / SLICE_M).floor() as usize).min(SLICES) + 1;
        self.lift = [[0.0; SLICES + 1]; BRIDGE_ANGLES];
        let span = (BRIDGE_M / SLICE_M).round() as usize;
        for j in 0..BRIDGE_ANGLES {
            let ang = std::f64::consts::TAU * j as f64 / BRIDGE_ANGLES as f64;
            let dir = DVec2::new(ang.cos(), ang.sin());
            let mut r = vec![0.0f32; n];
            let mut w = 0.0f32;
            for (k, rk) in r.iter_mut().enumerate() {
                let t = SLICE_M * k as f32;
                let (c, a, b, _) = Cone::section(&upper.p, f64::from(t));
                let xy = c + dir * (0.5 * (a + b));
                let centre =
                    upper.origin + upper.axis * t + upper.e1 * c.x as f32 + upper.e2 * c.y as f32;
                let q =
                    upper.origin + upper.axis * t + upper.e1 * xy.x as f32 + upper.e2 * xy.y as f32;
                *rk = self.widened_target(upper, q).distance(centre);
                if k == 0 {
                    w = self.angular_weight(upper, q);
                }
            }
            for k in 0..n {
                let mut h = r[k];
                for i in k.saturating_sub(span)..k {
                    for l in k + 1..n.min(i + span + 1) {
                        let f = (k - i) as f32 / (l - i) as f32;
                        h = h.max(r[i] + (r[l] - r[i]) * f);
                    }
                }
                self.lift[j][k] = (h - r[k]) * w;
            }
        }
    }

    /// The union's surface along `q`'s ray (see [`Elbow::target`], without the excess).
    fn union_target(&self, upper: &Cone, q: Vec3) -> Vec3 {
        let (t, _) = upper.local(q);
        let (c, _, _, _) = Cone::section(&upper.p, t);
        let centre =
            upper.origin + upper.axis * t as f32 + upper.e1 * c.x as f32 + upper.e2 * c.y as f32;
        let on_upper = upper.project(q);
        let r = q.distance(centre);
        if r < 1e-6 {
            return on_upper;
        }
        let dir = (q - centre) / r;
        let su = on_upper.distance(centre);
        // The forearm's last crossing along the ray within twice the upper arm's radius.
        let far = 2.0 * su;
        let n = 48;
        let mut last_in = None;
        for k in (0..=n).rev() {
            let s = far * k as f32 / n as f32;
            if self.rho(centre + dir * s) <= 1.0 {
                last_in = Some(s);
                break;
            }
        }
        let Some(s_in) = last_in else {
            return on_upper;
        };
        let (mut lo, mut hi) = (s_in, (s_in + far / n as f32).min(far));
        for _ in 0..20 {
            let mid = 0.5 * (lo + hi);
            if self.rho(centre + dir * mid) <= 1.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        if lo > su { centre + dir * lo } else { on_upper }
    }
}

/// Per-parameter scale of the prior pull (metres, metres per metre; the orientation is free:
/// the frame's `e1` is arbitrary).
fn prior_scale() -> [f64; 9] {
    [0.003, 0.03, 0.003, 0.03, 0.003, 0.03, 0.003, 0.03, 1e3]
}

fn prior_term(p: &[f64; 9], q: &[f64; 9]) -> f64 {
    let s = prior_scale();
    (0..9).map(|k| ((p[k] - q[k]) / s[k]).powi(2)).sum()
}

/// Solve a 9x9 system by Gaussian elimination with partial pivoting.
fn solve9(mut m: [[f64; 9]; 9], mut r: [f64; 9]) -> Option<[f64; 9]> {
    for c in 0..9 {
        let piv = (c..9).max_by(|&a, &b| m[a][c].abs().total_cmp(&m[b][c].abs()))?;
        if m[piv][c].abs() < 1e-300 {
            return None;
        }
        m.swap(c, piv);
        r.swap(c, piv);
        let pivot = m[c];
        for row in c + 1..9 {
            let f = m[row][c] / pivot[c];
            for (a, b) in m[row][c..].iter_mut().zip(&pivot[c..]) {
                *a -= f * b;
            }
            r[row] -= f * r[c];
        }
    }
    let mut x = [0.0; 9];
    for c in (0..9).rev() {
        let s: f64 = m[c][c + 1..]
            .iter()
            .zip(&x[c + 1..])
            .map(|(a, b)| a * b)
            .sum();
        x[c] = (r[c] - s) / m[c][c];
    }
    Some(x)
}

/// What the upper arm's cone fit assumes beyond the scan's points (see [`fit_upper_cone`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConeShape {
    /// The semi-axes taper in proportion ([`Cone::tie`]).
    pub tied: bool,
    /// The section's aspect (minor over major semi-axis) pulled toward `.0` with spread `.1`.
    pub aspect: Option<(f64, f64)>,
    /// The section's major axis pulled toward the elbow's hinge, spread in radians.
    pub hinge_sigma: Option<f64>,
    /// The semi-axes' taper (metres per metre along the axis) pulled toward `.0` with spread
    /// `.1`.
    pub taper: Option<(f64, f64)>,
    /// The section's centre along the elbow's hinge, at the elbow, pulled toward the
    /// forearm's centre line there (the elbow keypoint's hinge offset without the forearm's
    /// cone), spread in metres.
    pub centre_sigma: Option<f64>,
    /// A pull of one spread weighs as much as every fitted point off by this much (metres).
    pub strength_m: f64,
}

impl ConeShape {
    /// The cone as fitted before round 5: free, untied.
    pub const FREE: Self = Self {
        tied: false,
        aspect: None,
        hinge_sigma: None,
        taper: None,
        centre_sigma: None,
        strength_m: 0.0,
    };
}

impl ConeShape {
    /// Round 4's cone: the semi-axes tied, nothing else assumed.
    pub const TIED: Self = Self {
        tied: true,
        ..Self::FREE
    };
}

/// The spread of the section's orientation about the elbow's hinge, radians (about 6
/// degrees): the upper arm's section near the elbow is widest across the epicondyles, along
/// the hinge; fitted to the whole true skin (`TRUTH_CONE=1 fit_eval`) its major axis lies 0-2
/// degrees off the hinge on all eight rigid tuning demos.
pub const HINGE_SIGMA: f64 = 0.1;
/// The semi-axes' taper toward the arm start (metres per metre) and its spread: an adult's
/// arm widens from the elbow (~265 mm round) to the middle of the upper arm (~290 mm), about
/// 0.03 m/m of radius; the spread lets it be anything from flat to twice that.
pub const TAPER: (f64, f64) = (0.03, 0.03);
/// A pull of one spread weighs as much as every fitted point off by this much (metres).
pub const SHAPE_STRENGTH_M: f64 = 1e-4;
/// The spread of the upper arm's section centre along the hinge at the elbow about the
/// forearm's centre line (metres; see [`ConeShape::centre_sigma`]): the segments' centre lines
/// meet at the joint. Without it the one-sided arc traded the section's hidden end along the
/// hinge against its centre (mid upper-arm circumference +5.1 mm on one tuning scan; the
/// cone's halfway perimeter over 16 scans 2.0 -> 0.5 mm RMS off the truth with it).
pub const CENTRE_SIGMA: f64 = 0.001;

impl Default for ConeShape {
    /// The semi-axes tied, the section's orientation pulled toward the elbow's hinge
    /// ([`HINGE_SIGMA`]) and its taper toward an arm's ([`TAPER`]).
    fn default() -> Self {
        Self {
            tied: true,
            aspect: None,
            hinge_sigma: Some(HINGE_SIGMA),
            taper: Some(TAPER),
            centre_sigma: Some(CENTRE_SIGMA),
            strength_m: SHAPE_STRENGTH_M,
        }
    }
}

/// Penalty rows in [`Cone::fit_penalised`] (aspect, orientation, taper, centre).
const PENALTIES: usize = 4;

/// Fit the upper arm's elliptic cone to the scan's upper-arm points (from [`START`] of
/// elbow -> arm start to the arm start, nearer the upper arm's axis than the forearm's):
/// the cone, the points' RMS distance to it (within 3 mm), the start radius and the points
/// used. `None` with too few points or a fit the points do not support.
#[must_use]
pub fn fit_upper_cone(
    scan: &[Vec3],
    elbow: Vec3,
    arm_start: Vec3,
    wrist: Vec3,
    shape: &ConeShape,
) -> Option<(Cone, f64, f64, usize)> {
    let fore = shape
        .hinge_sigma
        .and_then(|_| Elbow::fit(scan, elbow, wrist, arm_start));
    fit_upper_cone_with(
        scan,
        elbow,
        arm_start,
        wrist,
        shape,
        fore.as_ref().map(|e| &e.fore),
    )
}

/// [`fit_upper_cone`] with the forearm's proximal cone ([`Elbow::fore`]) when it was fitted:
/// the elbow's hinge is then square to the upper arm's axis and that cone's centre line (the
/// forearm as the scan shows it; the wrist keypoint may come from a search, 10+ mm off),
/// else to the elbow -> wrist line.
#[must_use]
pub fn fit_upper_cone_with(
    scan: &[Vec3],
    elbow: Vec3,
    arm_start: Vec3,
    wrist: Vec3,
    shape: &ConeShape,
    fore_cone: Option<&Cone>,
) -> Option<(Cone, f64, f64, usize)> {
    let len = elbow.distance(arm_start);
    if len < 0.03 {
        return None;
    }
    let axis = (arm_start - elbow) / len;
    let fore = (wrist - elbow).normalize_or_zero();
    let in_range = |q: Vec3| {
        let d = q - elbow;
        let t = d.dot(axis);
        if t < START * len || t > len {
            return false;
        }
        // Nearer the upper arm's axis than the forearm's (a flexed forearm reaches in here).
        let du = (d - axis * t).length();
        let tf = d.dot(fore).max(0.0);
        let df = (d - fore * tf).length();
        du < df && du < 0.09
    };
    let sample: Vec<Vec3> = scan.iter().copied().filter(|q| in_range(*q)).collect();
    if sample.len() < MIN_POINTS {
        return None;
    }
    // Start from a straight round cylinder about the keypoints' axis (registration's
    // centreline) with the points' mean radius, and fit freely: a pull toward that start
    // ([`PRIOR_SIGMA`]) was better on two scans and 15x worse on a third (see its docs).
    let (mut sc, sample) = Cone::round_start(elbow, axis, len, sample);
    let r0 = sc.p[4];
    let hinge = axis.cross(fore_cone.map_or(fore, Cone::centre_direction));
    let phi_h = if hinge.length() > STRAIGHT_SIN {
        Some(f64::from(hinge.dot(sc.e2)).atan2(f64::from(hinge.dot(sc.e1))))
    } else {
        None
    };
    if let (Some(ph), Some(_)) = (phi_h, shape.hinge_sigma) {
        sc.p[8] = ph;
    }
    if let Some((m, _)) = shape.aspect {
        sc.p[4] = r0 / m.sqrt();
        sc.p[6] = r0 * m.sqrt();
    }
    // The hinge in the cone's frame, and where along it the forearm's centre line crosses the
    // elbow's plane (relative to the elbow keypoint).
    let hinge_local = phi_h.map(|ph| DVec2::new(ph.cos(), ph.sin()));
    let hinge_ref = match (hinge_local, fore_cone) {
        (Some(h), Some(fc)) => {
            let f0 = fc.e1 * fc.p[0] as f32 + fc.e2 * fc.p[2] as f32;
            let f0 = f0 + fc.origin - elbow;
            f64::from(f0.dot(sc.e1)) * h.x + f64::from(f0.dot(sc.e2)) * h.y
        }
        _ => 0.0,
    };
    let w = (sample.len() as f64).sqrt() * shape.strength_m;
    let mid = f64::from(len) * 0.5 * (1.0 + f64::from(START));
    let penalty = |p: &[f64; 9]| -> [f64; PENALTIES] {
        let mut out = [0.0; PENALTIES];
        if let Some((m, sd)) = shape.aspect {
            let a = p[4] + p[5] * mid;
            let b = p[6] + p[7] * mid;
            out[0] = w * (b / a.max(1e-3) - m) / sd;
        }
        if let (Some(ph), Some(sd)) = (phi_h, shape.hinge_sigma) {
            let d = (p[8] - ph + std::f64::consts::FRAC_PI_2).rem_euclid(std::f64::consts::PI)
                - std::f64::consts::FRAC_PI_2;
            out[1] = w * d / sd;
        }
        if let Some((m, sd)) = shape.taper {
            out[2] = w * (p[5] - m) / sd;
        }
        if let (Some(h), Some(sd)) = (hinge_local, shape.centre_sigma) {
            out[3] = w * (p[0] * h.x + p[2] * h.y - hinge_ref) / sd;
        }
        out
    };
    let rms = sc.fit_penalised(&sample, None, 40, shape.tied, &penalty);
    if !sc.p.iter().all(|v| v.is_finite()) {
        return None;
    }
    // A cone the scan cannot support (a degenerate fit, a section off by more than a template's
    // plausible range) is not used.
    let axes = [sc.p[4] + sc.p[5] * mid, sc.p[6] + sc.p[7] * mid];
    if axes.iter().any(|s| !(0.6 * r0..=1.6 * r0).contains(s)) || rms > 0.002 {
        return None;
    }
    Some((sc, rms, r0, sample.len()))
}

/// What the prior did.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PriorRecord {
    /// Scan points it was fitted to.
    pub points: usize,
    /// RMS distance of those points (within 3 mm) to the fitted cone, mm.
    pub rms_mm: f32,
    /// The start's radius (the points' mean distance from the axis), mm.
    pub start_radius_mm: f32,
    /// The fitted semi-axes halfway along the prior's range, mm.
    pub scan_axes_mm: [f32; 2],
    /// The cone fitted to the scan.
    #[serde(skip)]
    pub cone: Option<Cone>,
    /// The elbow's prior near the joint ([`Elbow`]), when the forearm's cone could be fitted.
    #[serde(skip)]
    pub elbow: Option<Elbow>,
    /// Its largest seen excess over the two cones' union, mm (0 without it).
    pub elbow_excess_mm: f32,
}

/// Per vertex: how strongly the prior holds it (its upper-arm skin weight `upper[v]`, ramped
/// in from [`START`] to [`FULL`] of the way from the elbow to the arm start; 0 on `fixed`).
#[must_use]
pub fn vertex_weights(cone: &Cone, positions: &[Vec3], upper: &[f32], fixed: &[bool]) -> Vec<f32> {
    vertex_weights_with(cone, None, positions, upper, fixed)
}

/// [`vertex_weights`] with the elbow's prior: nearer the elbow than [`FULL`], a vertex is
/// also held by it as far as its [`Elbow::angular_weight`] says (the elbow's back and sides,
/// not its inside).
#[must_use]
pub fn vertex_weights_with(
    cone: &Cone,
    elbow: Option<&Elbow>,
    positions: &[Vec3],
    upper: &[f32],
    fixed: &[bool],
) -> Vec<f32> {
    let len = cone.length;
    positions
        .iter()
        .zip(upper)
        .zip(fixed)
        .map(|((q, w), f)| {
            if *f || *w <= 0.0 || len <= 0.0 {
                return 0.0;
            }
            let t = (*q - cone.origin).dot(cone.axis) / len;
            if t > 1.0 {
                return 0.0;
            }
            let s = ((t - START) / (FULL - START)).clamp(0.0, 1.0);
            let ramp = s * s * (3.0 - 2.0 * s);
            let near = elbow.map_or(0.0, |e| {
                if t < 0.0 {
                    0.0
                } else {
                    e.angular_weight(cone, *q)
                }
            });
            ramp.max(near) * w
        })
        .collect()
}

/// Where the prior puts `q`: onto the elbow's prior when there is one ([`Elbow::target`]),
/// else onto the cone.
#[must_use]
pub fn target(cone: &Cone, elbow: Option<&Elbow>, q: Vec3) -> Vec3 {
    match elbow {
        Some(e) if (q - cone.origin).dot(cone.axis) < FULL * cone.length => e.target(cone, q),
        _ => cone.project(q),
    }
}

/// Map the posed template's upper arm onto the elliptic cone of the scan's upper arm (see the
/// module docs). `upper[v]` is vertex `v`'s skin weight on the upper-arm bones, `fixed[v]`
/// marks the cap (a fan on the cap plane: its rim is moved onto the cone's last section, its
/// centre stays). `None` (nothing changed) when the scan has too few
/// upper-arm points or a fit fails.
#[must_use]
pub fn apply(
    positions: &mut [Vec3],
    upper: &[f32],
    fixed: &[bool],
    scan: &[Vec3],
    elbow: Vec3,
    arm_start: Vec3,
    wrist: Vec3,
) -> Option<PriorRecord> {
    apply_with(positions, upper, fixed, scan, elbow, arm_start, wrist, true)
}

/// [`apply`], with the elbow's prior ([`Elbow`]) or without (`with_elbow` false: the cone
/// alone, from [`START`]).
#[must_use]
#[allow(clippy::too_many_arguments)]
pub fn apply_with(
    positions: &mut [Vec3],
    upper: &[f32],
    fixed: &[bool],
    scan: &[Vec3],
    elbow: Vec3,
    arm_start: Vec3,
    wrist: Vec3,
    with_elbow: bool,
) -> Option<PriorRecord> {
    let len = elbow.distance(arm_start);
    if len < 0.03 {
        return None;
    }
    let axis = (arm_start - elbow) / len;
    let fore = (wrist - elbow).normalize_or_zero();
    let shape = if with_elbow {
        ConeShape::default()
    } else {
        ConeShape::FREE
    };
    let elbow_fit = if with_elbow {
        Elbow::fit(scan, elbow, wrist, arm_start)
    } else {
        None
    };
    let (sc, rms, r0, points) = fit_upper_cone_with(
        scan,
        elbow,
        arm_start,
        wrist,
        &shape,
        elbow_fit.as_ref().map(|e| &e.fore),
    )?;
    let mid = f64::from(len) * 0.5 * (1.0 + f64::from(START));
    let axes = |p: &[f64; 9]| {
        [
            ((p[4] + p[5] * mid) * 1e3) as f32,
            ((p[6] + p[7] * mid) * 1e3) as f32,
        ]
    };
    let mut record = PriorRecord {
        points,
        rms_mm: (rms * 1e3) as f32,
        start_radius_mm: (r0 * 1e3) as f32,
        scan_axes_mm: axes(&sc.p),
        cone: Some(sc),
        elbow: None,
        elbow_excess_mm: 0.0,
    };
    if with_elbow {
        record.elbow = elbow_fit.map(|mut e| {
            let side = fore - axis * fore.dot(axis);
            e.inside = if side.length() > STRAIGHT_SIN {
                side.normalize()
            } else {
                Vec3::ZERO
            };
            let reach = SLICE_M * SLICES as f32;
            let near: Vec<Vec3> = scan
                .iter()
                .copied()
                .filter(|&q| {
                    let d = q - elbow;
                    let t = d.dot(axis);
                    if !(0.0..reach).contains(&t) {
                        return false;
                    }
                    let du = (d - axis * t).length();
                    let tf = d.dot(fore).max(0.0);
                    du < (d - fore * tf).length() && du < 0.09 && e.angular_weight(&sc, q) >= 0.5
                })
                .collect();
            e.measure(&sc, &near);
            e.bridge(&sc);
            e
        });
        record.elbow_excess_mm = record.elbow.map_or(0.0, |e| {
            e.excess.iter().fold(0.0f32, |a, b| a.max(*b)) * 1e3
        });
    }
    let el = record.elbow;
    let weights = vertex_weights_with(&sc, el.as_ref(), positions, upper, fixed);
    for ((q, s), f) in positions.iter_mut().zip(weights).zip(fixed) {
        if s > 0.0 {
            let m = target(&sc, el.as_ref(), *q);
            *q += (m - *q) * s;
        } else if *f && sc.rho(*q) > 0.5 {
            // The cap's rim goes onto the cone's last section (the cap plane: square to the
            // axis through the arm start), so the flat cap meets the moved wall without a fold;
            // its centre stays.
            *q = sc.project(*q);
        }
    }
    Some(record)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    fn ring(cone: &Cone, t: f64, angles: std::ops::Range<f64>, n: usize) -> Vec<Vec3> {
        let (c, a, b, u) = Cone::section(&cone.p, t);
        let v = u.perp();
        (0..n)
            .map(|i| {
                let th = angles.start + (angles.end - angles.start) * i as f64 / n as f64;
                let xy = c + u * (a * th.cos()) + v * (b * th.sin());
                cone.origin + cone.axis * t as f32 + cone.e1 * xy.x as f32 + cone.e2 * xy.y as f32
            })
            .collect()
    }

    #[test]
    fn half_a_ring_recovers_the_cone_and_maps_the_hidden_side_onto_it() {
        let mut truth = Cone::frame(Vec3::ZERO, Vec3::X);
        truth.p = [0.002, 0.01, -0.001, 0.0, 0.047, -0.05, 0.041, -0.04, 0.3];
        let mut templ = truth;
        templ.p = [0.0, 0.0, 0.0, 0.0, 0.043, 0.0, 0.043, 0.0, 0.0];
        // The scan: half of each section (0..pi), 30..110 mm along.
        let mut seen = Vec::new();
        for k in 0..20 {
            let t = 0.03 + 0.08 * f64::from(k) / 19.0;
            seen.extend(ring(&truth, t, 0.0..std::f64::consts::PI, 60));
        }
        // Without the pull the half ring gives the cone back exactly; with it (toward the
        // round template) it stays within a few hundredths of a millimetre of the points.
        let mut free = templ;
        let rms = free.fit(&seen, None, 40);
        assert!(rms < 1e-6, "{rms}");
        let mut fitted = templ;
        let rms = fitted.fit(&seen, Some(&templ.p), 40);
        assert!(rms < 5e-5, "{rms}");
        // The hidden side of a template section lands on the true one.
        for q in ring(
            &templ,
            0.08,
            std::f64::consts::PI..std::f64::consts::TAU,
            40,
        ) {
            for m in [templ.map_onto(&fitted, q), fitted.project(q)] {
                let (t, xy) = truth.local(m);
                let r = Cone::residual(&truth.p, t, xy);
                assert!(r.abs() < 3e-4, "{r}");
            }
        }
    }

    /// The ring's view of an upper arm: a third of its circumference (the elbow's inside and
    /// one side of the hinge), 0.3 mm noise. The truth is an elliptic cone (aspect 0.88, the
    /// major axis along the hinge, tapering 0.03 m/m, its centre 2 mm off the keypoints' line
    /// toward the forearm and on the forearm's centre line along the hinge). Fitted with the
    /// hinge, taper and centre pulls ([`ConeShape::default`]) the hidden two thirds land within
    /// a few hundredths of a millimetre; without the centre pull, or round 4's tied cone, free
    /// to trade its size against its centre and a turn, it lands farther.
    #[test]
    fn the_hinge_and_taper_pulls_hold_the_hidden_side_of_a_one_sided_arc() {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let elbow = Vec3::ZERO;
        let arm_start = Vec3::new(0.0, 0.11, 0.0);
        let a = 110f32.to_radians();
        let fore = Vec3::new(a.sin(), a.cos(), 0.0);
        let wrist = fore * 0.25;
        // Round the upper arm: u toward the forearm (+X), v along the hinge (-Z).
        let (u, v) = (Vec3::X, -Vec3::Z);
        let surface = |t: f32, deg: f32| {
            let th = deg.to_radians();
            let major = 0.046 + 0.03 * t;
            let minor = 0.88 * major;
            Vec3::Y * t + u * (0.002 + minor * th.cos()) + v * (major * th.sin())
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(15);
        let noise = rand_distr::Normal::new(0.0f32, 3e-4).unwrap();
        // A scan sees skin: none of the cone inside the forearm (0.04 m round its axis).
        let outside_forearm = |q: Vec3| (q - fore * q.dot(fore).max(0.0)).length() > 0.04;
        let mut scan = Vec::new();
        for i in 0..=110 {
            let t = i as f32 * 1e-3;
            for k in 0..40 {
                let q = surface(t, 240.0 + 3.0 * k as f32);
                let r = (q - Vec3::Y * t).normalize();
                if outside_forearm(q) {
                    scan.push(q + r * noise.sample(&mut rng));
                }
            }
        }
        // The forearm's proximal part, seen all round.
        let side = fore.cross(Vec3::Z).normalize();
        for i in 30..=100 {
            let t = i as f32 * 1e-3;
            for k in 0..120 {
                let th = (3.0 * k as f32).to_radians();
                scan.push(fore * t + (side * th.cos() + Vec3::Z * th.sin()) * 0.04);
            }
        }
        let hidden_rms = |shape: &ConeShape| {
            let (c, _, _, _) = fit_upper_cone(&scan, elbow, arm_start, wrist, shape).unwrap();
            let mut s = 0.0f64;
            let mut n = 0usize;
            for i in 0..=14 {
                let t = 0.04 + 0.005 * i as f32;
                for k in 0..48 {
                    let q = surface(t, 5.0 * k as f32);
                    s += f64::from(c.project(q).distance(q)).powi(2);
                    n += 1;
                }
            }
            (s / n as f64).sqrt() * 1e3
        };
        let shaped = hidden_rms(&ConeShape::default());
        let tied = hidden_rms(&ConeShape::TIED);
        let no_centre = hidden_rms(&ConeShape {
            centre_sigma: None,
            ..ConeShape::default()
        });
        eprintln!(
            "hidden RMS: shaped {shaped:.3} mm, without the centre pull {no_centre:.3}, tied {tied:.3} mm"
        );
        assert!(shaped < 0.5, "shaped {shaped:.2} mm (tied {tied:.2})");
        assert!(shaped < tied, "shaped {shaped:.2} mm, tied {tied:.2}");
        assert!(
            shaped < no_centre,
            "shaped {shaped:.2} mm, without the centre pull {no_centre:.2}"
        );
    }

    /// A flexed elbow (110 degrees between the segments) whose upper arm widens by 3 mm at the
    /// joint, fading over 30 mm: the scan sees half of the upper arm (away from its inside)
    /// and all of the forearm's proximal part. The elbow's prior puts a hidden vertex on the
    /// elbow's back onto the widened surface; the cone alone leaves it where it was.
    #[test]
    fn the_elbow_prior_carries_the_seen_widening_to_the_hidden_back() {
        let elbow = Vec3::ZERO;
        let arm_start = Vec3::new(0.0, 0.11, 0.0);
        let a = 110f32.to_radians();
        let fore = Vec3::new(a.sin(), a.cos(), 0.0);
        let wrist = fore * 0.25;
        let radius = |t: f32| 0.045 + 0.003 * (1.0 - t / 0.03).max(0.0);
        // Round the upper arm: angle 0 toward the forearm's side (+X), then +Z.
        let around = |t: f32, deg: f32, r: f32| {
            let th = deg.to_radians();
            Vec3::new(th.cos() * r, t, th.sin() * r)
        };
        // A scan sees skin: none of the upper arm inside the forearm (0.04 m round its axis).
        let outside_forearm = |q: Vec3| (q - fore * q.dot(fore).max(0.0)).length() > 0.04;
        let mut scan = Vec::new();
        for i in 0..=110 {
            let t = i as f32 * 1e-3;
            for k in 0..90 {
                let q = around(t, 180.0 + 2.0 * k as f32, radius(t));
                if outside_forearm(q) {
                    scan.push(q);
                }
            }
        }
        let side = fore.cross(Vec3::Z).normalize();
        for i in 30..=100 {
            let t = i as f32 * 1e-3;
            for k in 0..180 {
                let th = (2.0 * k as f32).to_radians();
                scan.push(fore * t + (side * th.cos() + Vec3::Z * th.sin()) * 0.04);
            }
        }
        // A hidden vertex on the elbow's back, 10 mm up the arm, 8 mm inside the truth.
        let hidden = around(0.01, 120.0, 0.04);
        let truth = radius(0.01);
        for with_elbow in [true, false] {
            let mut x = vec![hidden];
            let r = apply_with(
                &mut x,
                &[1.0],
                &[false],
                &scan,
                elbow,
                arm_start,
                wrist,
                with_elbow,
            )
            .unwrap();
            let got = (x[0] - Vec3::Y * x[0].y).length();
            eprintln!(
                "with_elbow {with_elbow}: {} vs {} mm",
                got * 1e3,
                truth * 1e3
            );
            if with_elbow {
                let e = r.elbow.unwrap();
                assert!(
                    (r.elbow_excess_mm - 3.0).abs() < 0.5,
                    "{}",
                    r.elbow_excess_mm
                );
                assert!(
                    (e.excess_at(0.01) - 0.002).abs() < 4e-4,
                    "{}",
                    e.excess_at(0.01)
                );
                assert!(
                    (got - truth).abs() < 6e-4,
                    "{} vs {}",
                    got * 1e3,
                    truth * 1e3
                );
            } else {
                assert!(r.elbow.is_none());
                assert!((got - 0.04).abs() < 1e-6, "{}", got * 1e3);
            }
        }
    }
}
