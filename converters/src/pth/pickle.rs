//! A restricted, non-executing unpickler for the pickles `torch.save` writes.
//!
//! Values live in an arena (`Vec<Value>`) and refer to each other by index,
//! so memo sharing, later mutation through the memo (`BINPUT` then
//! `SETITEMS`), even cycles, are all representable, and dropping the result
//! never recurses. Nothing here calls or imports anything: `GLOBAL` yields an
//! inert [`Value::Global`]; `REDUCE` is interpreted structurally for a short
//! whitelist of torch rebuild functions and `collections.OrderedDict`, and
//! yields an inert [`Value::Opaque`] for everything else.

use std::collections::HashMap;

use super::cursor::Cursor;
use super::tensor::DType;
use super::{PthError, PthLimits};

/// Index of a value in the arena.
pub(crate) type Id = u32;

/// A storage reference from a `('storage', type, key, location, numel)`
/// persistent id.
#[derive(Debug)]
pub(crate) struct StorageRef<'a> {
    /// `None` when the storage class is not one we decode.
    pub(crate) dtype: Option<DType>,
    pub(crate) class_module: &'a str,
    pub(crate) class_name: &'a str,
    pub(crate) key: &'a str,
    pub(crate) numel: u64,
}

/// A tensor view produced by a whitelisted rebuild function.
#[derive(Debug)]
pub(crate) struct TensorRef {
    /// Always the id of a [`Value::Storage`].
    pub(crate) storage: Id,
    pub(crate) offset: u64,
    pub(crate) shape: Vec<u64>,
    pub(crate) stride: Vec<u64>,
}

/// One unpickled value.
#[derive(Debug)]
pub(crate) enum Value<'a> {
    None,
    Bool(bool),
    Int(i64),
    /// An integer that does not fit `i64` (kept inert).
    BigInt,
    Float,
    Str(&'a str),
    /// Bytes, or a string that was not valid UTF-8.
    Bytes,
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Set(Vec<Id>),
    /// A `GLOBAL`/`STACK_GLOBAL` reference. Never imported.
    Global {
        module: &'a str,
        name: &'a str,
    },
    Storage(Box<StorageRef<'a>>),
    Tensor(Box<TensorRef>),
    /// A whitelisted tensor rebuild whose arguments were malformed;
    /// `culprit` is a value worth naming in the error (e.g. a GLOBAL).
    BadTensor {
        reason: &'static str,
        culprit: Option<Id>,
    },
    /// The would-be result of `REDUCE`/`NEWOBJ`/a persistent id this reader
    /// does not interpret. `callable` is what would have been called.
    Opaque {
        op: &'static str,
        callable: Option<Id>,
    },
}

/// The unpickled object graph.
#[derive(Debug)]
pub(crate) struct Pickle<'a> {
    values: Vec<Value<'a>>,
    pub(crate) root: Id,
}

static NONE_VALUE: Value<'static> = Value::None;

impl<'a> Pickle<'a> {
    /// The value with id `id` (ids handed out by the unpickler are always valid).
    pub(crate) fn get(&self, id: Id) -> &Value<'a> {
        self.values.get(id as usize).unwrap_or(&NONE_VALUE)
    }

    /// A short description of a value for error messages.
    pub(crate) fn describe(&self, id: Id) -> String {
        match self.get(id) {
            Value::None => "None".into(),
            Value::Bool(_) => "a bool".into(),
            Value::Int(_) | Value::BigInt => "an int".into(),
            Value::Float => "a float".into(),
            Value::Str(_) => "a str".into(),
            Value::Bytes => "bytes".into(),
            Value::Tuple(_) => "a tuple".into(),
            Value::List(_) => "a list".into(),
            Value::Dict(_) => "a dict".into(),
            Value::Set(_) => "a set".into(),
            Value::Global { module, name } => format!("a reference to {module}.{name}"),
            Value::Storage(_) => "a bare storage".into(),
            Value::Tensor(_) => "a tensor".into(),
            Value::BadTensor { reason, culprit: None } => format!("a malformed tensor ({reason})"),
            Value::BadTensor { reason, culprit: Some(c) } => {
                format!("a malformed tensor ({reason}: {})", self.describe_shallow(*c))
            }
            Value::Opaque { op, callable } => {
                let target = match callable.map(|c| self.get(c)) {
                    Some(Value::Global { module, name }) => format!("{module}.{name}"),
                    _ => "an unknown callable".into(),
                };
                format!("an object built by {op} of {target} (never executed)")
            }
        }
    }

    /// `describe` without looking into other values (no recursion).
    fn describe_shallow(&self, id: Id) -> String {
        match self.get(id) {
            Value::Global { module, name } => format!("{module}.{name}"),
            Value::Opaque { callable: Some(c), op } => match self.get(*c) {
                Value::Global { module, name } => {
                    format!("an object built by {op} of {module}.{name} (never executed)")
                }
                _ => format!("an object built by {op} (never executed)"),
            },
            Value::Tensor(_) | Value::BadTensor { .. } => "a tensor".into(),
            _ => "a value".into(),
        }
    }

    pub(crate) fn as_str(&self, id: Id) -> Option<&'a str> {
        match self.get(id) {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
}

