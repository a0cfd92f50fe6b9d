//! JPEG decoding exactly as the reference reads its frames: Pillow's
//! `Image.open(...)` (then `convert("RGB")` for greyscale), which is
//! libjpeg-turbo with its defaults: the accurate integer IDCT
//! (`JDCT_ISLOW`), "fancy" (triangle-filter) chroma upsampling, block
//! smoothing for progressive files, and libjpeg's YCbCr → RGB tables.
//!
//! The decoder is libjpeg-turbo's own C code (the `mozjpeg` crate builds
//! mozjpeg, a libjpeg-turbo fork whose decoder is libjpeg-turbo's, with
//! `cc` only: no nasm, no cmake), without its SIMD paths, which libjpeg-turbo
//! keeps bit-exact with the C ones for these algorithms. The pixel hashes of
//! Pillow's own decode in `cli/tests/fixtures/jpeg` pin the identity:
//! baseline, optimised and progressive, 4:4:4 / 4:2:2 / 4:2:0, restart
//! markers, odd sizes, greyscale, an RGB-coded (Adobe transform 0) file,
//! damaged entropy-coded data.
//!
//! Like Pillow, a stream that ends before the decoder has all it reads (cut
//! inside the image data, or before the end-of-image marker) is an error
//! where libjpeg alone would pad it with grey; libjpeg's warnings (corrupt
//! data, extraneous bytes, ...) are not, and the pixels it recovers are
//! Pillow's. Arithmetic-coded files decode too (libjpeg-turbo's decoder, not
//! checked against Pillow here: Pillow cannot write them). CMYK / YCCK files
//! are refused: Pillow opens them as 4-channel CMYK, which the reference does
//! not turn into RGB.

use std::cell::Cell;
use std::io::{self, BufRead, Read};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::rc::Rc;

use mozjpeg::ColorSpace;

use crate::frames::{Frame, check_size};

/// True when `bytes` starts like a JPEG file (SOI marker).
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xff, 0xd8])
}

/// Decodes a JPEG file to RGB, pixel for pixel what Pillow gives.
pub fn decode_jpeg(bytes: &[u8]) -> Result<Frame, String> {
    let hit_end = Rc::new(Cell::new(false));
    let src = Source {
        data: bytes,
        pos: 0,
        hit_end: hit_end.clone(),
    };
    // libjpeg's fatal errors unwind out of the C code (`resume_unwind`:
    // nothing is printed) and are caught here.
    match catch_unwind(AssertUnwindSafe(|| decode(src, &hit_end))) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| payload.downcast_ref::<&str>().copied())
                .unwrap_or("decoder error");
            Err(format!(
                "JPEG: {}",
                msg.trim_start_matches("libjpeg fatal error: ")
            ))
        }
    }
}

fn decode(src: Source<'_>, hit_end: &Cell<bool>) -> Result<Frame, String> {
    let io = |e: io::Error| format!("JPEG: {e}");
    if src.data.len() < 2 {
        return Err("JPEG: empty or truncated file".into());
    }
    let d = mozjpeg::Decompress::builder()
        .from_reader(src)
        .map_err(io)?;
    let (width, height) = d.size();
    check_size(width, height).map_err(|e| format!("JPEG: {e}"))?;
    match d.color_space() {
        ColorSpace::JCS_GRAYSCALE | ColorSpace::JCS_YCbCr | ColorSpace::JCS_RGB => {}
        ColorSpace::JCS_CMYK | ColorSpace::JCS_YCCK => {
            return Err(
                "JPEG: CMYK / YCCK (4-channel) images are not supported: Pillow opens them as \
                 CMYK, not RGB; convert the frames to RGB first"
                    .into(),
            );
        }
        other => {
            return Err(format!(
                "JPEG: unsupported colour space {other:?} ({} components)",
                d.components().len()
            ));
        }
    }
    let mut started = d.rgb().map_err(io)?;
    let rgb: Vec<u8> = started.read_scanlines().map_err(io)?;
    if hit_end.get() {
        return Err("JPEG: the file is truncated (it ends inside the image data)".into());
    }
    if rgb.len() != width * height * 3 {
        return Err(format!(
            "JPEG: decoder gave {} bytes for {width}x{height} RGB",
            rgb.len()
        ));
    }
    // Reads the markers up to the end-of-image one.
    started.finish().map_err(io)?;
    Ok(Frame { width, height, rgb })
}

/// The input as libjpeg's source: all of it at once, remembering whether
/// the decoder asked for more than there is.
struct Source<'a> {
    data: &'a [u8],
    pos: usize,
    hit_end: Rc<Cell<bool>>,
}

impl Read for Source<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = {
            let rest = self.fill_buf()?;
            let n = rest.len().min(buf.len());
            buf[..n].copy_from_slice(&rest[..n]);
            n
        };
        self.consume(n);
        Ok(n)
    }
}

impl BufRead for Source<'_> {
    fn fill_buf(&mut self) -> io::Result<&[u8]> {
        let rest = &self.data[self.pos..];
        if rest.is_empty() {
            self.hit_end.set(true);
        }
        Ok(rest)
    }

    fn consume(&mut self, n: usize) {
        self.pos = (self.pos + n).min(self.data.len());
    }
}
