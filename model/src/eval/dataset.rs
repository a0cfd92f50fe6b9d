//! The TAP-Vid benchmark files, read with the project's inert pickle reader.
//!
//! Layouts (as the reference `dataset/tapvid.py` of Track-On v1 reads them):
//!
//! - **DAVIS** (`tapvid_davis.pkl`): a dict from video name to
//!   `{'video': uint8 (T, H, W, 3), 'points': float (N, T, 2) in [0, 1] as
//!   (x, y), 'occluded': bool (N, T)}`; videos in sorted name order.
//! - **RGB-Stacking** (`tapvid_rgb_stacking.pkl`): a list of such dicts (a
//!   dict is accepted too), in file order.
//! - **Kinetics** (`*_of_0010.pkl`, as tapnet's `generate_tapvid.py` writes
//!   them): each file a list of such dicts (a dict in some copies: its
//!   values are taken) whose `video` is `np.array(tuple_of_jpeg_bytes)`, a
//!   fixed-width `S<n>` array; the files are concatenated in sorted name
//!   order.
//! - **RoboTAP** (`robotap_split*.pkl`): each file a dict whose values are
//!   such dicts; the files are concatenated.
//!
//! A `video` may be a uint8 array `(T, H, W, 3)`, a list of uint8 arrays
//! `(H, W, 3)`, or encoded images (`bytes`): an `S<n>` array (the pickle
//! reader strips each element's zero padding, as numpy does), an object
//! array or a list of them. Encoded frames are kept as they are and decoded
//! by the caller (see [`Frames::decode`]; the CLI's decoder is bit-identical
//! to Pillow's for JPEG).

use crate::checkpoint::{CheckpointError, DType, NdArray, Value, load_pickle_file};
use std::fmt;
use std::path::{Path, PathBuf};

/// Which TAP-Vid benchmark a file belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DatasetKind {
    /// TAP-Vid-DAVIS.
    Davis,
    /// TAP-Vid-Kinetics.
    Kinetics,
    /// TAP-Vid-RGB-Stacking.
    RgbStacking,
    /// RoboTAP.
    RoboTap,
}

/// The evaluation settings of the reference for one benchmark
/// (`read_args.py`: `val_memory_size`, `val_vis_delta`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Preset {
    /// Memory slots `K` (context and spatial) at inference.
    pub memory_size: usize,
    /// Visibility threshold τ.
    pub visibility_threshold: f32,
}

impl DatasetKind {
    /// Every kind, in a fixed order.
    pub const ALL: [DatasetKind; 4] = [
        DatasetKind::Davis,
        DatasetKind::Kinetics,
        DatasetKind::RgbStacking,
        DatasetKind::RoboTap,
    ];

    /// `davis`, `kinetics`, `rgb_stacking` or `robotap`.
    pub fn name(self) -> &'static str {
        match self {
            DatasetKind::Davis => "davis",
            DatasetKind::Kinetics => "kinetics",
            DatasetKind::RgbStacking => "rgb_stacking",
            DatasetKind::RoboTap => "robotap",
        }
    }

    /// The reference's settings: K = 48 for DAVIS and RoboTAP, 96 for
    /// Kinetics, 80 for RGB-Stacking; τ = 0.8, except 0.5 for RGB-Stacking.
    pub fn preset(self) -> Preset {
        let (memory_size, visibility_threshold) = match self {
            DatasetKind::Davis | DatasetKind::RoboTap => (48, 0.8),
            DatasetKind::Kinetics => (96, 0.8),
            DatasetKind::RgbStacking => (80, 0.5),
        };
        Preset {
            memory_size,
            visibility_threshold,
        }
    }

    /// Guesses the kind from a file or directory name (`davis`, `kinetics`,
    /// `rgb_stacking`, `robotap` anywhere in the last component).
    pub fn from_path(path: &Path) -> Option<DatasetKind> {
        let name = path.file_name()?.to_string_lossy().to_lowercase();
        DatasetKind::ALL
            .into_iter()
            .find(|k| name.contains(k.name()))
    }

    /// The pickle files a directory of this benchmark holds, as the
    /// reference globs them (`*_of_0010.pkl` for Kinetics,
    /// `robotap_split*.pkl` for RoboTAP, any `*.pkl` otherwise), sorted by
    /// name.
    pub fn files_in(self, dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
        let rd = std::fs::read_dir(dir)
            .map_err(|e| DatasetError::Io(format!("{}: {e}", dir.display())))?;
        let mut files = Vec::new();
        for entry in rd {
            let entry = entry.map_err(|e| DatasetError::Io(format!("{}: {e}", dir.display())))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let ok = match self {
                DatasetKind::Kinetics => name.ends_with("_of_0010.pkl"),
                DatasetKind::RoboTap => name.starts_with("robotap_split") && name.ends_with(".pkl"),
                _ => name.ends_with(".pkl"),
            };
            if ok && entry.path().is_file() {
                files.push(entry.path());
            }
        }
        files.sort();
        if files.is_empty() {
            return Err(DatasetError::Format(format!(
                "{}: no {} pickle files in this directory",
                dir.display(),
                self.name()
            )));
        }
        Ok(files)
    }
}

