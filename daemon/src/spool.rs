//! The on-disk spool: every acquisition is written here (durably) before it is sent, and removed
//! only when the host acknowledges it. After a restart the spool is re-read and what it holds is
//! sent again, so nothing a patient sat for is lost.
//!
//! Layout of the spool directory:
//! - `acq-<session:032x>-<seq:08x>.bin`: one acquisition, `MAGIC` (8 bytes) + body length (u64 LE)
//!   + CRC-32 of the body (u32 LE) + the body (the protocol's encoded acquisition, opaque here);
//! - `next-<session:032x>`: the session's next sequence number, decimal, so a sequence number is
//!   never reused within a session, across restarts too;
//! - `.<name>.tmp-<pid>-<n>` ([`limbrig_geometry::fsio`]'s temporary sibling) and `*.tmp`: a write
//!   in progress; a crash (a power cut, SIGKILL) leaves at most one of each, removed on open.
//! - `limbrigd.lock`: held (`flock`, exclusive) by the daemon that has the spool open, holding
//!   its process id: a second daemon on the same directory is refused, naming that process.
//!   The lock goes with the process (a killed daemon leaves the file, never the lock).
//!
//! Each file is written to a temp name, fsynced, renamed into place and the directory fsynced:
//! a file with the final name is always complete. A file whose checksum fails is renamed to
//! `.corrupt` (kept for inspection, never sent, never deleted silently).

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::Read as _;
use std::path::{Path, PathBuf};

/// File magic of a spooled acquisition.
pub const MAGIC: &[u8; 8] = b"LBRSPOOL";
/// Largest acquisition accepted into (or read back from) the spool.
pub const MAX_ENTRY_BYTES: u64 = 256 * 1024 * 1024;
const HEADER: usize = 8 + 8 + 4;

/// Errors from the spool.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// A file operation failed.
    #[error(
        "spool {path}: {action}: {source} (check free space and permissions of the spool directory)"
    )]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// An entry is too large.
    #[error("acquisition of {bytes} bytes exceeds the spool's limit of {MAX_ENTRY_BYTES} bytes")]
    TooLarge {
        /// Its size.
        bytes: u64,
    },
    /// An entry failed its checksum or header check.
    #[error("spooled acquisition {path} is damaged: {reason}; moved aside as .corrupt")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// Another process holds the spool.
    #[error(
        "spool {dir} is in use by {holder} (its lock {lock} is held): one daemon per spool; stop \
         that limbrigd, or give this one another spool_dir"
    )]
    Locked {
        /// The spool directory.
        dir: PathBuf,
        /// The lock file.
        lock: PathBuf,
        /// Who holds it, as far as the lock file says ("process 1234").
        holder: String,
    },
    /// No such entry.
    #[error("acquisition {id} is not in the spool")]
    Missing {
        /// The id.
        id: EntryId,
    },
}

impl SpoolError {
    /// Whether the spool's filesystem is full (or the user's quota spent): the capture is refused
    /// until the host takes what waits, or space is freed.
    #[must_use]
    pub fn is_storage_full(&self) -> bool {
        match self {
            Self::Io { source, .. } => {
                source.kind() == std::io::ErrorKind::StorageFull
                    || source.kind() == std::io::ErrorKind::QuotaExceeded
                    || source.raw_os_error() == Some(28) // ENOSPC on Linux
                    || source.raw_os_error() == Some(122) // EDQUOT on Linux
            }
            _ => false,
        }
    }
}

/// Whether `name` is [`limbrig_geometry::fsio`]'s temporary sibling of a spool file
/// (`.<name>.tmp-<pid>-<n>`): a write a crash interrupted.
fn is_write_in_progress(name: &str) -> bool {
    let Some(rest) = name.strip_prefix('.') else {
        return false;
    };
    let Some((target, suffix)) = rest.rsplit_once(".tmp-") else {
        return false;
    };
    let counters = suffix.split('-').collect::<Vec<_>>();
    (target.starts_with("acq-") || target.starts_with("next-"))
        && counters.len() == 2
        && counters
            .iter()
            .all(|c| !c.is_empty() && c.bytes().all(|b| b.is_ascii_digit()))
}

fn io<'a>(path: &'a Path, action: &'static str) -> impl FnOnce(std::io::Error) -> SpoolError + 'a {
    move |source| SpoolError::Io {
        path: path.to_owned(),
        action,
        source,
    }
}

/// The key of a spooled acquisition: its session and its sequence number within the session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct EntryId {
    /// Session id.
    pub session: u128,
    /// Sequence number within the session (from 1).
    pub seq: u32,
}

