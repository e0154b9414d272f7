//! Files that appear whole or not at all: written beside the target under a temporary name,
//! then renamed over it, so that a reader (or a crash) never sees half a file.

use std::path::Path;

use crate::error::ImageError;

/// Runs `write` on a temporary path in the directory of `path`, then renames the result to
/// `path`; on any error the temporary file is removed and `path` is left as it was. `what`
/// names the path in the error for a path without a file name (e.g. `"PNG path"`).
///
/// ```
/// let path = std::env::temp_dir().join("rayemb-doc-atomic.txt");
/// rayemb_image::write_atomically(&path, "text path", |tmp| {
///     std::fs::write(tmp, "whole").map_err(|e| rayemb_image::ImageError::Io { path: tmp.into(), source: e })
/// })?;
/// assert_eq!(std::fs::read_to_string(&path)?, "whole");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn write_atomically(
    path: &Path,
    what: &'static str,
    write: impl FnOnce(&Path) -> Result<(), ImageError>,
) -> Result<(), ImageError> {
    let file_name = path
        .file_name()
        .ok_or_else(|| ImageError::InvalidParameter { what, reason: format!("{} has no file name", path.display()) })?;
    // Same directory, so that the rename stays on one file system and is atomic.
    let tmp = path.with_file_name(format!(".{}.tmp{}", file_name.to_string_lossy(), std::process::id()));
    // The bytes reach the disk before the rename makes them the file: otherwise a power loss
    // could leave the new name over an empty file.
    let written = write(&tmp)
        .and_then(|()| std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(|e| ImageError::io(&tmp, e)));
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        ImageError::io(path, e)
    })
}
