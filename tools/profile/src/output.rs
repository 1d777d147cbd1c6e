//! Atomic file writing: each file is written beside its final name, synced and renamed, so a
//! reader (or a crash) never sees half a file. The work is
//! [`gaitd_service::files`]'s; these wrappers give this crate's `String` errors, which name the
//! path.

use std::io::{self, Write};
use std::path::Path;

use gaitd_service::files;

/// Lets `produce` create the file at a temporary path (keeping the extension: plotters picks
/// the image format from it), then renames it to `path`. On failure the temporary file is
/// removed and `path` is left as it was.
pub fn write_with<E: std::fmt::Display>(
    path: &Path,
    produce: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), String> {
    files::write_atomic_via(path, |tmp| {
        produce(tmp).map_err(|e| io::Error::other(e.to_string()))
    })
    .map_err(|e| e.to_string())
}

/// Writes what `fill` writes to a buffered file, synced before the rename.
pub fn write_atomic(path: &Path, fill: impl FnOnce(&mut dyn Write) -> io::Result<()>) -> Result<(), String> {
    files::write_atomic_with(path, fill).map_err(|e| e.to_string())
}

pub fn write_atomic_bytes(path: &Path, bytes: &[u8]) -> Result<(), String> {
    files::write_atomic(path, bytes).map_err(|e| e.to_string())
}

/// Creates `dir` and checks a file can be written in it (before a long run, not after).
pub fn prepare_dir(dir: &Path) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let probe = dir.join(".gaitd-profile-probe");
    write_atomic_bytes(&probe, b"")?;
    std::fs::remove_file(&probe).map_err(|e| format!("{}: {e}", probe.display()))
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;

    fn scratch(test: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gaitd-profile-test-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        prepare_dir(&d).unwrap();
        d
    }

    /// `dir` holds `path` alone (no temporary left behind), with `content`.
    fn assert_only_file(dir: &Path, path: &Path, content: &[u8]) {
        assert_eq!(std::fs::read(path).unwrap(), content);
        assert_eq!(std::fs::read_dir(dir).unwrap().count(), 1);
    }

    #[test]
    fn a_failed_producer_names_the_path_and_keeps_the_old_file() {
        let d = scratch("producer");
        let p = d.join("histogram.png");
        write_atomic_bytes(&p, b"old").unwrap();
        let e = write_with(&p, |tmp| {
            assert_eq!(tmp.extension(), p.extension());
            std::fs::write(tmp, b"half").unwrap();
            Err("no font")
        })
        .unwrap_err();
        assert!(
            e.contains("no font") && e.contains(&p.display().to_string()),
            "{e}"
        );
        assert_only_file(&d, &p, b"old");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn an_unwritable_directory_is_refused_up_front() {
        let d = scratch("unwritable");
        let file = d.join("f");
        std::fs::write(&file, b"").unwrap();
        // A directory below a regular file can never be created.
        assert!(prepare_dir(&file.join("sub")).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }
}