impl fmt::Display for DatasetKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for DatasetKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        DatasetKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                format!("unknown dataset kind `{s}` (davis, kinetics, rgb_stacking or robotap)")
            })
    }
}

/// Why a dataset could not be read.
#[derive(Debug)]
pub enum DatasetError {
    /// A file or directory could not be read.
    Io(String),
    /// The pickle could not be decoded.
    Pickle(CheckpointError),
    /// The pickle decodes, but not to the TAP-Vid layout.
    Format(String),
    /// A frame could not be decoded.
    Decode(String),
}

impl fmt::Display for DatasetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DatasetError::Io(m) | DatasetError::Format(m) | DatasetError::Decode(m) => {
                f.write_str(m)
            }
            DatasetError::Pickle(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for DatasetError {}

/// A decoded RGB video, `(T, H, W, 3)` uint8, row-major.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbVideo {
    /// Frames `T`.
    pub num_frames: usize,
    /// Height `H`.
    pub height: usize,
    /// Width `W`.
    pub width: usize,
    /// `T·H·W·3` bytes.
    pub data: Vec<u8>,
}

impl RgbVideo {
    /// Frame `t` as `H·W·3` bytes.
    pub fn frame(&self, t: usize) -> &[u8] {
        let n = self.height * self.width * 3;
        &self.data[t * n..(t + 1) * n]
    }
}

/// The frames of one video as the file holds them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Frames {
    /// Raw pixels.
    Rgb(RgbVideo),
    /// One encoded image (JPEG, PNG, ...) per frame.
    Encoded(Vec<Vec<u8>>),
}

impl Frames {
    /// Number of frames.
    pub fn len(&self) -> usize {
        match self {
            Frames::Rgb(v) => v.num_frames,
            Frames::Encoded(v) => v.len(),
        }
    }

    /// True when there is no frame.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The pixels: raw frames as they are, encoded frames through `decode`
    /// (bytes → `(rgb, width, height)`), which must give every frame the
    /// same size.
    pub fn decode<F>(self, mut decode: F) -> Result<RgbVideo, DatasetError>
    where
        F: FnMut(&[u8]) -> Result<(Vec<u8>, usize, usize), String>,
    {
        match self {
            Frames::Rgb(v) => Ok(v),
            Frames::Encoded(list) => {
                let mut data = Vec::new();
                let mut size = None;
                for (t, bytes) in list.iter().enumerate() {
                    let (rgb, w, h) = decode(bytes)
                        .map_err(|e| DatasetError::Decode(format!("frame {t}: {e}")))?;
                    if rgb.len() != w * h * 3 {
                        return Err(DatasetError::Decode(format!(
                            "frame {t}: decoder gave {} bytes for {w}x{h} RGB",
                            rgb.len()
                        )));
                    }
                    match size {
                        None => size = Some((w, h)),
                        Some(s) if s != (w, h) => {
                            return Err(DatasetError::Decode(format!(
                                "frame {t} is {w}x{h}, but frame 0 is {}x{}",
                                s.0, s.1
                            )));
                        }
                        _ => {}
                    }
                    data.extend_from_slice(&rgb);
                }
                let (width, height) = size.unwrap_or((0, 0));
                Ok(RgbVideo {
                    num_frames: list.len(),
                    height,
                    width,
                    data,
                })
            }
        }
    }
}

/// One benchmark video with its ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct TapVidVideo {
    /// The dict key (DAVIS, RoboTAP) or the index in the file order.
    pub name: String,
    /// The frames.
    pub frames: Frames,
    /// Tracks `N`.
    pub num_tracks: usize,
    /// Frames `T` of the annotations (equal to the number of frames).
    pub num_frames: usize,
    /// `(N, T)` positions `(x, y)` normalised to `[0, 1]`.
    pub points: Vec<[f32; 2]>,
    /// `(N, T)` occlusion flags.
    pub occluded: Vec<bool>,
}

