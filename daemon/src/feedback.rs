//! Operator feedback: each capture gets a [`Verdict`] (points, arm coverage, skew, cameras that
//! answered) that goes to the host and is shown on the ring through an [`Indicator`] (an LED and a
//! buzzer on GPIO lines, or log lines on a bench).

use std::sync::mpsc as std_mpsc;
use std::time::Duration;

/// Thresholds that make a capture "good".
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VerdictThresholds {
    /// Fewest points a good acquisition has after thinning.
    pub min_points: usize,
    /// Smallest fraction of the arm's circumference seen (0..1).
    pub min_coverage: f32,
    /// Fewest fused hand landmarks (of 21) before the verdict warns that the hand is not in
    /// view. A warning, not a failure: captures along the upper arm need not see the hand.
    /// The default, 4, is what seeding a registration needs with one to spare (3 non-collinear
    /// points fix a pose); fused landmarks need two cameras agreeing within 10 mm, so on the
    /// simulated ring's scripted sessions an acquisition fuses a median of 6 of 21 (quartiles
    /// 4 and 10; none in 6 of 54, healthy preset, seeds 1-9).
    pub min_landmarks: usize,
}

impl Default for VerdictThresholds {
    fn default() -> Self {
        Self {
            min_points: 5_000,
            min_coverage: 0.6,
            min_landmarks: 4,
        }
    }
}

/// The judgement on one capture.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Verdict {
    /// Acquisition sequence number.
    pub sequence: u64,
    /// Points after merging and thinning.
    pub points: usize,
    /// Fraction of the ring's angular sectors (round the arm) that hold points, 0..1.
    pub coverage: f32,
    /// Largest timestamp difference between the cameras' frames, microseconds.
    pub skew_us: u64,
    /// Cameras that delivered a frame.
    pub cameras_used: usize,
    /// Cameras expected.
    pub cameras_expected: usize,
    /// Whether the operator can move on.
    pub good: bool,
    /// Why not, when not good (human-readable).
    pub reasons: Vec<String>,
    /// Fused hand landmarks found (of 21); see [`Verdict::count_landmarks`].
    #[serde(default)]
    pub landmarks_found: usize,
    /// What the operator should know that does not make the capture poor (human-readable).
    #[serde(default)]
    pub warnings: Vec<String>,
}

impl Verdict {
    /// Judge a capture against the thresholds.
    #[must_use]
    pub fn judge(
        sequence: u64,
        points: usize,
        coverage: f32,
        skew_us: u64,
        cameras_used: usize,
        cameras_expected: usize,
        thresholds: &VerdictThresholds,
    ) -> Self {
        let mut reasons = Vec::new();
        if points < thresholds.min_points {
            reasons.push(format!(
                "only {points} points (want {}): is the arm inside the ring?",
                thresholds.min_points
            ));
        }
        if coverage < thresholds.min_coverage {
            reasons.push(format!(
                "coverage {:.0} % of the circumference (want {:.0} %)",
                coverage * 100.0,
                thresholds.min_coverage * 100.0
            ));
        }
        if cameras_used < cameras_expected {
            reasons.push(format!(
                "{cameras_used} of {cameras_expected} cameras delivered"
            ));
        }
        Self {
            sequence,
            points,
            coverage,
            skew_us,
            cameras_used,
            cameras_expected,
            good: points >= thresholds.min_points && coverage >= thresholds.min_coverage,
            reasons,
            landmarks_found: 0,
            warnings: Vec::new(),
        }
    }

    /// Count the fused hand landmarks: fewer than `thresholds.min_landmarks` adds a warning
    /// (with the hook's note, e.g. which camera saw no hand), never a failure.
    pub fn count_landmarks(
        &mut self,
        landmarks: &crate::landmark::Landmarks,
        thresholds: &VerdictThresholds,
    ) {
        self.landmarks_found = landmarks.found();
        if self.landmarks_found < thresholds.min_landmarks {
            let mut w = format!(
                "only {} of {} hand landmarks found (want {}): keep the hand in view",
                self.landmarks_found,
                crate::landmark::HAND_LANDMARKS,
                thresholds.min_landmarks
            );
            if let Some(note) = &landmarks.note {
                w.push_str(" (");
                w.push_str(note);
                w.push(')');
            }
            self.warnings.push(w);
        }
    }
}

