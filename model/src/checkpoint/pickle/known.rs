//! The globals the reader understands, decoded into data without importing
//! anything: torch tensor rebuilding and storages, numpy arrays / dtypes /
//! scalars (decoded in [`super::numpy`]), `OrderedDict`, `defaultdict`, `argparse.Namespace`, `set`,
//! `bytearray`, `_codecs.encode`. Anything else becomes an inert call.

use std::collections::HashMap;
use std::rc::Rc;

use super::super::DType;
use super::super::value::{StorageRef, TensorRef};
use super::arena::{Dict, Item, Obj};
use super::{Machine, PickleError};

/// Most dimensions a tensor / array may have.
const MAX_DIMS: usize = 64;

impl Machine<'_> {
    fn global_name(&self, it: &Item) -> Option<(Rc<str>, Rc<str>)> {
        match self.arena.get(it)? {
            Obj::Global { module, name } => Some((module.clone(), name.clone())),
            _ => None,
        }
    }

    /// A copy of a tuple's / list's items, charged to the budget (so that
    /// re-using one huge tuple many times cannot cost unbounded work).
    pub(super) fn copy_seq(&mut self, it: &Item) -> Result<Option<Vec<Item>>, PickleError> {
        let Some(xs) = self.arena.seq(it) else {
            return Ok(None);
        };
        let xs = xs.to_vec();
        self.arena
            .budget
            .charge(xs.len() * std::mem::size_of::<Item>(), self.op_at)?;
        Ok(Some(xs))
    }

    fn inert_call(
        &mut self,
        func: Item,
        args: Item,
        kwargs: Option<Item>,
    ) -> Result<Item, PickleError> {
        self.arena.alloc(
            Obj::Call {
                func,
                args,
                kwargs,
                state: None,
            },
            self.op_at,
        )
    }

    /// `REDUCE` / `NEWOBJ` / `NEWOBJ_EX`: decode a recognised constructor,
    /// otherwise record the call without making it.
    pub(super) fn call(
        &mut self,
        func: Item,
        args: Item,
        kwargs: Option<Item>,
    ) -> Result<Item, PickleError> {
        let Some((module, name)) = self.global_name(&func) else {
            return self.inert_call(func, args, kwargs);
        };
        let Some(argv) = self.copy_seq(&args)? else {
            return self.inert_call(func, args, kwargs);
        };
        let at = self.op_at;
        match (&*module, &*name) {
            ("collections", "OrderedDict") | ("collections", "defaultdict") => {
                let d = self.arena.alloc(Obj::Dict(Dict::default()), at)?;
                // OrderedDict([(k, v), ...]); defaultdict's argument is its factory.
                if &*name == "OrderedDict"
                    && let Some(pairs) = argv.first().and_then(|p| self.arena.seq(p))
                {
                    let mut flat = Vec::new();
                    for p in pairs {
                        match self.arena.seq(p) {
                            Some([k, v]) => flat.extend([k.clone(), v.clone()]),
                            _ => {
                                return self.err("OrderedDict item is not a (key, value) pair");
                            }
                        }
                    }
                    self.set_items(&d, flat)?;
                }
                Ok(d)
            }
            ("argparse", "Namespace") => self.arena.alloc(Obj::Namespace(Vec::new()), at),
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                self.rebuild_tensor(&argv, None)
            }
            ("torch._utils", "_rebuild_tensor_v3") => {
                let dtype = match argv.get(6).and_then(|d| self.global_name(d)) {
                    Some((m, n)) if &*m == "torch" => DType::from_torch_dtype(&n),
                    _ => None,
                };
                match dtype {
                    Some(dt) => self.rebuild_tensor(&argv, Some(dt)),
                    None => self.err("_rebuild_tensor_v3 without a known torch dtype"),
                }
            }
            ("torch._utils", "_rebuild_parameter")
            | ("torch._utils", "_rebuild_parameter_with_state") => match argv.first() {
                Some(t) if matches!(self.arena.get(t), Some(Obj::Tensor(_))) => Ok(t.clone()),
                _ => self.err("_rebuild_parameter without a tensor"),
            },
            // Tensor subclasses: `_rebuild_from_type_v2(func, type, args, state)`
            // is `func(*args)` with a type tag; only a plain rebuild may be inside.
            ("torch._tensor", "_rebuild_from_type_v2") => {
                let plain = |g: Option<(Rc<str>, Rc<str>)>| {
                    g.is_some_and(|(m, n)| &*m == "torch._utils" && n.starts_with("_rebuild_"))
                };
                match argv.as_slice() {
                    [inner, _, inner_args, ..] if plain(self.global_name(inner)) => {
                        self.call(inner.clone(), inner_args.clone(), None)
                    }
                    _ => self.inert_call(func, args, kwargs),
                }
            }
            ("torch", "Size") => match argv.first() {
                Some(t) if self.arena.seq(t).is_some() => Ok(t.clone()),
                _ => self.err("torch.Size without a tuple"),
            },
            ("numpy.core.multiarray", "_reconstruct")
            | ("numpy._core.multiarray", "_reconstruct") => self.arena.alloc(Obj::PendingArray, at),
            ("numpy", "dtype") => match argv.first() {
                Some(Item::Str(code)) => {
                    let code = code.clone();
                    self.arena.alloc(
                        Obj::NpDtype {
                            code,
                            byteorder: '=',
                        },
                        at,
                    )
                }
                _ => self.err("numpy.dtype without a type code"),
            },
            ("numpy.core.multiarray", "scalar") | ("numpy._core.multiarray", "scalar") => {
                self.numpy_scalar(&argv)
            }
            // Protocol 5: `_frombuffer(buffer, dtype, shape, order)`.
            ("numpy.core.numeric", "_frombuffer") | ("numpy._core.numeric", "_frombuffer") => {
                self.numpy_frombuffer(&argv)
            }
            ("_codecs", "encode") => match argv.as_slice() {
                [Item::Str(s), Item::Str(enc)]
                    if matches!(&**enc, "latin1" | "latin-1" | "iso-8859-1") =>
                {
                    let mut out = Vec::with_capacity(s.len());
                    for c in s.chars() {
                        match u8::try_from(c as u32) {
                            Ok(b) => out.push(b),
                            Err(_) => return self.err("_codecs.encode: character beyond latin-1"),
                        }
                    }
                    self.arena.budget.charge(out.len(), at)?;
                    Ok(Item::Bytes(Rc::new(out)))
                }
                [Item::Str(s)] => {
                    self.arena.budget.charge(s.len(), at)?;
                    Ok(Item::Bytes(Rc::new(s.as_bytes().to_vec())))
                }
                _ => self.inert_call(func, args, kwargs),
            },
            ("builtins", "bytearray") | ("__builtin__", "bytearray") => match argv.as_slice() {
                [] => Ok(Item::Bytes(Rc::new(Vec::new()))),
                [b @ Item::Bytes(_)] => Ok(b.clone()),
                _ => self.inert_call(func, args, kwargs),
            },
            ("builtins" | "__builtin__", "set" | "frozenset") => {
                let xs = match argv.first() {
                    None => Vec::new(),
                    Some(l) => match self.copy_seq(l)? {
                        Some(xs) => xs,
                        None => return self.inert_call(func, args, kwargs),
                    },
                };
                self.arena
                    .budget
                    .charge(xs.len() * std::mem::size_of::<Item>(), at)?;
                self.arena.alloc(Obj::Set(xs), at)
            }
            _ => self.inert_call(func, args, kwargs),
        }
    }

    /// `BUILD`: apply `state` to the object on top of the stack.
    pub(super) fn build(&mut self, target: &Item, state: Item) -> Result<(), PickleError> {
        let i = self.obj_index(target, "BUILD")?;
        match &self.arena.objs[i] {
            // Attributes of dict subclasses (e.g. a state dict's `_metadata`) are dropped.
            Obj::Dict(_) => Ok(()),
            Obj::Namespace(_) => self.build_namespace(i, state),
            Obj::NpDtype { .. } => {
                let bo = match self.arena.seq(&state).and_then(|s| s.get(1)) {
                    Some(Item::Str(s)) if s.len() == 1 => s.chars().next().unwrap_or('='),
                    _ => return self.err("numpy dtype state without a byte order"),
                };
                if let Obj::NpDtype { byteorder, .. } = &mut self.arena.objs[i] {
                    *byteorder = bo;
                }
                Ok(())
            }
            Obj::PendingArray => {
                let arr = self.numpy_array(&state)?;
                self.arena.objs[i] = arr;
                Ok(())
            }
            Obj::Call { .. } => {
                if let Obj::Call { state: s, .. } = &mut self.arena.objs[i] {
                    *s = Some(state);
                }
                Ok(())
            }
            other => {
                let k = other.kind();
                self.err(format!("BUILD on a {k}"))
            }
        }
    }

    fn build_namespace(&mut self, i: usize, state: Item) -> Result<(), PickleError> {
        // The state is the instance __dict__, or (dict, slotstate).
        let dict_item = match self.arena.get(&state) {
            Some(Obj::Dict(_)) => state,
            Some(Obj::Tuple(t)) if t.len() == 2 => t[0].clone(),
            _ => return self.err("Namespace state is not a dict"),
        };
        let items = match self.arena.get(&dict_item) {
            Some(Obj::Dict(d)) => d.items.clone(),
            Some(_) | None => return self.err("Namespace state is not a dict"),
        };
        self.arena
            .budget
            .charge(items.len() * 2 * std::mem::size_of::<Item>(), self.op_at)?;
        if items.iter().any(|(k, _)| !matches!(k, Item::Str(_))) {
            return self.err("Namespace attribute name is not a string");
        }
        if let Obj::Namespace(attrs) = &mut self.arena.objs[i] {
            let mut at: HashMap<Rc<str>, usize> = HashMap::new();
            for (j, (a, _)) in attrs.iter().enumerate() {
                if let Item::Str(a) = a {
                    at.insert(a.clone(), j);
                }
            }
            for (k, v) in items {
                let Item::Str(name) = &k else { continue };
                match at.get(name) {
                    Some(&j) => attrs[j].1 = v,
                    None => {
                        at.insert(name.clone(), attrs.len());
                        attrs.push((k, v));
                    }
                }
            }
        }
        Ok(())
    }

    pub(super) fn uint(&self, it: &Item, what: &str) -> Result<usize, PickleError> {
        match it {
            Item::Int(v) if *v >= 0 => match usize::try_from(*v) {
                Ok(v) => Ok(v),
                Err(_) => self.err(format!("{what} too large")),
            },
            Item::Bool(b) => Ok(*b as usize),
            _ => self.err(format!("{what} is not a non-negative integer")),
        }
    }

    pub(super) fn dims(&self, it: &Item, what: &str) -> Result<Vec<usize>, PickleError> {
        let Some(xs) = self.arena.seq(it) else {
            return self.err(format!("{what} is not a tuple"));
        };
        if xs.len() > MAX_DIMS {
            return self.err(format!(
                "{what} has {} dimensions (max {MAX_DIMS})",
                xs.len()
            ));
        }
        xs.iter().map(|x| self.uint(x, what)).collect()
    }

    /// `_rebuild_tensor_v2(storage, offset, size, stride, ...)`; `dtype` given
    /// for `_v3` (untyped storage).
    fn rebuild_tensor(&mut self, argv: &[Item], dtype: Option<DType>) -> Result<Item, PickleError> {
        if argv.len() < 4 {
            return self.err("_rebuild_tensor needs (storage, offset, size, stride)");
        }
        let storage = match self.arena.get(&argv[0]) {
            Some(Obj::Storage(s)) => s.clone(),
            _ => return self.err("_rebuild_tensor: first argument is not a storage"),
        };
        let offset = self.uint(&argv[1], "tensor storage offset")?;
        let shape = self.dims(&argv[2], "tensor size")?;
        let stride = self.dims(&argv[3], "tensor stride")?;
        if shape.len() != stride.len() {
            return self.err("tensor size and stride differ in length");
        }
        let dtype = dtype.unwrap_or(storage.dtype);
        let numel = shape
            .iter()
            .try_fold(1usize, |a, &n| a.checked_mul(n))
            .ok_or_else(|| {
                PickleError::new(self.op_at, format!("tensor shape {shape:?} overflows"))
            })?;
        // Elements spanned: offset + sum((n-1)*s) + 1, all checked.
        let span = if numel == 0 {
            0
        } else {
            shape
                .iter()
                .zip(&stride)
                .try_fold(offset, |a, (&n, &s)| a.checked_add((n - 1).checked_mul(s)?))
                .and_then(|a| a.checked_add(1))
                .ok_or_else(|| PickleError::new(self.op_at, "tensor extent overflows"))?
        };
        let storage_elems = storage.nbytes / dtype.size() as u64;
        if span as u64 > storage_elems {
            return self.err(format!(
                "tensor of shape {shape:?} (stride {stride:?}, offset {offset}) needs {span} \
                 elements but its storage `{}` holds {storage_elems}",
                storage.key
            ));
        }
        if numel as u64 > storage_elems {
            return self.err(format!(
                "tensor of shape {shape:?} has more elements than its storage `{}` ({storage_elems}); \
                 overlapping views are not supported",
                storage.key
            ));
        }
        self.arena
            .budget
            .charge(16 * shape.len() + storage.key.len(), self.op_at)?;
        self.arena.alloc(
            Obj::Tensor(TensorRef {
                storage,
                dtype,
                offset,
                shape,
                stride,
            }),
            self.op_at,
        )
    }

    /// `BINPERSID`: torch storages are `('storage', StorageClass, key, location, numel, ...)`.
    pub(super) fn persistent_load(&mut self, pid: Item) -> Result<Item, PickleError> {
        let Some(parts) = self.copy_seq(&pid)? else {
            return self.arena.alloc(Obj::PersId(pid), self.op_at);
        };
        let is_storage = matches!(parts.first(), Some(Item::Str(s)) if &**s == "storage");
        if !is_storage {
            return self.arena.alloc(Obj::PersId(pid), self.op_at);
        }
        if parts.len() < 5 {
            return self.err("torch storage id needs (tag, type, key, location, numel)");
        }
        let dtype = match self.global_name(&parts[1]) {
            Some((m, n)) if m.starts_with("torch") => match DType::from_torch_storage(&n) {
                Some(d) => d,
                None => return self.err(format!("unsupported torch storage type {m}.{n}")),
            },
            Some((m, n)) => {
                return self.err(format!("storage type {m}.{n} is not a torch storage"));
            }
            None => return self.err("storage type is not a global"),
        };
        let key = match &parts[2] {
            Item::Str(s) => s.to_string(),
            Item::Int(i) => i.to_string(),
            _ => return self.err("storage key is not a string"),
        };
        let location = match &parts[3] {
            Item::Str(s) => s.to_string(),
            _ => String::new(),
        };
        let numel = self.uint(&parts[4], "storage size")? as u64;
        let nbytes = numel
            .checked_mul(dtype.size() as u64)
            .ok_or_else(|| PickleError::new(self.op_at, "storage size overflows"))?;
        self.arena
            .budget
            .charge(key.len() + location.len(), self.op_at)?;
        self.arena.alloc(
            Obj::Storage(StorageRef {
                key,
                location,
                dtype,
                nbytes,
            }),
            self.op_at,
        )
    }
}
