//! Atomic file replacement for reports, baselines, manifests and figures: the new content is
//! written to a temporary file in the same directory, synced, renamed over the final name, and
//! the directory is synced, so a reader (or a crash, or a power cut) sees either the whole old
//! file or the whole new one, never half a file.
//!
//! Errors are [`std::io::Error`]s of the underlying kind whose message names the final path
//! and the step that failed ("out/a.json: creating out/.a.partial-12-0.json: No such file or
//! directory (os error 2)"). On failure the temporary file is removed and the
//! final path is left as it was.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Distinguishes the temporary files of concurrent writes from one process.
static NEXT_TEMP: AtomicU64 = AtomicU64::new(0);

/// The temporary name for `path`: in the same directory (a rename does not cross file
/// systems), hidden, unique to this process and call, and keeping the extension (plotters,
/// for one, picks the image format from it): `dir/.stem.partial-PID-N.ext`.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tag = format!(
        "partial-{}-{}",
        std::process::id(),
        NEXT_TEMP.fetch_add(1, Ordering::Relaxed)
    );
    let tmp = match name.rsplit_once('.') {
        Some((stem, ext)) if !stem.is_empty() => format!(".{stem}.{tag}.{ext}"),
        _ => format!(".{name}.{tag}"),
    };
    path.with_file_name(tmp)
}

/// Writes `bytes` to `path` atomically (see the module documentation).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Writes what `fill` writes (through a buffer) to `path` atomically. An error from `fill`
/// fails the write and leaves `path` as it was.
pub fn write_atomic_with(path: &Path, fill: impl FnOnce(&mut dyn Write) -> io::Result<()>) -> io::Result<()> {
    let tmp = temp_for(path)?;
    let written = (|| {
        let file = File::create(&tmp).map_err(|e| step(path, &format!("creating {}", tmp.display()), e))?;
        let mut w = BufWriter::new(file);
        fill(&mut w)
            .and_then(|()| w.flush())
            .map_err(|e| step(path, &format!("writing {}", tmp.display()), e))?;
        let file = w
            .into_inner()
            .map_err(|e| step(path, &format!("writing {}", tmp.display()), e.into_error()))?;
        file.sync_all()
            .map_err(|e| step(path, &format!("syncing {}", tmp.display()), e))
    })();
    install(path, &tmp, written)
}

/// Lets `produce` create the file at the temporary path it is given (for writers that take a
/// path rather than a stream, such as an image encoder), then syncs it, renames it to `path`
/// and syncs the directory. An error from `produce` comes back with `path` named in it, and
/// the temporary file is removed.
pub fn write_atomic_via(path: &Path, produce: impl FnOnce(&Path) -> io::Result<()>) -> io::Result<()> {
    let tmp = temp_for(path)?;
    let written = produce(&tmp)
        .map_err(|e| step(path, &format!("producing {}", tmp.display()), e))
        .and_then(|()| sync_file(&tmp).map_err(|e| step(path, &format!("syncing {}", tmp.display()), e)));
    install(path, &tmp, written)
}

/// The temporary path for `path`, or an error if `path` names no file.
fn temp_for(path: &Path) -> io::Result<PathBuf> {
    if path.file_name().is_none() {
        return Err(step(
            path,
            "the path names no file",
            io::Error::from(io::ErrorKind::InvalidInput),
        ));
    }
    Ok(temp_path(path))
}

/// After `written` (the synced temporary file `tmp`, or the error that stopped it): renames
/// `tmp` to `path` and syncs the directory, or removes `tmp` and returns the error.
fn install(path: &Path, tmp: &Path, written: io::Result<()>) -> io::Result<()> {
    let renamed = written.and_then(|()| {
        std::fs::rename(tmp, path).map_err(|e| step(path, &format!("renaming {}", tmp.display()), e))
    });
    if let Err(e) = renamed {
        let _ = std::fs::remove_file(tmp);
        return Err(e);
    }
    // The rename is done; syncing the directory makes it survive a crash.
    let dir = parent_dir(path);
    sync_dir(dir).map_err(|e| step(path, &format!("syncing the directory {}", dir.display()), e))
}

