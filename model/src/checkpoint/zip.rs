//! A minimal, safe reader for the zip archives `torch.save` writes: stored
//! (uncompressed) entries, zip64 records when present, CRC-32 checked.
//!
//! Every offset and size read from the file is checked against the file
//! length before use; entry counts never drive an allocation beyond what the
//! central directory's size allows.

use std::collections::HashMap;
use std::fmt;

/// Why a zip archive could not be read.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ZipError(pub String);

impl fmt::Display for ZipError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "zip: {}", self.0)
    }
}

impl std::error::Error for ZipError {}

fn err<T>(msg: impl Into<String>) -> Result<T, ZipError> {
    Err(ZipError(msg.into()))
}

/// One member of the archive.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Entry {
    /// Path inside the archive.
    pub name: String,
    /// Compression method (0 = stored, 8 = deflate, ...).
    pub method: u16,
    /// Offset of the entry's data in the file.
    pub data_offset: u64,
    /// Size of the (possibly compressed) data.
    pub compressed_size: u64,
    /// Size once uncompressed.
    pub size: u64,
    /// CRC-32 of the uncompressed data.
    pub crc32: u32,
}

/// A parsed archive borrowing the file's bytes.
#[derive(Debug)]
pub struct ZipArchive<'a> {
    data: &'a [u8],
    entries: Vec<Entry>,
    index: HashMap<String, usize>,
}

const EOCD_SIG: u32 = 0x0605_4b50;
const EOCD64_LOC_SIG: u32 = 0x0706_4b50;
const EOCD64_SIG: u32 = 0x0606_4b50;
const CDH_SIG: u32 = 0x0201_4b50;
const LFH_SIG: u32 = 0x0403_4b50;

fn le16(b: &[u8], at: usize) -> Option<u16> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?))
}
fn le32(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}
fn le64(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
}

/// `(start, end)` as usize if `start + len` lies within `total`.
fn range(start: u64, len: u64, total: usize) -> Option<(usize, usize)> {
    let end = start.checked_add(len)?;
    if end > total as u64 {
        return None;
    }
    Some((start as usize, end as usize))
}

impl<'a> ZipArchive<'a> {
    /// Parses the central directory of `data` (a whole file).
    pub fn new(data: &'a [u8]) -> Result<Self, ZipError> {
        let eocd = find_eocd(data)?;
        let mut count = le16(data, eocd + 10).unwrap_or(0) as u64;
        let mut cd_size = le32(data, eocd + 12).unwrap_or(0) as u64;
        let mut cd_offset = le32(data, eocd + 16).unwrap_or(0) as u64;
        if count == 0xffff || cd_size == 0xffff_ffff || cd_offset == 0xffff_ffff {
            (count, cd_size, cd_offset) = read_zip64_eocd(data, eocd)?;
        }
        let Some((cd_start, cd_end)) = range(cd_offset, cd_size, data.len()) else {
            return err(format!(
                "central directory ({cd_size} bytes at {cd_offset}) lies beyond the end of the \
                 {}-byte file (truncated?)",
                data.len()
            ));
        };
        let cd = &data[cd_start..cd_end];
        // Each header takes at least 46 bytes: never trust `count` for allocation.
        let mut entries = Vec::with_capacity(count.min(cd.len() as u64 / 46) as usize);
        let mut index = HashMap::new();
        let mut p = 0usize;
        for i in 0..count {
            let e = parse_central_header(data, cd, &mut p)
                .map_err(|ZipError(m)| ZipError(format!("central directory entry {i}: {m}")))?;
            if index.insert(e.name.clone(), entries.len()).is_some() {
                return err(format!("duplicate entry name `{}`", e.name));
            }
            entries.push(e);
        }
        Ok(Self {
            data,
            entries,
            index,
        })
    }

    /// All entries in central-directory order.
    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    /// The entry called `name`.
    pub fn find(&self, name: &str) -> Option<&Entry> {
        self.index.get(name).map(|&i| &self.entries[i])
    }

