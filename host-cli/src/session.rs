//! The session store: what `limbrig capture` writes and the rest of the host reads.
//!
//! A session is a directory:
//!
//! ```text
//! SESSION_DIR/
//!   manifest.json          format, session id, arm side, device, one entry per acquisition
//!   acq-0001.lbr           one acquisition: the protocol's encoded `Acquisition` message
//!   acq-0002.lbr           (a complete frame: magic, type, length, CRC-32, postcard body)
//!   ...
//! ```
//!
//! `manifest.json` lists, per acquisition, its sequence number, file name, size and SHA-256, and
//! a summary (points, coverage, skew, latency). Readers verify every checksum ([`Session::open`]).
//!
//! Atomicity: the session is built in `SESSION_DIR.partial/` (each acquisition file written to a
//! temp name, fsynced and renamed, before the ring is told it is stored), and the finished
//! directory is renamed to `SESSION_DIR` in one step. An existing `SESSION_DIR` is never
//! overwritten or added to. An interrupted capture leaves `SESSION_DIR.partial/`, which the next
//! `limbrig capture` to the same path resumes (the ring still holds what was not acknowledged).

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use limbrig_protocol::FrameError;
use limbrig_protocol::Message;
use limbrig_protocol::acquisition::Acquisition;
use limbrig_protocol::message::{ReadError, decode_messages};
use serde::{Deserialize, Serialize};
use sha2::{Digest as _, Sha256};

/// The manifest's format name and version.
pub const FORMAT: &str = "limbrig-session/1";
/// Largest acquisition file accepted when reading a session.
pub const MAX_ACQUISITION_BYTES: u64 = 256 * 1024 * 1024;

/// Errors from the session store.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The destination exists already.
    #[error("session {0} already exists; choose another --out (sessions are never overwritten)")]
    Exists(PathBuf),
    /// The destination path ends in no directory name (`..`, `/`).
    #[error("{0} names no directory; give --out a new directory, e.g. sessions/patient-01")]
    NoName(PathBuf),
    /// A file operation failed.
    #[error("{path}: {action}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// The manifest is unreadable or of another format.
    #[error("{path}: not a limbrig session manifest: {reason}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// An acquisition file does not match its checksum.
    #[error("{path}: {reason} (the file was altered or damaged after capture)")]
    Checksum {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// An acquisition file passed its checksum but does not hold a readable acquisition.
    #[error(
        "{path}: not a readable acquisition: {reason} (a file written by a newer limbrig needs that \
         version; otherwise it was damaged before its checksum was taken)"
    )]
    Decode {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// The resumed partial session belongs to another session.
    #[error(
        "{path} holds a partial capture of session {found}, not {wanted}; move it away or pick another --out"
    )]
    OtherSession {
        /// The partial directory.
        path: PathBuf,
        /// Its session.
        found: String,
        /// The session being captured.
        wanted: String,
    },
}

fn io<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> SessionError + 'a {
    move |source| SessionError::Io {
        path: path.to_owned(),
        action,
        source,
    }
}

/// One acquisition in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcquisitionEntry {
    /// Sequence number in the session (from 1).
    pub seq: u32,
    /// File name inside the session directory.
    pub file: String,
    /// File size, bytes.
    pub bytes: u64,
    /// SHA-256 of the file, lowercase hex.
    pub sha256: String,
    /// What the host reports about it (points, coverage, skew_us, latency_ms, ...).
    #[serde(default)]
    pub summary: serde_json::Value,
}

/// The manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always [`FORMAT`].
    pub format: String,
    /// Session id, 32 hex digits.
    pub session: String,
    /// "left" or "right".
    pub side: String,
    /// The device as it introduced itself (ring id, camera serials, calibration id).
    #[serde(default)]
    pub device: serde_json::Value,
    /// Creation time, seconds since the Unix epoch.
    pub created_unix_s: u64,
    /// The acquisitions, by sequence number.
    pub acquisitions: Vec<AcquisitionEntry>,
}

