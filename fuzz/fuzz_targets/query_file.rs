//! The query file parser of the `trackon` CLI (`t,x,y` lines or a JSON
//! array).
//!
//! Invariants, on any text: `Ok`/`Err` only, never a panic; an `Ok` holds at
//! least one query, every coordinate finite and every start frame at most
//! 10⁹; writing the queries back as `t,x,y` lines (coordinates printed
//! exactly) and as a JSON array and parsing again gives the same queries
//! (exactly for lines, to the nearest f32 for JSON); each line also parses
//! alone as `--query` syntax.
#![no_main]

use libfuzzer_sys::fuzz_target;
use trackon_cli::queries::{QuerySpec, parse_queries, parse_triple};

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let Ok(qs) = parse_queries(&text, "fuzz") else {
        return;
    };
    assert!(!qs.is_empty(), "Ok with no query");
    for q in &qs {
        assert!(q.x.is_finite() && q.y.is_finite(), "{q:?}");
        assert!(q.t <= 1_000_000_000, "{q:?}");
    }
    // `f32 as f64` printed by `{}` is exact, so lines round-trip bit for bit.
    let line = |q: &QuerySpec| format!("{},{},{}", q.t, q.x as f64, q.y as f64);
    let csv: String = std::iter::once("t,x,y".to_string())
        .chain(qs.iter().map(line))
        .collect::<Vec<_>>()
        .join("\n");
    let back = parse_queries(&csv, "csv").expect("written queries parse");
    assert_eq!(back.len(), qs.len());
    for (a, b) in qs.iter().zip(&back) {
        assert_eq!(
            (a.t, a.x.to_bits(), a.y.to_bits()),
            (b.t, b.x.to_bits(), b.y.to_bits())
        );
    }
    for q in qs.iter().take(4) {
        let one = parse_triple(&line(q), "arg").expect("a written line parses as --query");
        assert_eq!(
            (one.t, one.x.to_bits(), one.y.to_bits()),
            (q.t, q.x.to_bits(), q.y.to_bits())
        );
    }
    let json = format!(
        "[{}]",
        qs.iter()
            .map(|q| format!("[{}, {:e}, {:e}]", q.t, q.x as f64, q.y as f64))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let back = parse_queries(&json, "json").expect("written JSON parses");
    assert_eq!(back.len(), qs.len());
    for (a, b) in qs.iter().zip(&back) {
        assert_eq!(a.t, b.t);
        let close = |u: f32, v: f32| u == v || (u - v).abs() <= f32::EPSILON * u.abs().max(v.abs());
        assert!(close(a.x, b.x) && close(a.y, b.y), "{a:?} vs {b:?}");
    }
});