/// The directory holding `path` ("." for a bare file name).
fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

fn sync_file(path: &Path) -> io::Result<()> {
    std::fs::OpenOptions::new().write(true).open(path)?.sync_all()
}

fn sync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

/// `e` with the same kind and a message naming the final path and the step that failed.
fn step(path: &Path, what: &str, e: io::Error) -> io::Error {
    io::Error::new(e.kind(), format!("{}: {what}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(test: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gaitd-service-files-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// `dir` holds `path` alone (no temporary left behind), with `content`.
    fn assert_only_file(dir: &Path, path: &Path, content: &[u8]) {
        assert_eq!(std::fs::read(path).unwrap(), content);
        let names: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, [path.file_name().unwrap()], "{names:?}");
    }

    #[test]
    fn writes_then_replaces_and_leaves_no_temporary() {
        let d = scratch("replace");
        let p = d.join("a.json");
        write_atomic(&p, b"one").unwrap();
        assert_only_file(&d, &p, b"one");
        write_atomic(&p, b"two, longer").unwrap();
        assert_only_file(&d, &p, b"two, longer");
        write_atomic(&p, b"").unwrap();
        assert_only_file(&d, &p, b"");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_missing_directory_fails_naming_the_path() {
        let d = scratch("missing");
        let p = d.join("no-such-dir").join("report.md");
        let e = write_atomic(&p, b"x").unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::NotFound);
        let msg = e.to_string();
        assert!(msg.starts_with(&format!("{}: creating ", p.display())), "{msg}");
        assert!(!d.join("no-such-dir").exists());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_path_without_a_file_name_is_refused() {
        let e = write_atomic(Path::new("/"), b"x").unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        assert!(e.to_string().contains("names no file"), "{e}");
    }

    #[test]
    fn a_failed_fill_keeps_the_old_file() {
        let d = scratch("failed");
        let p = d.join("a.csv");
        write_atomic(&p, b"old").unwrap();
        let e = write_atomic_with(&p, |w| {
            w.write_all(b"half")?;
            Err(io::Error::other("disk full"))
        })
        .unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("disk full") && msg.contains(&p.display().to_string()),
            "{msg}"
        );
        assert_only_file(&d, &p, b"old");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_producer_writes_at_the_temporary_path() {
        let d = scratch("via");
        let p = d.join("figure.png");
        write_atomic_via(&p, |tmp| {
            assert_eq!(tmp.parent(), p.parent());
            assert_eq!(tmp.extension(), p.extension());
            std::fs::write(tmp, b"png")
        })
        .unwrap();
        assert_only_file(&d, &p, b"png");
        let e = write_atomic_via(&p, |tmp| {
            std::fs::write(tmp, b"half")?;
            Err(io::Error::other("encoder failed"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("encoder failed"), "{e}");
        assert_only_file(&d, &p, b"png");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn temp_names_are_hidden_unique_and_keep_the_extension() {
        let a = temp_path(Path::new("out/histogram.png"));
        let b = temp_path(Path::new("out/histogram.png"));
        assert_ne!(a, b);
        let name = a.file_name().unwrap().to_str().unwrap();
        assert!(
            name.starts_with(".histogram.partial-") && name.ends_with(".png"),
            "{name}"
        );
        assert_eq!(a.parent(), Some(Path::new("out")));
        let bare = temp_path(Path::new("LOG"));
        let name = bare.file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with(".LOG.partial-"), "{name}");
        let hidden = temp_path(Path::new(".env"));
        assert!(
            hidden.to_str().unwrap().starts_with("..env.partial-"),
            "{hidden:?}"
        );
    }

    #[test]
    fn a_bare_file_name_is_written_in_the_current_directory() {
        assert_eq!(parent_dir(Path::new("a.json")), Path::new("."));
        assert_eq!(parent_dir(Path::new("out/a.json")), Path::new("out"));
    }
}
