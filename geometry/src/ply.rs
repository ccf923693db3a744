//! PLY (Stanford polygon file) read and write.
//!
//! Reads `ascii`, `binary_little_endian` and `binary_big_endian` files. The `vertex` element gives
//! positions (`x y z`, any numeric type, stored as f32 metres), optional normals (`nx ny nz`),
//! colours (`red green blue`, which must be `uchar`), a per-point `confidence`, and every other
//! scalar vertex property as a named f32 column ([`PlyData::scalars`]: an acquisition index, a
//! deviation; [`PlyVertices::scalars`] writes them as `float`). The `face` element's `vertex_indices` (or `vertex_index`) list gives faces; polygons with more than three
//! corners are **fan-triangulated** (`a b c d` becomes `a b c`, `a c d`), which is exact for the
//! convex, planar polygons PLY writers produce, and [`PlyData::triangulated_polygons`] says how
//! many were split. Faces with fewer than three corners are an error. Every other property (lists
//! in the vertex element, anything in other elements) is skipped by its declared type.
//!
//! Untrusted input is handled defensively: the header is limited to [`MAX_HEADER_BYTES`], every
//! declared element count is checked against the bytes that follow the header before anything is
//! allocated, every face index is checked against the vertex count, and non-finite positions are
//! refused. Errors ([`PlyError`]) name the file (when read from a path), the header or ascii line,
//! the byte offset, and what was wrong.
//!
//! Writes are binary little endian by default or ascii; floats in ascii are written in Rust's
//! shortest round-trip form, so both formats round-trip bit-exactly. Writing to a path is atomic:
//! the data goes to a temporary file in the same directory, which is synced and renamed over the
//! target.

use std::fmt;
use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use glam::Vec3;

use crate::cloud::{CloudError, PointCloud};
use crate::mesh::{MeshError, TriangleMesh};

/// Longest header accepted, bytes. Real headers are a few hundred bytes; anything longer than
/// this is not a PLY file (or is hostile).
pub const MAX_HEADER_BYTES: usize = 1 << 20;

/// PLY storage format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
pub enum PlyFormat {
    /// Text, one record per line.
    Ascii,
    /// Binary, little endian (the default for writing: compact, fast, what most tools use).
    #[default]
    BinaryLittleEndian,
    /// Binary, big endian (read only).
    BinaryBigEndian,
}

impl PlyFormat {
    fn keyword(self) -> &'static str {
        match self {
            Self::Ascii => "ascii",
            Self::BinaryLittleEndian => "binary_little_endian",
            Self::BinaryBigEndian => "binary_big_endian",
        }
    }
}

/// Where in a PLY file an error was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Location {
    /// 1-based line number (header lines and ascii records).
    pub line: Option<usize>,
    /// Byte offset from the start of the file.
    pub offset: Option<u64>,
}

impl Location {
    fn at(line: usize, offset: usize) -> Self {
        Self {
            line: Some(line),
            offset: Some(offset as u64),
        }
    }

    fn byte(offset: usize) -> Self {
        Self {
            line: None,
            offset: Some(offset as u64),
        }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.line, self.offset) {
            (Some(l), Some(o)) => write!(f, "line {l} (byte {o})"),
            (Some(l), None) => write!(f, "line {l}"),
            (None, Some(o)) => write!(f, "byte {o}"),
            (None, None) => Ok(()),
        }
    }
}

/// What was wrong with a PLY file or a PLY write.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlyErrorKind {
    /// Reading or writing the file failed.
    #[error("I/O error: {0}; check the path, permissions and free space")]
    Io(#[from] io::Error),
    /// The file does not start with `ply`.
    #[error("not a PLY file: the first line must be 'ply'")]
    NotPly,
    /// The file ends before `end_header`.
    #[error("the file ends before 'end_header'; it is truncated or not a PLY file")]
    HeaderTruncated,
    /// No `end_header` within [`MAX_HEADER_BYTES`].
    #[error(
        "no 'end_header' within the first {max} bytes; this is not a PLY file limbrig can read"
    )]
    HeaderTooLong {
        /// The limit, bytes.
        max: usize,
    },
    /// A malformed header line; the message says what and how to fix it.
    #[error("{0}")]
    BadHeader(String),
    /// No `vertex` element.
    #[error("the header declares no 'vertex' element; limbrig needs one")]
    NoVertexElement,
    /// A required property is absent.
    #[error("element '{element}' has no property '{property}'; it is required")]
    MissingProperty {
        /// Element name.
        element: String,
        /// Property name.
        property: &'static str,
    },
    /// A property has a type limbrig cannot use for its meaning.
    #[error("property '{property}' of element '{element}' is {found}; limbrig needs {expected}")]
    PropertyType {
        /// Element name.
        element: String,
        /// Property name.
        property: String,
        /// The declared type.
        found: String,
        /// What is accepted.
        expected: &'static str,
    },
    /// The header's count cannot fit in the data that follows.
    #[error(
        "element '{element}' declares {count} records of at least {record_bytes} bytes, but only \
         {available} bytes remain; the file is truncated or the header count is wrong"
    )]
    CountExceedsData {
        /// Element name.
        element: String,
        /// Declared record count.
        count: u64,
        /// Smallest possible record size, bytes.
        record_bytes: u64,
        /// Bytes left in the file.
        available: u64,
    },
    /// The data ends inside an element.
    #[error(
        "the file ends in record {record} of element '{element}'; the file is truncated or the \
         header count is wrong"
    )]
    Truncated {
        /// Element name.
        element: String,
        /// 0-based record number.
        record: u64,
    },
    /// Data after the last declared record.
    #[error(
        "{bytes} bytes of unexpected data after the last element; the header counts are wrong \
         or the file was appended to"
    )]
    TrailingData {
        /// Number of surplus bytes.
        bytes: u64,
    },
    /// An ascii value does not parse as its declared type.
    #[error("'{token}' is not a valid {ty} for property '{property}'")]
    BadNumber {
        /// The offending text (shortened).
        token: String,
        /// The declared type.
        ty: &'static str,
        /// Property name.
        property: String,
    },
    /// An ascii record ends early.
    #[error("record of element '{element}' ends before property '{property}'")]
    MissingValues {
        /// Element name.
        element: String,
        /// First property without a value.
        property: String,
    },
    /// An ascii record has more values than its properties.
    #[error("record of element '{element}' has {extra} more values than its properties declare")]
    ExtraValues {
        /// Element name.
        element: String,
        /// Number of surplus values.
        extra: usize,
    },
    /// An ascii line is not text.
    #[error("the line is not ASCII text")]
    NotText,
    /// A face refers to a missing vertex.
    #[error("face {face} refers to vertex {index}, but there are {vertices} vertices")]
    IndexOutOfRange {
        /// 0-based face record.
        face: u64,
        /// The bad index.
        index: i64,
        /// Vertex count.
        vertices: u64,
    },
    /// A face with fewer than three corners.
    #[error("face {face} has {corners} corners; a face needs at least 3")]
    TooFewCorners {
        /// 0-based face record.
        face: u64,
        /// Its corner count.
        corners: u64,
    },
    /// A position is NaN or infinite.
    #[error("vertex {vertex} has a non-finite coordinate; remove or repair it")]
    NonFinite {
        /// 0-based vertex.
        vertex: u64,
    },
    /// Faces index more vertices than a u32 can address.
    #[error("{0} vertices are more than u32 face indices can address")]
    TooManyVertices(u64),
    /// A mesh was requested from a file without faces.
    #[error("the file has no 'face' element; read it as a point cloud instead")]
    NoFaceElement,
    /// The attributes given for writing disagree in length.
    #[error(transparent)]
    Cloud(#[from] CloudError),
    /// The data does not form a valid mesh.
    #[error(transparent)]
    Mesh(#[from] MeshError),
}

/// A PLY read or write error: which file, where in it, and what was wrong. (Boxed, so a
/// `Result<_, PlyError>` stays one pointer wide on the error side.)
#[derive(Debug)]
pub struct PlyError(Box<Inner>);

#[derive(Debug)]
struct Inner {
    file: Option<PathBuf>,
    location: Location,
    kind: PlyErrorKind,
}

impl PlyError {
    fn new(location: Location, kind: PlyErrorKind) -> Self {
        Self(Box::new(Inner {
            file: None,
            location,
            kind,
        }))
    }

    fn in_file(mut self, path: &Path) -> Self {
        self.0.file = Some(path.to_path_buf());
        self
    }

    fn relocated(mut self, location: Location) -> Self {
        self.0.location = location;
        self
    }

    /// The file, when the data came from (or was going to) a path.
    #[must_use]
    pub fn file(&self) -> Option<&Path> {
        self.0.file.as_deref()
    }

    /// Where in the file.
    #[must_use]
    pub fn location(&self) -> Location {
        self.0.location
    }

    /// What was wrong.
    #[must_use]
    pub fn kind(&self) -> &PlyErrorKind {
        &self.0.kind
    }
}

impl fmt::Display for PlyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.0.file {
            Some(p) => write!(f, "{}", p.display())?,
            None => f.write_str("<PLY data>")?,
        }
        if self.0.location != Location::default() {
            write!(f, ": {}", self.0.location)?;
        }
        write!(f, ": {}", self.0.kind)
    }
}

impl std::error::Error for PlyError {}

