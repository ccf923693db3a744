//! `report.html`: one self-contained page (pictures inline as data URIs and SVG, no script, no
//! network) with every figure of `report.json`.

use std::fmt::Write as _;

use crate::render;
use crate::section::Section;
use crate::stats::Stats;
use crate::{Comparison, ReportJson};

/// The paper's own figures, for the reader to set beside this model's (five subjects: one
/// healthy, three sports injuries, one stroke; model = reference, scan = tester).
pub const PAPER_FIGURES: &str = "paper, 5 subjects: mean deviation 0.85 to 1.90 mm, standard \
    deviation 1.49 to 3.33 mm (e.g. 0.85 (1.41/-1.59), 2.22); section means: upper arm 0.95, \
    forearm 0.83, wrist 0.58, palm 0.71 mm";

/// Everything the page is drawn from.
#[derive(Debug)]
pub struct Page<'a> {
    /// The figures.
    pub json: &'a ReportJson,
    /// The model coloured by its deviation from the scan, two views (PNG).
    pub scan_views_png: Option<&'a [u8]>,
    /// The model coloured by its deviation from the truth, two views (PNG).
    pub truth_views_png: Option<&'a [u8]>,
    /// The sections against the scan.
    pub scan_sections: Option<&'a [Section]>,
    /// The sections against the truth.
    pub truth_sections: Option<&'a [Section]>,
    /// Colour map half-range, mm.
    pub range_mm: f64,
}

/// Escape text for HTML.
#[must_use]
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

fn f2(v: f64) -> String {
    format!("{v:.2}")
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("&ndash;".to_owned(), |v| format!("{v:.digits$}"))
}

const STYLE: &str = "body{font-family:sans-serif;margin:24px auto;max-width:980px;color:#222;line-height:1.4}\
h1{font-size:1.6em;margin-bottom:0}h2{border-bottom:2px solid #ccc;padding-bottom:2px;margin-top:1.8em}\
table{border-collapse:collapse;margin:8px 0 16px}th,td{border:1px solid #bbb;padding:3px 8px;text-align:right}\
th{background:#eef}td.l,th.l{text-align:left}.note{color:#555;font-size:0.9em}\
.grid{display:flex;flex-wrap:wrap;gap:12px}.grid figure{margin:0;width:300px}figcaption{font-size:0.9em;text-align:center}\
img.views{max-width:100%;border:1px solid #ccc}.rule{background:#fff8e0;border:1px solid #e0c060;padding:6px 10px}";

