//! Frame sources: a directory of images, raw `rgb24` frames on a reader,
//! or a stream of binary PPM (P6) images; and [`decode_image`], the one
//! decoder of encoded frames (JPEG bit-identical to Pillow's).

use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};

/// One decoded RGB frame, `(height, width, 3)` bytes row-major.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height·width·3` bytes.
    pub rgb: Vec<u8>,
}

/// Largest frame side we accept (pixels); bigger headers are refused before
/// any allocation.
pub const MAX_SIDE: usize = 16_384;

/// Largest frame area we accept (pixels, 8192 × 8192: 192 MiB of rgb24);
/// bigger headers are refused before any allocation.
pub const MAX_PIXELS: usize = 1 << 26;

/// Why a frame could not be read.
#[derive(Debug)]
pub enum FrameError {
    /// An I/O error while reading.
    Io(String),
    /// The stream ended inside a frame.
    Truncated {
        /// Index of the incomplete frame.
        frame: usize,
        /// Bytes a complete frame needs.
        expected: usize,
        /// Bytes that arrived.
        found: usize,
        /// What the shortfall usually means, when the source can tell.
        hint: Option<String>,
    },
    /// A malformed frame (bad header, undecodable image, wrong size...).
    Bad {
        /// Index of the bad frame.
        frame: usize,
        /// What is wrong.
        why: String,
    },
}

impl fmt::Display for FrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FrameError::Io(m) => write!(f, "reading frames: {m}"),
            FrameError::Truncated {
                frame,
                expected,
                found,
                hint,
            } => {
                write!(
                    f,
                    "frame {frame} is truncated: expected {expected} bytes, found {found}"
                )?;
                match hint {
                    Some(h) => write!(f, " ({h})"),
                    None => Ok(()),
                }
            }
            FrameError::Bad { frame, why } => write!(f, "frame {frame}: {why}"),
        }
    }
}

impl std::error::Error for FrameError {}

/// Anything that yields frames one at a time.
pub trait FrameSource {
    /// The next frame, `Ok(None)` at a clean end of stream.
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError>;
    /// Number of frames, when known in advance.
    fn len_hint(&self) -> Option<usize> {
        None
    }
}