fn fail<T>(location: Location, kind: PlyErrorKind) -> Result<T, PlyError> {
    Err(PlyError::new(location, kind))
}

/// Everything limbrig reads from a PLY file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlyData {
    /// The vertices with whichever attributes the file has.
    pub cloud: PointCloud,
    /// Triangles (polygons fan-triangulated); empty without a face element.
    pub faces: Vec<[u32; 3]>,
    /// Whether the file has a `face` element (possibly with zero records).
    pub has_face_element: bool,
    /// How many polygons with more than three corners were fan-triangulated.
    pub triangulated_polygons: u64,
    /// The file's storage format.
    pub format: PlyFormat,
    /// The header's `comment` lines, without the keyword.
    pub comments: Vec<String>,
    /// Every other scalar vertex property, by name, in header order, as f32 (one per vertex).
    pub scalars: Vec<(String, Vec<f32>)>,
}

impl PlyData {
    /// The extra scalar vertex property `name`, if the file has it.
    #[must_use]
    pub fn scalar(&self, name: &str) -> Option<&[f32]> {
        self.scalars
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }

    /// The vertices and faces as a mesh (with the vertex normals, if present; colours and
    /// confidence are not part of [`TriangleMesh`] and are dropped).
    ///
    /// # Errors
    /// [`PlyErrorKind::NoFaceElement`] when the file had no face element;
    /// [`PlyErrorKind::Mesh`] if the mesh is invalid (cannot happen for data read by this module).
    pub fn into_mesh(self) -> Result<TriangleMesh, PlyError> {
        if !self.has_face_element {
            return fail(Location::default(), PlyErrorKind::NoFaceElement);
        }
        let (positions, normals, _, _) = self.cloud.into_parts();
        let wrap = |e: MeshError| PlyError::new(Location::default(), e.into());
        let mesh = TriangleMesh::new(positions, self.faces).map_err(wrap)?;
        match normals {
            Some(n) => mesh.with_normals(n).map_err(wrap),
            None => Ok(mesh),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Header.

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::I8 => "char",
            Self::U8 => "uchar",
            Self::I16 => "short",
            Self::U16 => "ushort",
            Self::I32 => "int",
            Self::U32 => "uint",
            Self::F32 => "float",
            Self::F64 => "double",
        }
    }