impl std::fmt::Display for EntryId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:032x}/{}", self.session, self.seq)
    }
}

/// Name of the lock file inside the spool directory.
pub const LOCK_FILE: &str = "limbrigd.lock";

/// The spool. One owner (the daemon's delivery task); never shared between processes (the
/// lock file sees to that).
#[derive(Debug)]
pub struct Spool {
    dir: PathBuf,
    /// The open, locked lock file: the lock lasts as long as the spool.
    _lock: File,
    /// Next sequence number per session seen.
    next_seq: BTreeMap<u128, u32>,
    /// Entries on disk -> body length.
    entries: BTreeMap<EntryId, u64>,
}

impl Spool {
    /// Open (creating if needed) a spool directory, clean up interrupted writes, verify every
    /// entry and move damaged ones aside.
    ///
    /// # Errors
    /// [`SpoolError::Io`].
    pub fn open(dir: &Path) -> Result<Self, SpoolError> {
        fs::create_dir_all(dir).map_err(io(dir, "creating the directory"))?;
        let lock = lock(dir)?;
        let mut entries = BTreeMap::new();
        let mut next_seq: BTreeMap<u128, u32> = BTreeMap::new();
        for item in fs::read_dir(dir).map_err(io(dir, "listing"))? {
            let item = item.map_err(io(dir, "listing"))?;
            let path = item.path();
            let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_owned) else {
                continue;
            };
            if name.ends_with(".tmp") || is_write_in_progress(&name) {
                tracing::warn!(file = %path.display(), "removing an interrupted spool write");
                fs::remove_file(&path).map_err(io(&path, "removing a temp file"))?;
                continue;
            }
            if let Some(session) = name
                .strip_prefix("next-")
                .and_then(|h| u128::from_str_radix(h, 16).ok())
            {
                let text = fs::read_to_string(&path).map_err(io(&path, "reading"))?;
                if let Ok(n) = text.trim().parse::<u32>() {
                    let e = next_seq.entry(session).or_insert(1);
                    *e = (*e).max(n);
                }
                continue;
            }
            let Some(id) = parse_name(&name) else {
                continue;
            };
            let bump = id.seq.saturating_add(1);
            let e = next_seq.entry(id.session).or_insert(1);
            *e = (*e).max(bump);
            match read_entry(&path) {
                Ok(body) => {
                    entries.insert(id, body.len() as u64);
                }
                Err(SpoolError::Corrupt { reason, .. }) => {
                    let aside = path.with_extension("corrupt");
                    tracing::error!(
                        file = %path.display(),
                        "damaged spool entry ({reason}); kept as {}",
                        aside.display()
                    );
                    fs::rename(&path, &aside).map_err(io(&path, "moving a damaged entry aside"))?;
                }
                Err(e) => return Err(e),
            }
        }
        Ok(Self {
            dir: dir.to_owned(),
            _lock: lock,
            next_seq,
            entries,
        })
    }

    /// Whether a daemon could open the spool at `dir` now, touching no entry (at most creating
    /// the empty lock file): the directory exists and is writable (or can be made: its nearest
    /// existing parent is a directory) and no other process holds its lock. `Ok` says which.
    ///
    /// # Errors
    /// [`SpoolError::Locked`] naming the holder, [`SpoolError::Io`].
    pub fn check(dir: &Path) -> Result<&'static str, SpoolError> {
        if !dir.exists() {
            let parent = dir.ancestors().skip(1).find(|a| a.exists());
            return match parent {
                Some(p) if p.is_dir() => Ok("does not exist yet; the daemon creates it"),
                _ => Err(io(dir, "finding a parent directory")(std::io::Error::from(
                    std::io::ErrorKind::NotFound,
                ))),
            };
        }
        if !dir.is_dir() {
            return Err(io(dir, "opening")(std::io::Error::from(
                std::io::ErrorKind::NotADirectory,
            )));
        }
        // Open (or create) the lock file for writing, as the start does: this also shows the
        // directory is writable. The probe takes a shared lock and drops it at once, leaving
        // the file's pid (the holder's) as it is.
        use rustix::fs::{FlockOperation, flock};
        let path = dir.join(LOCK_FILE);
        let mut file = fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path, "opening the lock file"))?;
        match flock(&file, FlockOperation::NonBlockingLockShared) {
            Ok(()) => Ok("free"),
            Err(e) if e == rustix::io::Errno::WOULDBLOCK => Err(locked(dir, path, &mut file)),
            Err(e) => Err(io(&path, "locking")(e.into())),
        }
    }

    /// The spool directory.
    #[must_use]
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Reserve the next sequence number of `session` (persisted, so a sequence number is never
    /// reused after a restart).
    ///
    /// # Errors
    /// [`SpoolError::Io`].
    pub fn allocate(&mut self, session: u128) -> Result<EntryId, SpoolError> {
        let next = self.next_seq.entry(session).or_insert(1);
        let seq = *next;
        *next = next.saturating_add(1);
        let value = *next;
        write_atomic(
            &self.dir,
            &format!("next-{session:032x}"),
            value.to_string().as_bytes(),
        )?;
        Ok(EntryId { session, seq })
    }

    /// Durably store an acquisition under `id`. An id already present is left as it is and
    /// `false` returned (an acquisition is stored once).
    ///
    /// # Errors
    /// [`SpoolError::TooLarge`], [`SpoolError::Io`].
    pub fn put(&mut self, id: EntryId, body: &[u8]) -> Result<bool, SpoolError> {
        let len = body.len() as u64;
        if len > MAX_ENTRY_BYTES {
            return Err(SpoolError::TooLarge { bytes: len });
        }
        if self.entries.contains_key(&id) {
            return Ok(false);
        }
        let mut data = Vec::with_capacity(HEADER + body.len());
        data.extend_from_slice(MAGIC);
        data.extend_from_slice(&len.to_le_bytes());
        data.extend_from_slice(&crc32fast::hash(body).to_le_bytes());
        data.extend_from_slice(body);
        write_atomic(&self.dir, &entry_name(id), &data)?;
        self.entries.insert(id, len);
        let next = self.next_seq.entry(id.session).or_insert(1);
        *next = (*next).max(id.seq.saturating_add(1));
        Ok(true)
    }

    /// Read an acquisition back.
    ///
    /// # Errors
    /// [`SpoolError::Missing`], [`SpoolError::Corrupt`], [`SpoolError::Io`].
    pub fn get(&self, id: EntryId) -> Result<Vec<u8>, SpoolError> {
        if !self.entries.contains_key(&id) {
            return Err(SpoolError::Missing { id });
        }
        read_entry(&self.dir.join(entry_name(id)))
    }

    /// Remove an acknowledged acquisition. Removing one that is not there returns false.
    ///
    /// # Errors
    /// [`SpoolError::Io`].
    pub fn remove(&mut self, id: EntryId) -> Result<bool, SpoolError> {
        if self.entries.remove(&id).is_none() {
            return Ok(false);
        }
        let path = self.dir.join(entry_name(id));
        fs::remove_file(&path).map_err(io(&path, "removing an acknowledged entry"))?;
        sync_dir(&self.dir)?;
        Ok(true)
    }

    /// Entries waiting for acknowledgement, oldest first (by session, then sequence).
    #[must_use]
    pub fn pending(&self) -> Vec<EntryId> {
        self.entries.keys().copied().collect()
    }

    /// Whether an entry is waiting.
    #[must_use]
    pub fn contains(&self, id: EntryId) -> bool {
        self.entries.contains_key(&id)
    }

    /// Number of acquisitions waiting.
    #[must_use]
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether nothing waits.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Bytes waiting (bodies only).
    #[must_use]
    pub fn bytes(&self) -> u64 {
        self.entries.values().sum()
    }

    /// Bytes the waiting acquisitions' files take on disk (headers and bodies).
    #[must_use]
    pub fn disk_bytes(&self) -> u64 {
        self.entries.values().map(|b| b + HEADER as u64).sum()
    }
}

