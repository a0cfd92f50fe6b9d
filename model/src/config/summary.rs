//! Parameter counts per module and dtype, for `inspect`.

use std::collections::BTreeMap;
use std::fmt;

use crate::Weights;
use crate::checkpoint::DType;

/// What a set of weights holds.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct ParamSummary {
    /// Number of tensors.
    pub tensors: usize,
    /// Learned parameters (elements, BatchNorm running statistics excluded).
    pub parameters: usize,
    /// All elements, buffers included.
    pub elements: usize,
    /// Elements per top-level module (`backbone.vit_encoder` counted apart
    /// from the rest of `backbone`), buffers included, in first-seen order.
    pub per_module: Vec<(String, usize)>,
    /// Elements per module one level deeper (e.g. `backbone.vit_encoder.blocks`,
    /// `query_decoder.token_to_query`), buffers included, in first-seen order.
    pub per_submodule: Vec<(String, usize)>,
    /// Tensor count and element count per source dtype.
    pub dtypes: BTreeMap<DType, (usize, usize)>,
}

/// True for BatchNorm running statistics.
pub fn is_buffer(name: &str) -> bool {
    name.ends_with(".running_mean")
        || name.ends_with(".running_var")
        || name.ends_with(".num_batches_tracked")
}

/// The top-level module of a tensor name, as the golden manifest groups them.
pub fn module_of(name: &str) -> &str {
    if name.starts_with("backbone.vit_encoder.") {
        return "backbone.vit_encoder";
    }
    name.split('.').next().unwrap_or(name)
}

/// The module one level below [`module_of`] (the name itself for a direct tensor).
pub fn submodule_of(name: &str) -> &str {
    let top = module_of(name);
    let rest = &name[top.len()..];
    match rest
        .strip_prefix('.')
        .and_then(|r| r.find('.').map(|i| top.len() + 1 + i))
    {
        Some(end) => &name[..end],
        None => name,
    }
}

fn bump(list: &mut Vec<(String, usize)>, key: &str, n: usize) {
    match list.iter_mut().find(|(k, _)| k == key) {
        Some(slot) => slot.1 += n,
        None => list.push((key.to_string(), n)),
    }
}

/// Summarises `(name, shape, source dtype)` triples.
pub fn summarize_shapes<'a>(
    items: impl IntoIterator<Item = (&'a str, &'a [usize], DType)>,
) -> ParamSummary {
    let mut s = ParamSummary::default();
    for (name, shape, dt) in items {
        let n: usize = shape.iter().product();
        s.tensors += 1;
        s.elements += n;
        if !is_buffer(name) {
            s.parameters += n;
        }
        bump(&mut s.per_module, module_of(name), n);
        bump(&mut s.per_submodule, submodule_of(name), n);
        let e = s.dtypes.entry(dt).or_default();
        e.0 += 1;
        e.1 += n;
    }
    s
}

/// Summarises loaded weights (dtypes as stored in the source file).
pub fn summarize(w: &Weights) -> ParamSummary {
    summarize_shapes(
        w.iter()
            .map(|(n, t)| (n, t.shape.as_slice(), w.source_dtype(n))),
    )
}

impl ParamSummary {
    /// The summary as JSON (for `inspect --format json`).
    pub fn to_json(&self) -> serde_json::Value {
        let pairs = |v: &[(String, usize)]| {
            serde_json::Value::Object(v.iter().map(|(k, n)| (k.clone(), (*n).into())).collect())
        };
        serde_json::json!({
            "tensors": self.tensors,
            "parameters": self.parameters,
            "elements": self.elements,
            "per_module": pairs(&self.per_module),
            "per_submodule": pairs(&self.per_submodule),
            "dtypes": self.dtypes.iter().map(|(d, (t, e))| (d.name().to_string(), serde_json::json!({"tensors": t, "elements": e}))).collect::<serde_json::Map<_, _>>(),
        })
    }
}

impl fmt::Display for ParamSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{} tensors, {} parameters ({:.2} M), {} elements with buffers",
            self.tensors,
            self.parameters,
            self.parameters as f64 / 1e6,
            self.elements
        )?;
        for (d, (t, e)) in &self.dtypes {
            writeln!(f, "  dtype {:<9} {t:>5} tensors {e:>12} elements", d.name())?;
        }
        for (m, n) in &self.per_module {
            writeln!(f, "  {m:<40} {n:>12}")?;
            for (sm, k) in self
                .per_submodule
                .iter()
                .filter(|(sm, _)| module_of(sm) == m && sm != m)
            {
                writeln!(f, "    {:<38} {k:>12}", &sm[m.len() + 1..])?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grouping() {
        assert_eq!(
            module_of("backbone.vit_encoder.blocks.0.norm1.weight"),
            "backbone.vit_encoder"
        );
        assert_eq!(module_of("backbone.token_projection.bias"), "backbone");
        assert_eq!(
            submodule_of("backbone.vit_encoder.blocks.0.norm1.weight"),
            "backbone.vit_encoder.blocks"
        );
        assert_eq!(submodule_of("projection1.weight"), "projection1.weight");
        assert_eq!(
            submodule_of("query_decoder.time_embedding"),
            "query_decoder.time_embedding"
        );
        assert!(is_buffer("x.num_batches_tracked"));
        let s = summarize_shapes([
            ("a.w", &[2usize, 3][..], DType::F32),
            ("a.bn.running_mean", &[3][..], DType::F32),
            ("b.n", &[][..], DType::I64),
        ]);
        assert_eq!((s.tensors, s.parameters, s.elements), (3, 7, 10));
        assert_eq!(
            s.per_module,
            vec![("a".to_string(), 9), ("b".to_string(), 1)]
        );
        assert_eq!(s.dtypes[&DType::I64], (1, 1));
    }
}