impl Page<'_> {
    /// The page's HTML.
    #[must_use]
    pub fn render(&self) -> String {
        let j = self.json;
        let mut s = String::with_capacity(1 << 20);
        let _ = write!(
            s,
            "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>limbrig report: {}</title><style>{STYLE}</style></head><body>",
            esc(&j.model.dir)
        );
        let _ = write!(
            s,
            "<h1>limbrig deviation report</h1><p class=\"note\">model <code>{}</code> ({} arm, {} vertices, {} triangles, {} bones){}</p>",
            esc(&j.model.dir),
            j.model.side,
            j.model.vertices,
            j.model.triangles,
            j.model.bones,
            j.scan.as_ref().map_or(String::new(), |sc| format!(
                "; scan <code>{}</code> ({} points)",
                esc(&sc.dir),
                sc.points
            ))
        );
        let _ = write!(
            s,
            "<p class=\"rule\"><b>Sign rule.</b> {}. Sign by {}.</p>",
            esc(j.sign_rule.text),
            match j.model.sign_method {
                crate::deviation::SignMethod::PseudoNormal => "inside/outside of the closed model",
                crate::deviation::SignMethod::FaceNormal =>
                    "the closest triangle's normal (the model is not closed)",
            }
        );
        self.session(&mut s);
        match &j.deviation {
            Some(dev) => {
                s.push_str("<h2 id=\"deviation\">Model against the scan</h2>");
                self.comparison(&mut s, dev, self.scan_views_png, self.scan_sections, "scan");
            }
            None => s.push_str("<h2>Model against the scan</h2><p>No scan was compared.</p>"),
        }
        self.measurements(&mut s);
        if let Some(t) = &j.truth {
            let _ = write!(
                s,
                "<h2 id=\"truth\">Model against the true surface (simulator)</h2><p class=\"note\">truth <code>{}</code>, patient {}</p>",
                esc(&t.dir),
                esc(&t.patient.to_string())
            );
            if let Some(l) = t.proximal_limit_mm {
                let _ = write!(
                    s,
                    "<p class=\"note\">The true surface is compared as far up the arm as the scan reaches ({l:.0} mm above the true elbow); {} sampled points beyond are left out.</p>",
                    t.points_beyond_limit
                );
            }
            if let Some(sd) = &t.scan_deviation {
                let _ = write!(
                    s,
                    "<p>The scan itself against the true surface: {} points, mean {} mm, std {} mm, mean |d| {} mm, p95 |d| {} mm.</p>",
                    sd.count,
                    f2(sd.mean_mm),
                    f2(sd.std_mm),
                    f2(sd.mean_abs_mm),
                    f2(sd.p95_abs_mm)
                );
            }
            self.comparison(
                &mut s,
                &t.deviation,
                self.truth_views_png,
                self.truth_sections,
                "truth",
            );
            if let Some(c) = &t.coverage {
                Self::coverage(&mut s, c);
            }
        }
        self.keypoints(&mut s);
        let _ = write!(
            s,
            "<p class=\"note\">Timings (ms): {}. Every figure is also in report.json; the coloured model is deviation.ply.</p></body></html>",
            esc(&serde_json::Value::Object(j.timings_ms.clone()).to_string())
        );
        s
    }

    fn session(&self, s: &mut String) {
        let Some(scan) = &self.json.scan else { return };
        s.push_str("<h2 id=\"session\">Session</h2>");
        if let Some(name) = &scan.session {
            let _ = write!(s, "<p>session <code>{}</code></p>", esc(name));
        }
        if scan.acquisitions.is_empty() {
            s.push_str("<p class=\"note\">registration.json lists no acquisitions.</p>");
            return;
        }
        let mut cols: Vec<String> = Vec::new();
        for a in &scan.acquisitions {
            if let Some(o) = a.as_object() {
                for k in o.keys() {
                    if !cols.contains(k) {
                        cols.push(k.clone());
                    }
                }
            }
        }
        s.push_str("<table><tr>");
        for c in &cols {
            let _ = write!(s, "<th>{}</th>", esc(c));
        }
        s.push_str("</tr>");
        for a in &scan.acquisitions {
            s.push_str("<tr>");
            for c in &cols {
                let v = a.get(c).map_or(String::new(), |v| match v {
                    serde_json::Value::String(t) => t.clone(),
                    serde_json::Value::Number(n) => n
                        .as_f64()
                        .filter(|x| x.fract() != 0.0)
                        .map_or(n.to_string(), |x| format!("{x:.3}")),
                    other => other.to_string(),
                });
                let _ = write!(s, "<td>{}</td>", esc(&v));
            }
            s.push_str("</tr>");
        }
        s.push_str("</table>");
    }

    fn stats_header(s: &mut String, first: &str) {
        let _ = write!(
            s,
            "<tr><th class=\"l\">{first}</th><th>points</th><th>Avg (+avg/&minus;avg), Std</th><th>mean |d|</th><th>RMS</th><th>p95 |d|</th><th>min</th><th>max</th></tr>"
        );
    }

    fn stats_row(s: &mut String, label: &str, st: &Stats) {
        if st.count == 0 {
            let _ = write!(
                s,
                "<tr><td class=\"l\">{}</td><td>0</td><td colspan=\"6\">no points</td></tr>",
                esc(label)
            );
            return;
        }
        let _ = write!(
            s,
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(label),
            st.count,
            st.paper_cell(),
            f2(st.mean_abs_mm),
            f2(st.rms_mm),
            f2(st.p95_abs_mm),
            f2(st.min_mm),
            f2(st.max_mm)
        );
    }

    /// The truth comparison where the scan saw the surface and where the model had to guess.
    fn coverage(s: &mut String, c: &crate::Coverage) {
        let _ = write!(
            s,
            "<h3>Where the scan saw the surface, and where it did not</h3><p class=\"note\">A true-surface point is unseen when no scan point lies within {:.0} mm of it: there the model follows the template and the priors, not the scan.</p><table><tr><th class=\"l\">region</th><th>seen points</th><th>seen RMS</th><th>seen Avg</th><th>unseen points</th><th>unseen RMS</th><th>unseen Avg</th></tr>",
            c.gap_mm
        );
        let row = |s: &mut String,
                   label: &str,
                   seen: &crate::stats::Stats,
                   unseen: &crate::stats::Stats| {
            let cell = |st: &crate::stats::Stats, v: f64| {
                if st.count == 0 {
                    "-".to_string()
                } else {
                    f2(v)
                }
            };
            let _ = write!(
                s,
                "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                esc(label),
                seen.count,
                cell(seen, seen.rms_mm),
                cell(seen, seen.mean_mm),
                unseen.count,
                cell(unseen, unseen.rms_mm),
                cell(unseen, unseen.mean_mm)
            );
        };
        row(s, "whole model", &c.seen, &c.unseen);
        for r in &c.regions {
            row(s, r.region, &r.seen, &r.unseen);
        }
        s.push_str("</table>");
    }

    fn comparison(
        &self,
        s: &mut String,
        c: &Comparison,
        views: Option<&[u8]>,
        sections: Option<&[Section]>,
        tester: &str,
    ) {
        if let Some(png) = views {
            let _ = write!(
                s,
                "<figure><img class=\"views\" alt=\"model coloured by its deviation from the {tester}, two sides\" src=\"data:image/png;base64,{}\"><figcaption>the model from two sides, coloured by the deviation of the {tester} (grey: no {tester} point near)</figcaption></figure>{}",
                render::base64(png),
                render::legend_svg(self.range_mm)
            );
        }
        let _ = write!(s, "<h3>Table 1: 3D deviation (mm)</h3><table>");
        Self::stats_header(s, "");
        Self::stats_row(s, "whole model", &c.whole);
        s.push_str("</table>");
        if c.points_beyond_model_end > 0 {
            let _ = write!(
                s,
                "<p class=\"note\">{} {tester} points beyond the model's proximal end (its flat cap) are left out.</p>",
                c.points_beyond_model_end
            );
        }
        let _ = write!(s, "<p class=\"note\">{}</p>", esc(PAPER_FIGURES));
        s.push_str("<h3>Per region (from the rig's skin weights), mm</h3><table>");
        Self::stats_header(s, "region");
        for r in &c.regions {
            Self::stats_row(s, r.label, &r.stats);
        }
        s.push_str("</table>");
        let _ = write!(
            s,
            "<h3>Histogram</h3><figure>{}<figcaption>share of {tester} points per 0.25 mm</figcaption></figure>",
            render::histogram_svg(&c.whole.histogram, self.range_mm)
        );
        s.push_str("<h3>Table 2: sections (in-plane deviation of the points within &plusmn;1 mm of the plane), mm</h3><table><tr><th class=\"l\">section</th><th>points</th><th>Avg</th><th>Std</th><th>+avg / &minus;avg</th><th>mean |d|</th><th>contour length</th><th>tape (hull)</th><th>loops cut</th></tr>");
        for r in &c.sections {
            let st = &r.stats;
            let _ = write!(
                s,
                "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{} / {}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                esc(r.label),
                st.count,
                f2(st.mean_mm),
                f2(st.std_mm),
                f2(st.mean_positive_mm),
                f2(st.mean_negative_mm),
                f2(st.mean_abs_mm),
                opt(r.contour_length_mm, 1),
                opt(r.hull_perimeter_mm, 1),
                r.loops
            );
        }
        s.push_str("</table>");
        if let Some(secs) = sections {
            s.push_str("<div class=\"grid\">");
            for sec in secs {
                let _ = write!(
                    s,
                    "<figure>{}<figcaption>{} (dark blue: model contour; dots: {tester} points by deviation)</figcaption></figure>",
                    render::section_svg(sec, self.range_mm),
                    esc(sec.kind.label())
                );
            }
            s.push_str("</div>");
        }
    }

    fn measurements(&self, s: &mut String) {
        let j = self.json;
        s.push_str("<h2 id=\"measurements\">Measurements (tape and goniometer)</h2><table>");
        let truth = j.truth.as_ref().map(|t| &t.measurements);
        match truth {
            Some(_) => s.push_str(
                "<tr><th class=\"l\">measurement</th><th>model</th><th>truth</th><th>model &minus; truth</th><th>model surface at the true keypoints &minus; truth</th><th>unit</th></tr>",
            ),
            None => s.push_str("<tr><th class=\"l\">measurement</th><th>model</th><th>unit</th></tr>"),
        }
        for (i, m) in j.measurements.iter().enumerate() {
            let digits = 1;
            match truth.and_then(|t| t.get(i)) {
                Some(c) => {
                    let _ = write!(
                        s,
                        "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                        esc(&m.label),
                        opt(m.value, digits),
                        opt(c.truth, digits),
                        c.difference
                            .map_or("&ndash;".to_owned(), |d| format!("{d:+.1}")),
                        c.model_at_true_keypoints
                            .zip(c.truth)
                            .map_or("&ndash;".to_owned(), |(a, t)| format!("{:+.1}", a - t)),
                        m.unit
                    );
                }
                None => {
                    let _ = write!(
                        s,
                        "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td></tr>",
                        esc(&m.label),
                        opt(m.value, digits),
                        m.unit
                    );
                }
            }
        }
        s.push_str("</table><p class=\"note\">Circumferences: the convex hull of the model's section (a tape). Lengths: between joint centres along the chain, plus the skin beyond a fingertip. Angles: from the keypoints (README of limbrig-report). With the truth, the last difference is the model's surface measured at the true keypoints: what is left of the difference once the fit's keypoints are set aside.</p>");
    }

    fn keypoints(&self, s: &mut String) {
        s.push_str("<h2 id=\"keypoints\">Keypoints used</h2><table><tr><th class=\"l\">keypoint</th><th class=\"l\">source</th><th>x</th><th>y</th><th>z (mm)</th></tr>");
        for k in &self.json.model.keypoints {
            match k.position_mm {
                Some(p) => {
                    let _ = write!(
                        s,
                        "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td></tr>",
                        k.name,
                        esc(&k.source),
                        p[0],
                        p[1],
                        p[2]
                    );
                }
                None => {
                    let _ = write!(
                        s,
                        "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td><td colspan=\"3\">not found</td></tr>",
                        k.name,
                        esc(&k.source)
                    );
                }
            }
        }
        s.push_str("</table>");
    }
}