mod op {
    pub const MARK: u8 = b'(';
    pub const STOP: u8 = b'.';
    pub const POP: u8 = b'0';
    pub const POP_MARK: u8 = b'1';
    pub const DUP: u8 = b'2';
    pub const BININT: u8 = b'J';
    pub const BININT1: u8 = b'K';
    pub const BININT2: u8 = b'M';
    pub const NONE: u8 = b'N';
    pub const BINPERSID: u8 = b'Q';
    pub const REDUCE: u8 = b'R';
    pub const BINSTRING: u8 = b'T';
    pub const SHORT_BINSTRING: u8 = b'U';
    pub const BINUNICODE: u8 = b'X';
    pub const APPEND: u8 = b'a';
    pub const BUILD: u8 = b'b';
    pub const GLOBAL: u8 = b'c';
    pub const DICT: u8 = b'd';
    pub const EMPTY_DICT: u8 = b'}';
    pub const APPENDS: u8 = b'e';
    pub const BINGET: u8 = b'h';
    pub const LONG_BINGET: u8 = b'j';
    pub const LIST: u8 = b'l';
    pub const EMPTY_LIST: u8 = b']';
    pub const BINPUT: u8 = b'q';
    pub const LONG_BINPUT: u8 = b'r';
    pub const SETITEM: u8 = b's';
    pub const TUPLE: u8 = b't';
    pub const EMPTY_TUPLE: u8 = b')';
    pub const SETITEMS: u8 = b'u';
    pub const BINFLOAT: u8 = b'G';
    pub const PROTO: u8 = 0x80;
    pub const NEWOBJ: u8 = 0x81;
    pub const TUPLE1: u8 = 0x85;
    pub const TUPLE2: u8 = 0x86;
    pub const TUPLE3: u8 = 0x87;
    pub const NEWTRUE: u8 = 0x88;
    pub const NEWFALSE: u8 = 0x89;
    pub const LONG1: u8 = 0x8a;
    pub const LONG4: u8 = 0x8b;
    pub const BINBYTES: u8 = b'B';
    pub const SHORT_BINBYTES: u8 = b'C';
    pub const SHORT_BINUNICODE: u8 = 0x8c;
    pub const BINUNICODE8: u8 = 0x8d;
    pub const BINBYTES8: u8 = 0x8e;
    pub const EMPTY_SET: u8 = 0x8f;
    pub const ADDITEMS: u8 = 0x90;
    pub const FROZENSET: u8 = 0x91;
    pub const NEWOBJ_EX: u8 = 0x92;
    pub const STACK_GLOBAL: u8 = 0x93;
    pub const MEMOIZE: u8 = 0x94;
    pub const FRAME: u8 = 0x95;
    pub const BYTEARRAY8: u8 = 0x96;
}

struct Unpickler<'a, 'l> {
    cur: Cursor<'a>,
    limits: &'l PthLimits,
    values: Vec<Value<'a>>,
    stack: Vec<Id>,
    /// Stack heights at each open MARK.
    marks: Vec<usize>,
    memo: HashMap<u32, Id>,
    /// Value units (values plus container slots) still allowed.
    budget: usize,
    /// Offset of the opcode being executed, for errors.
    at: u64,
}