/// Reads a benchmark: one pickle file, or a directory of the kind's pickle
/// files (see [`DatasetKind::files_in`]), concatenated.
pub fn load_dataset(path: &Path, kind: DatasetKind) -> Result<Vec<TapVidVideo>, DatasetError> {
    let files = if path.is_dir() {
        kind.files_in(path)?
    } else {
        vec![path.to_path_buf()]
    };
    let mut out = Vec::new();
    for f in &files {
        let value = load_pickle_file(f).map_err(|e| match e {
            CheckpointError::Io { .. } => DatasetError::Io(e.to_string()),
            other => DatasetError::Pickle(other),
        })?;
        let base = out.len();
        let videos = parse_dataset(value, kind).map_err(|e| match e {
            DatasetError::Format(m) => DatasetError::Format(format!("{}: {m}", f.display())),
            other => other,
        })?;
        // Names stay unique across the files of a split benchmark.
        let rename = files.len() > 1 && !matches!(kind, DatasetKind::Davis | DatasetKind::RoboTap);
        out.extend(videos.into_iter().enumerate().map(|(i, mut v)| {
            if rename {
                v.name = (base + i).to_string();
            }
            v
        }));
    }
    Ok(out)
}

/// Turns a decoded pickle into videos, moving the arrays out of it.
///
/// A dict is read as `name → video`, a list as videos named by index.
/// DAVIS videos come in sorted name order (as the reference iterates them),
/// the others in file order.
pub fn parse_dataset(value: Value, kind: DatasetKind) -> Result<Vec<TapVidVideo>, DatasetError> {
    let entries: Vec<(String, Value)> = match value {
        Value::Dict(items) => items
            .into_iter()
            .enumerate()
            .map(|(i, (k, v))| {
                let name = match k {
                    Value::Str(s) => s,
                    Value::Bytes(b) => String::from_utf8_lossy(&b).into_owned(),
                    Value::Int(n) => n.to_string(),
                    _ => i.to_string(),
                };
                (name, v)
            })
            .collect(),
        Value::List(items) | Value::Tuple(items) => items
            .into_iter()
            .enumerate()
            .map(|(i, v)| (i.to_string(), v))
            .collect(),
        other => {
            return Err(DatasetError::Format(format!(
                "a TAP-Vid file holds a dict or a list of videos, found a {}",
                other.kind()
            )));
        }
    };
    let mut entries = entries;
    if kind == DatasetKind::Davis {
        entries.sort_by(|a, b| a.0.cmp(&b.0));
    }
    entries
        .into_iter()
        .map(|(name, v)| {
            parse_video(&name, v).map_err(|e| match e {
                DatasetError::Format(m) => DatasetError::Format(format!("video `{name}`: {m}")),
                other => other,
            })
        })
        .collect()
}

fn take(items: &mut [(Value, Value)], key: &str) -> Option<Value> {
    items
        .iter_mut()
        .find(|(k, _)| k.as_str() == Some(key))
        .map(|(_, v)| std::mem::replace(v, Value::None))
}

fn fmt_err<T>(m: impl Into<String>) -> Result<T, DatasetError> {
    Err(DatasetError::Format(m.into()))
}

