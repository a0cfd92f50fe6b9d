//! The CLI's frame loader for Python: `read_frames(dir)`, `read_ppm(path)`,
//! `read_raw(path, width, height)`, each `(T, H, W, 3)` uint8.

use crate::errors::{Kind, about_file, err};
use numpy::ndarray::Array4;
use numpy::{IntoPyArray, PyArray4};
use pyo3::prelude::*;
use std::path::{Path, PathBuf};
use trackon_cli::frames::{DirSource, FrameError, FrameSource, PpmSource, RawSource};

/// Every frame of `source` stacked `(T, H, W, 3)`; a frame whose size
/// differs from the first is an error, as is a stream with no frame.
fn stack(source: &mut dyn FrameSource, path: Option<&Path>) -> PyResult<Array4<u8>> {
    let at = path.map_or(String::new(), |p| format!("{}: ", p.display()));
    let mut data = Vec::new();
    let mut size = None;
    let mut t = 0usize;
    let fail = |e: FrameError| match e {
        FrameError::Io(m) => err(Kind::File, format!("{at}reading frames: {m}")),
        other => err(Kind::Input, format!("{at}{other}")),
    };
    while let Some(f) = source.next_frame().map_err(fail)? {
        match size {
            None => size = Some((f.height, f.width)),
            Some((h, w)) if (h, w) != (f.height, f.width) => {
                return Err(err(
                    Kind::Input,
                    format!(
                        "{at}frame {t} is {}x{}, but the first frame is {w}x{h}",
                        f.width, f.height
                    ),
                ));
            }
            _ => {}
        }
        data.extend_from_slice(&f.rgb);
        t += 1;
    }
    let Some((h, w)) = size else {
        return Err(err(
            Kind::Input,
            format!("{at}no frames: the input stream was empty"),
        ));
    };
    Array4::from_shape_vec((t, h, w, 3), data).map_err(|e| err(Kind::Other, format!("{at}{e}")))
}

fn open(path: &Path) -> PyResult<std::io::BufReader<std::fs::File>> {
    std::fs::File::open(path)
        .map(std::io::BufReader::new)
        .map_err(|e| err(Kind::File, format!("{}: {e}", path.display())))
}

/// Reads a directory of PNG/JPEG/PPM frames in natural order (`2.png`
/// before `10.png`), exactly as `trackon track --frames DIR` does; returns a
/// `(T, H, W, 3)` uint8 array.
#[pyfunction]
pub fn read_frames<'py>(py: Python<'py>, dir: PathBuf) -> PyResult<Bound<'py, PyArray4<u8>>> {
    let mut src = DirSource::new(&dir).map_err(|m| about_file(&dir, m))?;
    // The directory source names the file in its messages.
    Ok(stack(&mut src, None)?.into_pyarray(py))
}

/// Reads a file holding a stream of binary PPM (P6) images (what
/// `ffmpeg -f image2pipe -vcodec ppm` writes), as `trackon track --stdin`
/// does; returns `(T, H, W, 3)` uint8.
#[pyfunction]
pub fn read_ppm<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray4<u8>>> {
    let mut src = PpmSource::new(open(&path)?);
    Ok(stack(&mut src, Some(&path))?.into_pyarray(py))
}

/// Reads a file of raw `rgb24` frames of `width × height` back to back (what
/// `ffmpeg -f rawvideo -pix_fmt rgb24` writes), as `trackon track --stdin
/// --size WxH` does; returns `(T, H, W, 3)` uint8.
#[pyfunction]
pub fn read_raw<'py>(
    py: Python<'py>,
    path: PathBuf,
    width: usize,
    height: usize,
) -> PyResult<Bound<'py, PyArray4<u8>>> {
    let mut src = RawSource::new(open(&path)?, width, height).map_err(|m| err(Kind::Input, m))?;
    Ok(stack(&mut src, Some(&path))?.into_pyarray(py))
}