/// Reads until `buf` is full or EOF; returns the number of bytes read.
fn read_full(r: &mut dyn Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Raw `rgb24` frames of a fixed size back to back (what
/// `ffmpeg -f rawvideo -pix_fmt rgb24 -` writes).
pub struct RawSource<R: Read> {
    reader: R,
    width: usize,
    height: usize,
    index: usize,
}

impl<R: Read> RawSource<R> {
    /// Frames of `width × height` read from `reader`.
    pub fn new(reader: R, width: usize, height: usize) -> Result<Self, String> {
        check_size(width, height)?;
        Ok(Self {
            reader,
            width,
            height,
            index: 0,
        })
    }
}

/// Refuses empty frames and frames beyond [`MAX_SIDE`] / [`MAX_PIXELS`].
pub fn check_size(width: usize, height: usize) -> Result<(), String> {
    if width == 0 || height == 0 {
        return Err(format!("frame size {width}x{height} is empty"));
    }
    if width > MAX_SIDE || height > MAX_SIDE {
        return Err(format!(
            "frame size {width}x{height} exceeds the {MAX_SIDE}-pixel limit per side"
        ));
    }
    if width * height > MAX_PIXELS {
        return Err(format!(
            "frame size {width}x{height} exceeds the limit of {MAX_PIXELS} pixels per frame ({} MiB of rgb24)",
            (MAX_PIXELS * 3) >> 20
        ));
    }
    Ok(())
}

impl<R: Read> FrameSource for RawSource<R> {
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        let need = self.width * self.height * 3;
        let mut rgb = vec![0u8; need];
        let got =
            read_full(&mut self.reader, &mut rgb).map_err(|e| FrameError::Io(e.to_string()))?;
        if got == 0 {
            return Ok(None);
        }
        if got < need {
            let (w, h) = (self.width, self.height);
            return Err(FrameError::Truncated {
                frame: self.index,
                expected: need,
                found: got,
                hint: Some(format!(
                    "raw rgb24 frames of {w}x{h} are {need} bytes each and the stream ended inside one: \
                     it was cut short, or --size does not match it"
                )),
            });
        }
        self.index += 1;
        Ok(Some(Frame {
            width: self.width,
            height: self.height,
            rgb,
        }))
    }
}

/// A stream of binary PPM (P6, maxval ≤ 255) images, as
/// `ffmpeg -f image2pipe -vcodec ppm -` writes.
pub struct PpmSource<R: Read> {
    reader: R,
    index: usize,
    peeked: Option<u8>,
}

impl<R: Read> PpmSource<R> {
    /// PPM images read from `reader`.
    pub fn new(reader: R) -> Self {
        Self {
            reader,
            index: 0,
            peeked: None,
        }
    }

    fn byte(&mut self) -> Result<Option<u8>, FrameError> {
        if let Some(b) = self.peeked.take() {
            return Ok(Some(b));
        }
        let mut b = [0u8; 1];
        match read_full(&mut self.reader, &mut b) {
            Ok(0) => Ok(None),
            Ok(_) => Ok(Some(b[0])),
            Err(e) => Err(FrameError::Io(e.to_string())),
        }
    }

    fn bad(&self, why: impl Into<String>) -> FrameError {
        FrameError::Bad {
            frame: self.index,
            why: why.into(),
        }
    }

    /// One header number after whitespace and `#` comments.
    fn number(&mut self, what: &str) -> Result<usize, FrameError> {
        let mut c = loop {
            match self.byte()? {
                None => return Err(self.bad(format!("PPM header ends before the {what}"))),
                Some(b'#') => while !matches!(self.byte()?, None | Some(b'\n')) {},
                Some(b) if b.is_ascii_whitespace() => {}
                Some(b) => break b,
            }
        };
        let mut v: usize = 0;
        if !c.is_ascii_digit() {
            return Err(self.bad(format!(
                "PPM header: expected the {what}, found byte 0x{c:02x}"
            )));
        }
        loop {
            v = v
                .checked_mul(10)
                .and_then(|v| v.checked_add((c - b'0') as usize))
                .filter(|&v| v <= 1 << 30)
                .ok_or_else(|| self.bad(format!("PPM header: {what} is too large")))?;
            match self.byte()? {
                Some(b) if b.is_ascii_digit() => c = b,
                Some(b) if b.is_ascii_whitespace() => return Ok(v),
                Some(b'#') => {
                    self.peeked = Some(b'#');
                    return Ok(v);
                }
                Some(b) => {
                    return Err(self.bad(format!(
                        "PPM header: unexpected byte 0x{b:02x} in the {what}"
                    )));
                }
                None => return Err(self.bad(format!("PPM header ends inside the {what}"))),
            }
        }
    }
}

impl<R: Read> FrameSource for PpmSource<R> {
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        // Skip whitespace between images.
        let first = loop {
            match self.byte()? {
                None => return Ok(None),
                Some(b) if b.is_ascii_whitespace() => {}
                Some(b) => break b,
            }
        };
        let second = self.byte()?;
        if first != b'P' || second != Some(b'6') {
            return Err(self.bad("not a binary PPM image (expected magic `P6`)"));
        }
        let width = self.number("width")?;
        let height = self.number("height")?;
        let maxval = self.number("maxval")?;
        check_size(width, height).map_err(|e| self.bad(e))?;
        if maxval == 0 || maxval > 255 {
            return Err(self.bad(format!("PPM maxval {maxval} is not supported (1..=255)")));
        }
        if self.peeked.is_some() {
            // `#` right after the maxval: the pixel data must follow a single
            // whitespace byte, a comment is not allowed there.
            return Err(self.bad("PPM header: expected one whitespace byte after the maxval"));
        }
        let need = width * height * 3;
        let mut rgb = vec![0u8; need];
        let got =
            read_full(&mut self.reader, &mut rgb).map_err(|e| FrameError::Io(e.to_string()))?;
        if got < need {
            return Err(FrameError::Truncated {
                frame: self.index,
                expected: need,
                found: got,
                hint: None,
            });
        }
        if maxval != 255 {
            for v in &mut rgb {
                *v = ((*v as u32 * 255 + maxval as u32 / 2) / maxval as u32).min(255) as u8;
            }
        }
        self.index += 1;
        Ok(Some(Frame { width, height, rgb }))
    }
}