    /// The bytes of a stored entry, CRC-checked. Compressed entries are refused.
    pub fn read(&self, e: &Entry) -> Result<&'a [u8], ZipError> {
        if e.method != 0 {
            let what = if e.method == 8 {
                "deflate"
            } else {
                "compression"
            };
            return err(format!(
                "entry `{}` is compressed ({what}, method {}); only stored entries are supported \
                 (torch.save writes them uncompressed)",
                e.name, e.method
            ));
        }
        if e.compressed_size != e.size {
            return err(format!("stored entry `{}` has differing sizes", e.name));
        }
        let Some((s, t)) = range(e.data_offset, e.size, self.data.len()) else {
            return err(format!("entry `{}` runs past the end of the file", e.name));
        };
        let bytes = &self.data[s..t];
        let crc = crc32(bytes);
        if crc != e.crc32 {
            return err(format!(
                "entry `{}` is corrupt (CRC-32 {crc:08x}, expected {:08x})",
                e.name, e.crc32
            ));
        }
        Ok(bytes)
    }

    /// The bytes of the entry called `name`.
    pub fn read_name(&self, name: &str) -> Result<&'a [u8], ZipError> {
        match self.find(name) {
            Some(e) => self.read(e),
            None => err(format!("no entry `{name}`")),
        }
    }
}

fn find_eocd(data: &[u8]) -> Result<usize, ZipError> {
    if data.len() < 22 {
        return err(format!(
            "{} bytes is too short for a zip archive",
            data.len()
        ));
    }
    let last = data.len() - 22;
    let first = last.saturating_sub(0xffff);
    for p in (first..=last).rev() {
        if le32(data, p) == Some(EOCD_SIG) {
            let comment = le16(data, p + 20).unwrap_or(0) as usize;
            if p + 22 + comment <= data.len() {
                return Ok(p);
            }
        }
    }
    err("no end-of-central-directory record (not a zip archive, or truncated)")
}

fn read_zip64_eocd(data: &[u8], eocd: usize) -> Result<(u64, u64, u64), ZipError> {
    let Some(loc) = eocd.checked_sub(20) else {
        return err("zip64 sizes flagged but no zip64 locator");
    };
    if le32(data, loc) != Some(EOCD64_LOC_SIG) {
        return err("zip64 sizes flagged but no zip64 locator");
    }
    let off = le64(data, loc + 8).unwrap_or(u64::MAX);
    let Some((s, _)) = range(off, 56, data.len()) else {
        return err("zip64 end record lies beyond the end of the file");
    };
    if le32(data, s) != Some(EOCD64_SIG) {
        return err("bad zip64 end record signature");
    }
    match (le64(data, s + 32), le64(data, s + 40), le64(data, s + 48)) {
        (Some(c), Some(z), Some(o)) => Ok((c, z, o)),
        _ => err("truncated zip64 end record"),
    }
}