/// Take the spool's lock (non-blocking) and write our process id into the lock file.
fn lock(dir: &Path) -> Result<File, SpoolError> {
    use rustix::fs::{FlockOperation, flock};
    use std::io::{Seek as _, Write as _};
    let path = dir.join(LOCK_FILE);
    let mut file = fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io(&path, "opening the lock file"))?;
    match flock(&file, FlockOperation::NonBlockingLockExclusive) {
        Ok(()) => {}
        Err(e) if e == rustix::io::Errno::WOULDBLOCK => return Err(locked(dir, path, &mut file)),
        Err(e) => return Err(io(&path, "locking")(e.into())),
    }
    file.set_len(0)
        .map_err(io(&path, "writing the lock file"))?;
    file.rewind().map_err(io(&path, "writing the lock file"))?;
    writeln!(file, "{}", std::process::id()).map_err(io(&path, "writing the lock file"))?;
    Ok(file)
}

/// The error for a spool whose lock `file` another process holds.
fn locked(dir: &Path, lock: PathBuf, file: &mut File) -> SpoolError {
    let mut text = String::new();
    let _ = file.read_to_string(&mut text);
    let holder = match text.trim().parse::<u32>() {
        Ok(pid) => format!("limbrigd process {pid}"),
        Err(_) => "another process".to_owned(),
    };
    SpoolError::Locked {
        dir: dir.to_owned(),
        lock,
        holder,
    }
}