/// A partial capture left at `SESSION_DIR.partial/` (interrupted, killed, or refused).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PartialCapture {
    /// The partial directory.
    pub path: PathBuf,
    /// Its session id (32 hex digits).
    pub session: String,
    /// Acquisitions stored in it.
    pub stored: usize,
}

/// A session being written.
#[derive(Debug)]
pub struct SessionWriter {
    dest: PathBuf,
    partial: PathBuf,
    manifest: Manifest,
    seqs: BTreeMap<u32, usize>,
}

fn partial_path(dest: &Path) -> PathBuf {
    let mut name = dest
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".partial");
    dest.with_file_name(name)
}

fn write_atomic(dir: &Path, name: &str, data: &[u8]) -> Result<(), SessionError> {
    let dest = dir.join(name);
    limbrig_geometry::fsio::write_atomic(&dest, data).map_err(io(&dest, "writing atomically"))
}

/// Lowercase hex SHA-256.
#[must_use]
pub fn sha256_hex(data: &[u8]) -> String {
    Sha256::digest(data)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl SessionWriter {
    /// The partial capture in the way of `dest`, if any.
    ///
    /// # Errors
    /// [`SessionError::Manifest`] when the partial directory's manifest is unreadable (the error
    /// names it: move it away by hand, or with [`SessionWriter::discard_partial`]).
    pub fn partial(dest: &Path) -> Result<Option<PartialCapture>, SessionError> {
        let path = partial_path(dest);
        let manifest = path.join("manifest.json");
        if !manifest.exists() {
            return Ok(None);
        }
        let m = read_manifest(&manifest)?;
        Ok(Some(PartialCapture {
            path,
            session: m.session,
            stored: m.acquisitions.len(),
        }))
    }

    /// Move a partial capture of `dest` aside, to `SESSION_DIR.partial.discarded-<unix time>/`
    /// (nothing a patient sat for is deleted); `None` when there was none.
    ///
    /// # Errors
    /// I/O errors.
    pub fn discard_partial(dest: &Path) -> Result<Option<PathBuf>, SessionError> {
        let path = partial_path(dest);
        if path.symlink_metadata().is_err() {
            return Ok(None);
        }
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let mut name = path
            .file_name()
            .map(|n| n.to_os_string())
            .unwrap_or_default();
        name.push(format!(".discarded-{t}"));
        let aside = path.with_file_name(name);
        limbrig_geometry::fsio::rename_dir_new(&path, &aside)
            .map_err(io(&aside, "moving the partial capture aside"))?;
        Ok(Some(aside))
    }

    /// Remove an empty partial capture of `dest` (a manifest and no acquisition: a capture
    /// that was refused, or killed before the first acquisition arrived). Returns whether there
    /// was one; a partial capture holding acquisitions is never removed.
    ///
    /// # Errors
    /// I/O errors, [`SessionError::Manifest`].
    pub fn remove_empty_partial(dest: &Path) -> Result<bool, SessionError> {
        match Self::partial(dest)? {
            Some(p) if p.stored == 0 => {
                remove_empty_partial_dir(&p.path)?;
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// Give up writing: an empty partial directory (no acquisition stored) is removed, so the
    /// same command can simply be run again; one holding acquisitions stays for the retry to
    /// resume. Returns the partial directory when it stays.
    ///
    /// # Errors
    /// I/O errors.
    pub fn abandon(self) -> Result<Option<PathBuf>, SessionError> {
        if self.is_empty() {
            remove_empty_partial_dir(&self.partial)?;
            Ok(None)
        } else {
            Ok(Some(self.partial))
        }
    }

    /// Start (or resume) writing the session `session` to `dest`.
    ///
    /// # Errors
    /// [`SessionError::Exists`] when `dest` exists; [`SessionError::OtherSession`] when a partial
    /// capture of another session is in the way; I/O errors.
    pub fn create(
        dest: &Path,
        session: &str,
        side: &str,
        device: serde_json::Value,
    ) -> Result<Self, SessionError> {
        if dest.file_name().is_none() {
            return Err(SessionError::NoName(dest.to_owned()));
        }
        if dest.symlink_metadata().is_ok() {
            return Err(SessionError::Exists(dest.to_owned()));
        }
        let partial = partial_path(dest);
        let manifest_path = partial.join("manifest.json");
        if manifest_path.exists() {
            let manifest = read_manifest(&manifest_path)?;
            if manifest.session != session {
                return Err(SessionError::OtherSession {
                    path: partial,
                    found: manifest.session,
                    wanted: session.to_owned(),
                });
            }
            let seqs = manifest
                .acquisitions
                .iter()
                .enumerate()
                .map(|(i, a)| (a.seq, i))
                .collect();
            return Ok(Self {
                dest: dest.to_owned(),
                partial,
                manifest,
                seqs,
            });
        }
        fs::create_dir_all(&partial).map_err(io(&partial, "creating"))?;
        let created_unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let w = Self {
            dest: dest.to_owned(),
            partial,
            manifest: Manifest {
                format: FORMAT.into(),
                session: session.to_owned(),
                side: side.to_owned(),
                device,
                created_unix_s,
                acquisitions: Vec::new(),
            },
            seqs: BTreeMap::new(),
        };
        w.write_manifest()?;
        Ok(w)
    }

    fn write_manifest(&self) -> Result<(), SessionError> {
        let text =
            serde_json::to_vec_pretty(&self.manifest).map_err(|e| SessionError::Manifest {
                path: self.partial.join("manifest.json"),
                reason: e.to_string(),
            })?;
        write_atomic(&self.partial, "manifest.json", &text)
    }

    /// Whether acquisition `seq` is stored already (a resend after a reconnect).
    #[must_use]
    pub fn contains(&self, seq: u32) -> bool {
        self.seqs.contains_key(&seq)
    }

    /// Acquisitions stored so far.
    #[must_use]
    pub fn len(&self) -> usize {
        self.manifest.acquisitions.len()
    }

    /// Whether nothing is stored yet.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.manifest.acquisitions.is_empty()
    }

    /// Store one acquisition durably. A sequence number already stored is not stored again
    /// (returns false): the ring resends what it has not seen acknowledged.
    ///
    /// # Errors
    /// I/O errors.
    pub fn store(
        &mut self,
        seq: u32,
        encoded: &[u8],
        summary: serde_json::Value,
    ) -> Result<bool, SessionError> {
        if self.contains(seq) {
            return Ok(false);
        }
        let file = format!("acq-{seq:04}.lbr");
        write_atomic(&self.partial, &file, encoded)?;
        self.manifest.acquisitions.push(AcquisitionEntry {
            seq,
            file,
            bytes: encoded.len() as u64,
            sha256: sha256_hex(encoded),
            summary,
        });
        self.manifest.acquisitions.sort_by_key(|a| a.seq);
        self.seqs = self
            .manifest
            .acquisitions
            .iter()
            .enumerate()
            .map(|(i, a)| (a.seq, i))
            .collect();
        self.write_manifest()?;
        Ok(true)
    }

    /// Finish: move the complete session to its final path in one rename.
    ///
    /// # Errors
    /// [`SessionError::Exists`] if the destination appeared meanwhile; I/O errors.
    pub fn finish(self) -> Result<PathBuf, SessionError> {
        match limbrig_geometry::fsio::rename_dir_new(&self.partial, &self.dest) {
            Ok(()) => Ok(self.dest),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                Err(SessionError::Exists(self.dest))
            }
            Err(e) => Err(io(&self.dest, "renaming the session into place")(e)),
        }
    }
}

/// Remove a partial directory that holds no acquisition: its manifest and temp files only.
fn remove_empty_partial_dir(dir: &Path) -> Result<(), SessionError> {
    for item in fs::read_dir(dir).map_err(io(dir, "listing"))? {
        let item = item.map_err(io(dir, "listing"))?;
        let name = item.file_name();
        let name = name.to_string_lossy();
        if name == "manifest.json" || name.contains(".tmp-") {
            fs::remove_file(item.path()).map_err(io(dir, "removing an empty partial capture"))?;
        } else {
            // Anything else is not ours to delete: keep the directory.
            return Ok(());
        }
    }
    fs::remove_dir(dir).map_err(io(dir, "removing an empty partial capture"))
}

fn read_manifest(path: &Path) -> Result<Manifest, SessionError> {
    let text = fs::read(path).map_err(io(path, "reading"))?;
    let bad = |reason: String| SessionError::Manifest {
        path: path.to_owned(),
        reason,
    };
    let value: serde_json::Value =
        serde_json::from_slice(&text).map_err(|e| bad(format!("not JSON: {e}")))?;
    // The format first: an older or newer manifest may not have this version's fields.
    let format = value
        .get("format")
        .and_then(serde_json::Value::as_str)
        .ok_or_else(|| bad("it has no \"format\" field".into()))?
        .to_owned();
    if format == FORMAT {
        return serde_json::from_value(value).map_err(|e| bad(e.to_string()));
    }
    let version = |f: &str| {
        f.strip_prefix("limbrig-session/")
            .and_then(|v| v.parse::<u32>().ok())
    };
    Err(bad(match (version(&format), version(FORMAT)) {
        (Some(v), Some(ours)) if v < ours => format!(
            "format {format:?} was written by an older limbrig; this one reads {FORMAT:?} only: \
             read it with the limbrig version that wrote it (`limbrig session export` there \
             keeps its clouds as PLY)"
        ),
        (Some(_), Some(_)) => format!(
            "format {format:?} was written by a newer limbrig; this one reads {FORMAT:?}: \
             upgrade limbrig to read it"
        ),
        _ => format!("format is {format:?}, this limbrig reads {FORMAT:?}"),
    }))
}

/// A stored session, checksums verified.
#[derive(Debug, Clone)]
pub struct Session {
    /// Its directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
}

impl Session {
    /// Open a session and verify every acquisition file against the manifest.
    ///
    /// # Errors
    /// [`SessionError::Manifest`], [`SessionError::Checksum`], I/O errors.
    pub fn open(dir: &Path) -> Result<Self, SessionError> {
        let (session, bad) = Self::open_lenient(dir)?;
        match bad.into_iter().next() {
            Some((_, e)) => Err(e),
            None => Ok(session),
        }
    }

    /// Open a session, keeping the acquisitions whose files are present and match the manifest,
    /// and returning the others with what is wrong with each (missing, truncated, altered). The
    /// manifest itself must be readable. For the model pipeline, which fits with what is left
    /// and says so; [`Session::open`] is the strict reader.
    ///
    /// # Errors
    /// [`SessionError::Manifest`] (unreadable, another format, a bad entry).
    pub fn open_lenient(
        dir: &Path,
    ) -> Result<(Self, Vec<(AcquisitionEntry, SessionError)>), SessionError> {
        let mut manifest = read_manifest(&dir.join("manifest.json"))?;
        let mut bad = Vec::new();
        let mut good = Vec::new();
        for a in std::mem::take(&mut manifest.acquisitions) {
            if a.file.contains('/') || a.file.contains("..") || a.bytes > MAX_ACQUISITION_BYTES {
                return Err(SessionError::Manifest {
                    path: dir.join("manifest.json"),
                    reason: format!("bad acquisition entry {:?}", a.file),
                });
            }
            let path = dir.join(&a.file);
            let problem = match fs::read(&path) {
                Err(e) => Some(io(&path, "reading")(e)),
                Ok(data) if data.len() as u64 != a.bytes => Some(SessionError::Checksum {
                    path,
                    reason: format!("{} bytes, manifest says {}", data.len(), a.bytes),
                }),
                Ok(data) => {
                    let sum = sha256_hex(&data);
                    (sum != a.sha256).then(|| SessionError::Checksum {
                        path,
                        reason: format!("SHA-256 {sum}, manifest says {}", a.sha256),
                    })
                }
            };
            match problem {
                Some(e) => bad.push((a, e)),
                None => good.push(a),
            }
        }
        manifest.acquisitions = good;
        Ok((
            Self {
                dir: dir.to_owned(),
                manifest,
            },
            bad,
        ))
    }

    /// Read one acquisition's bytes (verified at open).
    ///
    /// # Errors
    /// I/O errors.
    pub fn read(&self, entry: &AcquisitionEntry) -> Result<Vec<u8>, SessionError> {
        let path = self.dir.join(&entry.file);
        fs::read(&path).map_err(io(&path, "reading"))
    }

    /// Read and decode one acquisition: its file must hold exactly one frame, an
    /// [`Acquisition`] message whose sequence number is the manifest's.
    ///
    /// # Errors
    /// [`SessionError::Decode`], I/O errors.
    pub fn acquisition(&self, entry: &AcquisitionEntry) -> Result<Acquisition, SessionError> {
        let path = self.dir.join(&entry.file);
        let bytes = self.read(entry)?;
        // Checked again: the file may have changed since the session was opened.
        if bytes.len() as u64 != entry.bytes || sha256_hex(&bytes) != entry.sha256 {
            return Err(SessionError::Checksum {
                path,
                reason: "the file changed since the session was opened".into(),
            });
        }
        let bad = |reason: String| SessionError::Decode {
            path: path.clone(),
            reason,
        };
        let mut messages = decode_messages(&bytes).map_err(|e| match e {
            ReadError::Frame(FrameError::BadMagic { found }) => bad(format!(
                "it does not start with a limbrig frame (first bytes {found:02x?})"
            )),
            other => bad(other.to_string()),
        })?;
        if messages.len() != 1 {
            return Err(bad(format!(
                "{} messages, an acquisition file holds one",
                messages.len()
            )));
        }
        match messages.pop() {
            Some(Message::Acquisition(a)) if a.id.seq == entry.seq => Ok(a),
            Some(Message::Acquisition(a)) => Err(bad(format!(
                "acquisition {} where the manifest lists {}",
                a.id.seq, entry.seq
            ))),
            Some(other) => Err(bad(format!(
                "a {} message, not an acquisition",
                other.kind().name()
            ))),
            None => Err(bad("no message".into())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_resume_finish_verify() {
        let root = tempfile::tempdir().expect("tempdir");
        let dest = root.path().join("s1");
        let mut w = SessionWriter::create(&dest, "ab12", "left", serde_json::json!({"ring": "r1"}))
            .expect("create");
        assert!(
            w.store(1, b"one", serde_json::json!({"points": 10}))
                .expect("store")
        );
        assert!(
            !w.store(1, b"one again", serde_json::Value::Null)
                .expect("dup")
        );
        drop(w);
        // Interrupted: resume from the partial directory.
        let mut w =
            SessionWriter::create(&dest, "ab12", "left", serde_json::Value::Null).expect("resume");
        assert!(w.contains(1));
        assert!(w.store(2, b"two", serde_json::Value::Null).expect("store"));
        assert!(!dest.exists(), "nothing at the final path before finish");
        let path = w.finish().expect("finish");
        let s = Session::open(&path).expect("open");
        assert_eq!(s.manifest.acquisitions.len(), 2);
        assert_eq!(s.read(&s.manifest.acquisitions[1]).expect("read"), b"two");
        assert_eq!(s.manifest.device["ring"], "r1");
        // A destination without a name is refused before anything is written.
        let e = SessionWriter::create(&dest.join(".."), "ab12", "left", serde_json::Value::Null)
            .expect_err("no name");
        assert!(matches!(e, SessionError::NoName(_)), "{e}");
        // Never overwritten.
        let e = SessionWriter::create(&dest, "ab12", "left", serde_json::Value::Null)
            .expect_err("exists");
        assert!(matches!(e, SessionError::Exists(_)));
        // Tampering is caught.
        fs::write(path.join("acq-0002.lbr"), b"tw0").expect("tamper");
        let e = Session::open(&path).expect_err("checksum");
        assert!(e.to_string().contains("SHA-256"), "{e}");
    }

    #[test]
    fn an_empty_partial_goes_a_full_one_is_kept_or_moved_aside() {
        let root = tempfile::tempdir().expect("tempdir");
        let dest = root.path().join("s");
        assert_eq!(SessionWriter::partial(&dest).expect("none"), None);
        // Refused before the first acquisition: the manifest only, removed on abandon.
        let w =
            SessionWriter::create(&dest, "ab12", "left", serde_json::Value::Null).expect("create");
        assert_eq!(
            SessionWriter::partial(&dest)
                .expect("one")
                .map(|p| p.stored),
            Some(0)
        );
        assert_eq!(w.abandon().expect("abandon"), None);
        assert!(
            !root.path().join("s.partial").exists(),
            "nothing left to block a retry"
        );
        // Killed with the manifest only: removed at the next start.
        drop(
            SessionWriter::create(&dest, "ab12", "left", serde_json::Value::Null).expect("create"),
        );
        assert!(SessionWriter::remove_empty_partial(&dest).expect("remove"));
        // With an acquisition: kept, named with its session, and moved aside on request.
        let mut w =
            SessionWriter::create(&dest, "cd34", "left", serde_json::Value::Null).expect("create");
        w.store(1, b"one", serde_json::Value::Null).expect("store");
        let kept = w.abandon().expect("abandon").expect("kept");
        assert!(!SessionWriter::remove_empty_partial(&dest).expect("not empty"));
        let p = SessionWriter::partial(&dest).expect("read").expect("there");
        assert_eq!((p.path, p.session.as_str(), p.stored), (kept, "cd34", 1));
        let aside = SessionWriter::discard_partial(&dest)
            .expect("discard")
            .expect("moved");
        assert!(aside.join("acq-0001.lbr").exists(), "moved, not deleted");
        assert_eq!(SessionWriter::partial(&dest).expect("none"), None);
    }

    #[test]
    fn acquisition_files_that_hold_no_acquisition_are_clear_errors() {
        use limbrig_protocol::control::Ack;
        use limbrig_protocol::message::encode_message;
        use limbrig_protocol::session::{AcquisitionId, SessionId};
        let root = tempfile::tempdir().expect("tempdir");
        let dest = root.path().join("s");
        let mut w =
            SessionWriter::create(&dest, "cd34", "right", serde_json::Value::Null).expect("create");
        let ack = encode_message(&Message::Ack(Ack {
            id: AcquisitionId {
                session: SessionId(7),
                seq: 2,
            },
        }))
        .expect("encode");
        w.store(1, b"not a frame", serde_json::Value::Null)
            .expect("store");
        w.store(2, &ack, serde_json::Value::Null).expect("store");
        w.store(3, &[ack.clone(), ack].concat(), serde_json::Value::Null)
            .expect("store");
        let s = Session::open(&w.finish().expect("finish")).expect("checksums match");
        let errors: Vec<String> = s
            .manifest
            .acquisitions
            .iter()
            .map(|e| s.acquisition(e).expect_err("no acquisition").to_string())
            .collect();
        assert!(
            errors[0].contains("acq-0001.lbr: not a readable acquisition"),
            "{}",
            errors[0]
        );
        assert!(
            errors[1].contains("Ack message, not an acquisition"),
            "{}",
            errors[1]
        );
        assert!(errors[2].contains("2 messages"), "{}", errors[2]);
        assert!(
            errors[0].contains("does not start with a limbrig frame"),
            "{}",
            errors[0]
        );
    }

    #[test]
    fn partial_of_another_session_is_refused() {
        let root = tempfile::tempdir().expect("tempdir");
        let dest = root.path().join("s");
        let w =
            SessionWriter::create(&dest, "aaaa", "right", serde_json::Value::Null).expect("create");
        drop(w);
        let e = SessionWriter::create(&dest, "bbbb", "right", serde_json::Value::Null)
            .expect_err("other");
        assert!(e.to_string().contains("aaaa"), "{e}");
    }
}
