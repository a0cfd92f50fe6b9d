//! The raw rgb24 and PPM (P6) frame stream parsers of the `trackon` CLI.
//!
//! The first byte picks a mode:
//!
//! - **PPM, arbitrary bytes** (`0..=84`): the rest is parsed as a PPM stream.
//!   Invariant: `Ok`/`Err` only, never a panic; every frame obeys the size
//!   limits and holds exactly `width·height·3` bytes; frames never hold more
//!   pixel bytes than the input; the stream stops at the first error.
//! - **raw, arbitrary bytes** (`85..=169`): the next two bytes give the frame
//!   size (`1..=16` each), the rest is the stream. Invariant: exactly
//!   `len / frame_bytes` frames, whose concatenation is the input (a
//!   round-trip), then a clean end or a `Truncated` error reporting exactly
//!   the remainder.
//! - **PPM round-trip** (`170..=255`): the rest describes frames (size,
//!   maxval, header spacing and comments, pixels); they are encoded as a PPM
//!   stream and parsed back. Invariant: the same number of frames, sizes and
//!   pixels (scaled to 0..=255 exactly as the parser documents).
#![no_main]

use libfuzzer_sys::fuzz_target;
use trackon_cli::frames::{FrameError, FrameSource, MAX_PIXELS, MAX_SIDE, PpmSource, RawSource};

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    match mode {
        0..=84 => ppm_arbitrary(rest),
        85..=169 => raw_round_trip(rest),
        _ => ppm_round_trip(rest),
    }
});

fn ppm_arbitrary(data: &[u8]) {
    let mut s = PpmSource::new(data);
    let mut pixel_bytes = 0usize;
    for _ in 0..=data.len() {
        match s.next_frame() {
            Ok(Some(f)) => {
                assert!(f.width >= 1 && f.height >= 1);
                assert!(f.width <= MAX_SIDE && f.height <= MAX_SIDE);
                assert!(f.width * f.height <= MAX_PIXELS);
                assert_eq!(f.rgb.len(), f.width * f.height * 3);
                pixel_bytes += f.rgb.len();
                assert!(
                    pixel_bytes <= data.len(),
                    "frames hold more bytes than the input"
                );
            }
            Ok(None) => return,
            Err(e) => {
                let _ = e.to_string();
                return;
            }
        }
    }
    panic!("more frames than input bytes");
}

fn raw_round_trip(data: &[u8]) {
    let [w, h, stream @ ..] = data else {
        return;
    };
    let (w, h) = ((*w as usize % 16) + 1, (*h as usize % 16) + 1);
    let fb = w * h * 3;
    let mut s = RawSource::new(stream, w, h).expect("small sizes are accepted");
    let mut joined = Vec::with_capacity(stream.len());
    let mut frames = 0;
    loop {
        match s.next_frame() {
            Ok(Some(f)) => {
                assert_eq!((f.width, f.height, f.rgb.len()), (w, h, fb));
                joined.extend_from_slice(&f.rgb);
                frames += 1;
            }
            Ok(None) => {
                assert_eq!(stream.len() % fb, 0, "clean end only on a frame boundary");
                break;
            }
            Err(FrameError::Truncated {
                frame,
                expected,
                found,
                hint,
            }) => {
                assert_eq!(frame, frames);
                assert_eq!(expected, fb);
                assert_eq!(found, stream.len() % fb);
                assert!(found > 0);
                assert!(hint.is_some_and(|h| h.contains("--size")));
                break;
            }
            Err(e) => panic!("unexpected error {e}"),
        }
    }
    assert_eq!(frames, stream.len() / fb);
    assert_eq!(joined, stream[..frames * fb]);
}

/// Pulls bytes off the front of the fuzz input, zeros once it runs out.
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn u8(&mut self) -> u8 {
        match self.0.split_first() {
            Some((&b, rest)) => {
                self.0 = rest;
                b
            }
            None => 0,
        }
    }
}

fn spacing(b: &mut Bytes<'_>, out: &mut Vec<u8>) {
    // One or more whitespace bytes, sometimes a comment line.
    let c = b.u8();
    out.push([b' ', b'\n', b'\t', b'\r'][c as usize % 4]);
    if c & 0x10 != 0 {
        out.extend_from_slice(b"# c 12 P6\n");
    }
    for _ in 0..(c >> 6) {
        out.push(b' ');
    }
}

fn ppm_round_trip(data: &[u8]) {
    let mut b = Bytes(data);
    let n = b.u8() % 5;
    let mut stream = Vec::new();
    let mut expected = Vec::new();
    for i in 0..n {
        let (w, h) = ((b.u8() % 12) as usize + 1, (b.u8() % 12) as usize + 1);
        let maxval = match b.u8() {
            0..=199 => 255u32,
            m => (m as u32 % 255) + 1,
        };
        if i > 0 && b.u8() & 1 == 1 {
            stream.extend_from_slice(b"\n\n");
        }
        stream.extend_from_slice(b"P6");
        spacing(&mut b, &mut stream);
        stream.extend_from_slice(w.to_string().as_bytes());
        spacing(&mut b, &mut stream);
        stream.extend_from_slice(h.to_string().as_bytes());
        spacing(&mut b, &mut stream);
        stream.extend_from_slice(maxval.to_string().as_bytes());
        stream.push([b' ', b'\n'][b.u8() as usize % 2]);
        let mut rgb = Vec::with_capacity(w * h * 3);
        for _ in 0..w * h * 3 {
            let v = b.u8() as u32 % (maxval + 1);
            stream.push(v as u8);
            rgb.push(((v * 255 + maxval / 2) / maxval).min(255) as u8);
        }
        expected.push((w, h, rgb));
    }
    let mut s = PpmSource::new(&stream[..]);
    for (i, (w, h, rgb)) in expected.iter().enumerate() {
        let f = s
            .next_frame()
            .unwrap_or_else(|e| panic!("frame {i}: {e}"))
            .unwrap_or_else(|| panic!("frame {i}: stream ended early"));
        assert_eq!((f.width, f.height), (*w, *h), "frame {i}");
        assert_eq!(&f.rgb, rgb, "frame {i}");
    }
    assert!(
        s.next_frame().unwrap().is_none(),
        "no frame beyond the encoded ones"
    );
}
