//! numpy arrays, dtypes and scalars, decoded as data (nothing imported or
//! called):
//!
//! - `_reconstruct(ndarray, (0,), b'b')` + `BUILD (version, shape, dtype,
//!   is_fortran, rawdata)`: protocols 2–4 and every object array;
//! - `_frombuffer(buffer, dtype, shape, order)`: protocol 5, the buffer
//!   in-band (`BYTEARRAY8`); out-of-band buffers are refused at `NEXT_BUFFER`;
//! - `scalar(dtype, bytes)`: numpy scalars.
//!
//! Both the numpy 1.x (`numpy.core.*`) and 2.x (`numpy._core.*`) module
//! names are recognised (see [`super::known`]). Numeric dtypes become an
//! [`NdArray`](super::super::value::NdArray); fixed-width `S<n>` / `U<n>`
//! and object (`O`) arrays become (nested) lists of their elements, as
//! numpy's `tolist()` gives them: `S<n>` elements are `bytes` with the
//! trailing NUL bytes stripped, `U<n>` elements `str` with the trailing NUL
//! characters stripped, object elements whatever the pickle holds.

use std::rc::Rc;

use super::super::DType;
use super::arena::{Item, Obj};
use super::{Machine, PickleError};

/// What one element of a numpy array is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Elem {
    /// A number or bool.
    Num(DType),
    /// `S<n>`: `n` bytes, zero-padded.
    Bytes(usize),
    /// `U<n>`: `n` UCS-4 code points, zero-padded.
    Unicode(usize),
    /// `O`: a Python object, pickled in a list.
    Object,
}

impl Elem {
    /// Bytes per element in the raw data (objects have none).
    fn size(self) -> Option<usize> {
        match self {
            Elem::Num(d) => Some(d.size()),
            Elem::Bytes(n) => Some(n),
            Elem::Unicode(n) => n.checked_mul(4),
            Elem::Object => None,
        }
    }

    /// A numpy type code without byte order (`f4`, `S5279`, `U3`, `O8`, ...).
    fn parse(code: &str) -> Option<Elem> {
        if let Some(d) = DType::from_numpy_code(code) {
            return Some(Elem::Num(d));
        }
        let width = |rest: &str| -> Option<usize> {
            if rest.is_empty() || !rest.bytes().all(|b| b.is_ascii_digit()) {
                return None;
            }
            rest.parse().ok()
        };
        match code.as_bytes().first()? {
            b'S' | b'a' => width(&code[1..]).map(Elem::Bytes),
            b'U' => width(&code[1..]).map(Elem::Unicode),
            b'O' if code.len() == 1 || width(&code[1..]).is_some() => Some(Elem::Object),
            _ => None,
        }
    }
}

