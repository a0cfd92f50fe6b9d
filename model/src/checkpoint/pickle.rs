//! A small, safe pickle reader (protocols 2–5, plus the few older opcodes
//! torch and numpy still emit).
//!
//! The reader is a stack machine over an object arena. It never imports or
//! calls anything: the globals it recognises (torch tensor rebuilding, numpy
//! arrays (numeric, `S<n>` / `U<n>` strings, objects; protocol 5's
//! `_frombuffer`), `OrderedDict`, `argparse.Namespace`, ...) are decoded
//! into data by the private `known` module; every other global stays an
//! inert [`Value::Global`] and calling it an inert [`Value::Call`].
//!
//! Every allocation is bounded: lengths are checked against the remaining
//! input before anything is allocated, the memo and stack have caps, and a
//! byte budget (`arena::Budget`) proportional to the input size stops inputs
//! that would expand (for example one large string referenced a million times).

mod arena;
mod known;
mod numpy;
mod op;
mod resolve;

use std::collections::HashMap;
use std::fmt;
use std::rc::Rc;

use self::arena::{Arena, Budget, Dict, Item, Obj};
use super::value::Value;

/// Caps on what one pickle may make the reader allocate.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Most items on the stack at once.
    pub max_stack: usize,
    /// Most memo entries.
    pub max_memo: usize,
    /// Deepest nesting of containers in the result (also catches cycles).
    pub max_depth: usize,
    /// Allocation budget in bytes = `alloc_floor + alloc_factor * input length`.
    pub alloc_factor: usize,
    /// See `alloc_factor`.
    pub alloc_floor: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_stack: 1 << 22,
            max_memo: 1 << 22,
            max_depth: 256,
            alloc_factor: 32,
            alloc_floor: 64 << 20,
        }
    }
}

/// Why a pickle could not be read.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PickleError {
    /// Byte offset of the opcode being executed (or of the problem).
    pub offset: usize,
    /// What went wrong.
    pub message: String,
}

impl PickleError {
    fn new(offset: usize, message: impl Into<String>) -> Self {
        Self {
            offset,
            message: message.into(),
        }
    }
}

impl fmt::Display for PickleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "pickle: at byte {}: {}", self.offset, self.message)
    }
}

impl std::error::Error for PickleError {}

/// A decoded pickle with what the reader saw on the way.
#[derive(Clone, Debug, PartialEq)]
pub struct Decoded {
    /// The object tree.
    pub value: Value,
    /// Offset just past the `STOP` opcode.
    pub end: usize,
    /// Every global the pickle named (`module.name`), recognised or not, in
    /// first-seen order without repeats.
    pub globals: Vec<String>,
}

/// Decodes one pickle with the default [`Limits`]. Trailing bytes after
/// `STOP` are ignored (see [`load_prefix`] to learn where it ended).
pub fn load(bytes: &[u8]) -> Result<Value, PickleError> {
    load_prefix(bytes, &Limits::default()).map(|d| d.value)
}

/// Decodes the pickle at the start of `bytes` (the legacy torch format stores
/// several pickles back to back, so trailing bytes are allowed).
pub fn load_prefix(bytes: &[u8], limits: &Limits) -> Result<Decoded, PickleError> {
    let budget = limits
        .alloc_floor
        .saturating_add(limits.alloc_factor.saturating_mul(bytes.len()));
    let mut m = Machine {
        data: bytes,
        pos: 0,
        op_at: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        globals: Vec::new(),
        arena: Arena {
            objs: Vec::new(),
            budget: Budget::new(budget),
        },
        limits,
    };
    let root = m.run()?;
    let end = m.pos;
    let globals = std::mem::take(&mut m.globals);
    let value = m.finish(root)?;
    Ok(Decoded {
        value,
        end,
        globals,
    })
}

/// The unpickler state.
struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    /// Offset of the opcode being executed, for errors.
    op_at: usize,
    stack: Vec<Item>,
    /// Stack lengths at each open `MARK`.
    marks: Vec<usize>,
    memo: HashMap<u32, Item>,
    /// Distinct globals named so far.
    globals: Vec<String>,
    arena: Arena,
    limits: &'a Limits,
}