    fn is_integer(self) -> bool {
        !matches!(self, Self::F32 | Self::F64)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PropKind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

impl PropKind {
    fn describe(self) -> String {
        match self {
            Self::Scalar(s) => s.name().to_owned(),
            Self::List { count, item } => format!("list {} {}", count.name(), item.name()),
        }
    }
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    kind: PropKind,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
}

impl Element {
    /// Record size when every property is a scalar.
    fn fixed_stride(&self) -> Option<usize> {
        self.props
            .iter()
            .map(|p| match p.kind {
                PropKind::Scalar(s) => Some(s.size()),
                PropKind::List { .. } => None,
            })
            .sum()
    }

    /// Smallest possible binary record (lists empty).
    fn min_binary_bytes(&self) -> u64 {
        self.props
            .iter()
            .map(|p| match p.kind {
                PropKind::Scalar(s) | PropKind::List { count: s, .. } => s.size() as u64,
            })
            .sum()
    }

    fn prop(&self, name: &str) -> Option<(usize, &Property)> {
        self.props.iter().enumerate().find(|(_, p)| p.name == name)
    }
}

#[derive(Debug)]
struct Header {
    format: PlyFormat,
    elements: Vec<Element>,
    comments: Vec<String>,
    /// Byte offset of the first data byte.
    data_start: usize,
    /// Number of header lines (the first data line is `lines + 1`).
    lines: usize,
}

/// Split off one line starting at `pos`: (line without `\n`/`\r\n`, offset after the newline),
/// or `None` when there is no newline before the end.
fn next_line(data: &[u8], pos: usize) -> Option<(&[u8], usize)> {
    let rest = data.get(pos..)?;
    let nl = rest.iter().position(|&b| b == b'\n')?;
    let mut line = &rest[..nl];
    if let Some(stripped) = line.strip_suffix(b"\r") {
        line = stripped;
    }
    Some((line, pos + nl + 1))
}

fn parse_header(data: &[u8]) -> Result<Header, PlyError> {
    if !data.starts_with(b"ply") || !matches!(data.get(3), Some(b'\n' | b'\r')) {
        return fail(Location::at(1, 0), PlyErrorKind::NotPly);
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut comments = Vec::new();
    let mut pos = 0;
    let mut line_no = 0;
    loop {
        let start = pos;
        line_no += 1;
        if start > MAX_HEADER_BYTES {
            return fail(
                Location::at(line_no, start),
                PlyErrorKind::HeaderTooLong {
                    max: MAX_HEADER_BYTES,
                },
            );
        }
        let Some((raw, next)) = next_line(data, pos) else {
            let kind = if data.len() - start > MAX_HEADER_BYTES {
                PlyErrorKind::HeaderTooLong {
                    max: MAX_HEADER_BYTES,
                }
            } else {
                PlyErrorKind::HeaderTruncated
            };
            return fail(Location::at(line_no, start), kind);
        };
        pos = next;
        let here = Location::at(line_no, start);
        let bad = |msg: String| PlyError::new(here, PlyErrorKind::BadHeader(msg));
        if raw
            .iter()
            .any(|&b| !(b == b'\t' || (0x20..0x7f).contains(&b)))
        {
            return Err(bad(
                "header line contains non-ASCII or control bytes; the header must be plain text"
                    .into(),
            ));
        }
        // Checked ASCII just above, so this is valid UTF-8.
        let line = String::from_utf8_lossy(raw);
        let mut words = line.split_ascii_whitespace();
        let Some(keyword) = words.next() else {
            continue;
        };
        match keyword {
            "ply" if line_no == 1 => {}
            "comment" => {
                comments.push(line.trim_start()["comment".len()..].trim().to_owned());
            }
            "obj_info" => {}
            "format" => {
                if format.is_some() {
                    return Err(bad("a second 'format' line; keep one".into()));
                }
                let f = match words.next() {
                    Some("ascii") => PlyFormat::Ascii,
                    Some("binary_little_endian") => PlyFormat::BinaryLittleEndian,
                    Some("binary_big_endian") => PlyFormat::BinaryBigEndian,
                    other => {
                        return Err(bad(format!(
                            "unknown format {:?}; use ascii, binary_little_endian or binary_big_endian",
                            other.unwrap_or("")
                        )));
                    }
                };
                match words.next() {
                    Some("1.0" | "1") => {}
                    other => {
                        return Err(bad(format!(
                            "unsupported PLY version {:?}; only 1.0 exists",
                            other.unwrap_or("")
                        )));
                    }
                }
                format = Some(f);
            }
            "element" => {
                if format.is_none() {
                    return Err(bad("'element' before the 'format' line".into()));
                }
                let (Some(name), Some(count), None) = (words.next(), words.next(), words.next())
                else {
                    return Err(bad("expected 'element NAME COUNT'".into()));
                };
                let Ok(count) = count.parse::<u64>() else {
                    return Err(bad(format!(
                        "element count {count:?} is not a non-negative integer"
                    )));
                };
                if elements.iter().any(|e| e.name == name) {
                    return Err(bad(format!(
                        "element '{name}' is declared twice; merge the declarations"
                    )));
                }
                elements.push(Element {
                    name: name.to_owned(),
                    count,
                    props: Vec::new(),
                });
            }
            "property" => {
                let Some(element) = elements.last_mut() else {
                    return Err(bad("'property' before any 'element' line".into()));
                };
                let parts: Vec<&str> = words.collect();
                let ty = |s: &str| {
                    Scalar::parse(s).ok_or_else(|| {
                        bad(format!(
                            "unknown property type {s:?}; use char, uchar, short, ushort, int, \
                             uint, float or double"
                        ))
                    })
                };
                let (kind, name) = match parts.as_slice() {
                    ["list", count, item, name] => {
                        let count = ty(count)?;
                        if !count.is_integer() {
                            return Err(bad(format!(
                                "list count type {} must be an integer type",
                                count.name()
                            )));
                        }
                        (
                            PropKind::List {
                                count,
                                item: ty(item)?,
                            },
                            *name,
                        )
                    }
                    [t, name] if *t != "list" => (PropKind::Scalar(ty(t)?), *name),
                    _ => {
                        return Err(bad(
                            "expected 'property TYPE NAME' or 'property list COUNT_TYPE ITEM_TYPE NAME'"
                                .into(),
                        ));
                    }
                };
                if element.prop(name).is_some() {
                    return Err(bad(format!(
                        "property '{name}' is declared twice in element '{}'",
                        element.name
                    )));
                }
                element.props.push(Property {
                    name: name.to_owned(),
                    kind,
                });
            }
            "end_header" => {
                let Some(format) = format else {
                    return Err(bad("'end_header' without a 'format' line".into()));
                };
                return Ok(Header {
                    format,
                    elements,
                    comments,
                    data_start: pos,
                    lines: line_no,
                });
            }
            other => {
                return Err(bad(format!(
                    "unknown header keyword {:?}; expected format, comment, element, property or end_header",
                    shorten(other)
                )));
            }
        }
    }
}

fn shorten(s: &str) -> String {
    if s.len() <= 40 {
        s.to_owned()
    } else {
        let mut end = 40;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        format!("{}...", &s[..end])
    }
}

// ---------------------------------------------------------------------------------------------
// What the vertex and face elements mean.

/// Where each vertex attribute lives in the vertex element.
#[derive(Debug, Clone)]
struct VertexLayout {
    pos: [usize; 3],
    normal: Option<[usize; 3]>,
    color: Option<[usize; 3]>,
    confidence: Option<usize>,
    /// Other scalar properties: name and property index.
    extra: Vec<(String, usize)>,
}

fn scalar_prop(el: &Element, name: &'static str) -> Result<Option<(usize, Scalar)>, PlyError> {
    match el.prop(name) {
        None => Ok(None),
        Some((i, p)) => match p.kind {
            PropKind::Scalar(s) => Ok(Some((i, s))),
            k @ PropKind::List { .. } => fail(
                Location::default(),
                PlyErrorKind::PropertyType {
                    element: el.name.clone(),
                    property: name.to_owned(),
                    found: k.describe(),
                    expected: "a scalar",
                },
            ),
        },
    }
}

fn triple(el: &Element, names: [&'static str; 3]) -> Result<Option<[usize; 3]>, PlyError> {
    let found = [
        scalar_prop(el, names[0])?,
        scalar_prop(el, names[1])?,
        scalar_prop(el, names[2])?,
    ];
    if found.iter().all(Option::is_none) {
        return Ok(None);
    }
    let mut out = [0; 3];
    for (k, f) in found.iter().enumerate() {
        match f {
            Some((i, _)) => out[k] = *i,
            None => {
                return fail(
                    Location::default(),
                    PlyErrorKind::MissingProperty {
                        element: el.name.clone(),
                        property: names[k],
                    },
                );
            }
        }
    }
    Ok(Some(out))
}

fn vertex_layout(el: &Element) -> Result<VertexLayout, PlyError> {
    let Some(pos) = triple(el, ["x", "y", "z"])? else {
        return fail(
            Location::default(),
            PlyErrorKind::MissingProperty {
                element: el.name.clone(),
                property: "x",
            },
        );
    };
    let color = triple(el, ["red", "green", "blue"])?;
    if let Some(c) = color {
        for i in c {
            if el.props[i].kind != PropKind::Scalar(Scalar::U8) {
                return fail(
                    Location::default(),
                    PlyErrorKind::PropertyType {
                        element: el.name.clone(),
                        property: el.props[i].name.clone(),
                        found: el.props[i].kind.describe(),
                        expected: "uchar colours",
                    },
                );
            }
        }
    }
    let normal = triple(el, ["nx", "ny", "nz"])?;
    let confidence = scalar_prop(el, "confidence")?.map(|(i, _)| i);
    let mut used: Vec<usize> = pos.to_vec();
    used.extend(normal.iter().flatten());
    used.extend(color.iter().flatten());
    used.extend(confidence);
    let extra = el
        .props
        .iter()
        .enumerate()
        .filter(|(i, p)| matches!(p.kind, PropKind::Scalar(_)) && !used.contains(i))
        .map(|(i, p)| (p.name.clone(), i))
        .collect();
    Ok(VertexLayout {
        pos,
        normal,
        color,
        confidence,
        extra,
    })
}

/// Index of the face element's vertex index list.
fn face_index_prop(el: &Element) -> Result<usize, PlyError> {
    let found = el
        .prop("vertex_indices")
        .or_else(|| el.prop("vertex_index"));
    let Some((i, p)) = found else {
        return fail(
            Location::default(),
            PlyErrorKind::MissingProperty {
                element: el.name.clone(),
                property: "vertex_indices",
            },
        );
    };
    match p.kind {
        PropKind::List { item, .. } if item.is_integer() => Ok(i),
        k => fail(
            Location::default(),
            PlyErrorKind::PropertyType {
                element: el.name.clone(),
                property: p.name.clone(),
                found: k.describe(),
                expected: "a list of integers",
            },
        ),
    }
}

/// Output being filled for the vertex element.
#[derive(Debug, Default)]
struct Vertices {
    positions: Vec<Vec3>,
    normals: Option<Vec<Vec3>>,
    colors: Option<Vec<[u8; 3]>>,
    confidence: Option<Vec<f32>>,
    extra: Vec<(String, Vec<f32>)>,
}

/// Faces being collected, with fan triangulation.
#[derive(Debug)]
struct Faces {
    tris: Vec<[u32; 3]>,
    vertices: u64,
    split: u64,
    corners: Vec<u32>,
}

impl Faces {
    fn new(capacity: usize, vertices: u64) -> Self {
        Self {
            tris: Vec::with_capacity(capacity),
            vertices,
            split: 0,
            corners: Vec::new(),
        }
    }

    #[inline]
    fn index(&self, face: u64, index: i64) -> Result<u32, PlyErrorKind> {
        if index < 0 || index as u64 >= self.vertices {
            return Err(PlyErrorKind::IndexOutOfRange {
                face,
                index,
                vertices: self.vertices,
            });
        }
        // `vertices <= u32::MAX + 1` is checked before faces are read, so this fits.
        Ok(index as u32)
    }

    /// Fan-triangulate the collected corners of face `face`.
    fn finish_polygon(&mut self, face: u64) -> Result<(), PlyErrorKind> {
        let c = &self.corners;
        if c.len() < 3 {
            return Err(PlyErrorKind::TooFewCorners {
                face,
                corners: c.len() as u64,
            });
        }
        if c.len() > 3 {
            self.split += 1;
        }
        for k in 1..c.len() - 1 {
            self.tris.push([c[0], c[k], c[k + 1]]);
        }
        self.corners.clear();
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Reading.

/// Read a PLY file: vertices with their attributes, and faces if any.
///
/// # Errors
/// [`PlyError`] naming the file, the line or byte offset, and the problem.
pub fn read_ply(path: impl AsRef<Path>) -> Result<PlyData, PlyError> {
    let path = path.as_ref();
    let bytes =
        fs::read(path).map_err(|e| PlyError::new(Location::default(), e.into()).in_file(path))?;
    parse_ply(&bytes).map_err(|e| e.in_file(path))
}

/// Read a PLY file as a point cloud (faces, if any, are ignored).
///
/// # Errors
/// As [`read_ply`].
pub fn read_ply_cloud(path: impl AsRef<Path>) -> Result<PointCloud, PlyError> {
    Ok(read_ply(path)?.cloud)
}

/// Read a PLY file as a triangle mesh (vertex normals kept; colours and confidence dropped).
///
/// # Errors
/// As [`read_ply`], plus [`PlyErrorKind::NoFaceElement`] for a file without faces.
pub fn read_ply_mesh(path: impl AsRef<Path>) -> Result<TriangleMesh, PlyError> {
    let path = path.as_ref();
    read_ply(path)?.into_mesh().map_err(|e| e.in_file(path))
}

/// Parse PLY data held in memory. Errors carry no file name; [`read_ply`] adds it.
///
/// # Errors
/// [`PlyError`] naming the line or byte offset and the problem.
pub fn parse_ply(data: &[u8]) -> Result<PlyData, PlyError> {
    let header = parse_header(data)?;
    let end_of_header = Location::at(header.lines, header.data_start);
    let at_header = |e: PlyError| e.relocated(end_of_header);
    let Some(vertex_el) = header.elements.iter().position(|e| e.name == "vertex") else {
        return fail(end_of_header, PlyErrorKind::NoVertexElement);
    };
    let layout = vertex_layout(&header.elements[vertex_el]).map_err(at_header)?;
    let vertex_count = header.elements[vertex_el].count;
    let face_el = header.elements.iter().position(|e| e.name == "face");
    let face_prop = match face_el {
        Some(i) => {
            let p = face_index_prop(&header.elements[i]).map_err(at_header)?;
            if header.elements[i].count > 0 && vertex_count > u64::from(u32::MAX) + 1 {
                return fail(end_of_header, PlyErrorKind::TooManyVertices(vertex_count));
            }
            Some(p)
        }
        None => None,
    };
    check_counts(&header, data.len())?;

    let mut verts = Vertices::default();
    let mut faces = Faces::new(0, vertex_count);
    match header.format {
        PlyFormat::Ascii => {
            let mut r = AsciiReader {
                data,
                pos: header.data_start,
                line: header.lines,
            };
            for (i, el) in header.elements.iter().enumerate() {
                if i == vertex_el {
                    verts = r.vertices(el, &layout)?;
                } else if Some(i) == face_el {
                    faces = Faces::new(el.count as usize, vertex_count);
                    r.faces(el, face_prop.unwrap_or(0), &mut faces)?;
                } else {
                    r.skip(el)?;
                }
            }
            r.finish()?;
        }
        PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
            let big = header.format == PlyFormat::BinaryBigEndian;
            let mut pos = header.data_start;
            for (i, el) in header.elements.iter().enumerate() {
                if i == vertex_el {
                    let (v, next) = binary_vertices(data, pos, el, &layout, big)?;
                    verts = v;
                    pos = next;
                } else if Some(i) == face_el {
                    faces = Faces::new(el.count as usize, vertex_count);
                    pos = binary_faces(data, pos, el, face_prop.unwrap_or(0), big, &mut faces)?;
                } else {
                    pos = binary_skip(data, pos, el, big)?;
                }
            }
            if pos < data.len() {
                return fail(
                    Location::byte(pos),
                    PlyErrorKind::TrailingData {
                        bytes: (data.len() - pos) as u64,
                    },
                );
            }
        }
    }

    let no_loc = |e: CloudError| PlyError::new(end_of_header, e.into());
    let mut cloud = PointCloud::new(verts.positions);
    if let Some(n) = verts.normals {
        cloud = cloud.with_normals(n).map_err(no_loc)?;
    }
    if let Some(c) = verts.colors {
        cloud = cloud.with_colors(c).map_err(no_loc)?;
    }
    if let Some(c) = verts.confidence {
        cloud = cloud.with_confidence(c).map_err(no_loc)?;
    }
    Ok(PlyData {
        cloud,
        faces: faces.tris,
        has_face_element: face_el.is_some(),
        triangulated_polygons: faces.split,
        format: header.format,
        comments: header.comments,
        scalars: verts.extra,
    })
}

/// Check every declared count against the bytes after the header, before allocating anything.
/// Binary records take at least their scalar sizes (lists empty); ascii records take at least
/// two bytes per property (a digit and a separator).
fn check_counts(header: &Header, len: usize) -> Result<(), PlyError> {
    let available = (len - header.data_start) as u64;
    let mut need: u64 = 0;
    for el in &header.elements {
        let record_bytes = match header.format {
            PlyFormat::Ascii => 2 * el.props.len() as u64,
            _ => el.min_binary_bytes(),
        };
        let total = el
            .count
            .checked_mul(record_bytes)
            .and_then(|t| t.checked_add(need));
        // An ascii file may lack its final newline: allow one byte of slack.
        let slack = u64::from(header.format == PlyFormat::Ascii);
        match total {
            Some(t) if t <= available + slack => need = t,
            _ => {
                let offset = header.data_start as u64 + need.min(available);
                return Err(PlyError::new(
                    Location {
                        line: None,
                        offset: Some(offset),
                    },
                    PlyErrorKind::CountExceedsData {
                        element: el.name.clone(),
                        count: el.count,
                        record_bytes,
                        available: available - need.min(available),
                    },
                ));
            }
        }
    }
    Ok(())
}

// --- binary ----------------------------------------------------------------------------------

#[inline(always)]
fn bytes_at<const N: usize>(rec: &[u8], offset: usize) -> [u8; N] {
    let mut b = [0u8; N];
    b.copy_from_slice(&rec[offset..offset + N]);
    b
}

/// Read one scalar as f64 (exact for every PLY type). `rec[offset..]` must hold the value.
#[inline(always)]
fn read_scalar(rec: &[u8], offset: usize, ty: Scalar, big: bool) -> f64 {
    macro_rules! rd {
        ($t:ty, $n:literal) => {{
            let b = bytes_at::<$n>(rec, offset);
            f64::from(if big {
                <$t>::from_be_bytes(b)
            } else {
                <$t>::from_le_bytes(b)
            })
        }};
    }
    match ty {
        Scalar::I8 => rd!(i8, 1),
        Scalar::U8 => rd!(u8, 1),
        Scalar::I16 => rd!(i16, 2),
        Scalar::U16 => rd!(u16, 2),
        Scalar::I32 => rd!(i32, 4),
        Scalar::U32 => rd!(u32, 4),
        Scalar::F32 => rd!(f32, 4),
        Scalar::F64 => rd!(f64, 8),
    }
}

/// Read one integer scalar (for list counts and indices). Floats are never passed here.
#[inline(always)]
fn read_int(rec: &[u8], offset: usize, ty: Scalar, big: bool) -> i64 {
    read_scalar(rec, offset, ty, big) as i64
}

/// Call `sink(record, value)` for one scalar column of fixed-stride records. The type and byte
/// order are matched once per column, not per value.
fn column(
    data: &[u8],
    stride: usize,
    offset: usize,
    ty: Scalar,
    big: bool,
    mut sink: impl FnMut(usize, f64),
) {
    macro_rules! go {
        ($t:ty, $n:literal) => {{
            if big {
                for (i, rec) in data.chunks_exact(stride).enumerate() {
                    sink(
                        i,
                        f64::from(<$t>::from_be_bytes(bytes_at::<$n>(rec, offset))),
                    );
                }
            } else {
                for (i, rec) in data.chunks_exact(stride).enumerate() {
                    sink(
                        i,
                        f64::from(<$t>::from_le_bytes(bytes_at::<$n>(rec, offset))),
                    );
                }
            }
        }};
    }
    match ty {
        Scalar::I8 => go!(i8, 1),
        Scalar::U8 => go!(u8, 1),
        Scalar::I16 => go!(i16, 2),
        Scalar::U16 => go!(u16, 2),
        Scalar::I32 => go!(i32, 4),
        Scalar::U32 => go!(u32, 4),
        Scalar::F32 => go!(f32, 4),
        Scalar::F64 => go!(f64, 8),
    }
}

fn f32_triple<const BIG: bool>(data: &[u8], stride: usize, o: [usize; 3]) -> Vec<Vec3> {
    let rd = |rec: &[u8], off: usize| {
        let b = bytes_at::<4>(rec, off);
        if BIG {
            f32::from_be_bytes(b)
        } else {
            f32::from_le_bytes(b)
        }
    };
    data.chunks_exact(stride)
        .map(|rec| Vec3::new(rd(rec, o[0]), rd(rec, o[1]), rd(rec, o[2])))
        .collect()
}

/// Three scalar columns as `Vec3`s: one pass when all are f32 (the common case), else one pass
/// per column.
fn vec3_columns(
    data: &[u8],
    stride: usize,
    o: [usize; 3],
    ty: [Scalar; 3],
    big: bool,
) -> Vec<Vec3> {
    if ty == [Scalar::F32; 3] {
        return if big {
            f32_triple::<true>(data, stride, o)
        } else {
            f32_triple::<false>(data, stride, o)
        };
    }
    let mut out = vec![Vec3::ZERO; data.len() / stride];
    for k in 0..3 {
        column(data, stride, o[k], ty[k], big, |i, v| out[i][k] = v as f32);
    }
    out
}

/// Byte offset of each property within a fixed-stride record.
fn prop_offsets(el: &Element) -> Vec<(usize, Scalar)> {
    let mut off = 0;
    el.props
        .iter()
        .map(|p| {
            let s = match p.kind {
                PropKind::Scalar(s) => s,
                // Only called on fixed-stride (scalar-only) layouts.
                PropKind::List { count, .. } => count,
            };
            let here = off;
            off += s.size();
            (here, s)
        })
        .collect()
}

/// Size in bytes of the record starting at `pos`, or the record's truncation error.
#[inline]
fn binary_record_len(
    data: &[u8],
    pos: usize,
    el: &Element,
    record: u64,
    big: bool,
) -> Result<usize, PlyError> {
    let truncated = || {
        PlyError::new(
            Location::byte(pos),
            PlyErrorKind::Truncated {
                element: el.name.clone(),
                record,
            },
        )
    };
    let mut len = 0usize;
    for p in &el.props {
        match p.kind {
            PropKind::Scalar(s) => len += s.size(),
            PropKind::List { count, item } => {
                if data.len() < pos + len + count.size() {
                    return Err(truncated());
                }
                let n = read_int(data, pos + len, count, big);
                if n < 0 {
                    return fail(
                        Location::byte(pos + len),
                        PlyErrorKind::BadHeader(format!(
                            "list '{}' in record {record} of element '{}' has negative length {n}",
                            p.name, el.name
                        )),
                    );
                }
                len += count.size();
                let items = (n as u64)
                    .checked_mul(item.size() as u64)
                    .filter(|&b| b <= (data.len() - pos - len) as u64)
                    .ok_or_else(truncated)?;
                len += items as usize;
            }
        }
    }
    if data.len() - pos < len {
        return Err(truncated());
    }
    Ok(len)
}

fn binary_skip(data: &[u8], pos: usize, el: &Element, big: bool) -> Result<usize, PlyError> {
    if let Some(stride) = el.fixed_stride() {
        // check_counts proved count * stride fits.
        return Ok(pos + el.count as usize * stride);
    }
    let mut pos = pos;
    for r in 0..el.count {
        pos += binary_record_len(data, pos, el, r, big)?;
    }
    Ok(pos)
}

fn binary_vertices(
    data: &[u8],
    pos: usize,
    el: &Element,
    layout: &VertexLayout,
    big: bool,
) -> Result<(Vertices, usize), PlyError> {
    let n = el.count as usize;
    // Scalar-only records are read in place. With list properties (rare), the scalars are first
    // compacted into fixed-stride records; the list contents are dropped.
    let compacted;
    let (records, stride, offsets, end) = if let Some(stride) = el.fixed_stride() {
        let end = pos + n * stride; // check_counts proved this fits
        (&data[pos..end], stride, prop_offsets(el), end)
    } else {
        let scalars: Vec<Property> = el
            .props
            .iter()
            .filter(|p| matches!(p.kind, PropKind::Scalar(_)))
            .cloned()
            .collect();
        let compact_el = Element {
            name: el.name.clone(),
            count: el.count,
            props: scalars,
        };
        let stride = compact_el.fixed_stride().unwrap_or(0);
        // n * stride <= n * min_binary_bytes <= file size (check_counts).
        let mut buf = Vec::with_capacity(n * stride);
        let mut at = pos;
        for r in 0..el.count {
            let len = binary_record_len(data, at, el, r, big)?;
            let mut o = at;
            for p in &el.props {
                match p.kind {
                    PropKind::Scalar(s) => {
                        buf.extend_from_slice(&data[o..o + s.size()]);
                        o += s.size();
                    }
                    PropKind::List { count, item } => {
                        let k = read_int(data, o, count, big) as usize;
                        o += count.size() + k * item.size();
                    }
                }
            }
            at += len;
        }
        // Map each original property index to its offset in the compacted record.
        let mut offsets = Vec::with_capacity(el.props.len());
        let mut off = 0;
        for p in &el.props {
            match p.kind {
                PropKind::Scalar(s) => {
                    offsets.push((off, s));
                    off += s.size();
                }
                PropKind::List { count, .. } => offsets.push((usize::MAX, count)),
            }
        }
        compacted = buf;
        (&compacted[..], stride, offsets, at)
    };
    let fields = |idx: [usize; 3]| (idx.map(|i| offsets[i].0), idx.map(|i| offsets[i].1));
    let mut v = Vertices::default();
    if n == 0 {
        v.normals = layout.normal.map(|_| Vec::new());
        v.colors = layout.color.map(|_| Vec::new());
        v.confidence = layout.confidence.map(|_| Vec::new());
        v.extra = layout
            .extra
            .iter()
            .map(|(name, _)| (name.clone(), Vec::new()))
            .collect();
        return Ok((v, end));
    }
    let (o, t) = fields(layout.pos);
    v.positions = vec3_columns(records, stride, o, t, big);
    if let Some(bad) = v.positions.iter().position(|p| !p.is_finite()) {
        let offset = if el.fixed_stride().is_some() {
            pos + bad * stride
        } else {
            pos
        };
        return fail(
            Location::byte(offset),
            PlyErrorKind::NonFinite { vertex: bad as u64 },
        );
    }
    if let Some(idx) = layout.normal {
        let (o, t) = fields(idx);
        v.normals = Some(vec3_columns(records, stride, o, t, big));
    }
    if let Some(idx) = layout.color {
        let mut c = vec![[0u8; 3]; n];
        for (k, i) in idx.into_iter().enumerate() {
            // uchar columns (checked by vertex_layout): the value is an exact u8.
            column(records, stride, offsets[i].0, offsets[i].1, big, |r, x| {
                c[r][k] = x as u8
            });
        }
        v.colors = Some(c);
    }
    if let Some(i) = layout.confidence {
        let mut c = vec![0f32; n];
        column(records, stride, offsets[i].0, offsets[i].1, big, |r, x| {
            c[r] = x as f32
        });
        v.confidence = Some(c);
    }
    for (name, i) in &layout.extra {
        let mut c = vec![0f32; n];
        column(
            records,
            stride,
            offsets[*i].0,
            offsets[*i].1,
            big,
            |r, x| c[r] = x as f32,
        );
        v.extra.push((name.clone(), c));
    }
    Ok((v, end))
}

fn binary_faces(
    data: &[u8],
    pos: usize,
    el: &Element,
    index_prop: usize,
    big: bool,
    faces: &mut Faces,
) -> Result<usize, PlyError> {
    let mut pos = pos;
    let at = |pos: usize, kind: PlyErrorKind| PlyError::new(Location::byte(pos), kind);
    // Fast path: the face element is just `list uchar int|uint vertex_indices` of triangles.
    let fast = el.props.len() == 1
        && matches!(
            el.props[0].kind,
            PropKind::List {
                count: Scalar::U8,
                item: Scalar::I32 | Scalar::U32
            }
        );
    let signed = matches!(
        el.props[0].kind,
        PropKind::List {
            item: Scalar::I32,
            ..
        }
    );
    for r in 0..el.count {
        if fast {
            if let Some(rec) = data.get(pos..pos + 13) {
                if rec[0] == 3 {
                    let mut tri = [0u32; 3];
                    for (k, t) in tri.iter_mut().enumerate() {
                        let b = bytes_at::<4>(rec, 1 + 4 * k);
                        let raw = if big {
                            u32::from_be_bytes(b)
                        } else {
                            u32::from_le_bytes(b)
                        };
                        let index = if signed {
                            i64::from(raw as i32)
                        } else {
                            i64::from(raw)
                        };
                        *t = faces.index(r, index).map_err(|e| at(pos + 1 + 4 * k, e))?;
                    }
                    faces.tris.push(tri);
                    pos += 13;
                    continue;
                }
            }
        }
        let len = binary_record_len(data, pos, el, r, big)?;
        let mut o = pos;
        for (pi, p) in el.props.iter().enumerate() {
            match p.kind {
                PropKind::Scalar(s) => o += s.size(),
                PropKind::List { count, item } => {
                    let k = read_int(data, o, count, big) as usize;
                    o += count.size();
                    if pi == index_prop {
                        for _ in 0..k {
                            let index = read_int(data, o, item, big);
                            let i = faces.index(r, index).map_err(|e| at(o, e))?;
                            faces.corners.push(i);
                            o += item.size();
                        }
                        faces.finish_polygon(r).map_err(|e| at(pos, e))?;
                    } else {
                        o += k * item.size();
                    }
                }
            }
        }
        pos += len;
    }
    Ok(pos)
}

// --- ascii -----------------------------------------------------------------------------------

/// What a vertex property is used for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slot {
    Pos(usize),
    Normal(usize),
    Color(usize),
    Confidence,
    /// The i-th named extra scalar.
    Extra(usize),
    Skip,
}

struct AsciiReader<'a> {
    data: &'a [u8],
    pos: usize,
    /// Number of the last line consumed.
    line: usize,
}

impl<'a> AsciiReader<'a> {
    fn here(&self) -> Location {
        Location::at(self.line, self.pos)
    }

    /// The next non-blank line as text, with its location; `None` at the end of the data.
    fn next_record(&mut self) -> Result<Option<(&'a str, Location)>, PlyError> {
        loop {
            if self.pos >= self.data.len() {
                return Ok(None);
            }
            let start = self.pos;
            let (raw, next) = match next_line(self.data, self.pos) {
                Some(x) => x,
                None => (&self.data[self.pos..], self.data.len()),
            };
            self.pos = next;
            self.line += 1;
            let loc = Location::at(self.line, start);
            let Ok(text) = std::str::from_utf8(raw) else {
                return fail(loc, PlyErrorKind::NotText);
            };
            if !text.trim().is_empty() {
                return Ok(Some((text, loc)));
            }
        }
    }

    fn record(&mut self, el: &Element, r: u64) -> Result<(&'a str, Location), PlyError> {
        match self.next_record()? {
            Some(x) => Ok(x),
            None => fail(
                self.here(),
                PlyErrorKind::Truncated {
                    element: el.name.clone(),
                    record: r,
                },
            ),
        }
    }

    fn vertices(&mut self, el: &Element, layout: &VertexLayout) -> Result<Vertices, PlyError> {
        let n = el.count as usize; // bounded by check_counts
        let mut slots = vec![Slot::Skip; el.props.len()];
        for k in 0..3 {
            slots[layout.pos[k]] = Slot::Pos(k);
            if let Some(i) = layout.normal {
                slots[i[k]] = Slot::Normal(k);
            }
            if let Some(i) = layout.color {
                slots[i[k]] = Slot::Color(k);
            }
        }
        if let Some(i) = layout.confidence {
            slots[i] = Slot::Confidence;
        }
        for (j, (_, i)) in layout.extra.iter().enumerate() {
            slots[*i] = Slot::Extra(j);
        }
        let mut v = Vertices {
            positions: Vec::with_capacity(n),
            normals: layout.normal.map(|_| Vec::with_capacity(n)),
            colors: layout.color.map(|_| Vec::with_capacity(n)),
            confidence: layout.confidence.map(|_| Vec::with_capacity(n)),
            extra: layout
                .extra
                .iter()
                .map(|(name, _)| (name.clone(), Vec::with_capacity(n)))
                .collect(),
        };
        for r in 0..el.count {
            if el.props.is_empty() {
                break;
            }
            let (text, loc) = self.record(el, r)?;
            let mut tokens = text.split_ascii_whitespace();
            let (mut p, mut nrm, mut col, mut conf) = ([0f32; 3], [0f32; 3], [0u8; 3], 0f32);
            for (prop, slot) in el.props.iter().zip(&slots) {
                match prop.kind {
                    PropKind::Scalar(s) => {
                        let x = parse_value(&mut tokens, el, prop, s, loc)?;
                        match *slot {
                            Slot::Pos(k) => p[k] = x as f32,
                            Slot::Normal(k) => nrm[k] = x as f32,
                            Slot::Color(k) => col[k] = x as u8,
                            Slot::Confidence => conf = x as f32,
                            Slot::Extra(j) => v.extra[j].1.push(x as f32),
                            Slot::Skip => {}
                        }
                    }
                    PropKind::List { count, item } => {
                        let k = parse_count(&mut tokens, el, prop, count, loc)?;
                        for _ in 0..k {
                            parse_value(&mut tokens, el, prop, item, loc)?;
                        }
                    }
                }
            }
            no_extra(tokens, el, loc)?;
            let p = Vec3::from_array(p);
            if !p.is_finite() {
                return fail(loc, PlyErrorKind::NonFinite { vertex: r });
            }
            v.positions.push(p);
            if let Some(n) = &mut v.normals {
                n.push(Vec3::from_array(nrm));
            }
            if let Some(c) = &mut v.colors {
                c.push(col);
            }
            if let Some(c) = &mut v.confidence {
                c.push(conf);
            }
        }
        Ok(v)
    }

    fn faces(
        &mut self,
        el: &Element,
        index_prop: usize,
        faces: &mut Faces,
    ) -> Result<(), PlyError> {
        for r in 0..el.count {
            if el.props.is_empty() {
                break;
            }
            let (text, loc) = self.record(el, r)?;
            let mut tokens = text.split_ascii_whitespace();
            for (pi, prop) in el.props.iter().enumerate() {
                match prop.kind {
                    PropKind::Scalar(s) => {
                        parse_value(&mut tokens, el, prop, s, loc)?;
                    }
                    PropKind::List { count, item } => {
                        let k = parse_count(&mut tokens, el, prop, count, loc)?;
                        for _ in 0..k {
                            let x = parse_value(&mut tokens, el, prop, item, loc)?;
                            if pi == index_prop {
                                let i = faces
                                    .index(r, x as i64)
                                    .map_err(|e| PlyError::new(loc, e))?;
                                faces.corners.push(i);
                            }
                        }
                        if pi == index_prop {
                            faces.finish_polygon(r).map_err(|e| PlyError::new(loc, e))?;
                        }
                    }
                }
            }
            no_extra(tokens, el, loc)?;
        }
        Ok(())
    }

    fn skip(&mut self, el: &Element) -> Result<(), PlyError> {
        for r in 0..el.count {
            if el.props.is_empty() {
                break;
            }
            let (text, loc) = self.record(el, r)?;
            let mut tokens = text.split_ascii_whitespace();
            for prop in &el.props {
                match prop.kind {
                    PropKind::Scalar(s) => {
                        parse_value(&mut tokens, el, prop, s, loc)?;
                    }
                    PropKind::List { count, item } => {
                        let k = parse_count(&mut tokens, el, prop, count, loc)?;
                        for _ in 0..k {
                            parse_value(&mut tokens, el, prop, item, loc)?;
                        }
                    }
                }
            }
            no_extra(tokens, el, loc)?;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), PlyError> {
        let start = self.pos;
        if let Some((_, loc)) = self.next_record()? {
            return fail(
                loc,
                PlyErrorKind::TrailingData {
                    bytes: (self.data.len() - start) as u64,
                },
            );
        }
        Ok(())
    }
}

fn no_extra<'a>(
    tokens: impl Iterator<Item = &'a str>,
    el: &Element,
    loc: Location,
) -> Result<(), PlyError> {
    let extra = tokens.count();
    if extra > 0 {
        return fail(
            loc,
            PlyErrorKind::ExtraValues {
                element: el.name.clone(),
                extra,
            },
        );
    }
    Ok(())
}

/// Parse one ascii value as its declared type, returned as f64 (exact for every PLY type; a
/// `float` is parsed as f32 directly, so no double rounding).
fn parse_value<'a>(
    tokens: &mut impl Iterator<Item = &'a str>,
    el: &Element,
    prop: &Property,
    ty: Scalar,
    loc: Location,
) -> Result<f64, PlyError> {
    let Some(tok) = tokens.next() else {
        return fail(
            loc,
            PlyErrorKind::MissingValues {
                element: el.name.clone(),
                property: prop.name.clone(),
            },
        );
    };
    let value = match ty {
        Scalar::F32 => tok.parse::<f32>().ok().map(f64::from),
        Scalar::F64 => tok.parse::<f64>().ok(),
        int => tok
            .parse::<i64>()
            .ok()
            .filter(|&i| in_range(i, int))
            .map(|i| i as f64),
    };
    value.ok_or_else(|| {
        PlyError::new(
            loc,
            PlyErrorKind::BadNumber {
                token: shorten(tok),
                ty: ty.name(),
                property: prop.name.clone(),
            },
        )
    })
}

fn in_range(i: i64, ty: Scalar) -> bool {
    let (lo, hi) = match ty {
        Scalar::I8 => (i64::from(i8::MIN), i64::from(i8::MAX)),
        Scalar::U8 => (0, i64::from(u8::MAX)),
        Scalar::I16 => (i64::from(i16::MIN), i64::from(i16::MAX)),
        Scalar::U16 => (0, i64::from(u16::MAX)),
        Scalar::I32 => (i64::from(i32::MIN), i64::from(i32::MAX)),
        Scalar::U32 => (0, i64::from(u32::MAX)),
        Scalar::F32 | Scalar::F64 => return true,
    };
    (lo..=hi).contains(&i)
}

fn parse_count<'a>(
    tokens: &mut impl Iterator<Item = &'a str>,
    el: &Element,
    prop: &Property,
    ty: Scalar,
    loc: Location,
) -> Result<u64, PlyError> {
    let n = parse_value(tokens, el, prop, ty, loc)?;
    if n < 0.0 {
        return fail(
            loc,
            PlyErrorKind::BadNumber {
                token: format!("{n}"),
                ty: "list length",
                property: prop.name.clone(),
            },
        );
    }
    // The line holds the items, so a count beyond the token count fails as MissingValues.
    Ok(n as u64)
}

// ---------------------------------------------------------------------------------------------
// Writing.

/// Borrowed vertex attributes to write. Build one with [`PlyVertices::from_cloud`] or
/// [`PlyVertices::from_mesh`], or fill the fields directly.
#[derive(Debug, Clone, Copy, Default)]
pub struct PlyVertices<'a> {
    /// Positions, metres.
    pub positions: &'a [Vec3],
    /// Normals (one per position).
    pub normals: Option<&'a [Vec3]>,
    /// RGB8 colours (one per position).
    pub colors: Option<&'a [[u8; 3]]>,
    /// Confidence (one per position).
    pub confidence: Option<&'a [f32]>,
    /// Extra named scalars (one value per position each), written as `property float NAME`.
    pub scalars: &'a [(&'a str, &'a [f32])],
}

