//! Files written whole or not at all: the content goes to a temporary file beside the target,
//! which then replaces it in one rename, so a reader (or a crash) never sees half a file.

use std::io;
use std::path::Path;

/// `fill` writes the content to the temporary path it is given; then it replaces `path`.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&Path) -> io::Result<()>,
) -> io::Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let tmp = tempfile::Builder::new().prefix(".apex-").tempfile_in(dir)?;
    fill(tmp.path())?;
    // The bytes reach the disk before the name does, and then the rename: after a power cut
    // `path` is the old file or the new one, whole.
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    fsync(dir)
}

/// Flushes a file's bytes, or a directory's entries (a file created or renamed there), to the
/// disk.
pub fn fsync(path: &Path) -> io::Result<()> {
    std::fs::File::open(path)?.sync_all()
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: impl AsRef<[u8]>) -> io::Result<()> {
    write_atomic_with(path, |tmp| std::fs::write(tmp, bytes.as_ref()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_and_leaves_nothing_behind_on_failure() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.json");
        write_atomic(&path, "one").unwrap();
        write_atomic(&path, "two").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "two");
        let failed = write_atomic_with(&path, |_| Err(io::Error::other("disk full")));
        assert!(failed.is_err());
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