impl Machine<'_> {
    /// The element type and big-endianness of a `numpy.dtype` object.
    fn np_dtype(&self, it: &Item) -> Result<(Elem, bool), PickleError> {
        let (code, byteorder) = match self.arena.get(it) {
            Some(Obj::NpDtype { code, byteorder }) => (code.clone(), *byteorder),
            _ => return self.err("numpy array without a dtype"),
        };
        let (prefix, bare) = match code.chars().next() {
            Some(c @ ('<' | '>' | '|' | '=')) => (Some(c), &code[1..]),
            _ => (None, &*code),
        };
        let Some(elem) = Elem::parse(bare) else {
            return self.err(format!(
                "unsupported numpy dtype '{code}' (complex, datetime, void and structured \
                 arrays are not decoded)"
            ));
        };
        let big = prefix.unwrap_or(byteorder) == '>';
        Ok((elem, big))
    }

    /// The `BUILD` state of an ndarray: `(version, shape, dtype, is_fortran, rawdata)`
    /// (or the same without `version`).
    pub(super) fn numpy_array(&mut self, state: &Item) -> Result<Obj, PickleError> {
        let Some(st) = self.copy_seq(state)? else {
            return self.err("ndarray state is not a tuple");
        };
        let st = match st.len() {
            5 => &st[1..],
            4 => &st[..],
            n => return self.err(format!("ndarray state has {n} items, expected 4 or 5")),
        };
        let shape = self.dims(&st[0], "ndarray shape")?;
        let fortran = matches!(st[2], Item::Bool(true) | Item::Int(1));
        self.array(shape, &st[1], fortran, &st[3])
    }

    /// Protocol 5's `_frombuffer(buffer, dtype, shape, order)`: the buffer is
    /// the raw data in `order` (`'C'` or `'F'`).
    pub(super) fn numpy_frombuffer(&mut self, argv: &[Item]) -> Result<Item, PickleError> {
        let [buf, dtype, shape, order] = argv else {
            return self.err(format!(
                "numpy _frombuffer needs (buffer, dtype, shape, order), got {} arguments",
                argv.len()
            ));
        };
        let fortran = match order {
            Item::Str(o) if &**o == "C" => false,
            Item::Str(o) if &**o == "F" => true,
            _ => return self.err("numpy _frombuffer: order is not 'C' or 'F'"),
        };
        if !matches!(buf, Item::Bytes(_)) {
            return self.err("numpy _frombuffer: the buffer is not in-band bytes");
        }
        if matches!(self.np_dtype(dtype)?.0, Elem::Object) {
            return self.err("numpy _frombuffer with an object dtype");
        }
        let shape = self.dims(shape, "ndarray shape")?;
        let obj = self.array(shape, dtype, fortran, buf)?;
        self.arena.alloc(obj, self.op_at)
    }

    /// An array of `shape` and `dtype` from its data: raw bytes (in Fortran
    /// order when `fortran`), or the list of elements of an object array.
    fn array(
        &mut self,
        shape: Vec<usize>,
        dtype: &Item,
        fortran: bool,
        data: &Item,
    ) -> Result<Obj, PickleError> {
        let (elem, big) = self.np_dtype(dtype)?;
        let Some(numel) = shape.iter().try_fold(1usize, |a, &n| a.checked_mul(n)) else {
            return self.err(format!("ndarray shape {shape:?} overflows"));
        };
        let Some(esize) = elem.size() else {
            return self.object_array(shape, numel, data);
        };
        let raw = match data {
            Item::Bytes(b) => b.clone(),
            Item::Str(s) => {
                // Python 2 `str` decoded as latin-1 by the writer.
                let mut out = Vec::with_capacity(s.len());
                for c in s.chars() {
                    match u8::try_from(c as u32) {
                        Ok(b) => out.push(b),
                        Err(_) => return self.err("ndarray raw data string beyond latin-1"),
                    }
                }
                Rc::new(out)
            }
            _ => return self.err("ndarray data is not raw bytes"),
        };
        let Some(nbytes) = numel.checked_mul(esize) else {
            return self.err(format!("ndarray shape {shape:?} overflows"));
        };
        if nbytes != raw.len() {
            return self.err(format!(
                "ndarray of shape {shape:?} and dtype {} needs {nbytes} bytes, data has {}",
                elem_name(elem),
                raw.len()
            ));
        }
        let swap = big && matches!(elem, Elem::Num(_));
        let reorder = fortran && shape.len() > 1;
        let raw = if swap || reorder {
            self.arena.budget.charge(raw.len(), self.op_at)?;
            let mut v = raw.to_vec();
            if swap {
                for e in v.chunks_exact_mut(esize) {
                    e.reverse();
                }
            }
            if reorder {
                v = fortran_to_c(&v, &shape, esize);
            }
            Rc::new(v)
        } else {
            raw
        };
        match elem {
            Elem::Num(dtype) => Ok(Obj::Array {
                dtype,
                shape,
                data: raw,
            }),
            Elem::Bytes(_) | Elem::Unicode(_) => {
                let items = self.string_elements(elem, big, &raw, numel)?;
                self.nest(items, &shape)
            }
            Elem::Object => self.err("object array with raw data"),
        }
    }

    /// The elements of an `S<n>` / `U<n>` buffer, trailing NULs stripped.
    fn string_elements(
        &mut self,
        elem: Elem,
        big: bool,
        raw: &[u8],
        numel: usize,
    ) -> Result<Vec<Item>, PickleError> {
        self.arena
            .budget
            .charge(numel * std::mem::size_of::<Item>() + raw.len(), self.op_at)?;
        let mut items = Vec::with_capacity(numel);
        if numel == 0 {
            return Ok(items);
        }
        let esize = raw.len() / numel;
        if esize == 0 {
            let empty = match elem {
                Elem::Unicode(_) => Item::Str(Rc::from("")),
                _ => Item::Bytes(Rc::new(Vec::new())),
            };
            items.resize(numel, empty);
            return Ok(items);
        }
        for e in raw.chunks_exact(esize) {
            items.push(match elem {
                Elem::Unicode(_) => {
                    let mut s = String::with_capacity(e.len() / 4);
                    for c in e.chunks_exact(4) {
                        let c = [c[0], c[1], c[2], c[3]];
                        let u = if big {
                            u32::from_be_bytes(c)
                        } else {
                            u32::from_le_bytes(c)
                        };
                        match char::from_u32(u) {
                            Some(ch) => s.push(ch),
                            None => {
                                return self.err(format!(
                                    "numpy unicode array holds an invalid code point 0x{u:x}"
                                ));
                            }
                        }
                    }
                    Item::Str(Rc::from(s.trim_end_matches('\0')))
                }
                _ => {
                    let n = e.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
                    Item::Bytes(Rc::new(e[..n].to_vec()))
                }
            });
        }
        Ok(items)
    }

    /// An object array: its state holds the elements as a list, in C order.
    fn object_array(
        &mut self,
        shape: Vec<usize>,
        numel: usize,
        data: &Item,
    ) -> Result<Obj, PickleError> {
        let Some(items) = self.copy_seq(data)? else {
            return self.err("object array data is not a list of its elements");
        };
        if items.len() != numel {
            return self.err(format!(
                "object array of shape {shape:?} holds {} elements, expected {numel}",
                items.len()
            ));
        }
        self.nest(items, &shape)
    }

    /// `items` (C order) as nested lists of `shape`; a 0-d array is its one
    /// element.
    fn nest(&mut self, mut items: Vec<Item>, shape: &[usize]) -> Result<Obj, PickleError> {
        match shape {
            [] => Ok(Obj::Element(items.pop().unwrap_or(Item::None))),
            [_] => Ok(Obj::List(items)),
            [n, inner @ ..] => {
                let per: usize = inner.iter().product();
                let mut rows = Vec::with_capacity((*n).min(items.len().max(1)));
                let mut rest = items.into_iter();
                for _ in 0..*n {
                    let chunk: Vec<Item> = rest.by_ref().take(per).collect();
                    let o = self.nest(chunk, inner)?;
                    rows.push(self.arena.alloc(o, self.op_at)?);
                }
                self.arena
                    .budget
                    .charge(rows.len() * std::mem::size_of::<Item>(), self.op_at)?;
                Ok(Obj::List(rows))
            }
        }
    }

    /// `numpy.core.multiarray.scalar(dtype, bytes)`.
    pub(super) fn numpy_scalar(&mut self, argv: &[Item]) -> Result<Item, PickleError> {
        let [d, raw, ..] = argv else {
            return self.err("numpy scalar needs (dtype, data)");
        };
        let (elem, big) = self.np_dtype(d)?;
        let Item::Bytes(b) = raw else {
            return self.err("numpy scalar data is not bytes");
        };
        let dtype = match elem {
            Elem::Num(dtype) => dtype,
            Elem::Bytes(_) | Elem::Unicode(_) if Some(b.len()) == elem.size() => {
                let mut items = self.string_elements(elem, big, b, 1)?;
                return Ok(items.pop().unwrap_or(Item::None));
            }
            _ => {
                return self.err(format!(
                    "numpy {} scalar with {} bytes",
                    elem_name(elem),
                    b.len()
                ));
            }
        };
        if b.len() != dtype.size() {
            return self.err(format!("numpy {dtype} scalar with {} bytes", b.len()));
        }
        let mut v = b.to_vec();
        if big {
            v.reverse();
        }
        self.arena.alloc(
            Obj::Array {
                dtype,
                shape: Vec::new(),
                data: Rc::new(v),
            },
            self.op_at,
        )
    }
}

