//! One process per role and service prefix: a second daemon (or simulator) on the same
//! prefix would publish commands beside the first. The lock is an advisory file lock, so the
//! kernel releases it however the holder dies; the file holds the holder's pid for the error.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Overrides the lock directory (tests, or a service manager's runtime directory shared by
/// every gaitd process of a machine).
pub const LOCK_DIR_ENV: &str = "GAITD_LOCK_DIR";

#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("another {role} is already running on service prefix '{prefix}' (pid {pid}, lock {path}); stop it first or pick another --prefix")]
    Held {
        role: String,
        prefix: String,
        pid: String,
        path: PathBuf,
    },
    #[error("cannot use the instance lock {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Held for the life of the process; dropping it releases the lock.
#[derive(Debug)]
pub struct InstanceLock {
    _file: File,
    path: PathBuf,
}

impl InstanceLock {
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The lock directory: `$GAITD_LOCK_DIR`, else `gaitd` in the system's temporary directory
/// (the one iceoryx2 keeps its own files in, so every process that shares the services
/// shares the locks).
pub fn lock_dir() -> PathBuf {
    std::env::var_os(LOCK_DIR_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/tmp/gaitd"))
}

fn lock_path(dir: &Path, role: &str, prefix: &str) -> PathBuf {
    let safe: String = prefix
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    dir.join(format!("{role}.{safe}.lock"))
}

/// Takes the lock of `role` (e.g. "gaitd") on `prefix`, or says who holds it.
pub fn acquire(role: &str, prefix: &str) -> Result<InstanceLock, LockError> {
    acquire_in(&lock_dir(), role, prefix)
}

pub fn acquire_in(dir: &Path, role: &str, prefix: &str) -> Result<InstanceLock, LockError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| LockError::Io { path, source }
    };
    if !dir.exists() {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        // Shared by every user's processes, like /tmp itself.
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o1777));
    }
    let path = lock_path(dir, role, prefix);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io(&path))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let mut pid = String::new();
            let _ = file.read_to_string(&mut pid);
            let pid = pid.trim();
            return Err(LockError::Held {
                role: role.into(),
                prefix: prefix.into(),
                pid: if pid.is_empty() {
                    "unknown".into()
                } else {
                    pid.into()
                },
                path,
            });
        }
        Err(TryLockError::Error(e)) => return Err(io(&path)(e)),
    }
    let write_pid = |f: &mut File| -> std::io::Result<()> {
        f.set_len(0)?;
        f.seek(SeekFrom::Start(0))?;
        writeln!(f, "{}", std::process::id())?;
        f.flush()
    };
    write_pid(&mut file).map_err(io(&path))?;
    Ok(InstanceLock { _file: file, path })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(test: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gaitd-lock-test-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_until_it_drops() {
        let dir = scratch("second");
        let first = acquire_in(&dir, "gaitd", "robot/one").unwrap();
        assert!(first.path().starts_with(&dir));
        let err = acquire_in(&dir, "gaitd", "robot/one").unwrap_err();
        let text = err.to_string();
        assert!(text.contains("already running"), "{text}");
        assert!(text.contains(&std::process::id().to_string()), "{text}");
        // Another prefix or another role is independent.
        let _other = acquire_in(&dir, "gaitd", "robot-two").unwrap();
        let _sim = acquire_in(&dir, "gaitd-sim", "robot/one").unwrap();
        drop(first);
        let again = acquire_in(&dir, "gaitd", "robot/one").unwrap();
        drop(again);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_unusable_directory_is_an_io_error() {
        let dir = scratch("file");
        std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
        std::fs::write(&dir, b"not a directory").unwrap();
        let err = acquire_in(&dir, "gaitd", "p").unwrap_err();
        assert!(matches!(err, LockError::Io { .. }), "{err:?}");
        let _ = std::fs::remove_file(&dir);
    }
}