impl<'a> PlyVertices<'a> {
    /// All attributes of a cloud.
    #[must_use]
    pub fn from_cloud(cloud: &'a PointCloud) -> Self {
        Self {
            positions: cloud.positions(),
            normals: cloud.normals(),
            colors: cloud.colors(),
            confidence: cloud.confidence(),
            scalars: &[],
        }
    }

    /// A mesh's vertices and normals.
    #[must_use]
    pub fn from_mesh(mesh: &'a TriangleMesh) -> Self {
        Self {
            positions: mesh.vertices(),
            normals: mesh.normals(),
            colors: None,
            confidence: None,
            scalars: &[],
        }
    }

    fn check(&self, faces: &[[u32; 3]]) -> Result<(), PlyError> {
        let n = self.positions.len();
        let lens = [
            ("normals", self.normals.map(<[Vec3]>::len)),
            ("colors", self.colors.map(<[[u8; 3]]>::len)),
            ("confidence", self.confidence.map(<[f32]>::len)),
        ];
        for (attribute, len) in lens {
            if let Some(got) = len.filter(|&l| l != n) {
                return fail(
                    Location::default(),
                    CloudError::AttributeLength {
                        attribute,
                        expected: n,
                        got,
                    }
                    .into(),
                );
            }
        }
        const RESERVED: [&str; 10] = [
            "x",
            "y",
            "z",
            "nx",
            "ny",
            "nz",
            "red",
            "green",
            "blue",
            "confidence",
        ];
        for (k, (name, values)) in self.scalars.iter().enumerate() {
            let bad_name = name.is_empty()
                || !name.chars().all(|c| c.is_ascii_graphic())
                || RESERVED.contains(name)
                || self.scalars[..k].iter().any(|(other, _)| other == name);
            if bad_name {
                return fail(
                    Location::default(),
                    PlyErrorKind::BadHeader(format!(
                        "extra vertex property name {name:?} is empty, not plain ASCII, \
                         reserved or repeated; choose another name"
                    )),
                );
            }
            if values.len() != n {
                return fail(
                    Location::default(),
                    CloudError::AttributeLength {
                        attribute: "extra scalar",
                        expected: n,
                        got: values.len(),
                    }
                    .into(),
                );
            }
        }
        if let Some(v) = self.positions.iter().position(|p| !p.is_finite()) {
            return fail(
                Location::default(),
                PlyErrorKind::NonFinite { vertex: v as u64 },
            );
        }
        for (f, t) in faces.iter().enumerate() {
            if let Some(&i) = t.iter().find(|&&i| i as usize >= n) {
                return fail(
                    Location::default(),
                    PlyErrorKind::IndexOutOfRange {
                        face: f as u64,
                        index: i64::from(i),
                        vertices: n as u64,
                    },
                );
            }
        }
        Ok(())
    }
}

