//! Storage faults on purpose: a registry of [`FaultPlan`]s, each covering one directory tree,
//! that every write of the storage layer consults before it touches the disk.
//!
//! A full disk is the failure a lab daemon meets most often and tests least: it arrives in the
//! middle of a run, at whichever write happens to be next. Filling a real file system is slow,
//! needs privileges and cannot aim at one file, so the storage layer asks this registry first.
//! With no plan registered (every production daemon) a check is one uncontended lock of an empty
//! list. A plan is found by path prefix, so two daemons in one test process, each on its own
//! data directory, never see each other's faults.
//!
//! The injected error is the operating system's own `ENOSPC` ("No space left on device"), so
//! what reaches a client is exactly what a real full disk would produce.

use std::io;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// What goes wrong under one directory tree.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FaultPlan {
    /// Writes fail with `ENOSPC` once this many bytes have been written under the tree since
    /// the plan was installed (a write that would cross the budget fails whole). `Some(0)`: every
    /// write fails, the catalogue's included.
    pub no_space_after_bytes: Option<u64>,
    /// Writes to files with one of these names (the last path component, e.g.
    /// `histograms.npy`, `catalogue.sqlite`) fail with `ENOSPC`.
    pub no_space_on_files: Vec<String>,
    /// The free space reported for the tree instead of the file system's, bytes.
    pub free_bytes: Option<u64>,
}

impl FaultPlan {
    /// A plan under which writes to files named `name` fail.
    pub fn no_space_on_file(name: &str) -> Self {
        Self {
            no_space_on_files: vec![name.to_owned()],
            ..Self::default()
        }
    }

    /// A plan under which writes fail once `bytes` more have been written.
    pub fn no_space_after(bytes: u64) -> Self {
        Self {
            no_space_after_bytes: Some(bytes),
            ..Self::default()
        }
    }

    /// A plan that only reports `bytes` of free space.
    pub fn free_space(bytes: u64) -> Self {
        Self {
            free_bytes: Some(bytes),
            ..Self::default()
        }
    }
}

struct Entry {
    root: PathBuf,
    plan: FaultPlan,
    written: u64,
}

static REGISTRY: Mutex<Vec<Entry>> = Mutex::new(Vec::new());

fn registry() -> std::sync::MutexGuard<'static, Vec<Entry>> {
    REGISTRY.lock().unwrap_or_else(|p| p.into_inner())
}

/// Installs `plan` for every path under `root` (replacing an earlier plan for the same root and
/// restarting its byte count).
pub fn inject(root: &Path, plan: FaultPlan) {
    let mut reg = registry();
    reg.retain(|e| e.root != root);
    reg.push(Entry {
        root: root.to_path_buf(),
        plan,
        written: 0,
    });
}

/// Removes the plan for `root`, if any: the disk "has space again".
pub fn clear(root: &Path) {
    registry().retain(|e| e.root != root);
}

/// The error a full disk gives.
pub fn no_space_error() -> io::Error {
    io::Error::from_raw_os_error(rustix::io::Errno::NOSPC.raw_os_error())
}

/// Whether `bytes` may be written to `path` now; counts them against the plan's budget when
/// they may. The storage layer calls this before every write (with 0 for writes whose size it
/// does not control, such as SQLite's).
pub fn check_write(path: &Path, bytes: u64) -> io::Result<()> {
    let mut reg = registry();
    let Some(entry) = reg.iter_mut().find(|e| path.starts_with(&e.root)) else {
        return Ok(());
    };
    let named = path
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| entry.plan.no_space_on_files.iter().any(|f| f == n));
    if named {
        return Err(no_space_error());
    }
    if let Some(budget) = entry.plan.no_space_after_bytes {
        let after = entry.written.saturating_add(bytes);
        if after > budget || (bytes == 0 && entry.written >= budget) {
            return Err(no_space_error());
        }
        entry.written = after;
    }
    Ok(())
}

/// Bytes an unprivileged process may still write on the file system holding `dir` (what
/// `df` shows as available), or the plan's figure when a plan covers `dir`.
pub fn free_bytes(dir: &Path) -> io::Result<u64> {
    if let Some(free) = registry()
        .iter()
        .find(|e| dir.starts_with(&e.root))
        .and_then(|e| e.plan.free_bytes)
    {
        return Ok(free);
    }
    let st = rustix::fs::statvfs(dir).map_err(io::Error::from)?;
    Ok(st.f_bavail.saturating_mul(st.f_frsize))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn plans_apply_under_their_root_only_and_clear() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("a");
        let other = dir.path().join("b");
        inject(&root, FaultPlan::no_space_on_file("x.npy"));
        let e = check_write(&root.join("run/x.npy"), 10).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::StorageFull);
        assert!(e.to_string().contains("No space left on device"), "{e}");
        check_write(&root.join("run/y.npy"), 10).unwrap();
        check_write(&other.join("run/x.npy"), 10).unwrap();
        clear(&root);
        check_write(&root.join("run/x.npy"), 10).unwrap();
    }

    #[test]
    fn a_byte_budget_fails_the_write_that_crosses_it_and_every_later_one() {
        let dir = tempfile::tempdir().unwrap();
        inject(dir.path(), FaultPlan::no_space_after(100));
        let f = dir.path().join("f");
        check_write(&f, 60).unwrap();
        check_write(&f, 0).unwrap();
        check_write(&f, 40).unwrap();
        assert!(check_write(&f, 1).is_err());
        assert!(check_write(&f, 0).is_err());
        inject(dir.path(), FaultPlan::no_space_after(0));
        assert!(check_write(&f, 0).is_err());
        clear(dir.path());
    }

    #[test]
    fn free_space_is_the_file_systems_unless_a_plan_says_otherwise() {
        let dir = tempfile::tempdir().unwrap();
        assert!(free_bytes(dir.path()).unwrap() > 0);
        inject(dir.path(), FaultPlan::free_space(1234));
        assert_eq!(free_bytes(&dir.path().join("runs")).unwrap(), 1234);
        clear(dir.path());
        assert!(free_bytes(dir.path()).unwrap() != 1234);
        assert!(free_bytes(&dir.path().join("missing")).is_err());
    }
}