/// The numpy name of an element type, for messages.
fn elem_name(e: Elem) -> String {
    match e {
        Elem::Num(d) => d.name().to_string(),
        Elem::Bytes(n) => format!("S{n}"),
        Elem::Unicode(n) => format!("U{n}"),
        Elem::Object => "object".to_string(),
    }
}

/// Reorders a Fortran-ordered (column-major) buffer into C order.
fn fortran_to_c(src: &[u8], shape: &[usize], esize: usize) -> Vec<u8> {
    let n: usize = shape.iter().product();
    let mut out = vec![0u8; src.len()];
    // Fortran strides (in elements): 1, d0, d0*d1, ...
    let mut fstride = vec![1usize; shape.len()];
    for k in 1..shape.len() {
        fstride[k] = fstride[k - 1] * shape[k - 1];
    }
    let mut idx = vec![0usize; shape.len()];
    for c in 0..n {
        let f: usize = idx.iter().zip(&fstride).map(|(i, s)| i * s).sum();
        out[c * esize..(c + 1) * esize].copy_from_slice(&src[f * esize..(f + 1) * esize]);
        // Advance the C-order multi-index (last dimension fastest).
        for k in (0..shape.len()).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::{Elem, fortran_to_c};
    use crate::checkpoint::DType;

    #[test]
    fn fortran_reorder() {
        // 2x3 matrix [[0,1,2],[3,4,5]] stored column-major: 0,3,1,4,2,5.
        let f = [0u8, 3, 1, 4, 2, 5];
        assert_eq!(fortran_to_c(&f, &[2, 3], 1), vec![0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn type_codes() {
        assert_eq!(Elem::parse("S5279"), Some(Elem::Bytes(5279)));
        assert_eq!(Elem::parse("a3"), Some(Elem::Bytes(3)));
        assert_eq!(Elem::parse("U7"), Some(Elem::Unicode(7)));
        assert_eq!(Elem::parse("O8"), Some(Elem::Object));
        assert_eq!(Elem::parse("u1"), Some(Elem::Num(DType::U8)));
        for bad in ["S", "Sx", "U-1", "c8", "M8", "V16", "Ox", ""] {
            assert_eq!(Elem::parse(bad), None, "{bad}");
        }
        assert_eq!(Elem::Unicode(3).size(), Some(12));
        assert_eq!(Elem::Object.size(), None);
    }
}
