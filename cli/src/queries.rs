//! Query input: `t,x,y` lines (optional header, `#` comments), a JSON array
//! of `[t, x, y]`, `--query t,x,y` arguments, or an `N×N` grid.

use std::fmt;

/// One query in raw-pixel coordinates, starting at frame `t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QuerySpec {
    /// Start frame.
    pub t: usize,
    /// Column in raw pixels.
    pub x: f32,
    /// Row in raw pixels.
    pub y: f32,
}

/// A malformed query input, with the place it was found.
#[derive(Clone, Debug, PartialEq)]
pub struct QueryError(pub String);

impl fmt::Display for QueryError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for QueryError {}

/// Largest start frame accepted (guards against absurd numbers).
const MAX_T: f64 = 1e9;

/// One query from numbers, checked: finite, `t` a non-negative whole number
/// (≤ 1e9), `x` and `y` within f32; `at` names the place in the message.
pub fn checked_query(t: f64, x: f64, y: f64, at: &str) -> Result<QuerySpec, QueryError> {
    if !(t.is_finite() && x.is_finite() && y.is_finite()) {
        return Err(QueryError(format!(
            "{at}: coordinates must be finite numbers (got t={t}, x={x}, y={y})"
        )));
    }
    if t < 0.0 || t.fract() != 0.0 || t > MAX_T {
        return Err(QueryError(format!(
            "{at}: start frame t={t} must be a non-negative whole number"
        )));
    }
    // Finite as f64 but beyond f32 (e.g. 1e39) would become infinite.
    if !((x as f32).is_finite() && (y as f32).is_finite()) {
        return Err(QueryError(format!(
            "{at}: coordinates must be finite numbers (x={x}, y={y} are out of range)"
        )));
    }
    Ok(QuerySpec {
        t: t as usize,
        x: x as f32,
        y: y as f32,
    })
}

/// Parses one `t,x,y` triple (commas and/or whitespace separate).
pub fn parse_triple(s: &str, at: &str) -> Result<QuerySpec, QueryError> {
    let parts: Vec<&str> = s
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|p| !p.is_empty())
        .collect();
    if parts.len() != 3 {
        return Err(QueryError(format!(
            "{at}: expected `t,x,y`, found `{}`",
            s.trim()
        )));
    }
    let mut v = [0f64; 3];
    for (slot, p) in v.iter_mut().zip(&parts) {
        *slot = p
            .parse::<f64>()
            .map_err(|_| QueryError(format!("{at}: `{p}` is not a number")))?;
    }
    checked_query(v[0], v[1], v[2], at)
}

/// Parses a query file's text: a JSON array of `[t, x, y]` when it starts
/// with `[`, otherwise `t,x,y` lines with an optional header line and `#`
/// comments. An input with no query is an error.
pub fn parse_queries(text: &str, source: &str) -> Result<Vec<QuerySpec>, QueryError> {
    let trimmed = text.trim_start();
    let out = if trimmed.starts_with('[') {
        parse_json(trimmed, source)?
    } else {
        let mut out = Vec::new();
        let mut seen_data = false;
        for (i, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let at = format!("{source}:{}", i + 1);
            let first = line
                .split(|c: char| c == ',' || c.is_whitespace())
                .next()
                .unwrap_or("");
            if !seen_data
                && first.parse::<f64>().is_err()
                && line.chars().any(|c| c.is_ascii_alphabetic())
            {
                // A header such as `t,x,y`.
                seen_data = true;
                continue;
            }
            seen_data = true;
            out.push(parse_triple(line, &at)?);
        }
        out
    };
    if out.is_empty() {
        return Err(QueryError(format!("{source}: holds no query")));
    }
    Ok(out)
}

fn parse_json(text: &str, source: &str) -> Result<Vec<QuerySpec>, QueryError> {
    let v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| QueryError(format!("{source}: invalid JSON: {e}")))?;
    let arr = v
        .as_array()
        .ok_or_else(|| QueryError(format!("{source}: expected a JSON array of [t, x, y]")))?;
    arr.iter()
        .enumerate()
        .map(|(i, e)| {
            let at = format!("{source}: query {i}");
            let t = e
                .as_array()
                .filter(|a| a.len() == 3)
                .ok_or_else(|| QueryError(format!("{at}: expected [t, x, y]")))?;
            let num = |j: usize| {
                t[j].as_f64()
                    .ok_or_else(|| QueryError(format!("{at}: element {j} is not a number")))
            };
            checked_query(num(0)?, num(1)?, num(2)?, &at)
        })
        .collect()
}

/// `n × n` queries at frame 0 spread over a `width × height` frame at cell
/// centres, rows outer.
pub fn grid_queries(n: usize, width: usize, height: usize) -> Vec<QuerySpec> {
    let mut out = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            out.push(QuerySpec {
                t: 0,
                x: (j as f32 + 0.5) * width as f32 / n as f32,
                y: (i as f32 + 0.5) * height as f32 / n as f32,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_with_header_and_comments() {
        let q = parse_queries("t,x,y\n# c\n0, 1.5, 2\n\n3 4 5 # tail\n", "q.csv").unwrap();
        assert_eq!(
            q,
            vec![
                QuerySpec {
                    t: 0,
                    x: 1.5,
                    y: 2.0
                },
                QuerySpec {
                    t: 3,
                    x: 4.0,
                    y: 5.0
                }
            ]
        );
    }

    #[test]
    fn json_array() {
        let q = parse_queries(" [[0, 1, 2], [2.0, 3.5, 4]]", "q.json").unwrap();
        assert_eq!(
            q[1],
            QuerySpec {
                t: 2,
                x: 3.5,
                y: 4.0
            }
        );
    }

    #[test]
    fn bad_inputs_are_named() {
        for (text, needle) in [
            ("", "no query"),
            ("# only\n", "no query"),
            ("0,nan,1", "finite"),
            ("0,inf,1", "finite"),
            ("0,4.5,1e39", "out of range"),
            ("[[0, -1e300, 2]]", "out of range"),
            ("-1,2,3", "non-negative"),
            ("1.5,2,3", "whole"),
            ("0,1", "expected `t,x,y`"),
            ("0,1,zz", "not a number"),
            ("[[0,1]]", "expected [t, x, y]"),
            ("[1,2", "invalid JSON"),
        ] {
            let e = parse_queries(text, "f").unwrap_err().to_string();
            assert!(e.contains(needle), "{text:?} -> {e}");
        }
    }

    #[test]
    fn grid_is_rows_outer() {
        let g = grid_queries(2, 100, 50);
        assert_eq!(g.len(), 4);
        assert_eq!((g[1].x, g[1].y), (75.0, 12.5));
    }
}