fn entry_name(id: EntryId) -> String {
    format!("acq-{:032x}-{:08x}.bin", id.session, id.seq)
}

fn parse_name(name: &str) -> Option<EntryId> {
    let stem = name.strip_prefix("acq-")?.strip_suffix(".bin")?;
    let (s, q) = stem.split_once('-')?;
    if s.len() != 32 || q.len() != 8 {
        return None;
    }
    Some(EntryId {
        session: u128::from_str_radix(s, 16).ok()?,
        seq: u32::from_str_radix(q, 16).ok()?,
    })
}

fn read_entry(path: &Path) -> Result<Vec<u8>, SpoolError> {
    let corrupt = |reason: String| SpoolError::Corrupt {
        path: path.to_owned(),
        reason,
    };
    let mut file = File::open(path).map_err(io(path, "opening"))?;
    let mut header = [0u8; HEADER];
    if let Err(e) = file.read_exact(&mut header) {
        return Err(corrupt(format!("header unreadable ({e})")));
    }
    if &header[..8] != MAGIC {
        return Err(corrupt("not a spool entry (bad magic)".into()));
    }
    let mut len_bytes = [0u8; 8];
    len_bytes.copy_from_slice(&header[8..16]);
    let len = u64::from_le_bytes(len_bytes);
    if len > MAX_ENTRY_BYTES {
        return Err(corrupt(format!("length {len} exceeds the limit")));
    }
    let mut crc_bytes = [0u8; 4];
    crc_bytes.copy_from_slice(&header[16..20]);
    let crc = u32::from_le_bytes(crc_bytes);
    let actual = file.metadata().map_err(io(path, "reading metadata"))?.len();
    if actual != HEADER as u64 + len {
        return Err(corrupt(format!(
            "file holds {actual} bytes, header says {}",
            HEADER as u64 + len
        )));
    }
    let mut body = Vec::with_capacity(len as usize);
    file.read_to_end(&mut body).map_err(io(path, "reading"))?;
    if crc32fast::hash(&body) != crc {
        return Err(corrupt("checksum mismatch".into()));
    }
    Ok(body)
}

fn sync_dir(dir: &Path) -> Result<(), SpoolError> {
    limbrig_geometry::fsio::sync_dir(dir).map_err(io(dir, "syncing the directory"))
}