/// What the ring shows.
#[derive(Debug, Clone, PartialEq)]
pub enum Signal {
    /// Daemon up, host connected or not, ready for the button.
    Ready,
    /// A capture is running (hold still).
    Capturing,
    /// The capture was judged.
    Judged(Verdict),
    /// The capture failed outright (no frames).
    Failed(String),
}

/// An LED/buzzer (or anything else that tells the operator). Object-safe; must not block long.
pub trait Indicator: Send + std::fmt::Debug {
    /// Show a signal.
    fn show(&mut self, signal: &Signal);
}

/// Indicator that writes log lines (bench use, and the default without GPIO).
#[derive(Debug, Default)]
pub struct LogIndicator;

impl Indicator for LogIndicator {
    fn show(&mut self, signal: &Signal) {
        match signal {
            Signal::Ready => tracing::info!("ready"),
            Signal::Capturing => tracing::info!("capturing: hold still"),
            Signal::Judged(v) if v.good => tracing::info!(
                seq = v.sequence,
                points = v.points,
                coverage = v.coverage,
                skew_us = v.skew_us,
                landmarks = v.landmarks_found,
                "capture good{}{}",
                if v.warnings.is_empty() { "" } else { ": " },
                v.warnings.join("; ")
            ),
            Signal::Judged(v) => tracing::warn!(
                seq = v.sequence,
                points = v.points,
                coverage = v.coverage,
                skew_us = v.skew_us,
                landmarks = v.landmarks_found,
                "capture poor: {}",
                v.reasons
                    .iter()
                    .chain(&v.warnings)
                    .cloned()
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
            Signal::Failed(why) => tracing::error!("capture failed: {why}"),
        }
    }
}

/// One step of an LED/buzzer pattern.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Step {
    /// LED on.
    pub led: bool,
    /// Buzzer on.
    pub buzzer: bool,
    /// How long, milliseconds.
    pub ms: u64,
}

/// The pattern for a signal: steady light when ready, one short beep for good, three for poor,
/// a long one for failure.
#[must_use]
pub fn pattern(signal: &Signal) -> Vec<Step> {
    let s = |led, buzzer, ms| Step { led, buzzer, ms };
    match signal {
        Signal::Ready => vec![s(true, false, 0)],
        Signal::Capturing => vec![s(false, false, 0)],
        Signal::Judged(v) if v.good => vec![s(true, true, 80), s(true, false, 0)],
        Signal::Judged(_) => [s(false, true, 80), s(false, false, 80)]
            .repeat(3)
            .into_iter()
            .chain([s(true, false, 0)])
            .collect(),
        Signal::Failed(_) => vec![s(false, true, 600), s(true, false, 0)],
    }
}

/// Settings of the GPIO LED/buzzer.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GpioIndicatorConfig {
    /// GPIO character device.
    pub chip: String,
    /// Line driving the LED.
    pub led_line: u32,
    /// Line driving the buzzer, if fitted.
    pub buzzer_line: Option<u32>,
}

/// Errors from the GPIO indicator.
#[derive(Debug, thiserror::Error)]
pub enum FeedbackError {
    /// A line could not be requested as output.
    #[error(
        "cannot drive {what} on {chip} line {line}: {reason} (check `feedback.gpio` in the config)"
    )]
    Gpio {
        /// "LED" or "buzzer".
        what: &'static str,
        /// Chip path.
        chip: String,
        /// Line offset.
        line: u32,
        /// Kernel's reason.
        reason: String,
    },
}

/// LED and buzzer on GPIO output lines; patterns play on a worker thread so `show` never blocks.
#[derive(Debug)]
pub struct GpioIndicator {
    tx: std_mpsc::SyncSender<Vec<Step>>,
}