fn parse_central_header(data: &[u8], cd: &[u8], p: &mut usize) -> Result<Entry, ZipError> {
    let h = *p;
    if le32(cd, h) != Some(CDH_SIG) {
        return err("bad signature (truncated or corrupt central directory)");
    }
    let (
        Some(flags),
        Some(method),
        Some(crc),
        Some(csize),
        Some(usize_),
        Some(nlen),
        Some(xlen),
        Some(clen),
        Some(loff),
    ) = (
        le16(cd, h + 8),
        le16(cd, h + 10),
        le32(cd, h + 16),
        le32(cd, h + 20),
        le32(cd, h + 24),
        le16(cd, h + 28),
        le16(cd, h + 30),
        le16(cd, h + 32),
        le32(cd, h + 42),
    )
    else {
        return err("truncated header");
    };
    let name_end = h + 46 + nlen as usize;
    let extra_end = name_end + xlen as usize;
    let end = extra_end + clen as usize;
    if end > cd.len() {
        return err("header runs past the central directory");
    }
    let name = String::from_utf8_lossy(&cd[h + 46..name_end]).into_owned();
    if flags & 1 != 0 {
        return err(format!("entry `{name}` is encrypted"));
    }
    let (mut size, mut compressed_size, mut offset) = (usize_ as u64, csize as u64, loff as u64);
    // Zip64 extended information: the 0xffffffff fields, in this order.
    let mut x = name_end;
    while x + 4 <= extra_end {
        let id = le16(cd, x).unwrap_or(0);
        let n = le16(cd, x + 2).unwrap_or(0) as usize;
        let body = x + 4;
        if body + n > extra_end {
            return err(format!("entry `{name}`: malformed extra field"));
        }
        if id == 1 {
            let mut q = body;
            for field in [&mut size, &mut compressed_size, &mut offset] {
                if *field == 0xffff_ffff {
                    if q + 8 > body + n {
                        return err(format!("entry `{name}`: short zip64 extra field"));
                    }
                    *field = le64(cd, q).unwrap_or(0);
                    q += 8;
                }
            }
        }
        x = body + n;
    }
    *p = end;
    // The local header's own name / extra lengths decide where the data starts.
    let Some((l, _)) = range(offset, 30, data.len()) else {
        return err(format!(
            "entry `{name}`: local header beyond the end of the file (truncated?)"
        ));
    };
    if le32(data, l) != Some(LFH_SIG) {
        return err(format!("entry `{name}`: bad local header signature"));
    }
    let lnlen = le16(data, l + 26).unwrap_or(0) as u64;
    let lxlen = le16(data, l + 28).unwrap_or(0) as u64;
    let data_offset = offset + 30 + lnlen + lxlen;
    if range(data_offset, compressed_size, data.len()).is_none() {
        return err(format!(
            "entry `{name}`: {compressed_size} bytes at {data_offset} run past the end of the \
             {}-byte file (truncated?)",
            data.len()
        ));
    }
    Ok(Entry {
        name,
        method,
        data_offset,
        compressed_size,
        size,
        crc32: crc,
    })
}