/// Unpickles `data` (the bytes of `data.pkl`).
pub(crate) fn unpickle<'a>(data: &'a [u8], limits: &PthLimits) -> Result<Pickle<'a>, PthError> {
    let mut u = Unpickler {
        cur: Cursor::new(data, 0),
        limits,
        values: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        budget: limits.max_values,
        at: 0,
    };
    let root = u.run()?;
    Ok(Pickle { values: u.values, root })
}

/// The result of interpreting a REDUCE.
enum Reduced<'a> {
    New(Value<'a>),
    /// An existing value (a parameter is its data tensor).
    Same(Id),
}

/// Value units a value costs beyond the one every value costs: boxed
/// storages and tensors are larger than other values.
fn extra_cost(v: &Value<'_>) -> usize {
    match v {
        Value::Storage(_) => 3,
        Value::Tensor(t) => t.shape.len().saturating_add(t.stride.len()).saturating_add(3),
        _ => 0,
    }
}

fn int_of(v: &Value<'_>) -> Option<i64> {
    match v {
        Value::Int(i) => Some(*i),
        Value::Bool(b) => Some(i64::from(*b)),
        _ => None,
    }
}

/// Decodes a little-endian two's-complement integer of any length, as
/// LONG1/LONG4 carry it; `None` when it does not fit `i64`.
fn decode_long(bytes: &[u8]) -> Option<i64> {
    let negative = bytes.last().is_some_and(|&b| b & 0x80 != 0);
    let pad = if negative { 0xFF } else { 0x00 };
    let mut buf = [pad; 8];
    if bytes.len() > 8 {
        // Longer encodings only fit when the excess bytes are sign padding
        // and the sign bit of byte 7 agrees.
        let (low, high) = bytes.split_at(8);
        if high.iter().any(|&b| b != pad) {
            return None;
        }
        buf.copy_from_slice(low);
        let v = i64::from_le_bytes(buf);
        return ((v < 0) == negative).then_some(v);
    }
    for (dst, src) in buf.iter_mut().zip(bytes) {
        *dst = *src;
    }
    Some(i64::from_le_bytes(buf))
}