impl GpioIndicator {
    /// Request the lines as outputs and start the worker.
    ///
    /// # Errors
    /// [`FeedbackError::Gpio`].
    pub fn open(config: &GpioIndicatorConfig) -> Result<Self, FeedbackError> {
        use gpio_cdev::{Chip, LineRequestFlags};
        let err = |what, line, e: gpio_cdev::Error| FeedbackError::Gpio {
            what,
            chip: config.chip.clone(),
            line,
            reason: e.to_string(),
        };
        let mut chip = Chip::new(&config.chip).map_err(|e| err("LED", config.led_line, e))?;
        let led = chip
            .get_line(config.led_line)
            .and_then(|l| l.request(LineRequestFlags::OUTPUT, 0, "limbrigd-led"))
            .map_err(|e| err("LED", config.led_line, e))?;
        let buzzer = match config.buzzer_line {
            Some(b) => Some(
                chip.get_line(b)
                    .and_then(|l| l.request(LineRequestFlags::OUTPUT, 0, "limbrigd-buzzer"))
                    .map_err(|e| err("buzzer", b, e))?,
            ),
            None => None,
        };
        // Two patterns may wait; a newer signal while both wait is dropped (the LED catches up).
        let (tx, rx) = std_mpsc::sync_channel::<Vec<Step>>(2);
        std::thread::Builder::new()
            .name("indicator".into())
            .spawn(move || {
                for steps in rx {
                    for step in steps {
                        let _ = led.set_value(u8::from(step.led));
                        if let Some(b) = &buzzer {
                            let _ = b.set_value(u8::from(step.buzzer));
                        }
                        if step.ms > 0 {
                            std::thread::sleep(Duration::from_millis(step.ms));
                        }
                    }
                }
            })
            .map_err(|e| FeedbackError::Gpio {
                what: "LED",
                chip: config.chip.clone(),
                line: config.led_line,
                reason: format!("cannot start the worker thread: {e}"),
            })?;
        Ok(Self { tx })
    }
}

impl Indicator for GpioIndicator {
    fn show(&mut self, signal: &Signal) {
        LogIndicator.show(signal);
        let _ = self.tx.try_send(pattern(signal));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdict_names_what_is_wrong() {
        let t = VerdictThresholds::default();
        let good = Verdict::judge(1, 20_000, 0.9, 1_200, 3, 3, &t);
        assert!(good.good && good.reasons.is_empty());
        let poor = Verdict::judge(2, 800, 0.3, 1_200, 2, 3, &t);
        assert!(!poor.good);
        assert_eq!(poor.reasons.len(), 3, "{:?}", poor.reasons);
        assert!(poor.reasons[0].contains("800"));
        assert!(poor.reasons[2].contains("2 of 3"));
    }

    #[test]
    fn few_landmarks_warn_but_do_not_fail_the_capture() {
        use crate::landmark::{HAND_LANDMARKS, Landmark, Landmarks};
        let t = VerdictThresholds::default();
        let mut fused = [Landmark::MISSING; HAND_LANDMARKS];
        for l in fused.iter_mut().take(3) {
            *l = Landmark {
                position: [0.0, 0.0, 0.3],
                score: 0.9,
            };
        }
        let few = Landmarks {
            per_camera: Vec::new(),
            fused,
            note: Some("camera B: no hand in view".into()),
        };
        let mut v = Verdict::judge(1, 20_000, 0.9, 0, 3, 3, &t);
        v.count_landmarks(&few, &t);
        assert!(v.good, "landmarks never fail a capture");
        assert_eq!(v.landmarks_found, 3);
        assert_eq!(v.warnings.len(), 1);
        assert!(v.warnings[0].contains("only 3 of 21"), "{:?}", v.warnings);
        assert!(v.warnings[0].contains("camera B"), "{:?}", v.warnings);
        let all = Landmarks {
            fused: [Landmark {
                position: [0.0, 0.0, 0.3],
                score: 0.9,
            }; HAND_LANDMARKS],
            note: None,
            ..few
        };
        let mut v = Verdict::judge(2, 20_000, 0.9, 0, 3, 3, &t);
        v.count_landmarks(&all, &t);
        assert_eq!(v.landmarks_found, 21);
        assert!(v.warnings.is_empty());
    }

    #[test]
    fn patterns_end_with_the_led_state() {
        let t = VerdictThresholds::default();
        let good = pattern(&Signal::Judged(Verdict::judge(1, 20_000, 0.9, 0, 3, 3, &t)));
        let poor = pattern(&Signal::Judged(Verdict::judge(1, 2, 0.1, 0, 3, 3, &t)));
        assert_eq!(good.iter().filter(|s| s.buzzer).count(), 1);
        assert_eq!(poor.iter().filter(|s| s.buzzer).count(), 3);
        assert!(good.last().is_some_and(|s| s.led && !s.buzzer));
    }

    #[test]
    fn missing_gpio_chip_is_a_clear_error() {
        let e = GpioIndicator::open(&GpioIndicatorConfig {
            chip: "/dev/nope".into(),
            led_line: 4,
            buzzer_line: None,
        })
        .expect_err("no chip");
        assert!(e.to_string().contains("/dev/nope line 4"), "{e}");
    }
}
