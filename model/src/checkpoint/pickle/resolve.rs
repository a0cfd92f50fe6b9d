//! Turns the arena graph into the owned [`Value`] tree.
//!
//! Unreachable objects are dropped first and each object is moved (not
//! copied) into the tree at its last reference, so large byte buffers are
//! never duplicated unless the pickle really shares them; any copy is charged
//! to the budget, and nesting is capped (which also stops reference cycles).

use std::rc::Rc;

use super::super::value::{NdArray, Value};
use super::arena::{Budget, Item, Obj};
use super::{Machine, PickleError};

struct Resolver {
    objs: Vec<Obj>,
    refs: Vec<usize>,
    budget: Budget,
    max_depth: usize,
    at: usize,
}

impl Machine<'_> {
    /// Consumes the machine and builds the tree rooted at `root`.
    pub(super) fn finish(mut self, root: Item) -> Result<Value, PickleError> {
        self.stack = Vec::new();
        self.memo = Default::default();
        let mut objs = std::mem::take(&mut self.arena.objs);
        let n = objs.len();
        let mut refs = vec![0usize; n];
        let mut seen = vec![false; n];
        let mut todo = Vec::new();
        if let Item::Obj(i) = root {
            refs[i] += 1;
            todo.push(i);
        }
        let mut kids = Vec::new();
        while let Some(i) = todo.pop() {
            if seen[i] {
                continue;
            }
            seen[i] = true;
            kids.clear();
            objs[i].children(&mut kids);
            for &c in &kids {
                refs[c] += 1;
                if !seen[c] {
                    todo.push(c);
                }
            }
        }
        for (o, s) in objs.iter_mut().zip(&seen) {
            if !s {
                *o = Obj::Taken;
            }
        }
        let mut r = Resolver {
            objs,
            refs,
            budget: std::mem::replace(&mut self.arena.budget, Budget::new(0)),
            max_depth: self.limits.max_depth,
            at: self.pos,
        };
        r.value(root, 0)
    }
}

impl Resolver {
    fn err<T>(&self, msg: impl Into<String>) -> Result<T, PickleError> {
        Err(PickleError::new(self.at, msg))
    }

    fn bytes(&mut self, rc: Rc<Vec<u8>>) -> Result<Vec<u8>, PickleError> {
        match Rc::try_unwrap(rc) {
            Ok(v) => Ok(v),
            Err(rc) => {
                self.budget.charge(rc.len(), self.at)?;
                Ok((*rc).clone())
            }
        }
    }

    fn list(&mut self, xs: Vec<Item>, depth: usize) -> Result<Vec<Value>, PickleError> {
        xs.into_iter().map(|x| self.value(x, depth + 1)).collect()
    }

    fn value(&mut self, item: Item, depth: usize) -> Result<Value, PickleError> {
        Ok(match item {
            Item::None => Value::None,
            Item::Bool(b) => Value::Bool(b),
            Item::Int(i) => Value::Int(i),
            Item::Float(f) => Value::Float(f),
            Item::BigInt(b) => Value::BigInt(self.bytes(b)?),
            Item::Bytes(b) => Value::Bytes(self.bytes(b)?),
            Item::Str(s) => {
                self.budget.charge(s.len(), self.at)?;
                Value::Str(s.to_string())
            }
            Item::Obj(i) => {
                if depth >= self.max_depth {
                    return self.err(format!(
                        "nesting deeper than {} (or a recursive structure)",
                        self.max_depth
                    ));
                }
                let obj = if self.refs[i] <= 1 {
                    std::mem::replace(&mut self.objs[i], Obj::Taken)
                } else {
                    self.refs[i] -= 1;
                    let o = self.objs[i].clone();
                    let mut kids = Vec::new();
                    o.children(&mut kids);
                    self.budget
                        .charge(kids.len() * std::mem::size_of::<Item>() + 64, self.at)?;
                    o
                };
                self.budget.charge(std::mem::size_of::<Value>(), self.at)?;
                self.object(obj, depth)?
            }
        })
    }

    fn object(&mut self, obj: Obj, depth: usize) -> Result<Value, PickleError> {
        let boxed = |s: &mut Self, it: Item| s.value(it, depth + 1).map(Box::new);
        Ok(match obj {
            Obj::Taken => return self.err("recursive structure (an object contains itself)"),
            Obj::List(xs) => Value::List(self.list(xs, depth)?),
            Obj::Tuple(xs) => Value::Tuple(self.list(xs, depth)?),
            Obj::Set(xs) => Value::Set(self.list(xs, depth)?),
            Obj::Dict(d) => {
                let mut out = Vec::with_capacity(d.items.len());
                for (k, v) in d.items {
                    out.push((self.value(k, depth + 1)?, self.value(v, depth + 1)?));
                }
                Value::Dict(out)
            }
            Obj::Namespace(kv) => {
                let mut out = Vec::with_capacity(kv.len());
                for (k, v) in kv {
                    let Item::Str(k) = k else {
                        return self.err("Namespace attribute name is not a string");
                    };
                    out.push((k.to_string(), self.value(v, depth + 1)?));
                }
                Value::Namespace(out)
            }
            Obj::Global { module, name } => Value::Global {
                module: module.to_string(),
                name: name.to_string(),
            },
            Obj::Call {
                func,
                args,
                kwargs,
                state,
            } => Value::Call {
                func: boxed(self, func)?,
                args: boxed(self, args)?,
                kwargs: kwargs.map(|k| boxed(self, k)).transpose()?,
                state: state.map(|s| boxed(self, s)).transpose()?,
            },
            Obj::PersId(p) => Value::PersistentId(boxed(self, p)?),
            Obj::Storage(s) => Value::Storage(s),
            Obj::Tensor(t) => Value::Tensor(t),
            Obj::NpDtype { code, byteorder } => Value::Call {
                func: Box::new(Value::Global {
                    module: "numpy".into(),
                    name: "dtype".into(),
                }),
                args: Box::new(Value::Tuple(vec![Value::Str(code.to_string())])),
                kwargs: None,
                state: Some(Box::new(Value::Str(byteorder.to_string()))),
            },
            Obj::Element(it) => self.value(it, depth + 1)?,
            Obj::PendingArray => return self.err("ndarray without its BUILD state"),
            Obj::Array { dtype, shape, data } => Value::Array(NdArray {
                dtype,
                shape,
                data: self.bytes(data)?,
            }),
        })
    }
}