impl<'a> Unpickler<'a, '_> {
    fn err(&self, reason: &'static str) -> PthError {
        PthError::Pickle { offset: self.at, reason }
    }

    fn spend(&mut self, units: usize) -> Result<(), PthError> {
        self.budget = self
            .budget
            .checked_sub(units)
            .ok_or(PthError::LimitExceeded { what: "max_values", limit: self.limits.max_values as u64 })?;
        Ok(())
    }

    /// Adds a value to the arena without pushing it.
    fn alloc(&mut self, v: Value<'a>) -> Result<Id, PthError> {
        self.spend(1)?;
        let id = Id::try_from(self.values.len())
            .map_err(|_| PthError::LimitExceeded { what: "max_values", limit: self.limits.max_values as u64 })?;
        self.values.push(v);
        Ok(id)
    }

    fn push_id(&mut self, id: Id) -> Result<(), PthError> {
        if self.stack.len() >= self.limits.max_stack_depth {
            return Err(PthError::LimitExceeded { what: "max_stack_depth", limit: self.limits.max_stack_depth as u64 });
        }
        self.stack.push(id);
        Ok(())
    }

    fn push(&mut self, v: Value<'a>) -> Result<(), PthError> {
        let id = self.alloc(v)?;
        self.push_id(id)
    }

    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }

    /// Pops one value; never reaches below the innermost MARK.
    fn pop(&mut self) -> Result<Id, PthError> {
        if self.stack.len() <= self.floor() {
            return Err(self.err("stack underflow"));
        }
        self.stack.pop().ok_or_else(|| self.err("stack underflow"))
    }

    fn top(&self) -> Result<Id, PthError> {
        if self.stack.len() <= self.floor() {
            return Err(self.err("stack underflow"));
        }
        self.stack.last().copied().ok_or_else(|| self.err("stack underflow"))
    }

    /// Pops everything above the innermost MARK, and the MARK.
    fn pop_mark(&mut self) -> Result<Vec<Id>, PthError> {
        let m = self.marks.pop().ok_or_else(|| self.err("no MARK on the stack"))?;
        if m > self.stack.len() {
            return Err(self.err("MARK above the stack"));
        }
        Ok(self.stack.split_off(m))
    }

    fn value_mut(&mut self, id: Id) -> Option<&mut Value<'a>> {
        self.values.get_mut(id as usize)
    }

    fn value(&self, id: Id) -> &Value<'a> {
        self.values.get(id as usize).unwrap_or(&NONE_VALUE)
    }

    fn text(&self, bytes: &'a [u8]) -> Value<'a> {
        match core::str::from_utf8(bytes) {
            Ok(s) => Value::Str(s),
            Err(_) => Value::Bytes,
        }
    }

    fn memo_put(&mut self, index: u32) -> Result<(), PthError> {
        let id = self.top()?;
        if !self.memo.contains_key(&index) && self.memo.len() >= self.limits.max_memo {
            return Err(PthError::LimitExceeded { what: "max_memo", limit: self.limits.max_memo as u64 });
        }
        self.memo.insert(index, id);
        Ok(())
    }

    fn memo_get(&mut self, index: u32) -> Result<(), PthError> {
        let id = *self.memo.get(&index).ok_or_else(|| self.err("memo index not defined"))?;
        self.push_id(id)
    }

    fn sized(&mut self, n: u64, what: &'static str) -> Result<&'a [u8], PthError> {
        self.cur.take(n, what)
    }

    fn run(&mut self) -> Result<Id, PthError> {
        loop {
            self.at = self.cur.pos() as u64;
            let code = self.cur.u8("pickle opcode (no STOP)")?;
            match code {
                op::PROTO => {
                    let v = self.cur.u8("PROTO")?;
                    if v > 5 {
                        return Err(self.err("unsupported pickle protocol"));
                    }
                }
                op::FRAME => {
                    // A buffering hint; its length must still fit the data.
                    let n = self.cur.u64("FRAME")?;
                    if n > self.cur.remaining() as u64 {
                        return Err(PthError::Truncated {
                            what: "FRAME",
                            offset: self.at,
                            needed: n,
                            available: self.cur.remaining() as u64,
                        });
                    }
                }
                op::STOP => return self.pop(),
                op::MARK => {
                    if self.marks.len() >= self.limits.max_mark_depth {
                        return Err(PthError::LimitExceeded {
                            what: "max_mark_depth",
                            limit: self.limits.max_mark_depth as u64,
                        });
                    }
                    self.marks.push(self.stack.len());
                }
                op::POP => {
                    if self.stack.len() > self.floor() {
                        self.pop()?;
                    } else {
                        self.pop_mark()?;
                    }
                }
                op::POP_MARK => {
                    self.pop_mark()?;
                }
                op::DUP => {
                    let id = self.top()?;
                    self.push_id(id)?;
                }
                op::NONE => self.push(Value::None)?,
                op::NEWTRUE => self.push(Value::Bool(true))?,
                op::NEWFALSE => self.push(Value::Bool(false))?,
                op::BININT => {
                    let v = i32::from_le_bytes(self.cur.array("BININT")?);
                    self.push(Value::Int(i64::from(v)))?;
                }
                op::BININT1 => {
                    let v = self.cur.u8("BININT1")?;
                    self.push(Value::Int(i64::from(v)))?;
                }
                op::BININT2 => {
                    let v = self.cur.u16("BININT2")?;
                    self.push(Value::Int(i64::from(v)))?;
                }
                op::LONG1 | op::LONG4 => {
                    let n = if code == op::LONG1 {
                        u64::from(self.cur.u8("LONG1")?)
                    } else {
                        let n = i32::from_le_bytes(self.cur.array("LONG4")?);
                        u64::try_from(n).map_err(|_| self.err("negative LONG4 length"))?
                    };
                    let bytes = self.sized(n, "LONG")?;
                    self.push(decode_long(bytes).map_or(Value::BigInt, Value::Int))?;
                }
                op::BINFLOAT => {
                    let _: [u8; 8] = self.cur.array("BINFLOAT")?;
                    self.push(Value::Float)?;
                }
                op::SHORT_BINUNICODE | op::BINUNICODE | op::BINUNICODE8 => {
                    let n = self.len_prefix(code, op::SHORT_BINUNICODE, op::BINUNICODE, "str")?;
                    let bytes = self.sized(n, "str")?;
                    let v = self.text(bytes);
                    self.push(v)?;
                }
                op::SHORT_BINSTRING | op::BINSTRING => {
                    let n = self.len_prefix(code, op::SHORT_BINSTRING, op::BINSTRING, "str")?;
                    let bytes = self.sized(n, "str")?;
                    let v = self.text(bytes);
                    self.push(v)?;
                }
                op::SHORT_BINBYTES | op::BINBYTES | op::BINBYTES8 | op::BYTEARRAY8 => {
                    let n = match code {
                        op::SHORT_BINBYTES => u64::from(self.cur.u8("bytes")?),
                        op::BINBYTES => u64::from(self.cur.u32("bytes")?),
                        _ => self.cur.u64("bytes")?,
                    };
                    self.sized(n, "bytes")?;
                    self.push(Value::Bytes)?;
                }
                op::EMPTY_TUPLE => self.push(Value::Tuple(Vec::new()))?,
                op::EMPTY_LIST => self.push(Value::List(Vec::new()))?,
                op::EMPTY_DICT => self.push(Value::Dict(Vec::new()))?,
                op::EMPTY_SET => self.push(Value::Set(Vec::new()))?,
                op::TUPLE1 | op::TUPLE2 | op::TUPLE3 => {
                    let n = usize::from(code.wrapping_sub(op::TUPLE1)).saturating_add(1);
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.spend(n)?;
                    self.push(Value::Tuple(items))?;
                }
                op::TUPLE | op::LIST | op::FROZENSET => {
                    let items = self.pop_mark()?;
                    self.spend(items.len())?;
                    let v = match code {
                        op::TUPLE => Value::Tuple(items),
                        op::LIST => Value::List(items),
                        _ => Value::Set(items),
                    };
                    self.push(v)?;
                }
                op::DICT => {
                    let items = self.pop_mark()?;
                    let pairs = self.pairs(items)?;
                    self.push(Value::Dict(pairs))?;
                }
                op::APPEND => {
                    let item = self.pop()?;
                    self.extend_list(vec![item])?;
                }
                op::APPENDS => {
                    let items = self.pop_mark()?;
                    self.extend_list(items)?;
                }
                op::ADDITEMS => {
                    let items = self.pop_mark()?;
                    self.spend(items.len())?;
                    let target = self.top()?;
                    match self.value_mut(target) {
                        Some(Value::Set(s)) => s.extend(items),
                        _ => return Err(self.err("ADDITEMS to a non-set")),
                    }
                }
                op::SETITEM => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.extend_dict(vec![k, v])?;
                }
                op::SETITEMS => {
                    let items = self.pop_mark()?;
                    self.extend_dict(items)?;
                }
                op::BINPUT => {
                    let i = self.cur.u8("BINPUT")?;
                    self.memo_put(u32::from(i))?;
                }
                op::LONG_BINPUT => {
                    let i = self.cur.u32("LONG_BINPUT")?;
                    self.memo_put(i)?;
                }
                op::MEMOIZE => {
                    let i = u32::try_from(self.memo.len()).map_err(|_| self.err("memo full"))?;
                    self.memo_put(i)?;
                }
                op::BINGET => {
                    let i = self.cur.u8("BINGET")?;
                    self.memo_get(u32::from(i))?;
                }
                op::LONG_BINGET => {
                    let i = self.cur.u32("LONG_BINGET")?;
                    self.memo_get(i)?;
                }
                op::GLOBAL => {
                    let module = self.cur.line("GLOBAL module")?;
                    let name = self.cur.line("GLOBAL name")?;
                    let (Ok(module), Ok(name)) = (core::str::from_utf8(module), core::str::from_utf8(name)) else {
                        return Err(self.err("GLOBAL name is not UTF-8"));
                    };
                    self.push(Value::Global { module, name })?;
                }
                op::STACK_GLOBAL => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(module), Value::Str(name)) = (self.value(module), self.value(name)) else {
                        return Err(self.err("STACK_GLOBAL operands are not strings"));
                    };
                    let v = Value::Global { module, name };
                    self.push(v)?;
                }
                op::BINPERSID => {
                    let pid = self.pop()?;
                    let v = self.persistent(pid);
                    self.spend(extra_cost(&v))?;
                    self.push(v)?;
                }
                op::REDUCE => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    match self.reduce(func, args) {
                        Reduced::Same(id) => self.push_id(id)?,
                        Reduced::New(v) => {
                            self.spend(extra_cost(&v))?;
                            self.push(v)?;
                        }
                    }
                }
                op::NEWOBJ => {
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    self.push(Value::Opaque { op: "NEWOBJ", callable: Some(cls) })?;
                }
                op::NEWOBJ_EX => {
                    let _kwargs = self.pop()?;
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    self.push(Value::Opaque { op: "NEWOBJ_EX", callable: Some(cls) })?;
                }
                op::BUILD => {
                    // `obj.__setstate__(state)` is never called: the state
                    // (e.g. an OrderedDict's `_metadata`, an object's
                    // `__dict__`) is dropped and the object stays as it is.
                    let _state = self.pop()?;
                    self.top()?;
                }
                _ => return Err(PthError::PickleOpcode { op: code, offset: self.at }),
            }
        }
    }

    /// Reads the 1-, 4- or 8-byte length prefix of a string opcode.
    fn len_prefix(&mut self, code: u8, short: u8, four: u8, what: &'static str) -> Result<u64, PthError> {
        Ok(if code == short {
            u64::from(self.cur.u8(what)?)
        } else if code == four {
            u64::from(self.cur.u32(what)?)
        } else {
            self.cur.u64(what)?
        })
    }

    fn pairs(&mut self, items: Vec<Id>) -> Result<Vec<(Id, Id)>, PthError> {
        if !items.chunks_exact(2).remainder().is_empty() {
            return Err(self.err("odd number of items for a dict"));
        }
        self.spend(items.len())?;
        Ok(items.chunks_exact(2).filter_map(|kv| Some((*kv.first()?, *kv.get(1)?))).collect())
    }

    fn extend_list(&mut self, items: Vec<Id>) -> Result<(), PthError> {
        self.spend(items.len())?;
        let target = self.top()?;
        let err = self.err("APPEND to a non-list");
        match self.value_mut(target) {
            Some(Value::List(l)) => l.extend(items),
            // Python would call `obj.append`/`obj.extend`; we call nothing.
            Some(Value::Opaque { .. }) => {}
            _ => return Err(err),
        }
        Ok(())
    }

    fn extend_dict(&mut self, items: Vec<Id>) -> Result<(), PthError> {
        let pairs = self.pairs(items)?;
        let target = self.top()?;
        let err = self.err("SETITEM on a non-dict");
        match self.value_mut(target) {
            // Duplicate keys are kept; readers of a dict reject them.
            Some(Value::Dict(d)) => d.extend(pairs),
            // Python would call `obj.__setitem__`; we call nothing.
            Some(Value::Opaque { .. }) => {}
            _ => return Err(err),
        }
        Ok(())
    }

    fn tuple(&self, id: Id) -> Option<&[Id]> {
        match self.value(id) {
            Value::Tuple(t) => Some(t),
            _ => None,
        }
    }

    /// Interprets torch's `('storage', storage_type, key, location, numel)`.
    fn persistent(&self, pid: Id) -> Value<'a> {
        let opaque = Value::Opaque { op: "a persistent id", callable: None };
        let Some(&[tag, class, key, _location, numel]) = self.tuple(pid) else {
            return opaque;
        };
        let (Value::Str("storage"), Value::Global { module, name }, Value::Str(key), Some(numel)) =
            (self.value(tag), self.value(class), self.value(key), int_of(self.value(numel)))
        else {
            return opaque;
        };
        let Ok(numel) = u64::try_from(numel) else {
            return opaque;
        };
        Value::Storage(Box::new(StorageRef {
            dtype: DType::from_storage_class(module, name),
            class_module: module,
            class_name: name,
            key,
            numel,
        }))
    }

    /// `REDUCE`: structural interpretation of whitelisted callables only.
    /// Nothing copied here grows with a string from the file: a hostile
    /// pickle can repeat a REDUCE cheaply through the memo.
    fn reduce(&self, func: Id, args: Id) -> Reduced<'a> {
        let opaque = Reduced::New(Value::Opaque { op: "REDUCE", callable: Some(func) });
        let bad = |reason: &'static str, culprit: Option<Id>| Reduced::New(Value::BadTensor { reason, culprit });
        let Value::Global { module, name } = self.value(func) else {
            return opaque;
        };
        let Some(args) = self.tuple(args) else {
            return opaque;
        };
        match (*module, *name) {
            ("collections", "OrderedDict") if args.is_empty() => Reduced::New(Value::Dict(Vec::new())),
            ("torch._utils", "_rebuild_parameter" | "_rebuild_parameter_with_state") => {
                let arity_ok = if *name == "_rebuild_parameter" { args.len() == 3 } else { args.len() == 4 };
                match (args.first(), arity_ok) {
                    // The parameter *is* its data tensor (or its error).
                    (Some(&t), true) if matches!(self.value(t), Value::Tensor(_) | Value::BadTensor { .. }) => {
                        Reduced::Same(t)
                    }
                    (Some(_), true) => bad("parameter data is not a tensor", None),
                    _ => bad("parameter rebuilt with the wrong number of arguments", Some(func)),
                }
            }
            ("torch._tensor", "_rebuild_from_type_v2") => {
                // (func, new_type, args, state): only plain tensors and
                // parameters, rebuilt by a whitelisted function (one level).
                let &[inner, new_type, inner_args, _state] = args else {
                    return bad("_rebuild_from_type_v2 with the wrong number of arguments", None);
                };
                match self.value(new_type) {
                    Value::Global { module: "torch", name: "Tensor" }
                    | Value::Global { module: "torch.nn.parameter", name: "Parameter" } => {}
                    Value::Global { .. } => return bad("a tensor subclass is not rebuilt", Some(new_type)),
                    _ => return bad("tensor subclass is not a class reference", None),
                }
                let (Value::Global { module: "torch._utils", name: inner_name }, Some(a)) =
                    (self.value(inner), self.tuple(inner_args))
                else {
                    return bad("_rebuild_from_type_v2 of an unsupported rebuild function", Some(inner));
                };
                match self.rebuild_tensor(inner_name, a) {
                    Some(v) => Reduced::New(v),
                    None => bad("_rebuild_from_type_v2 of an unsupported rebuild function", Some(inner)),
                }
            }
            ("torch._utils", n) => self.rebuild_tensor(n, args).map_or(opaque, Reduced::New),
            _ => opaque,
        }
    }

    /// `_rebuild_tensor_v2(storage, offset, size, stride, requires_grad,
    /// backward_hooks[, metadata])` and the older `_rebuild_tensor(storage,
    /// offset, size, stride)`; `None` for other names.
    fn rebuild_tensor(&self, name: &str, args: &[Id]) -> Option<Value<'a>> {
        let arity_ok = match name {
            "_rebuild_tensor_v2" => args.len() == 6 || args.len() == 7,
            "_rebuild_tensor" => args.len() == 4,
            _ => return None,
        };
        let bad = |reason: &'static str| Some(Value::BadTensor { reason, culprit: None });
        let (true, Some(&[storage, offset, size, stride])) = (arity_ok, args.get(0..4)) else {
            return bad("rebuild function called with the wrong number of arguments");
        };
        if !matches!(self.value(storage), Value::Storage(_)) {
            return Some(Value::BadTensor { reason: "first argument is not a storage", culprit: Some(storage) });
        }
        let Some(offset) = int_of(self.value(offset)).and_then(|o| u64::try_from(o).ok()) else {
            return bad("storage offset is not a non-negative int");
        };
        let dims = |id: Id| -> Option<Vec<u64>> {
            let t = self.tuple(id)?;
            if t.len() > self.limits.max_tensor_rank {
                return None;
            }
            t.iter().map(|&d| int_of(self.value(d)).and_then(|v| u64::try_from(v).ok())).collect()
        };
        let Some(shape) = dims(size) else {
            return bad("size is not a tuple of non-negative ints within max_tensor_rank");
        };
        let Some(stride) = dims(stride) else {
            return bad("stride is not a tuple of non-negative ints within max_tensor_rank");
        };
        if shape.len() != stride.len() {
            return bad("size and stride have different lengths");
        }
        Some(Value::Tensor(Box::new(TensorRef { storage, offset, shape, stride })))
    }
}
