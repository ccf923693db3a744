//! `limbrig landmarks IMAGE`: the hand landmark pipeline on one photo, printed as a table or
//! JSON, or drawn onto a copy of the photo.

use std::io::Write;
use std::path::{Path, PathBuf};

use limbrig_geometry::RgbImage;
use limbrig_landmarks::{
    Hand2d, HandLandmarker, LANDMARK_NAMES, LandmarkError, LandmarkerConfig, draw_hand,
};
use serde::Serialize;

/// Errors of the `landmarks` command.
#[derive(Debug, thiserror::Error)]
pub enum LandmarksCmdError {
    /// The image could not be read or decoded.
    #[error("cannot read image {path}: {message} (JPEG and PNG are supported)")]
    Read {
        /// The image.
        path: PathBuf,
        /// What the decoder said.
        message: String,
    },
    /// The landmark pipeline failed.
    #[error(transparent)]
    Landmarks(#[from] LandmarkError),
    /// Writing the drawing failed.
    #[error("cannot write {path}: {message}")]
    Write {
        /// The output file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// Decode a JPEG or PNG file into an RGB image.
///
/// # Errors
/// [`LandmarksCmdError::Read`].
pub fn read_rgb(path: &Path) -> Result<RgbImage, LandmarksCmdError> {
    let read = |message: String| LandmarksCmdError::Read {
        path: path.to_path_buf(),
        message,
    };
    let reader = image::ImageReader::open(path)
        .map_err(|e| read(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| read(e.to_string()))?;
    let mut reader = reader;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(limbrig_landmarks::landmarker::MAX_IMAGE_SIDE);
    limits.max_image_height = Some(limbrig_landmarks::landmarker::MAX_IMAGE_SIDE);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| read(e.to_string()))?.to_rgb8();
    let (w, h) = img.dimensions();
    RgbImage::new(w, h, img.into_raw()).map_err(|e| read(e.to_string()))
}

/// Write an RGB image as PNG, atomically ([`crate::preview::write_png`]).
///
/// # Errors
/// [`LandmarksCmdError::Write`].
pub fn write_png(path: &Path, image: &RgbImage) -> Result<(), LandmarksCmdError> {
    crate::preview::write_png(path, image).map_err(|e| LandmarksCmdError::Write {
        path: path.to_path_buf(),
        message: match e {
            crate::preview::PreviewError::Write { message, .. } => message,
            other => other.to_string(),
        },
    })
}

#[derive(Serialize)]
struct JsonLandmark {
    index: usize,
    name: &'static str,
    x_px: f32,
    y_px: f32,
    z_px: f32,
    score: f32,
}

#[derive(Serialize)]
struct JsonHand<'a> {
    palm_score: f32,
    presence: f32,
    handedness: String,
    handedness_score: f32,
    landmarks: Vec<JsonLandmark>,
    roi: &'a limbrig_landmarks::RotatedRect,
}

#[derive(Serialize)]
struct JsonReport<'a> {
    image: String,
    width: u32,
    height: u32,
    hand: Option<JsonHand<'a>>,
}

fn report<'a>(path: &Path, image: &RgbImage, hand: Option<&'a Hand2d>) -> JsonReport<'a> {
    JsonReport {
        image: path.display().to_string(),
        width: image.width(),
        height: image.height(),
        hand: hand.map(|h| JsonHand {
            palm_score: h.palm_score,
            presence: h.presence,
            handedness: format!("{:?}", h.handedness),
            handedness_score: h.handedness_score,
            landmarks: h
                .landmarks
                .iter()
                .enumerate()
                .map(|(index, l)| JsonLandmark {
                    index,
                    name: LANDMARK_NAMES[index],
                    x_px: l.x,
                    y_px: l.y,
                    z_px: l.z,
                    score: h.presence,
                })
                .collect(),
            roi: &h.roi,
        }),
    }
}

/// Run the 2D pipeline on `image_path`; print to `out` (a table, or JSON with `json`); with
/// `draw`, also write the photo with the landmarks drawn as PNG.
///
/// # Errors
/// [`LandmarksCmdError`]; a missing ONNX Runtime library or model names its path.
pub fn run(
    image_path: &Path,
    json: bool,
    draw: Option<&Path>,
    out: &mut dyn Write,
) -> Result<(), LandmarksCmdError> {
    let image = read_rgb(image_path)?;
    let mut landmarker = HandLandmarker::new(LandmarkerConfig::default())?;
    let hand = landmarker.detect_2d(&image)?;
    let write_err = |e: std::io::Error| LandmarksCmdError::Write {
        path: PathBuf::from("<stdout>"),
        message: e.to_string(),
    };
    if json {
        let text = serde_json::to_string_pretty(&report(image_path, &image, hand.as_ref()))
            .map_err(|e| write_err(std::io::Error::other(e)))?;
        writeln!(out, "{text}").map_err(write_err)?;
    } else {
        match &hand {
            None => writeln!(
                out,
                "{}: {}x{}, no hand found",
                image_path.display(),
                image.width(),
                image.height()
            )
            .map_err(write_err)?,
            Some(h) => {
                writeln!(
                    out,
                    "{}: {}x{}, hand: palm score {:.3}, presence {:.3}, {:?} ({:.3}, MediaPipe's label)",
                    image_path.display(),
                    image.width(),
                    image.height(),
                    h.palm_score,
                    h.presence,
                    h.handedness,
                    h.handedness_score
                )
                .map_err(write_err)?;
                writeln!(out, " #  landmark        x_px     y_px     z_px  score")
                    .map_err(write_err)?;
                for (i, l) in h.landmarks.iter().enumerate() {
                    writeln!(
                        out,
                        "{i:2}  {:<12} {:8.2} {:8.2} {:8.2}  {:.3}",
                        LANDMARK_NAMES[i], l.x, l.y, l.z, h.presence
                    )
                    .map_err(write_err)?;
                }
            }
        }
    }
    if let Some(dest) = draw {
        let mut canvas = image.clone();
        if let Some(h) = &hand {
            draw_hand(&mut canvas, h);
        }
        write_png(dest, &canvas)?;
    }
    Ok(())
}
