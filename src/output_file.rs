//! Writing a command's outputs safely: never over one of its own inputs, and never half.
//!
//! Every output file is written under a temporary name in its own folder
//! ([`tempfile::NamedTempFile`]) and renamed over the final name only once it is complete, so a
//! crash, Ctrl-C or `kill -9` leaves the previous file or none, never a broken one (a rename
//! within one file system is atomic). A killed process can leave a `.NAME.*.tmp` file beside
//! the output; it is never read.
//!
//! [`refuse_overlap`] runs before a command writes anything: an output that is one of the
//! command's inputs (the same file by canonical path or by device and inode, so symlinks,
//! hard links and `./a/../a` are caught), or an output folder that contains one, is refused.

use std::fs::File;
use std::io::{self, BufWriter, Cursor, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Component, Path, PathBuf};

use image::{EncodableLayout, ImageBuffer, ImageFormat, Pixel, PixelWithColorType};
use tempfile::NamedTempFile;

/// An output file being written: bytes go to a temporary file beside `path`, which
/// [`AtomicFile::commit`] renames to `path`. Dropped without a commit, the temporary file is
/// removed and `path` is untouched.
pub struct AtomicFile {
    path: PathBuf,
    temp: BufWriter<NamedTempFile>,
}

impl AtomicFile {
    /// Starts writing `path` (its folder must exist).
    pub fn create(path: &Path) -> io::Result<AtomicFile> {
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let name = path.file_name().ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidInput,
                "the output path has no file name",
            )
        })?;
        let mut prefix = std::ffi::OsString::from(".");
        prefix.push(name);
        prefix.push(".");
        let temp = tempfile::Builder::new()
            .prefix(&prefix)
            .suffix(".tmp")
            .tempfile_in(dir)?;
        Ok(AtomicFile {
            path: path.to_path_buf(),
            temp: BufWriter::new(temp),
        })
    }

    /// Flushes the data to disk and renames the file to its final name.
    pub fn commit(self) -> io::Result<()> {
        let temp = self.temp.into_inner().map_err(|e| e.into_error())?;
        // The data must be on disk before the rename makes it the output, or a power cut
        // could leave the new name with no data.
        temp.as_file().sync_all()?;
        set_output_permissions(temp.as_file())?;
        temp.persist(&self.path).map_err(|e| e.error)?;
        Ok(())
    }
}

/// Gives a file made by `tempfile` (mode 0600) the mode `File::create` would have given it.
pub fn set_output_permissions(file: &File) -> io::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    file.set_permissions(std::fs::Permissions::from_mode(0o666 & !umask()))
}

/// The process's umask, read from /proc (setting it to read it back would race with other
/// threads creating files); 022 where /proc does not say.
fn umask() -> u32 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("Umask:"))
                .and_then(|v| u32::from_str_radix(v.trim(), 8).ok())
        })
        .unwrap_or(0o022)
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.temp.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.temp.flush()
    }
}

/// Writes `bytes` to `path` atomically (the previous file or the new one, never a part).
pub fn write_atomic(path: &Path, bytes: impl AsRef<[u8]>) -> io::Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.write_all(bytes.as_ref())?;
    f.commit()
}

/// Saves an image atomically, in the format its extension names (as `ImageBuffer::save`).
pub fn save_image<P, C>(img: &ImageBuffer<P, C>, path: &Path) -> image::ImageResult<()>
where
    P: Pixel + PixelWithColorType,
    [P::Subpixel]: EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    save_image_with_format(img, path, ImageFormat::from_path(path)?)
}

/// Saves an image atomically in `format`.
pub fn save_image_with_format<P, C>(
    img: &ImageBuffer<P, C>,
    path: &Path,
    format: ImageFormat,
) -> image::ImageResult<()>
where
    P: Pixel + PixelWithColorType,
    [P::Subpixel]: EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let mut bytes = Cursor::new(Vec::new());
    img.write_to(&mut bytes, format)?;
    write_atomic(path, bytes.into_inner())?;
    Ok(())
}

