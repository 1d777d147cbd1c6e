//! Atomic file writing: each file is written beside its final name and renamed, so a reader
//! (or a crash) never sees half a file.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// The temporary name for `path`: hidden, with the pid, keeping the extension (plotters picks
/// the image format from it).
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = match name.rsplit_once('.') {
        Some((stem, ext)) => format!(".{stem}.partial-{}.{ext}", std::process::id()),
        None => format!(".{name}.partial-{}", std::process::id()),
    };
    path.with_file_name(tmp)
}

/// Lets `produce` create the file at a temporary path, then renames it to `path`. On failure
/// the temporary file is removed and `path` is left as it was.
pub fn write_with<E: std::fmt::Display>(
    path: &Path,
    produce: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), String> {
    let tmp = temp_path(path);
    let result = produce(&tmp)
        .map_err(|e| e.to_string())
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| e.to_string()))
        .map_err(|e| format!("{}: {e}", path.display()));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes what `fill` writes to a buffered file, synced before the rename.
pub fn write_atomic(path: &Path, fill: impl FnOnce(&mut dyn Write) -> io::Result<()>) -> Result<(), String> {
    write_with(path, |tmp| -> io::Result<()> {
        let mut w = BufWriter::new(File::create(tmp)?);
        fill(&mut w)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()
    })
}

pub fn write_atomic_bytes(path: &Path, bytes: &[u8]) -> Result<(), String> {
    write_atomic(path, |w| w.write_all(bytes))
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
    fn temp_names_keep_the_extension() {
        let t = temp_path(Path::new("out/histogram.png"));
        let name = t.file_name().unwrap().to_str().unwrap();
        assert!(
            name.starts_with(".histogram.partial-") && name.ends_with(".png"),
            "{name}"
        );
        assert_eq!(t.parent(), Some(Path::new("out")));
    }

    #[test]
    fn writes_replace_the_file_and_leave_no_temporary() {
        let d = scratch("atomic");
        let p = d.join("a.json");
        write_atomic_bytes(&p, b"one").unwrap();
        write_atomic_bytes(&p, b"two").unwrap();
        assert_only_file(&d, &p, b"two");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let d = scratch("failed");
        let p = d.join("a.csv");
        write_atomic_bytes(&p, b"old").unwrap();
        let e = write_atomic(&p, |w| {
            w.write_all(b"half")?;
            Err(io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(e.contains("disk full"), "{e}");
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