/// Encode vertices (and triangles, if any) as PLY into a writer. Pass an empty `faces` slice for
/// a point cloud (no face element is written).
///
/// # Errors
/// [`PlyErrorKind::Io`] from the writer; [`PlyErrorKind::Cloud`] for attribute lengths that
/// differ from the positions; [`PlyErrorKind::NonFinite`] for a NaN/infinite position;
/// [`PlyErrorKind::IndexOutOfRange`] for a bad face; [`PlyErrorKind::BadHeader`] for
/// [`PlyFormat::BinaryBigEndian`], which is not written.
pub fn encode_ply<W: Write>(
    mut w: W,
    v: PlyVertices<'_>,
    faces: &[[u32; 3]],
    format: PlyFormat,
) -> Result<(), PlyError> {
    v.check(faces)?;
    if format == PlyFormat::BinaryBigEndian {
        return fail(
            Location::default(),
            PlyErrorKind::BadHeader(
                "writing binary_big_endian is not supported; write binary_little_endian".into(),
            ),
        );
    }
    let io = |e: io::Error| PlyError::new(Location::default(), e.into());
    let n = v.positions.len();
    let mut head = format!(
        "ply\nformat {} 1.0\ncomment written by limbrig\nelement vertex {n}\n\
         property float x\nproperty float y\nproperty float z\n",
        format.keyword()
    );
    if v.normals.is_some() {
        head.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if v.colors.is_some() {
        head.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    if v.confidence.is_some() {
        head.push_str("property float confidence\n");
    }
    for (name, _) in v.scalars {
        head.push_str(&format!("property float {name}\n"));
    }
    // Indices as `int` (the convention every reader knows) unless they do not fit.
    let index_type = if n > i32::MAX as usize { "uint" } else { "int" };
    if !faces.is_empty() {
        head.push_str(&format!(
            "element face {}\nproperty list uchar {index_type} vertex_indices\n",
            faces.len()
        ));
    }
    head.push_str("end_header\n");
    w.write_all(head.as_bytes()).map_err(io)?;

    const FLUSH: usize = 1 << 16;
    let mut buf: Vec<u8> = Vec::with_capacity(FLUSH + 256);
    let ascii = format == PlyFormat::Ascii;
    let mut line = String::with_capacity(128);
    for i in 0..n {
        if ascii {
            use std::fmt::Write as _;
            let s = &mut line;
            s.clear();
            let p = v.positions[i];
            // `{}` on f32 is the shortest decimal that parses back to the same bits.
            let _ = write!(s, "{} {} {}", p.x, p.y, p.z);
            if let Some(nr) = v.normals {
                let q = nr[i];
                let _ = write!(s, " {} {} {}", q.x, q.y, q.z);
            }
            if let Some(c) = v.colors {
                let _ = write!(s, " {} {} {}", c[i][0], c[i][1], c[i][2]);
            }
            if let Some(c) = v.confidence {
                let _ = write!(s, " {}", c[i]);
            }
            for (_, c) in v.scalars {
                let _ = write!(s, " {}", c[i]);
            }
            s.push('\n');
            buf.extend_from_slice(s.as_bytes());
        } else {
            for x in v.positions[i].to_array() {
                buf.extend_from_slice(&x.to_le_bytes());
            }
            if let Some(nr) = v.normals {
                for x in nr[i].to_array() {
                    buf.extend_from_slice(&x.to_le_bytes());
                }
            }
            if let Some(c) = v.colors {
                buf.extend_from_slice(&c[i]);
            }
            if let Some(c) = v.confidence {
                buf.extend_from_slice(&c[i].to_le_bytes());
            }
            for (_, c) in v.scalars {
                buf.extend_from_slice(&c[i].to_le_bytes());
            }
        }
        if buf.len() >= FLUSH {
            w.write_all(&buf).map_err(io)?;
            buf.clear();
        }
    }
    for t in faces {
        if ascii {
            buf.extend_from_slice(format!("3 {} {} {}\n", t[0], t[1], t[2]).as_bytes());
        } else {
            buf.push(3);
            for i in t {
                buf.extend_from_slice(&i.to_le_bytes());
            }
        }
        if buf.len() >= FLUSH {
            w.write_all(&buf).map_err(io)?;
            buf.clear();
        }
    }
    w.write_all(&buf).map_err(io)?;
    w.flush().map_err(io)
}

/// Write vertices and triangles to a PLY file atomically (temporary file in the same directory,
/// synced, then renamed over `path`).
///
/// # Errors
/// As [`encode_ply`], naming the file.
pub fn write_ply(
    path: impl AsRef<Path>,
    v: PlyVertices<'_>,
    faces: &[[u32; 3]],
    format: PlyFormat,
) -> Result<(), PlyError> {
    let path = path.as_ref();
    v.check(faces).map_err(|e| e.in_file(path))?;
    write_atomic(path, |w| encode_ply(w, v, faces, format)).map_err(|e| e.in_file(path))
}

/// Write a point cloud with all its attributes.
///
/// # Errors
/// As [`write_ply`].
pub fn write_ply_cloud(
    path: impl AsRef<Path>,
    cloud: &PointCloud,
    format: PlyFormat,
) -> Result<(), PlyError> {
    write_ply(path, PlyVertices::from_cloud(cloud), &[], format)
}

/// Write a triangle mesh (vertices, normals if present, faces).
///
/// # Errors
/// As [`write_ply`].
pub fn write_ply_mesh(
    path: impl AsRef<Path>,
    mesh: &TriangleMesh,
    format: PlyFormat,
) -> Result<(), PlyError> {
    write_ply(path, PlyVertices::from_mesh(mesh), mesh.triangles(), format)
}

/// Write through `body` into a temporary sibling of `path`, sync it, and rename it over `path`
/// ([`crate::fsio::write_atomic_with`]).
fn write_atomic(
    path: &Path,
    body: impl FnOnce(&mut BufWriter<File>) -> Result<(), PlyError>,
) -> Result<(), PlyError> {
    crate::fsio::write_atomic_with(path, body, |e| PlyError::new(Location::default(), e.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_cloud(n: usize) -> PointCloud {
        let mut s = 0x1234_5678_u32;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s
        };
        let mut f =
            || f32::from_bits(next() % 0x7f00_0000) * if next() % 2 == 0 { 1.0 } else { -1.0 };
        let p: Vec<Vec3> = (0..n).map(|_| Vec3::new(f(), f(), f())).collect();
        let nr: Vec<Vec3> = (0..n).map(|_| Vec3::new(f(), f(), f())).collect();
        let c: Vec<[u8; 3]> = (0..n)
            .map(|i| [i as u8, (i * 7) as u8, 255 - i as u8])
            .collect();
        let conf: Vec<f32> = (0..n).map(|i| i as f32 / n as f32).collect();
        PointCloud::new(p)
            .with_normals(nr)
            .unwrap()
            .with_colors(c)
            .unwrap()
            .with_confidence(conf)
            .unwrap()
    }

    fn bits(v: &[Vec3]) -> Vec<[u32; 3]> {
        v.iter().map(|p| p.to_array().map(f32::to_bits)).collect()
    }

    fn encode(v: PlyVertices<'_>, faces: &[[u32; 3]], format: PlyFormat) -> Vec<u8> {
        let mut out = Vec::new();
        encode_ply(&mut out, v, faces, format).unwrap();
        out
    }

    #[test]
    fn round_trip_is_bit_exact_in_both_formats() {
        let cloud = sample_cloud(500);
        let faces: Vec<[u32; 3]> = (0..100).map(|i| [i, i + 1, 499 - i]).collect();
        for format in [PlyFormat::BinaryLittleEndian, PlyFormat::Ascii] {
            let bytes = encode(PlyVertices::from_cloud(&cloud), &faces, format);
            let back = parse_ply(&bytes).unwrap();
            assert_eq!(back.format, format);
            assert_eq!(bits(back.cloud.positions()), bits(cloud.positions()));
            assert_eq!(
                bits(back.cloud.normals().unwrap()),
                bits(cloud.normals().unwrap())
            );
            assert_eq!(back.cloud.colors(), cloud.colors());
            let cb: Vec<u32> = back
                .cloud
                .confidence()
                .unwrap()
                .iter()
                .map(|c| c.to_bits())
                .collect();
            let ca: Vec<u32> = cloud
                .confidence()
                .unwrap()
                .iter()
                .map(|c| c.to_bits())
                .collect();
            assert_eq!(cb, ca);
            assert_eq!(back.faces, faces);
            assert!(back.has_face_element);
            assert_eq!(back.comments, vec!["written by limbrig".to_owned()]);
        }
    }

    #[test]
    fn reads_doubles_big_endian_polygons_and_skips_unknown_properties() {
        // Big endian, double positions, an unknown short and a list in the vertex, a quad face
        // with an extra face property, and an unknown element.
        let mut b = b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\n\
property short junk\nproperty double y\nproperty list uchar float tex\nproperty double z\n\
element face 1\nproperty uchar flags\nproperty list ushort uint vertex_indices\n\
element extra 2\nproperty list int double stuff\nend_header\n"
            .to_vec();
        let pts: [[f64; 3]; 4] = [
            [0.1, 0.2, 0.3],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ];
        for (i, p) in pts.iter().enumerate() {
            b.extend_from_slice(&p[0].to_be_bytes());
            b.extend_from_slice(&(-7i16).to_be_bytes());
            b.extend_from_slice(&p[1].to_be_bytes());
            b.push(i as u8);
            for k in 0..i {
                b.extend_from_slice(&(k as f32).to_be_bytes());
            }
            b.extend_from_slice(&p[2].to_be_bytes());
        }
        b.push(9);
        b.extend_from_slice(&4u16.to_be_bytes());
        for i in [0u32, 1, 2, 3] {
            b.extend_from_slice(&i.to_be_bytes());
        }
        for k in [1i32, 0] {
            b.extend_from_slice(&k.to_be_bytes());
            for _ in 0..k {
                b.extend_from_slice(&1.5f64.to_be_bytes());
            }
        }
        let d = parse_ply(&b).unwrap();
        assert_eq!(d.cloud.len(), 4);
        assert_eq!(d.cloud.positions()[0], Vec3::new(0.1, 0.2, 0.3));
        assert_eq!(d.cloud.positions()[2], Vec3::new(1.0, 1.0, 0.0));
        assert_eq!(d.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(d.triangulated_polygons, 1);
        // The unknown short comes back as a named extra scalar, in the list-compacted path too.
        assert_eq!(d.scalar("junk"), Some(&[-7.0f32; 4][..]));
        let mesh = d.into_mesh().unwrap();
        assert_eq!(mesh.triangle_count(), 2);
    }

    #[test]
    fn ascii_with_crlf_blank_lines_and_comments() {
        let text = "ply\r\nformat ascii 1.0\r\ncomment hello world\r\nelement vertex 3\r\n\
property float x\r\nproperty float y\r\nproperty float z\r\nproperty uchar red\r\n\
property uchar green\r\nproperty uchar blue\r\nelement face 1\r\n\
property list uchar int vertex_index\r\nend_header\r\n0 0 0 1 2 3\r\n\r\n1 0 0 4 5 6\r\n\
0 1 0 7 8 9\r\n3 0 1 2";
        let d = parse_ply(text.as_bytes()).unwrap();
        assert_eq!(d.comments, vec!["hello world".to_owned()]);
        assert_eq!(d.cloud.colors().unwrap()[2], [7, 8, 9]);
        assert_eq!(d.faces, vec![[0, 1, 2]]);
    }

    fn err(data: &[u8]) -> PlyError {
        parse_ply(data).unwrap_err()
    }

    #[test]
    fn errors_name_line_offset_and_problem() {
        let e = err(b"plx\n");
        assert!(matches!(e.kind(), PlyErrorKind::NotPly));
        let e = err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty flaot x\nend_header\n");
        assert_eq!(e.location(), Location::at(4, 38));
        assert!(e.to_string().contains("line 4 (byte 38)"), "{e}");
        assert!(e.to_string().contains("flaot"), "{e}");
        let e = err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n");
        assert!(matches!(
            e.kind(),
            PlyErrorKind::MissingProperty { property: "y", .. }
        ));
        let hdr = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
                   property float z\nend_header\n";
        let e = err(format!("{hdr}1 2 3\n1 2 x\n").as_bytes());
        assert!(matches!(e.kind(), PlyErrorKind::BadNumber { .. }), "{e}");
        assert_eq!(e.location().line, Some(9));
        let e = err(format!("{hdr}1 2 3\n1 2 3 4\n").as_bytes());
        assert!(
            matches!(e.kind(), PlyErrorKind::ExtraValues { extra: 1, .. }),
            "{e}"
        );
        let e = err(format!("{hdr}1 2 3\n1 2 3\n4 5 6\n").as_bytes());
        assert!(matches!(e.kind(), PlyErrorKind::TrailingData { .. }), "{e}");
        let e = err(format!("{hdr}1 2 3\nnan 2 3\n").as_bytes());
        assert!(
            matches!(e.kind(), PlyErrorKind::NonFinite { vertex: 1 }),
            "{e}"
        );
        let e = err(format!("{hdr}1 2 3\n").as_bytes());
        assert!(
            matches!(e.kind(), PlyErrorKind::CountExceedsData { .. }),
            "{e}"
        );
    }

    #[test]
    fn huge_counts_are_refused_before_allocating() {
        let e = err(
            b"ply\nformat binary_little_endian 1.0\nelement vertex 18446744073709551615\n\
property float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0",
        );
        assert!(
            matches!(e.kind(), PlyErrorKind::CountExceedsData { .. }),
            "{e}"
        );
        assert!(e.location().offset.is_some());
        // Faces with a list count that runs past the end.
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n\
property float y\nproperty float z\nelement face 1\nproperty list int int vertex_indices\nend_header\n"
            .to_vec();
        let start = b.len();
        b.extend_from_slice(&[0; 12]);
        b.extend_from_slice(&i32::MAX.to_le_bytes());
        b.extend_from_slice(&0i32.to_le_bytes());
        let e = err(&b);
        assert!(matches!(e.kind(), PlyErrorKind::Truncated { .. }), "{e}");
        assert_eq!(e.location().offset, Some(start as u64 + 12));
    }

    #[test]
    fn bad_face_indices_are_refused() {
        let cloud = PointCloud::new(vec![Vec3::ZERO, Vec3::X, Vec3::Y]);
        let mut bytes = encode(
            PlyVertices::from_cloud(&cloud),
            &[[0, 1, 2]],
            PlyFormat::BinaryLittleEndian,
        );
        let n = bytes.len();
        bytes[n - 4..].copy_from_slice(&3i32.to_le_bytes());
        let e = err(&bytes);
        assert!(
            matches!(
                e.kind(),
                PlyErrorKind::IndexOutOfRange {
                    face: 0,
                    index: 3,
                    vertices: 3
                }
            ),
            "{e}"
        );
        assert_eq!(e.location().offset, Some(n as u64 - 4));
        bytes[n - 4..].copy_from_slice(&(-1i32).to_le_bytes());
        assert!(matches!(
            err(&bytes).kind(),
            PlyErrorKind::IndexOutOfRange { index: -1, .. }
        ));
        let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
0 0 0\n1 0 0\n0 1 0\n2 0 1\n";
        let e = err(text.as_bytes());
        assert!(
            matches!(e.kind(), PlyErrorKind::TooFewCorners { corners: 2, .. }),
            "{e}"
        );
        assert_eq!(e.location().line, Some(13));
    }

    #[test]
    fn writing_refuses_bad_data_and_is_atomic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.ply");
        let cloud = sample_cloud(10);
        write_ply_cloud(&path, &cloud, PlyFormat::Ascii).unwrap();
        let back = read_ply_cloud(&path).unwrap();
        assert_eq!(bits(back.positions()), bits(cloud.positions()));
        // A failed write leaves the old file and no temporary behind.
        let bad = PointCloud::new(vec![Vec3::NAN]);
        let e = write_ply_cloud(&path, &bad, PlyFormat::BinaryLittleEndian).unwrap_err();
        assert!(matches!(e.kind(), PlyErrorKind::NonFinite { vertex: 0 }));
        assert_eq!(e.file(), Some(path.as_path()));
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("c.ply")]);
        assert_eq!(read_ply_cloud(&path).unwrap().len(), 10);
        let v = PlyVertices::from_cloud(&cloud);
        assert!(matches!(
            write_ply(&path, v, &[[0, 1, 10]], PlyFormat::Ascii)
                .unwrap_err()
                .kind(),
            PlyErrorKind::IndexOutOfRange { index: 10, .. }
        ));
        let missing = dir.path().join("nope.ply");
        let e = read_ply(&missing).unwrap_err();
        assert!(e.to_string().contains("nope.ply"), "{e}");
        assert!(matches!(
            read_ply_mesh(&path).unwrap_err().kind(),
            PlyErrorKind::NoFaceElement
        ));
    }

    #[test]
    fn extra_scalars_round_trip_in_both_formats_and_bad_names_are_refused() {
        let pts = vec![Vec3::new(0.0, 0.0, 0.0), Vec3::new(1.0, 2.0, 3.0)];
        let acq = [0.0f32, 5.0];
        let dev = [-0.25f32, 1.5e-3];
        let scalars = [("acquisition", &acq[..]), ("deviation_mm", &dev[..])];
        for format in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian] {
            let mut bytes = Vec::new();
            let v = PlyVertices {
                positions: &pts,
                scalars: &scalars,
                ..PlyVertices::default()
            };
            encode_ply(&mut bytes, v, &[], format).unwrap();
            let d = parse_ply(&bytes).unwrap();
            assert_eq!(d.cloud.positions(), &pts[..]);
            assert_eq!(d.scalar("acquisition"), Some(&acq[..]));
            assert_eq!(d.scalar("deviation_mm"), Some(&dev[..]));
            assert_eq!(d.scalars.len(), 2);
            assert!(d.scalar("missing").is_none());
        }
        for bad in ["", "has space", "x", "acquisition"] {
            let twice = [("acquisition", &acq[..]), (bad, &dev[..])];
            let v = PlyVertices {
                positions: &pts,
                scalars: &twice,
                ..PlyVertices::default()
            };
            let e = encode_ply(Vec::new(), v, &[], PlyFormat::Ascii).unwrap_err();
            assert!(
                matches!(e.kind(), PlyErrorKind::BadHeader(_)),
                "{bad:?}: {e}"
            );
        }
        let short = [1.0f32];
        let v = PlyVertices {
            positions: &pts,
            scalars: &[("acquisition", &short[..])],
            ..PlyVertices::default()
        };
        assert!(encode_ply(Vec::new(), v, &[], PlyFormat::Ascii).is_err());
    }
}
