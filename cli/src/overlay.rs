//! Overlay images: every track drawn on its frame.

use crate::frames::Frame;
use crate::output::PointOut;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};

/// Frames of trail drawn behind each point.
pub const TRAIL: usize = 8;

/// Draws tracks onto frames and writes one PNG per frame.
pub struct Overlay {
    dir: PathBuf,
    trails: Vec<VecDeque<(f32, f32)>>,
}

/// A distinct colour for query `i` (golden-angle hue walk).
pub fn colour(i: usize) -> [u8; 3] {
    let h = (i as f32 * 0.618_034).fract() * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

fn put(img: &mut Frame, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < img.width && (y as usize) < img.height {
        let at = (y as usize * img.width + x as usize) * 3;
        img.rgb[at..at + 3].copy_from_slice(&c);
    }
}

fn line(img: &mut Frame, a: (f32, f32), b: (f32, f32), c: [u8; 3]) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 4096);
    for s in 0..=steps {
        let t = s as f32 / steps as f32;
        put(
            img,
            (a.0 + (b.0 - a.0) * t).round() as i64,
            (a.1 + (b.1 - a.1) * t).round() as i64,
            c,
        );
    }
}

/// A disk (filled) or ring (hollow) of radius `r` centred at `(x, y)`.
fn mark(img: &mut Frame, x: f32, y: f32, r: f32, filled: bool, c: [u8; 3]) {
    let ri = r.ceil() as i64 + 1;
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            let d = ((dx * dx + dy * dy) as f32).sqrt();
            if (filled && d <= r) || (!filled && (d - r).abs() <= 0.6) {
                put(img, cx + dx, cy + dy, c);
            }
        }
    }
}

impl Overlay {
    /// Writes overlays into `dir` (created if missing).
    pub fn new(dir: &Path, n_queries: usize) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            trails: vec![VecDeque::new(); n_queries],
        })
    }

    /// Draws frame `t`'s points (query order, `None` before a start) and
    /// writes `DIR/NNNNNN.png`.
    pub fn write(
        &mut self,
        t: usize,
        frame: &Frame,
        points: &[Option<PointOut>],
    ) -> Result<(), String> {
        let mut img = frame.clone();
        let r = (img.width.min(img.height) as f32 / 120.0).max(2.0);
        for (i, p) in points.iter().enumerate() {
            let Some(p) = p.filter(|p| p.is_finite()) else {
                continue;
            };
            let trail = &mut self.trails[i];
            trail.push_back((p.x, p.y));
            if trail.len() > TRAIL {
                trail.pop_front();
            }
            let c = colour(i);
            for w in trail.iter().collect::<Vec<_>>().windows(2) {
                line(&mut img, *w[0], *w[1], c);
            }
            mark(&mut img, p.x, p.y, r, p.visible, c);
        }
        let path = self.dir.join(format!("{t:06}.png"));
        image::RgbImage::from_raw(img.width as u32, img.height as u32, img.rgb)
            .ok_or("overlay: bad frame buffer")?
            .save(&path)
            .map_err(|e| format!("writing overlay {}: {e}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn visible_marks_are_filled_and_occluded_are_hollow() {
        let dir = std::env::temp_dir().join(format!("trackon-overlay-{}", std::process::id()));
        let mut o = Overlay::new(&dir, 2).unwrap();
        let f = Frame {
            width: 40,
            height: 40,
            rgb: vec![0; 40 * 40 * 3],
        };
        let pts = [
            Some(PointOut {
                x: 10.0,
                y: 10.0,
                visible: true,
            }),
            Some(PointOut {
                x: 30.0,
                y: 30.0,
                visible: false,
            }),
        ];
        o.write(0, &f, &pts).unwrap();
        let img = image::open(dir.join("000000.png")).unwrap().to_rgb8();
        assert_eq!(img.get_pixel(10, 10).0, colour(0));
        assert_eq!(
            img.get_pixel(30, 30).0,
            [0, 0, 0],
            "occluded mark is hollow"
        );
        assert_ne!(
            img.get_pixel(32, 30).0,
            [0, 0, 0],
            "ring drawn at the radius"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