/// Image files of a directory in natural order (`2.png` before `10.png`).
pub struct DirSource {
    files: Vec<PathBuf>,
    index: usize,
    size: Option<(usize, usize)>,
}

/// Extensions read as frames.
pub const IMAGE_EXTENSIONS: [&str; 4] = ["png", "jpg", "jpeg", "ppm"];

impl DirSource {
    /// Lists `dir`. Hidden files (`.name`) are ignored; any other file that is
    /// not a PNG/JPEG/PPM by extension is an error, as is an empty directory.
    pub fn new(dir: &Path) -> Result<Self, String> {
        let rd = std::fs::read_dir(dir)
            .map_err(|e| format!("frames directory {}: {e}", dir.display()))?;
        let mut files = Vec::new();
        for entry in rd {
            let entry = entry.map_err(|e| format!("frames directory {}: {e}", dir.display()))?;
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') || path.is_dir() {
                continue;
            }
            let ext = path
                .extension()
                .map(|e| e.to_string_lossy().to_ascii_lowercase())
                .unwrap_or_default();
            if !IMAGE_EXTENSIONS.contains(&ext.as_str()) {
                return Err(format!(
                    "frames directory {} holds `{name}`, which is not a frame image (expected .png, .jpg, .jpeg or .ppm)",
                    dir.display()
                ));
            }
            files.push(path);
        }
        if files.is_empty() {
            return Err(format!(
                "frames directory {} holds no images",
                dir.display()
            ));
        }
        files.sort_by(|a, b| {
            natural_cmp(
                &a.file_name().unwrap().to_string_lossy(),
                &b.file_name().unwrap().to_string_lossy(),
            )
        });
        Ok(Self {
            files,
            index: 0,
            size: None,
        })
    }

    /// The files in reading order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl FrameSource for DirSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        let Some(path) = self.files.get(self.index) else {
            return Ok(None);
        };
        let frame = self.index;
        let bad = |e: &dyn fmt::Display| FrameError::Bad {
            frame,
            why: format!("{}: {e}", path.display()),
        };
        let bytes = std::fs::read(path).map_err(|e| bad(&e))?;
        let Frame {
            width: w,
            height: h,
            rgb,
        } = decode_image(&bytes).map_err(|e| bad(&e))?;
        match self.size {
            None => self.size = Some((w, h)),
            Some((w0, h0)) if (w0, h0) != (w, h) => {
                return Err(FrameError::Bad {
                    frame,
                    why: format!(
                        "{} is {w}x{h}, but the first frame is {w0}x{h0}",
                        path.display()
                    ),
                });
            }
            _ => {}
        }
        self.index += 1;
        Ok(Some(Frame {
            width: w,
            height: h,
            rgb,
        }))
    }

    fn len_hint(&self) -> Option<usize> {
        Some(self.files.len())
    }
}

/// Decodes one image file (JPEG, PNG or PPM, told apart by content) to RGB:
/// the one decoder of frame directories, encoded dataset frames and the
/// library. JPEG goes through libjpeg-turbo's decoder, bit-identical to
/// Pillow's (see [`crate::jpeg`]); grey, grey+alpha and RGBA images become
/// RGB (alpha dropped, grey replicated, as Pillow's `convert("RGB")`).
pub fn decode_image(bytes: &[u8]) -> Result<Frame, String> {
    if crate::jpeg::is_jpeg(bytes) {
        return crate::jpeg::decode_jpeg(bytes);
    }
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    // Refuse absurd dimensions from the header, before the pixels are
    // allocated (the area limit is checked again on the decoded size).
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_SIDE as u32);
    limits.max_image_height = Some(MAX_SIDE as u32);
    limits.max_alloc = Some((MAX_PIXELS * 4) as u64);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| e.to_string())?.to_rgb8();
    let (width, height) = (img.width() as usize, img.height() as usize);
    check_size(width, height)?;
    Ok(Frame {
        width,
        height,
        rgb: img.into_raw(),
    })
}