/// What a command writes: one file, or a folder it fills.
#[derive(Debug, Clone, Copy)]
pub enum Output<'a> {
    File(&'a Path),
    Dir(&'a Path),
}

/// An output that would overwrite, or hold, one of the command's inputs.
#[derive(Debug, thiserror::Error)]
#[error("refusing to write {output}: {how} the input {input} (choose another output path)")]
pub struct OverlapError {
    pub output: PathBuf,
    pub input: PathBuf,
    pub how: &'static str,
}

/// The absolute path of `p` with every symlink resolved, for a path that may not exist yet:
/// the longest existing ancestor is canonicalised and the rest appended (`..` in the rest
/// taken lexically, as nothing there exists to be a symlink).
pub fn resolve(p: &Path) -> io::Result<PathBuf> {
    let abs = if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir()?.join(p)
    };
    let mut existing = abs.as_path();
    let mut rest = Vec::new();
    loop {
        match existing.canonicalize() {
            Ok(c) => {
                let mut out = c;
                for part in rest.iter().rev() {
                    match part {
                        Component::ParentDir => {
                            out.pop();
                        }
                        Component::CurDir => {}
                        other => out.push(other.as_os_str()),
                    }
                }
                return Ok(out);
            }
            Err(_) => match (existing.parent(), existing.components().next_back()) {
                (Some(parent), Some(last)) => {
                    rest.push(last);
                    existing = parent;
                }
                _ => return Ok(abs),
            },
        }
    }
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}

/// Refuses outputs that are, or (a folder) contain, one of `inputs`. Inputs that do not exist
/// are ignored (the command reports them itself).
pub fn refuse_overlap(inputs: &[&Path], outputs: &[Output<'_>]) -> Result<(), OverlapError> {
    for input in inputs {
        let Ok(input_real) = input.canonicalize() else {
            continue;
        };
        for output in outputs {
            let (path, is_dir) = match *output {
                Output::File(p) => (p, false),
                Output::Dir(p) => (p, true),
            };
            let out_real = resolve(path).unwrap_or_else(|_| path.to_path_buf());
            let err = |how| OverlapError {
                output: path.to_path_buf(),
                input: input.to_path_buf(),
                how,
            };
            if out_real == input_real || same_file(path, input) {
                return Err(err("it is"));
            }
            if is_dir && input_real.starts_with(&out_real) {
                return Err(err("it is a folder holding"));
            }
        }
    }
    Ok(())
}

/// [`refuse_overlap`] for a folder output whose files are known by name: besides the folder
/// holding an input, a file it would write that is a hard link to an input is refused.
pub fn refuse_overlap_in_dir(
    inputs: &[&Path],
    dir: &Path,
    names: &[&str],
) -> Result<(), OverlapError> {
    let files: Vec<PathBuf> = names.iter().map(|n| dir.join(n)).collect();
    let mut outputs = vec![Output::Dir(dir)];
    outputs.extend(files.iter().map(|f| Output::File(f)));
    refuse_overlap(inputs, &outputs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("lidarcam-output-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn overlap_is_caught_through_symlinks_hard_links_and_dot_dot() {
        let d = scratch("overlap");
        let input = d.join("log.mcap");
        std::fs::write(&input, b"x").unwrap();
        std::os::unix::fs::symlink(&input, d.join("link.mcap")).unwrap();
        std::fs::hard_link(&input, d.join("hard.mcap")).unwrap();
        std::fs::create_dir(d.join("sub")).unwrap();
        let inputs = [input.as_path()];
        for out in [
            input.clone(),
            d.join("link.mcap"),
            d.join("hard.mcap"),
            d.join("sub/../log.mcap"),
        ] {
            let e = refuse_overlap(&inputs, &[Output::File(&out)]).unwrap_err();
            assert_eq!(e.how, "it is", "{}", out.display());
        }
        let e = refuse_overlap(&inputs, &[Output::Dir(&d.join("sub/.."))]).unwrap_err();
        assert_eq!(e.how, "it is a folder holding");
        // Elsewhere, and a new folder beside the input: fine.
        refuse_overlap(&inputs, &[Output::File(&d.join("other.mcap"))]).unwrap();
        refuse_overlap(&inputs, &[Output::Dir(&d.join("new/deeper"))]).unwrap();
        refuse_overlap(&inputs, &[Output::Dir(&d.join("sub"))]).unwrap();
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn an_uncommitted_file_leaves_the_previous_one_and_no_temporary() {
        let d = scratch("atomic");
        let p = d.join("out.txt");
        write_atomic(&p, b"old").unwrap();
        {
            let mut f = AtomicFile::create(&p).unwrap();
            f.write_all(b"new but unfinished").unwrap();
            // Dropped: as if the command failed half-way.
        }
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        write_atomic(&p, b"new").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        let names: Vec<_> = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["out.txt"], "temporary files left behind");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