fn parse_video(name: &str, v: Value) -> Result<TapVidVideo, DatasetError> {
    let mut items = match v {
        Value::Dict(items) => items,
        other => {
            return fmt_err(format!(
                "expected a dict with video/points/occluded, found a {}",
                other.kind()
            ));
        }
    };
    let video =
        take(&mut items, "video").ok_or_else(|| DatasetError::Format("no `video` entry".into()))?;
    let points = take(&mut items, "points")
        .ok_or_else(|| DatasetError::Format("no `points` entry".into()))?;
    let occluded = take(&mut items, "occluded")
        .ok_or_else(|| DatasetError::Format("no `occluded` entry".into()))?;
    let frames = parse_frames(video)?;

    let points = match points {
        Value::Array(a) => a,
        other => {
            return fmt_err(format!(
                "`points` is a {}, expected an array (N, T, 2)",
                other.kind()
            ));
        }
    };
    if points.shape.len() != 3 || points.shape[2] != 2 {
        return fmt_err(format!(
            "`points` has shape {:?}, expected (N, T, 2)",
            points.shape
        ));
    }
    if !points.dtype.is_float() {
        return fmt_err(format!(
            "`points` is {}, expected a float array",
            points.dtype
        ));
    }
    let (n, t) = (points.shape[0], points.shape[1]);
    let occluded = match occluded {
        Value::Array(a) => a,
        other => {
            return fmt_err(format!(
                "`occluded` is a {}, expected an array (N, T)",
                other.kind()
            ));
        }
    };
    if occluded.shape != [n, t] {
        return fmt_err(format!(
            "`occluded` has shape {:?}, but `points` is {:?}",
            occluded.shape, points.shape
        ));
    }
    if !matches!(occluded.dtype, DType::Bool | DType::U8 | DType::I8) {
        return fmt_err(format!("`occluded` is {}, expected bool", occluded.dtype));
    }
    if frames.len() != t {
        return fmt_err(format!(
            "`video` has {} frames, but the tracks have {t}",
            frames.len()
        ));
    }
    let xy = points.to_f32();
    if let Some(i) = xy.iter().position(|v| !v.is_finite()) {
        return fmt_err(format!(
            "`points` holds a non-finite value at track {}, frame {}",
            i / 2 / t,
            i / 2 % t
        ));
    }
    Ok(TapVidVideo {
        name: name.to_string(),
        frames,
        num_tracks: n,
        num_frames: t,
        points: xy.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
        occluded: occluded.data.iter().map(|&b| b != 0).collect(),
    })
}

fn rgb_array(a: NdArray, what: &str) -> Result<(usize, usize, Vec<u8>), DatasetError> {
    if a.dtype != DType::U8 {
        return fmt_err(format!("{what} is {}, expected uint8", a.dtype));
    }
    match a.shape[..] {
        [h, w, 3] if h > 0 && w > 0 => Ok((h, w, a.data)),
        _ => fmt_err(format!(
            "{what} has shape {:?}, expected (H, W, 3)",
            a.shape
        )),
    }
}

fn parse_frames(video: Value) -> Result<Frames, DatasetError> {
    match video {
        Value::Array(a) => {
            if a.dtype != DType::U8 {
                return fmt_err(format!("`video` is {}, expected uint8", a.dtype));
            }
            match a.shape[..] {
                [t, h, w, 3] if h > 0 && w > 0 => Ok(Frames::Rgb(RgbVideo {
                    num_frames: t,
                    height: h,
                    width: w,
                    data: a.data,
                })),
                _ => fmt_err(format!(
                    "`video` has shape {:?}, expected (T, H, W, 3)",
                    a.shape
                )),
            }
        }
        Value::List(items) | Value::Tuple(items) => {
            if items.is_empty() {
                return Ok(Frames::Encoded(Vec::new()));
            }
            if matches!(items[0], Value::Bytes(_)) {
                let mut out = Vec::with_capacity(items.len());
                for (t, it) in items.into_iter().enumerate() {
                    match it {
                        Value::Bytes(b) => out.push(b),
                        other => {
                            return fmt_err(format!(
                                "`video` frame {t} is a {}, expected encoded bytes",
                                other.kind()
                            ));
                        }
                    }
                }
                return Ok(Frames::Encoded(out));
            }
            let num_frames = items.len();
            let mut data = Vec::new();
            let mut size = None;
            for (t, it) in items.into_iter().enumerate() {
                let a = match it {
                    Value::Array(a) => a,
                    other => {
                        return fmt_err(format!(
                            "`video` frame {t} is a {}, expected bytes or a uint8 array",
                            other.kind()
                        ));
                    }
                };
                let (h, w, d) = rgb_array(a, &format!("`video` frame {t}"))?;
                match size {
                    None => size = Some((h, w)),
                    Some(s) if s != (h, w) => {
                        return fmt_err(format!(
                            "`video` frame {t} is {h}x{w}, frame 0 is {}x{}",
                            s.0, s.1
                        ));
                    }
                    _ => {}
                }
                data.extend_from_slice(&d);
            }
            let (height, width) = size.unwrap_or((0, 0));
            Ok(Frames::Rgb(RgbVideo {
                num_frames,
                height,
                width,
                data,
            }))
        }
        other => fmt_err(format!(
            "`video` is a {}, expected a uint8 array or a list of frames",
            other.kind()
        )),
    }
}