impl<'a> Machine<'a> {
    fn err<T>(&self, msg: impl Into<String>) -> Result<T, PickleError> {
        Err(PickleError::new(self.op_at, msg))
    }

    // ---- input ----

    fn take(&mut self, n: u64, what: &str) -> Result<&'a [u8], PickleError> {
        let left = self.data.len() - self.pos;
        if n > left as u64 {
            return self.err(format!(
                "truncated: {what} needs {n} bytes, only {left} left"
            ));
        }
        let s = &self.data[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    fn arr<const N: usize>(&mut self, what: &str) -> Result<[u8; N], PickleError> {
        let s = self.take(N as u64, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn line(&mut self, what: &str) -> Result<&'a str, PickleError> {
        const MAX_LINE: usize = 1024;
        let rest = &self.data[self.pos..];
        let n = match rest.iter().take(MAX_LINE + 1).position(|&b| b == b'\n') {
            Some(n) => n,
            None => return self.err(format!("{what}: no newline within {MAX_LINE} bytes")),
        };
        let s = match std::str::from_utf8(&rest[..n]) {
            Ok(s) => s,
            Err(_) => return self.err(format!("{what}: not UTF-8")),
        };
        self.pos += n + 1;
        Ok(s)
    }

    fn utf8(&mut self, n: u64, what: &str) -> Result<Item, PickleError> {
        let b = self.take(n, what)?;
        self.arena.budget.charge(b.len(), self.op_at)?;
        match std::str::from_utf8(b) {
            Ok(s) => Ok(Item::Str(Rc::from(s))),
            Err(e) => self.err(format!("{what}: invalid UTF-8 ({e})")),
        }
    }

    fn bytes(&mut self, n: u64, what: &str) -> Result<Item, PickleError> {
        let b = self.take(n, what)?;
        self.arena.budget.charge(b.len(), self.op_at)?;
        Ok(Item::Bytes(Rc::new(b.to_vec())))
    }

    // ---- stack ----

    fn push(&mut self, it: Item) -> Result<(), PickleError> {
        if self.stack.len() >= self.limits.max_stack {
            return self.err(format!("stack deeper than {}", self.limits.max_stack));
        }
        self.stack.push(it);
        Ok(())
    }

    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    fn pop(&mut self) -> Result<Item, PickleError> {
        if self.stack.len() <= self.floor() {
            return self.err("stack underflow");
        }
        Ok(self.stack.pop().unwrap_or(Item::None))
    }

    fn top(&self) -> Result<&Item, PickleError> {
        if self.stack.len() <= self.floor() {
            return self.err("stack underflow");
        }
        Ok(&self.stack[self.stack.len() - 1])
    }

    fn pop_mark(&mut self) -> Result<Vec<Item>, PickleError> {
        match self.marks.pop() {
            Some(m) => Ok(self.stack.split_off(m)),
            None => self.err("no MARK open"),
        }
    }

    fn memo_put(&mut self, idx: u32) -> Result<(), PickleError> {
        let it = self.top()?.clone();
        if self.memo.len() >= self.limits.max_memo && !self.memo.contains_key(&idx) {
            return self.err(format!("memo larger than {}", self.limits.max_memo));
        }
        self.memo.insert(idx, it);
        Ok(())
    }

    fn memo_get(&mut self, idx: u32) -> Result<(), PickleError> {
        match self.memo.get(&idx) {
            Some(it) => {
                let it = it.clone();
                self.push(it)
            }
            None => self.err(format!("memo key {idx} not defined")),
        }
    }

    fn tuple(&mut self, items: Vec<Item>) -> Result<Item, PickleError> {
        self.arena
            .budget
            .charge(items.len() * std::mem::size_of::<Item>(), self.op_at)?;
        self.arena.alloc(Obj::Tuple(items), self.op_at)
    }

    /// The object index behind an item that must be a container.
    fn obj_index(&self, it: &Item, what: &str) -> Result<usize, PickleError> {
        match it {
            Item::Obj(i) => Ok(*i),
            _ => self.err(format!("{what} applied to a non-object")),
        }
    }

    fn append(&mut self, target: &Item, items: Vec<Item>) -> Result<(), PickleError> {
        let i = self.obj_index(target, "APPEND")?;
        self.arena
            .budget
            .charge(items.len() * std::mem::size_of::<Item>(), self.op_at)?;
        match &mut self.arena.objs[i] {
            Obj::List(xs) => {
                xs.extend(items);
                Ok(())
            }
            other => {
                let k = other.kind();
                self.err(format!("APPEND(S) to a {k}"))
            }
        }
    }

    fn set_items(&mut self, target: &Item, items: Vec<Item>) -> Result<(), PickleError> {
        if !items.len().is_multiple_of(2) {
            return self.err("SETITEMS with an odd number of items");
        }
        let i = self.obj_index(target, "SETITEM")?;
        self.arena
            .budget
            .charge(items.len() * std::mem::size_of::<Item>() * 2, self.op_at)?;
        match &mut self.arena.objs[i] {
            Obj::Dict(d) => {
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.set(k, v);
                }
                Ok(())
            }
            other => {
                let k = other.kind();
                self.err(format!("SETITEM(S) on a {k}"))
            }
        }
    }

    fn global(&mut self, module: &str, name: &str) -> Result<Item, PickleError> {
        self.arena
            .budget
            .charge(module.len() + name.len(), self.op_at)?;
        let full = format!("{module}.{name}");
        if !self.globals.contains(&full) {
            if self.globals.len() >= 4096 {
                return self.err("more than 4096 distinct globals");
            }
            self.globals.push(full);
        }
        self.arena.alloc(
            Obj::Global {
                module: Rc::from(module),
                name: Rc::from(name),
            },
            self.op_at,
        )
    }

    // ---- the loop ----

    fn run(&mut self) -> Result<Item, PickleError> {
        loop {
            self.op_at = self.pos;
            let code = self.arr::<1>("opcode")?[0];
            match code {
                op::PROTO => {
                    let v = self.arr::<1>("PROTO")?[0];
                    if v > 5 {
                        return self.err(format!("unsupported pickle protocol {v}"));
                    }
                }
                op::FRAME => {
                    let n = u64::from_le_bytes(self.arr("FRAME")?);
                    if n > (self.data.len() - self.pos) as u64 {
                        return self
                            .err(format!("truncated: FRAME of {n} bytes runs past the end"));
                    }
                }
                op::STOP => return self.pop(),
                op::MARK => {
                    if self.marks.len() >= self.limits.max_stack {
                        return self.err("too many open MARKs");
                    }
                    self.marks.push(self.stack.len());
                }
                op::POP => {
                    if self.stack.len() > self.floor() {
                        self.pop()?;
                    } else {
                        // Python's POP with an empty frame discards the mark.
                        self.pop_mark()?;
                    }
                }
                op::POP_MARK => {
                    self.pop_mark()?;
                }
                op::DUP => {
                    let it = self.top()?.clone();
                    self.push(it)?;
                }
                op::NONE => self.push(Item::None)?,
                op::NEWTRUE => self.push(Item::Bool(true))?,
                op::NEWFALSE => self.push(Item::Bool(false))?,
                op::BININT => {
                    let v = i32::from_le_bytes(self.arr("BININT")?);
                    self.push(Item::Int(v as i64))?
                }
                op::BININT1 => {
                    let v = self.arr::<1>("BININT1")?[0];
                    self.push(Item::Int(v as i64))?
                }
                op::BININT2 => {
                    let v = u16::from_le_bytes(self.arr("BININT2")?);
                    self.push(Item::Int(v as i64))?
                }
                op::LONG1 => {
                    let n = self.arr::<1>("LONG1")?[0] as u64;
                    let it = self.long(n)?;
                    self.push(it)?
                }
                op::LONG4 => {
                    let n = i32::from_le_bytes(self.arr("LONG4")?);
                    if n < 0 {
                        return self.err("LONG4 with a negative length");
                    }
                    let it = self.long(n as u64)?;
                    self.push(it)?
                }
                op::BINFLOAT => {
                    let v = f64::from_be_bytes(self.arr("BINFLOAT")?);
                    self.push(Item::Float(v))?
                }
                op::SHORT_BINUNICODE => {
                    let n = self.arr::<1>("SHORT_BINUNICODE")?[0] as u64;
                    let it = self.utf8(n, "SHORT_BINUNICODE")?;
                    self.push(it)?
                }
                op::BINUNICODE => {
                    let n = u32::from_le_bytes(self.arr("BINUNICODE")?) as u64;
                    let it = self.utf8(n, "BINUNICODE")?;
                    self.push(it)?
                }
                op::BINUNICODE8 => {
                    let n = u64::from_le_bytes(self.arr("BINUNICODE8")?);
                    let it = self.utf8(n, "BINUNICODE8")?;
                    self.push(it)?
                }
                op::SHORT_BINBYTES | op::SHORT_BINSTRING => {
                    let n = self.arr::<1>("SHORT_BINBYTES")?[0] as u64;
                    let it = self.bytes(n, "SHORT_BINBYTES")?;
                    self.push(it)?
                }
                op::BINBYTES => {
                    let n = u32::from_le_bytes(self.arr("BINBYTES")?) as u64;
                    let it = self.bytes(n, "BINBYTES")?;
                    self.push(it)?
                }
                op::BINSTRING => {
                    let n = i32::from_le_bytes(self.arr("BINSTRING")?);
                    if n < 0 {
                        return self.err("BINSTRING with a negative length");
                    }
                    let it = self.bytes(n as u64, "BINSTRING")?;
                    self.push(it)?
                }
                op::BINBYTES8 | op::BYTEARRAY8 => {
                    let n = u64::from_le_bytes(self.arr("BINBYTES8")?);
                    let it = self.bytes(n, "BINBYTES8")?;
                    self.push(it)?
                }
                op::EMPTY_TUPLE => {
                    let t = self.tuple(Vec::new())?;
                    self.push(t)?
                }
                op::TUPLE1 | op::TUPLE2 | op::TUPLE3 => {
                    let n = (code - op::TUPLE1 + 1) as usize;
                    let mut xs = Vec::with_capacity(n);
                    for _ in 0..n {
                        xs.push(self.pop()?);
                    }
                    xs.reverse();
                    let t = self.tuple(xs)?;
                    self.push(t)?
                }
                op::TUPLE => {
                    let xs = self.pop_mark()?;
                    let t = self.tuple(xs)?;
                    self.push(t)?
                }
                op::EMPTY_LIST => {
                    let l = self.arena.alloc(Obj::List(Vec::new()), self.op_at)?;
                    self.push(l)?
                }
                op::LIST => {
                    let xs = self.pop_mark()?;
                    self.arena
                        .budget
                        .charge(xs.len() * std::mem::size_of::<Item>(), self.op_at)?;
                    let l = self.arena.alloc(Obj::List(xs), self.op_at)?;
                    self.push(l)?
                }
                op::APPEND => {
                    let v = self.pop()?;
                    let target = self.top()?.clone();
                    self.append(&target, vec![v])?;
                }
                op::APPENDS => {
                    let xs = self.pop_mark()?;
                    let target = self.top()?.clone();
                    self.append(&target, xs)?;
                }
                op::EMPTY_DICT => {
                    let d = self.arena.alloc(Obj::Dict(Dict::default()), self.op_at)?;
                    self.push(d)?
                }
                op::DICT => {
                    let xs = self.pop_mark()?;
                    let d = self.arena.alloc(Obj::Dict(Dict::default()), self.op_at)?;
                    self.set_items(&d, xs)?;
                    self.push(d)?
                }
                op::SETITEM => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let target = self.top()?.clone();
                    self.set_items(&target, vec![k, v])?;
                }
                op::SETITEMS => {
                    let xs = self.pop_mark()?;
                    let target = self.top()?.clone();
                    self.set_items(&target, xs)?;
                }
                op::EMPTY_SET => {
                    let s = self.arena.alloc(Obj::Set(Vec::new()), self.op_at)?;
                    self.push(s)?
                }
                op::ADDITEMS => {
                    let xs = self.pop_mark()?;
                    let target = self.top()?.clone();
                    let i = self.obj_index(&target, "ADDITEMS")?;
                    self.arena
                        .budget
                        .charge(xs.len() * std::mem::size_of::<Item>(), self.op_at)?;
                    match &mut self.arena.objs[i] {
                        Obj::Set(s) => s.extend(xs),
                        other => {
                            let k = other.kind();
                            return self.err(format!("ADDITEMS on a {k}"));
                        }
                    }
                }
                op::FROZENSET => {
                    let xs = self.pop_mark()?;
                    self.arena
                        .budget
                        .charge(xs.len() * std::mem::size_of::<Item>(), self.op_at)?;
                    let s = self.arena.alloc(Obj::Set(xs), self.op_at)?;
                    self.push(s)?
                }
                op::BINPUT => {
                    let i = self.arr::<1>("BINPUT")?[0] as u32;
                    self.memo_put(i)?
                }
                op::LONG_BINPUT => {
                    let i = u32::from_le_bytes(self.arr("LONG_BINPUT")?);
                    self.memo_put(i)?
                }
                op::MEMOIZE => {
                    let i = match u32::try_from(self.memo.len()) {
                        Ok(i) => i,
                        Err(_) => return self.err("memo overflow"),
                    };
                    self.memo_put(i)?
                }
                op::BINGET => {
                    let i = self.arr::<1>("BINGET")?[0] as u32;
                    self.memo_get(i)?
                }
                op::LONG_BINGET => {
                    let i = u32::from_le_bytes(self.arr("LONG_BINGET")?);
                    self.memo_get(i)?
                }
                op::GLOBAL => {
                    let module = self.line("GLOBAL module")?;
                    let name = self.line("GLOBAL name")?;
                    let g = self.global(module, name)?;
                    self.push(g)?
                }
                op::STACK_GLOBAL => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Item::Str(module), Item::Str(name)) = (module, name) else {
                        return self.err("STACK_GLOBAL needs two strings");
                    };
                    let g = self.global(&module, &name)?;
                    self.push(g)?
                }
                op::REDUCE => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let r = self.call(func, args, None)?;
                    self.push(r)?
                }
                op::NEWOBJ => {
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let r = self.call(cls, args, None)?;
                    self.push(r)?
                }
                op::NEWOBJ_EX => {
                    let kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let r = self.call(cls, args, Some(kwargs))?;
                    self.push(r)?
                }
                op::BUILD => {
                    let state = self.pop()?;
                    let target = self.top()?.clone();
                    self.build(&target, state)?;
                }
                op::BINPERSID => {
                    let pid = self.pop()?;
                    let r = self.persistent_load(pid)?;
                    self.push(r)?
                }
                b'I' | b'L' | b'F' | b'S' | b'V' | b'P' | b'g' | b'p' | b'i' | b'o' => {
                    return self.err(format!(
                        "text-mode (protocol 0/1) opcode {:?} is not supported",
                        code as char
                    ));
                }
                0x82..=0x84 => {
                    return self.err("extension-registry opcodes (EXT1/2/4) are not supported");
                }
                0x97 | 0x98 => {
                    return self.err(
                        "out-of-band buffer (protocol 5 NEXT_BUFFER / READONLY_BUFFER): the data \
                         was handed to a buffer_callback and is not in this file; pickle it \
                         without buffer_callback to keep the data in-band",
                    );
                }
                other => return self.err(format!("unknown opcode 0x{other:02x}")),
            }
        }
    }

    /// `LONG1` / `LONG4` payload: little-endian two's complement.
    fn long(&mut self, n: u64) -> Result<Item, PickleError> {
        let b = self.take(n, "LONG")?;
        if b.len() <= 8 {
            let mut a = if b.last().is_some_and(|&x| x & 0x80 != 0) {
                [0xffu8; 8]
            } else {
                [0u8; 8]
            };
            a[..b.len()].copy_from_slice(b);
            Ok(Item::Int(i64::from_le_bytes(a)))
        } else {
            self.arena.budget.charge(b.len(), self.op_at)?;
            Ok(Item::BigInt(Rc::new(b.to_vec())))
        }
    }
}

#[cfg(test)]
mod tests;