/// Natural string order: digit runs compare by numeric value.
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    use std::cmp::Ordering;
    let (ab, bb) = (a.as_bytes(), b.as_bytes());
    let (mut i, mut j) = (0, 0);
    while i < ab.len() && j < bb.len() {
        if ab[i].is_ascii_digit() && bb[j].is_ascii_digit() {
            let si = i;
            while i < ab.len() && ab[i].is_ascii_digit() {
                i += 1;
            }
            let sj = j;
            while j < bb.len() && bb[j].is_ascii_digit() {
                j += 1;
            }
            let na = a[si..i].trim_start_matches('0');
            let nb = b[sj..j].trim_start_matches('0');
            let o = na.len().cmp(&nb.len()).then_with(|| na.cmp(nb));
            if o != Ordering::Equal {
                return o;
            }
        } else {
            let o = ab[i].cmp(&bb[j]);
            if o != Ordering::Equal {
                return o;
            }
            i += 1;
            j += 1;
        }
    }
    (ab.len() - i).cmp(&(bb.len() - j)).then_with(|| a.cmp(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut v = ["10.png", "2.png", "1.png", "frame_010.png", "frame_9.png"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            ["1.png", "2.png", "10.png", "frame_9.png", "frame_010.png"]
        );
    }

    #[test]
    fn raw_frames_and_truncation() {
        let data = [7u8; 2 * 3 * 3 * 2 + 5];
        let mut s = RawSource::new(&data[..], 3, 2).unwrap();
        assert_eq!(s.next_frame().unwrap().unwrap().rgb.len(), 18);
        assert!(s.next_frame().unwrap().is_some());
        match s.next_frame() {
            Err(FrameError::Truncated {
                frame: 2,
                expected: 18,
                found: 5,
                hint: Some(h),
            }) => assert!(h.contains("--size"), "{h}"),
            other => panic!("{other:?}"),
        }
        let mut empty = RawSource::new(&[][..], 3, 2).unwrap();
        assert!(empty.next_frame().unwrap().is_none());
        assert!(RawSource::new(&[][..], 0, 2).is_err());
    }

    #[test]
    fn ppm_stream() {
        let mut data = b"P6\n# comment\n2 1\n255\n".to_vec();
        data.extend_from_slice(&[1, 2, 3, 4, 5, 6]);
        data.extend_from_slice(b"P6 1 1 255 ");
        data.extend_from_slice(&[9, 9, 9]);
        let mut s = PpmSource::new(&data[..]);
        let f = s.next_frame().unwrap().unwrap();
        assert_eq!(
            (f.width, f.height, f.rgb.clone()),
            (2, 1, vec![1, 2, 3, 4, 5, 6])
        );
        assert_eq!(s.next_frame().unwrap().unwrap().rgb, vec![9, 9, 9]);
        assert!(s.next_frame().unwrap().is_none());
    }

    #[test]
    fn ppm_errors_name_the_problem() {
        for (bytes, needle) in [
            (&b"P5 1 1 255 abc"[..], "P6"),
            (&b"P6 0 1 255 "[..], "empty"),
            (&b"P6 99999 99999 255 "[..], "limit"),
            (&b"P6 99999999999999999999 1 255 "[..], "too large"),
            (&b"P6 1 1 65535 "[..], "maxval"),
            (&b"P6 2 2 255 abc"[..], "truncated"),
            (&b"P6 2"[..], "ends"),
            (&b"P6 16000 16000 255 "[..], "pixels per frame"),
            (&b"P6 1 1 255#c\nabc"[..], "after the maxval"),
        ] {
            let e = PpmSource::new(bytes).next_frame().unwrap_err().to_string();
            assert!(e.contains(needle), "{e}");
        }
    }
}
