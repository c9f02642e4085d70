//! Files written whole or not at all.
//!
//! A result file that a client downloads must never be a prefix of itself: a `.npy` whose
//! header promises more rows than follow it is worse than no file, because every reader trusts
//! the header. So every result is written to `<name>.tmp` beside its final place, synced, and
//! renamed over it (a rename within one directory is atomic on POSIX file systems); a failure at
//! any step removes the temporary file and leaves whatever was there before. Every write goes
//! through [`faults::check_write`](super::faults::check_write), so tests can make any of them
//! fail like a full disk.

use super::{faults, Result, StorageError};
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// The temporary name a file is written under before it is committed.
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

/// The file under the buffer: every write is first checked against the fault plans, by the
/// final name so a plan aimed at `histograms.npy` catches it.
struct Checked {
    file: File,
    path: PathBuf,
}

impl Write for Checked {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        faults::check_write(&self.path, buf.len() as u64)?;
        self.file.write(buf)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

/// A file being written under its temporary name; [`AtomicFile::commit`] puts it in place.
/// Dropped without a commit, the temporary file is removed.
pub struct AtomicFile {
    out: Option<BufWriter<Checked>>,
    tmp: PathBuf,
    path: PathBuf,
}

impl std::fmt::Debug for AtomicFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AtomicFile")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl AtomicFile {
    /// Starts writing `path` (as `<path>.tmp`, replacing a stale one).
    pub fn create(path: &Path) -> Result<Self> {
        let tmp = temp_path(path);
        faults::check_write(path, 0).map_err(|e| StorageError::from_io(path, e))?;
        let file = File::create(&tmp).map_err(|e| StorageError::from_io(path, e))?;
        Ok(Self {
            out: Some(BufWriter::new(Checked {
                file,
                path: path.to_path_buf(),
            })),
            tmp,
            path: path.to_path_buf(),
        })
    }

    /// The final path, for messages.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Flushes, syncs and renames the file into place, then syncs the directory so the new
    /// name survives a power cut.
    pub fn commit(mut self) -> Result<()> {
        let Some(out) = self.out.take() else {
            return Err(StorageError::invalid(format!(
                "{} was already committed",
                self.path.display()
            )));
        };
        let checked = out
            .into_inner()
            .map_err(|e| StorageError::from_io(&self.path, e.into_error()))?;
        checked
            .file
            .sync_all()
            .map_err(|e| StorageError::from_io(&self.path, e))?;
        drop(checked);
        std::fs::rename(&self.tmp, &self.path).map_err(|e| StorageError::from_io(&self.path, e))?;
        if let Some(dir) = self.path.parent() {
            super::chunks::sync_dir(dir)?;
        }
        Ok(())
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match &mut self.out {
            Some(out) => out.write(buf),
            None => Err(io::Error::other("the file was already committed")),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        match &mut self.out {
            Some(out) => out.flush(),
            None => Ok(()),
        }
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.out.take().is_some() {
            // Not committed: the half-written file must not be mistaken for a result.
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Writes `bytes` to `path` atomically (see [`AtomicFile`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.write_all(bytes)
        .map_err(|e| StorageError::from_io(path, e))?;
    f.commit()
}

/// Puts a file some other code wrote at `tmp` in place as `path`, atomically, after the same
/// checks as [`AtomicFile::commit`] (its size counts against a fault plan's byte budget).
/// On failure `tmp` is removed.
pub fn commit_written(tmp: &Path, path: &Path) -> Result<()> {
    let done = (|| {
        let len = std::fs::metadata(tmp)
            .map_err(|e| StorageError::from_io(path, e))?
            .len();
        faults::check_write(path, len).map_err(|e| StorageError::from_io(path, e))?;
        File::open(tmp)
            .and_then(|f| f.sync_all())
            .map_err(|e| StorageError::from_io(path, e))?;
        std::fs::rename(tmp, path).map_err(|e| StorageError::from_io(path, e))?;
        if let Some(dir) = path.parent() {
            super::chunks::sync_dir(dir)?;
        }
        Ok(())
    })();
    if done.is_err() {
        let _ = std::fs::remove_file(tmp);
    }
    done
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::storage::faults::{clear, inject, FaultPlan};

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("histograms.npy");
        write_atomic(&path, b"old").unwrap();
        inject(dir.path(), FaultPlan::no_space_after(10_000));
        let e = write_atomic(&path, &vec![7u8; 20_000]).unwrap_err();
        assert_eq!(e.kind(), "storage-no-space");
        assert!(e.to_string().contains("histograms.npy"), "{e}");
        assert!(e.to_string().contains("No space left on device"), "{e}");
        clear(dir.path());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert!(!temp_path(&path).exists());
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
    }

    #[test]
    fn committing_a_file_written_elsewhere_is_checked_too() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("depth.png");
        let tmp = temp_path(&path);
        std::fs::write(&tmp, b"png").unwrap();
        inject(dir.path(), FaultPlan::no_space_on_file("depth.png"));
        assert_eq!(
            commit_written(&tmp, &path).unwrap_err().kind(),
            "storage-no-space"
        );
        assert!(!tmp.exists() && !path.exists());
        clear(dir.path());
        std::fs::write(&tmp, b"png").unwrap();
        commit_written(&tmp, &path).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"png");
    }
}
