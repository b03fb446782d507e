//! Writing outputs so that a failure leaves nothing half-written: every file goes to a
//! temporary name in its folder and is renamed into place only once it is whole.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The temporary name `path` is written under: `.<name>.tmp-<pid>` beside it.
pub fn temporary(path: &Path) -> PathBuf {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    dir.join(format!(".{name}.tmp-{}", std::process::id()))
}

/// Write `bytes` to `path` atomically. A failure (a full disk, a read-only folder) removes
/// the temporary file and names `path` in the error.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temporary(path);
    let written = std::fs::write(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path));
    written.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}