/// Write `name` in `dir` atomically and durably ([`limbrig_geometry::fsio::write_atomic`]).
fn write_atomic(dir: &Path, name: &str, data: &[u8]) -> Result<(), SpoolError> {
    let dest = dir.join(name);
    limbrig_geometry::fsio::write_atomic(&dest, data).map_err(io(&dest, "writing atomically"))
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u128 = 0xabcdef;

    #[test]
    fn put_get_remove_and_reopen() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut s = Spool::open(dir.path()).expect("open");
        let a = s.allocate(S).expect("id");
        let b = s.allocate(S).expect("id");
        assert_eq!((a.seq, b.seq), (1, 2));
        assert!(s.put(a, b"first").expect("put"));
        assert!(s.put(b, &[7u8; 10_000]).expect("put"));
        assert!(!s.put(a, b"again").expect("dup"), "an id is stored once");
        assert_eq!(s.get(a).expect("get"), b"first");
        assert!(s.remove(a).expect("remove"));
        assert!(!s.remove(a).expect("remove twice"));
        drop(s);
        let mut s = Spool::open(dir.path()).expect("reopen");
        assert_eq!(s.pending(), vec![b]);
        assert_eq!(s.get(b).expect("get").len(), 10_000);
        assert_eq!(
            s.allocate(S).expect("id").seq,
            3,
            "never reused after a restart"
        );
        assert_eq!(
            s.allocate(7).expect("id").seq,
            1,
            "sessions count separately"
        );
    }

    #[test]
    fn acknowledged_then_restart_still_does_not_reuse() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut s = Spool::open(dir.path()).expect("open");
        let a = s.allocate(S).expect("id");
        s.put(a, b"x").expect("put");
        s.remove(a).expect("ack");
        drop(s);
        let mut s = Spool::open(dir.path()).expect("reopen");
        assert!(s.is_empty());
        assert_eq!(s.allocate(S).expect("id").seq, 2);
    }

    #[test]
    fn interrupted_and_damaged_entries() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut s = Spool::open(dir.path()).expect("open");
        let one = EntryId { session: S, seq: 1 };
        let two = EntryId { session: S, seq: 2 };
        s.put(one, b"good entry").expect("put");
        s.put(two, b"soon damaged").expect("put");
        drop(s);
        // A crash mid-write leaves a temp file; bit rot flips a byte of entry 2.
        let tmp = dir.path().join(format!(
            "{}.tmp",
            entry_name(EntryId { session: S, seq: 3 })
        ));
        fs::write(&tmp, b"partial").expect("write");
        let p2 = dir.path().join(entry_name(two));
        let mut bytes = fs::read(&p2).expect("read");
        let last = bytes.len() - 1;
        bytes[last] ^= 0xff;
        fs::write(&p2, bytes).expect("write");
        let s = Spool::open(dir.path()).expect("reopen");
        assert_eq!(s.pending(), vec![one]);
        assert!(p2.with_extension("corrupt").exists());
        assert!(!tmp.exists());
        assert!(matches!(s.get(two), Err(SpoolError::Missing { .. })));
    }

    #[test]
    fn a_second_owner_is_refused_naming_the_first() {
        let dir = tempfile::tempdir().expect("tempdir");
        let first = Spool::open(dir.path()).expect("open");
        let e = Spool::open(dir.path()).expect_err("locked");
        let msg = e.to_string();
        assert!(matches!(e, SpoolError::Locked { .. }), "{msg}");
        assert!(
            msg.contains(&format!("process {}", std::process::id())),
            "names the holder: {msg}"
        );
        assert!(matches!(
            Spool::check(dir.path()),
            Err(SpoolError::Locked { .. })
        ));
        drop(first);
        assert_eq!(Spool::check(dir.path()).expect("free"), "free");
        Spool::open(dir.path()).expect("free again once the first is closed");
    }

    #[test]
    fn a_write_cut_by_a_crash_is_removed_on_open() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut s = Spool::open(dir.path()).expect("open");
        let one = EntryId { session: S, seq: 1 };
        s.put(one, b"kept").expect("put");
        drop(s);
        // What fsio leaves when the process dies between create and rename: a torn entry and a
        // torn sequence counter, each under its temporary name.
        let torn = [
            format!(".{}.tmp-4242-0", entry_name(EntryId { session: S, seq: 2 })),
            format!(".next-{S:032x}.tmp-4242-1"),
        ];
        for t in &torn {
            fs::write(dir.path().join(t), b"LBRSPOOL torn").expect("write");
        }
        // Not ours: left alone.
        fs::write(dir.path().join(".hidden.tmp-x"), b"x").expect("write");
        let s = Spool::open(dir.path()).expect("reopen");
        assert_eq!(s.pending(), vec![one]);
        for t in &torn {
            assert!(!dir.path().join(t).exists(), "{t} removed");
        }
        assert!(dir.path().join(".hidden.tmp-x").exists());
        assert!(is_write_in_progress(".acq-x.bin.tmp-1-2"));
        assert!(!is_write_in_progress(".acq-x.bin.tmp-1-"));
        assert!(!is_write_in_progress("acq-x.bin.tmp-1-2"));
    }

    #[test]
    fn a_full_disk_is_told_apart() {
        let full = SpoolError::Io {
            path: PathBuf::from("/spool/acq.bin"),
            action: "writing atomically",
            source: std::io::Error::from_raw_os_error(28),
        };
        assert!(full.is_storage_full());
        let denied = SpoolError::Io {
            path: PathBuf::from("/spool/acq.bin"),
            action: "writing atomically",
            source: std::io::Error::from(std::io::ErrorKind::PermissionDenied),
        };
        assert!(!denied.is_storage_full());
        assert!(!SpoolError::TooLarge { bytes: 1 }.is_storage_full());
    }

    #[test]
    fn truncated_entry_is_caught() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut s = Spool::open(dir.path()).expect("open");
        let id = EntryId { session: S, seq: 5 };
        s.put(id, &[1u8; 100]).expect("put");
        let p = dir.path().join(entry_name(id));
        let bytes = fs::read(&p).expect("read");
        fs::write(&p, &bytes[..50]).expect("truncate");
        let err = read_entry(&p).expect_err("truncated");
        assert!(err.to_string().contains("header says"), "{err}");
        assert_eq!(parse_name(&entry_name(id)), Some(id));
        assert_eq!(parse_name("acq-1-2.bin"), None);
    }
}
