//! Track writers: JSON lines per frame, CSV rows, or one JSON document.

use crate::queries::QuerySpec;
use std::io::{self, Write};

/// Output format of `trackon track`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// One JSON object per frame: `{"frame": t, "points": [[x, y, visible], …]}`.
    Jsonl,
    /// `frame,query,x,y,visible` rows.
    Csv,
    /// One document at the end with queries, points and visibility.
    Json,
}

/// A tracked point of one query in one frame, raw pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PointOut {
    /// Column.
    pub x: f32,
    /// Row.
    pub y: f32,
    /// Predicted visible.
    pub visible: bool,
}

impl PointOut {
    /// Whether both coordinates are finite numbers.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }
}

/// Writes frames as they complete; `jsonl` and `csv` flush every frame.
///
/// Non-finite coordinates are never written as numbers: the point is written
/// as `[null, null, false]` (JSON) or with empty `x,y` and `visible` 0 (CSV),
/// and the JSON frame object gains `"nonfinite": [query indices]`.
pub struct TrackWriter<W: Write> {
    format: Format,
    out: W,
    frames: Vec<Vec<Option<PointOut>>>,
}

fn num(v: f32) -> String {
    format!("{v}")
}

fn point_json(p: &Option<PointOut>) -> String {
    match p {
        None => "null".to_string(),
        Some(p) if !p.is_finite() => "[null, null, false]".to_string(),
        Some(p) => format!("[{}, {}, {}]", num(p.x), num(p.y), p.visible),
    }
}

impl<W: Write> TrackWriter<W> {
    /// A writer of `format` onto `out`; writes the CSV header at once.
    pub fn new(format: Format, mut out: W) -> io::Result<Self> {
        if format == Format::Csv {
            writeln!(out, "frame,query,x,y,visible")?;
        }
        Ok(Self {
            format,
            out,
            frames: Vec::new(),
        })
    }

    /// Writes one frame: an entry per query in query order, `None` for a
    /// query that has not started.
    pub fn write_frame(&mut self, frame: usize, points: &[Option<PointOut>]) -> io::Result<()> {
        match self.format {
            Format::Jsonl => {
                let body: Vec<String> = points.iter().map(point_json).collect();
                let bad: Vec<String> = points
                    .iter()
                    .enumerate()
                    .filter(|(_, p)| p.is_some_and(|p| !p.is_finite()))
                    .map(|(i, _)| i.to_string())
                    .collect();
                if bad.is_empty() {
                    writeln!(
                        self.out,
                        "{{\"frame\": {frame}, \"points\": [{}]}}",
                        body.join(", ")
                    )?;
                } else {
                    writeln!(
                        self.out,
                        "{{\"frame\": {frame}, \"points\": [{}], \"nonfinite\": [{}]}}",
                        body.join(", "),
                        bad.join(", ")
                    )?;
                }
                self.out.flush()
            }
            Format::Csv => {
                for (q, p) in points.iter().enumerate() {
                    match p {
                        None => {}
                        Some(p) if !p.is_finite() => writeln!(self.out, "{frame},{q},,,0")?,
                        Some(p) => writeln!(
                            self.out,
                            "{frame},{q},{},{},{}",
                            num(p.x),
                            num(p.y),
                            p.visible as u8
                        )?,
                    }
                }
                self.out.flush()
            }
            Format::Json => {
                self.frames.push(points.to_vec());
                Ok(())
            }
        }
    }

    /// Ends the output: the `json` format writes its document now.
    pub fn finish(&mut self, queries: &[QuerySpec]) -> io::Result<()> {
        if self.format == Format::Json {
            let qs: Vec<String> = queries
                .iter()
                .map(|q| format!("[{}, {}, {}]", q.t, num(q.x), num(q.y)))
                .collect();
            let pts: Vec<String> = self
                .frames
                .iter()
                .map(|f| {
                    let v: Vec<String> = f
                        .iter()
                        .map(|p| match p {
                            Some(p) if p.is_finite() => format!("[{}, {}]", num(p.x), num(p.y)),
                            _ => "null".to_string(),
                        })
                        .collect();
                    format!("[{}]", v.join(", "))
                })
                .collect();
            let vis: Vec<String> = self
                .frames
                .iter()
                .map(|f| {
                    let v: Vec<String> = f
                        .iter()
                        .map(|p| match p {
                            Some(p) if p.is_finite() => p.visible.to_string(),
                            _ => "null".to_string(),
                        })
                        .collect();
                    format!("[{}]", v.join(", "))
                })
                .collect();
            writeln!(
                self.out,
                "{{\"queries\": [{}],\n \"points\": [{}],\n \"visibility\": [{}]}}",
                qs.join(", "),
                pts.join(",\n  "),
                vis.join(",\n  ")
            )?;
        }
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pts() -> Vec<Option<PointOut>> {
        vec![
            Some(PointOut {
                x: 1.5,
                y: 2.0,
                visible: true,
            }),
            None,
            Some(PointOut {
                x: f32::NAN,
                y: 0.0,
                visible: true,
            }),
        ]
    }

    #[test]
    fn jsonl_line_per_frame_and_nonfinite_marked() {
        let mut w = TrackWriter::new(Format::Jsonl, Vec::new()).unwrap();
        w.write_frame(3, &pts()).unwrap();
        let s = String::from_utf8(w.out.clone()).unwrap();
        assert_eq!(
            s,
            "{\"frame\": 3, \"points\": [[1.5, 2, true], null, [null, null, false]], \"nonfinite\": [2]}\n"
        );
        let v: serde_json::Value = serde_json::from_str(s.trim()).unwrap();
        assert_eq!(v["points"][0][0], 1.5);
    }

    #[test]
    fn csv_rows() {
        let mut w = TrackWriter::new(Format::Csv, Vec::new()).unwrap();
        w.write_frame(0, &pts()).unwrap();
        assert_eq!(
            String::from_utf8(w.out).unwrap(),
            "frame,query,x,y,visible\n0,0,1.5,2,1\n0,2,,,0\n"
        );
    }

    #[test]
    fn json_document_parses() {
        let mut w = TrackWriter::new(Format::Json, Vec::new()).unwrap();
        w.write_frame(0, &pts()).unwrap();
        w.write_frame(1, &pts()).unwrap();
        w.finish(&[QuerySpec {
            t: 0,
            x: 1.0,
            y: 2.0,
        }])
        .unwrap();
        let v: serde_json::Value = serde_json::from_slice(&w.out).unwrap();
        assert_eq!(v["points"].as_array().unwrap().len(), 2);
        assert_eq!(v["visibility"][1][0], true);
        assert!(v["points"][0][2].is_null());
    }
}
