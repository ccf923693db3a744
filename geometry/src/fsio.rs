//! Durable, atomic file writes: the one implementation every crate uses for files a user must
//! not lose (sessions, spool entries, calibration files, PLY scans, rendered truth).
//!
//! A write goes to a uniquely named temporary sibling (`.<name>.tmp-<pid>-<n>`, created with
//! `create_new` so two writers never share it), is flushed and `fsync`ed, renamed over the
//! destination, and the directory is `fsync`ed so the rename itself survives a power cut. On any
//! failure the temporary file is removed and the destination is untouched: a reader sees either
//! the old file or the whole new one, never a torn one.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Write `bytes` to `path` atomically and durably (see the module docs).
///
/// # Errors
/// The underlying I/O error; `InvalidInput` when `path` has no file name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes), |e| e)
}

/// Write through `body` into a temporary sibling of `path`, then sync and rename it over `path`
/// (see the module docs). `io_error` turns this function's own I/O failures into `E`.
///
/// # Errors
/// What `body` returns, or an I/O failure mapped by `io_error`.
pub fn write_atomic_with<E>(
    path: &Path,
    body: impl FnOnce(&mut BufWriter<File>) -> Result<(), E>,
    io_error: impl Fn(io::Error) -> E,
) -> Result<(), E> {
    let Some(name) = path.file_name() else {
        return Err(io_error(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("{} has no file name", path.display()),
        )));
    };
    let dir = parent_dir(path);
    let tmp = dir.join(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        TEMP_COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&tmp)
        .map_err(&io_error)?;
    let result = (|| {
        let mut w = BufWriter::with_capacity(1 << 16, file);
        body(&mut w)?;
        let file = w.into_inner().map_err(|e| io_error(e.into_error()))?;
        file.sync_all().map_err(&io_error)?;
        drop(file);
        fs::rename(&tmp, path).map_err(&io_error)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
        return result;
    }
    sync_dir(&dir).map_err(&io_error)
}

/// `fsync` a directory so that renames and creations in it are durable.
///
/// # Errors
/// The I/O error from opening or syncing it.
pub fn sync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

/// Move the finished directory `from` to `to`, which must not exist yet (not even as a
/// dangling symlink or an empty directory), and make the move durable. The name is claimed
/// first with `create_dir`, which fails on anything already there, and the rename then
/// replaces that empty directory in one step; so a directory that appears at `to` meanwhile is
/// never replaced. On failure `from` is left as it was and nothing stays at `to`.
///
/// # Errors
/// `AlreadyExists` when `to` exists; other I/O errors.
pub fn rename_dir_new(from: &Path, to: &Path) -> io::Result<()> {
    fs::create_dir(to)?;
    if let Err(e) = fs::rename(from, to) {
        let _ = fs::remove_dir(to);
        return Err(e);
    }
    sync_dir(&parent_dir(to))
}

fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_moves_only_to_a_free_name() {
        let root = tempfile::tempdir().expect("tempdir");
        let (from, to) = (root.path().join("a.partial"), root.path().join("a"));
        fs::create_dir(&from).expect("mkdir");
        fs::write(from.join("f"), b"x").expect("write");
        // Taken names, even an empty directory or a dangling symlink, are refused.
        fs::create_dir(&to).expect("mkdir");
        let e = rename_dir_new(&from, &to).expect_err("taken");
        assert_eq!(e.kind(), io::ErrorKind::AlreadyExists);
        fs::remove_dir(&to).expect("rmdir");
        std::os::unix::fs::symlink(root.path().join("nowhere"), &to).expect("symlink");
        assert!(rename_dir_new(&from, &to).is_err());
        fs::remove_file(&to).expect("rm");
        assert!(
            from.join("f").exists(),
            "the source is untouched on failure"
        );
        rename_dir_new(&from, &to).expect("free name");
        assert_eq!(fs::read(to.join("f")).expect("moved"), b"x");
        assert!(!from.exists());
    }

    #[test]
    fn writes_replaces_and_leaves_no_temporaries() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("scan.bin");
        write_atomic(&path, b"first").expect("write");
        write_atomic(&path, b"second, longer").expect("replace");
        assert_eq!(fs::read(&path).expect("read"), b"second, longer");
        let names: Vec<_> = fs::read_dir(dir.path())
            .expect("list")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("scan.bin")]);
    }

    #[test]
    fn a_failing_body_keeps_the_old_file_and_removes_the_temporary() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("calibration.toml");
        write_atomic(&path, b"good").expect("write");
        let r: Result<(), String> = write_atomic_with(
            &path,
            |w| {
                w.write_all(b"half").map_err(|e| e.to_string())?;
                Err("encoder failed".to_string())
            },
            |e| e.to_string(),
        );
        assert_eq!(r, Err("encoder failed".to_string()));
        assert_eq!(fs::read(&path).expect("read"), b"good");
        assert_eq!(fs::read_dir(dir.path()).expect("list").count(), 1);
    }

    #[test]
    fn a_missing_directory_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("no/such/dir/file");
        let e = write_atomic(&path, b"x").expect_err("must fail");
        assert_eq!(e.kind(), io::ErrorKind::NotFound);
        assert!(write_atomic(Path::new("/"), b"x").is_err());
    }
}
