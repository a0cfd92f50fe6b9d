//! The unpickler's working objects: stack items, the object arena, and the
//! allocation budget that bounds everything the reader allocates.

use std::collections::HashMap;
use std::rc::Rc;

use super::super::value::{StorageRef, TensorRef};
use super::PickleError;

/// A stack / memo entry. Scalars and immutable data are held directly (shared
/// through `Rc`, so `BINGET` never copies data); everything mutable or
/// composite lives in the arena and is referenced by index.
#[derive(Clone, Debug)]
pub(super) enum Item {
    None,
    Bool(bool),
    Int(i64),
    BigInt(Rc<Vec<u8>>),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<Vec<u8>>),
    Obj(usize),
}

/// A dict key that can be compared by value (Python's `d[k] = v` replaces).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub(super) enum Key {
    None,
    Int(i64),
    Str(Rc<str>),
    Bytes(Rc<Vec<u8>>),
}

impl Key {
    pub(super) fn of(item: &Item) -> Option<Key> {
        Some(match item {
            Item::None => Key::None,
            Item::Bool(b) => Key::Int(*b as i64),
            Item::Int(i) => Key::Int(*i),
            Item::Str(s) => Key::Str(s.clone()),
            Item::Bytes(b) => Key::Bytes(b.clone()),
            _ => return None,
        })
    }
}

/// Insertion-ordered dict with value-replacement for scalar keys.
#[derive(Clone, Debug, Default)]
pub(super) struct Dict {
    pub(super) items: Vec<(Item, Item)>,
    index: HashMap<Key, usize>,
}

impl Dict {
    /// `d[k] = v`.
    pub(super) fn set(&mut self, k: Item, v: Item) {
        if let Some(key) = Key::of(&k) {
            if let Some(&i) = self.index.get(&key) {
                self.items[i].1 = v;
                return;
            }
            self.index.insert(key, self.items.len());
        }
        self.items.push((k, v));
    }
}

/// An arena object.
#[derive(Clone, Debug)]
pub(super) enum Obj {
    /// Placeholder left behind once an object has been moved out.
    Taken,
    List(Vec<Item>),
    Tuple(Vec<Item>),
    Set(Vec<Item>),
    Dict(Dict),
    Namespace(Vec<(Item, Item)>),
    Global {
        module: Rc<str>,
        name: Rc<str>,
    },
    Call {
        func: Item,
        args: Item,
        kwargs: Option<Item>,
        state: Option<Item>,
    },
    PersId(Item),
    Storage(StorageRef),
    Tensor(TensorRef),
    /// `numpy.dtype(...)` before / after its `BUILD`; `byteorder` is the
    /// state's byte-order character (`<`, `>`, `|`, `=`).
    NpDtype {
        code: Rc<str>,
        byteorder: char,
    },
    /// `ndarray._reconstruct(...)` waiting for its `BUILD` state.
    PendingArray,
    /// A 0-d string or object array: its one element.
    Element(Item),
    /// A finished array; `data` is shared with the bytes item it came from
    /// when no conversion was needed.
    Array {
        dtype: super::super::DType,
        shape: Vec<usize>,
        data: Rc<Vec<u8>>,
    },
}

impl Obj {
    /// The child items of this object, for reachability and reference counts.
    pub(super) fn children(&self, out: &mut Vec<usize>) {
        let mut push = |it: &Item| {
            if let Item::Obj(i) = it {
                out.push(*i);
            }
        };
        match self {
            Obj::List(xs) | Obj::Tuple(xs) | Obj::Set(xs) => xs.iter().for_each(push),
            Obj::Dict(d) => d.items.iter().for_each(|(k, v)| {
                push(k);
                push(v);
            }),
            Obj::Namespace(kv) => kv.iter().for_each(|(k, v)| {
                push(k);
                push(v);
            }),
            Obj::Call {
                func,
                args,
                kwargs,
                state,
            } => {
                push(func);
                push(args);
                kwargs.iter().for_each(&mut push);
                state.iter().for_each(&mut push);
            }
            Obj::PersId(p) | Obj::Element(p) => push(p),
            _ => {}
        }
    }

    /// A short description for error messages.
    pub(super) fn kind(&self) -> &'static str {
        match self {
            Obj::Taken => "moved object",
            Obj::List(_) => "list",
            Obj::Tuple(_) => "tuple",
            Obj::Set(_) => "set",
            Obj::Dict(_) => "dict",
            Obj::Namespace(_) => "Namespace",
            Obj::Global { .. } => "global",
            Obj::Call { .. } => "call",
            Obj::PersId(_) => "persistent id",
            Obj::Storage(_) => "storage",
            Obj::Tensor(_) => "tensor",
            Obj::NpDtype { .. } => "numpy dtype",
            Obj::PendingArray => "ndarray (no state yet)",
            Obj::Element(_) => "0-d ndarray",
            Obj::Array { .. } => "ndarray",
        }
    }
}

/// Counts the bytes the reader allocates and fails once they exceed a limit
/// proportional to the input size.
#[derive(Debug)]
pub(super) struct Budget {
    used: usize,
    limit: usize,
}

impl Budget {
    pub(super) fn new(limit: usize) -> Self {
        Self { used: 0, limit }
    }

    /// Charges `n` bytes; fails with a clear message past the limit.
    pub(super) fn charge(&mut self, n: usize, at: usize) -> Result<(), PickleError> {
        self.used = self.used.saturating_add(n);
        if self.used > self.limit {
            return Err(PickleError::new(
                at,
                format!(
                    "pickle would allocate more than {} bytes (limit for this input size); \
                     refusing (shared references expanding, or a malformed file)",
                    self.limit
                ),
            ));
        }
        Ok(())
    }
}

/// The arena plus its budget.
#[derive(Debug)]
pub(super) struct Arena {
    pub(super) objs: Vec<Obj>,
    pub(super) budget: Budget,
}

impl Arena {
    /// Stores a new object and returns the item referencing it.
    pub(super) fn alloc(&mut self, obj: Obj, at: usize) -> Result<Item, PickleError> {
        self.budget.charge(std::mem::size_of::<Obj>(), at)?;
        self.objs.push(obj);
        Ok(Item::Obj(self.objs.len() - 1))
    }

    /// The object behind `item`, if it is one.
    pub(super) fn get(&self, item: &Item) -> Option<&Obj> {
        match item {
            Item::Obj(i) => self.objs.get(*i),
            _ => None,
        }
    }

    /// The items of a tuple (or list) item.
    pub(super) fn seq(&self, item: &Item) -> Option<&[Item]> {
        match self.get(item)? {
            Obj::Tuple(xs) | Obj::List(xs) => Some(xs),
            _ => None,
        }
    }
}
