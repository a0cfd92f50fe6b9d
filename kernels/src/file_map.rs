//! Read-only memory maps of whole files: the one `unsafe` call the
//! checkpoint readers need, kept here so that every other crate of the
//! workspace can `#![forbid(unsafe_code)]`.

use std::fs::File;
use std::io;

/// A whole file mapped read-only; dereferences to its bytes.
pub struct ReadOnlyMap(memmap2::Mmap);

/// Maps all of `file` read-only.
///
/// The bytes may change under the map if another process writes the file
/// while it is mapped: callers treat them as possibly-changing input, bounds-
/// check every length and offset read from them, and copy data out rather
/// than trust it to stay constant between reads (as the checkpoint readers
/// do).
pub fn map_read_only(file: &File) -> io::Result<ReadOnlyMap> {
    // SAFETY: the file is opened by the caller and mapped read-only (no
    // `MmapMut`), so no Rust reference aliases a mutable view of it. Another
    // process could still change it while mapped; the map is only exposed as
    // `&[u8]` to callers documented to treat it as possibly-changing bytes:
    // every length and offset read from it is bounds-checked before use and
    // data is only ever copied out of it, never trusted to stay constant
    // between reads.
    let map = unsafe { memmap2::Mmap::map(file) }?;
    Ok(ReadOnlyMap(map))
}

impl core::ops::Deref for ReadOnlyMap {
    type Target = [u8];

    fn deref(&self) -> &[u8] {
        &self.0
    }
}