/// CRC-32 (IEEE 802.3, as zip uses) of `bytes`.
pub fn crc32(bytes: &[u8]) -> u32 {
    const TABLE: [[u32; 256]; 4] = crc_tables();
    let mut c = !0u32;
    let mut chunks = bytes.chunks_exact(4);
    for w in &mut chunks {
        c ^= u32::from_le_bytes([w[0], w[1], w[2], w[3]]);
        c = TABLE[3][(c & 0xff) as usize]
            ^ TABLE[2][((c >> 8) & 0xff) as usize]
            ^ TABLE[1][((c >> 16) & 0xff) as usize]
            ^ TABLE[0][(c >> 24) as usize];
    }
    for &b in chunks.remainder() {
        c = TABLE[0][((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// Slice-by-4 tables for [`crc32`].
const fn crc_tables() -> [[u32; 256]; 4] {
    let mut t = [[0u32; 256]; 4];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
            k += 1;
        }
        t[0][i] = c;
        i += 1;
    }
    let mut i = 0;
    while i < 256 {
        let mut s = 1;
        while s < 4 {
            let prev = t[s - 1][i];
            t[s][i] = (prev >> 8) ^ t[0][(prev & 0xff) as usize];
            s += 1;
        }
        i += 1;
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_known_values() {
        assert_eq!(crc32(b""), 0);
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        assert_eq!(
            crc32(b"The quick brown fox jumps over the lazy dog"),
            0x414f_a339
        );
    }

    /// One stored entry written with every size in zip64 records.
    fn zip64_archive(name: &str, data: &[u8]) -> Vec<u8> {
        let mut z = Vec::new();
        let put16 = |z: &mut Vec<u8>, v: u16| z.extend_from_slice(&v.to_le_bytes());
        let put32 = |z: &mut Vec<u8>, v: u32| z.extend_from_slice(&v.to_le_bytes());
        let put64 = |z: &mut Vec<u8>, v: u64| z.extend_from_slice(&v.to_le_bytes());
        let crc = crc32(data);
        put32(&mut z, LFH_SIG);
        for v in [45u16, 0, 0, 0, 0] {
            put16(&mut z, v);
        }
        put32(&mut z, crc);
        put32(&mut z, u32::MAX);
        put32(&mut z, u32::MAX);
        put16(&mut z, name.len() as u16);
        put16(&mut z, 20);
        z.extend_from_slice(name.as_bytes());
        put16(&mut z, 1);
        put16(&mut z, 16);
        put64(&mut z, data.len() as u64);
        put64(&mut z, data.len() as u64);
        z.extend_from_slice(data);
        let cd_off = z.len() as u64;
        put32(&mut z, CDH_SIG);
        for v in [45u16, 45, 0, 0, 0, 0] {
            put16(&mut z, v);
        }
        put32(&mut z, crc);
        put32(&mut z, u32::MAX);
        put32(&mut z, u32::MAX);
        put16(&mut z, name.len() as u16);
        put16(&mut z, 28);
        for v in [0u16, 0, 0] {
            put16(&mut z, v);
        }
        put32(&mut z, 0);
        put32(&mut z, u32::MAX);
        z.extend_from_slice(name.as_bytes());
        put16(&mut z, 1);
        put16(&mut z, 24);
        put64(&mut z, data.len() as u64);
        put64(&mut z, data.len() as u64);
        put64(&mut z, 0);
        let cd_size = z.len() as u64 - cd_off;
        let rec = z.len() as u64;
        put32(&mut z, EOCD64_SIG);
        put64(&mut z, 44);
        put16(&mut z, 45);
        put16(&mut z, 45);
        put32(&mut z, 0);
        put32(&mut z, 0);
        put64(&mut z, 1);
        put64(&mut z, 1);
        put64(&mut z, cd_size);
        put64(&mut z, cd_off);
        put32(&mut z, EOCD64_LOC_SIG);
        put32(&mut z, 0);
        put64(&mut z, rec);
        put32(&mut z, 1);
        put32(&mut z, EOCD_SIG);
        for v in [0u16, 0, 0xffff, 0xffff] {
            put16(&mut z, v);
        }
        put32(&mut z, u32::MAX);
        put32(&mut z, u32::MAX);
        put16(&mut z, 0);
        z
    }

    #[test]
    fn zip64_records() {
        let z = zip64_archive("a/data.pkl", b"hello zip64");
        let a = ZipArchive::new(&z).unwrap();
        assert_eq!(a.entries().len(), 1);
        assert_eq!(a.read_name("a/data.pkl").unwrap(), b"hello zip64");
        assert!(a.read_name("missing").is_err());
        for cut in 0..z.len() {
            assert!(ZipArchive::new(&z[..cut]).is_err(), "cut at {cut}");
        }
        let mut bad = z.clone();
        bad[60] ^= 1; // a data byte: CRC mismatch on read
        let e = ZipArchive::new(&bad)
            .unwrap()
            .read_name("a/data.pkl")
            .unwrap_err();
        assert!(e.0.contains("corrupt"), "{e}");
    }

    #[test]
    fn garbage_is_an_error() {
        assert!(ZipArchive::new(b"").is_err());
        assert!(ZipArchive::new(&[0u8; 100]).is_err());
        let mut eocd = vec![0u8; 22];
        eocd[..4].copy_from_slice(&EOCD_SIG.to_le_bytes());
        eocd[10..12].copy_from_slice(&0xfffeu16.to_le_bytes()); // many entries,
        eocd[12..16].copy_from_slice(&1000u32.to_le_bytes()); // directory past the end
        let e = ZipArchive::new(&eocd).unwrap_err();
        assert!(e.0.contains("beyond the end"), "{e}");
    }
}
