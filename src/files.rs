//! Bounded reads of input files (a device such as `/dev/zero`, or a file far larger than any
//! model, calibration or pose file, would otherwise be read until memory runs out) and atomic
//! writes of output files (and the quoting of their CSV cells).

use std::fs::File;
use std::io::{self, Read};
use std::os::unix::fs::FileTypeExt;
use std::path::Path;

/// Largest text input (calibration, pose, config files): 64 MiB, thousands of times a real one.
pub const MAX_TEXT_BYTES: u64 = 64 << 20;

/// Largest mesh file: 1 GiB, a binary STL of 20 million triangles.
pub const MAX_MESH_BYTES: u64 = 1 << 30;

/// The directory `path` names a file in: its parent, or `.` for a bare file name.
pub fn directory_of(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// The free bytes (for an unprivileged writer) of the file system that `path`'s directory
/// is on, if it can be asked.
pub fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let dir = directory_of(path);
    let c_path = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: `c_path` is NUL-terminated and `stats` a valid place for statvfs to fill.
    let mut stats: libc::statvfs = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::statvfs(c_path.as_ptr(), &mut stats) };
    (r == 0).then(|| (stats.f_bavail as u64).saturating_mul(stats.f_frsize as u64))
}

/// The bytes of `path`, refused (`InvalidData`) if it is a device or holds more than
/// `max_bytes`.
pub fn read_bounded(path: &Path, max_bytes: u64) -> io::Result<Vec<u8>> {
    let file = File::open(path)?;
    let kind = file.metadata()?.file_type();
    if kind.is_char_device() || kind.is_block_device() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            "is a device, not a file",
        ));
    }
    let mut bytes = Vec::new();
    file.take(max_bytes + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max_bytes {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("is larger than {} MiB", max_bytes >> 20),
        ));
    }
    Ok(bytes)
}

/// [`read_bounded`] as UTF-8 text.
pub fn read_text_bounded(path: &Path, max_bytes: u64) -> io::Result<String> {
    String::from_utf8(read_bounded(path, max_bytes)?)
        .map_err(|_| io::Error::new(io::ErrorKind::InvalidData, "is not UTF-8 text"))
}

/// Writes `bytes` to `path` through a temporary file beside it and a rename, so a reader
/// never sees a half-written file. A failed write or rename (the target a directory, a full
/// disk) leaves no temporary file behind.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let tmp = path.with_extension(format!(
        "{}.tmp{}",
        path.extension().and_then(|e| e.to_str()).unwrap_or(""),
        std::process::id()
    ));
    let written = std::fs::write(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// `field` as one CSV cell (RFC 4180): quoted, inner quotes doubled, where it holds a comma,
/// a quote or a line break; as it is otherwise.
pub fn csv_field(field: &str) -> std::borrow::Cow<'_, str> {
    if field.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", field.replace('"', "\"\"")).into()
    } else {
        field.into()
    }
}

/// The file name a lab file's `file` column gives a frame from `source` (a path, or a
/// capture adapter's name for a frame without one): the path's last component, else
/// `source` as it is.
pub fn frame_file_name(source: &str) -> String {
    std::path::Path::new(source)
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| source.to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frames_file_name_is_its_paths_last_part_or_its_source() {
        assert_eq!(frame_file_name("/lab/trial 3/AT_0160.tif"), "AT_0160.tif");
        assert_eq!(frame_file_name("AT_0160.tif"), "AT_0160.tif");
        assert_eq!(frame_file_name("synthetic frame 12"), "synthetic frame 12");
        assert_eq!(frame_file_name("/"), "/");
        assert_eq!(frame_file_name(""), "");
    }

    #[test]
    fn csv_cells_are_quoted_only_where_they_must_be() {
        assert_eq!(
            csv_field("last pose (by edge support)"),
            "last pose (by edge support)"
        );
        assert_eq!(
            csv_field("first pose, confirmed"),
            "\"first pose, confirmed\""
        );
        assert_eq!(csv_field("a \"b\"\nc"), "\"a \"\"b\"\"\nc\"");
    }

    #[test]
    fn devices_and_oversized_files_are_refused_and_others_read() {
        let dev = read_bounded(Path::new("/dev/zero"), MAX_TEXT_BYTES);
        assert!(dev.is_err_and(|e| e.to_string().contains("device")));
        let dir = std::env::temp_dir().join(format!("ft-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.txt");
        std::fs::write(&p, "0123456789").unwrap();
        assert_eq!(
            read_text_bounded(&p, 10).ok().as_deref(),
            Some("0123456789")
        );
        assert!(read_bounded(&p, 9).is_err_and(|e| e.to_string().contains("larger")));
        // Onto a directory: refused, and nothing left beside it.
        let target = dir.join("sub");
        std::fs::create_dir(&target).unwrap();
        assert!(write_atomically(&target, b"x").is_err());
        let left: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(left.len(), 2, "{left:?}");
        write_atomically(&dir.join("b.txt"), b"ok").unwrap();
        assert_eq!(std::fs::read(dir.join("b.txt")).unwrap(), b"ok");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
