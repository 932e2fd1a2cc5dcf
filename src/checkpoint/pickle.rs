//! The subset of Python's pickle that `torch.save` writes for a state dict, and nothing more.
//!
//! This is not a Python VM: it builds plain values, knows a fixed allow-list of globals
//! (OrderedDict, torch's tensor rebuild functions and storage types) and rejects every other
//! global and every opcode outside the list below, so loading a checkpoint can never run code.

use std::collections::HashMap;

#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    /// An allowed global, e.g. ("torch", "FloatStorage").
    Global(String, String),
    /// A persistent storage reference: ('storage', type, key, location, numel).
    Storage {
        dtype: StorageType,
        key: String,
        numel: u64,
    },
    Tensor(TensorRef),
}

/// Element type of a torch storage class.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StorageType {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl StorageType {
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => Self::F32,
            "DoubleStorage" => Self::F64,
            "HalfStorage" => Self::F16,
            "BFloat16Storage" => Self::BF16,
            "LongStorage" => Self::I64,
            "IntStorage" => Self::I32,
            "ShortStorage" => Self::I16,
            "CharStorage" => Self::I8,
            "ByteStorage" => Self::U8,
            "BoolStorage" => Self::Bool,
            _ => return None,
        })
    }
    pub fn size(self) -> usize {
        match self {
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 | Self::I16 => 2,
            Self::I8 | Self::U8 | Self::Bool => 1,
        }
    }
}

/// A tensor as `_rebuild_tensor_v2` describes it: a view into a storage.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorRef {
    pub dtype: StorageType,
    pub key: String,
    pub storage_numel: u64,
    pub offset: u64,
    pub shape: Vec<u64>,
    pub stride: Vec<u64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PickleError(pub String);

impl std::fmt::Display for PickleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

fn err<T>(msg: impl Into<String>) -> Result<T, PickleError> {
    Err(PickleError(msg.into()))
}

const ALLOWED_GLOBALS: &[(&str, &str)] = &[
    ("collections", "OrderedDict"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_parameter"),
];

fn allowed(module: &str, name: &str) -> bool {
    ALLOWED_GLOBALS.contains(&(module, name))
        || (module == "torch" && StorageType::from_name(name).is_some())
}

/// Guard against hostile inputs that would grow memory without bound.
const MAX_ITEMS: usize = 1 << 22;

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        if self.data.len() - self.pos < n {
            return err(format!(
                "pickle truncated at byte {} (needs {n} more)",
                self.pos
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, PickleError> {
        Ok(u16::from_le_bytes(
            self.take(2)?.try_into().unwrap_or([0; 2]),
        ))
    }
    fn u32(&mut self) -> Result<u32, PickleError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().unwrap_or([0; 4]),
        ))
    }
    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| PickleError("pickle truncated inside a GLOBAL name".into()))?;
        self.pos += n + 1;
        std::str::from_utf8(&rest[..n]).map_err(|_| PickleError("GLOBAL name is not UTF-8".into()))
    }
    fn utf8(&mut self, n: usize) -> Result<String, PickleError> {
        String::from_utf8(self.take(n)?.to_vec())
            .map_err(|_| PickleError("string is not UTF-8".into()))
    }
}

enum Slot {
    V(Value),
    Mark,
}

fn as_int(v: &Value, what: &str) -> Result<i64, PickleError> {
    match v {
        Value::Int(i) => Ok(*i),
        Value::Bool(b) => Ok(*b as i64),
        _ => err(format!("{what}: expected an integer, got {v:?}")),
    }
}

fn as_dims(v: &Value, what: &str) -> Result<Vec<u64>, PickleError> {
    match v {
        Value::Tuple(items) | Value::List(items) => items
            .iter()
            .map(|x| {
                as_int(x, what).and_then(|i| {
                    u64::try_from(i).map_err(|_| PickleError(format!("{what}: negative value {i}")))
                })
            })
            .collect(),
        _ => err(format!("{what}: expected a tuple, got {v:?}")),
    }
}

fn rebuild_tensor(args: Vec<Value>) -> Result<Value, PickleError> {
    if args.len() < 4 {
        return err("_rebuild_tensor_v2 needs (storage, offset, size, stride, ...)");
    }
    let (dtype, key, numel) = match &args[0] {
        Value::Storage { dtype, key, numel } => (*dtype, key.clone(), *numel),
        v => {
            return err(format!(
                "_rebuild_tensor_v2: first argument is not a storage: {v:?}"
            ))
        }
    };
    let offset = u64::try_from(as_int(&args[1], "storage offset")?)
        .map_err(|_| PickleError("negative storage offset".into()))?;
    let shape = as_dims(&args[2], "tensor size")?;
    let stride = as_dims(&args[3], "tensor stride")?;
    if shape.len() != stride.len() {
        return err(format!(
            "tensor size {shape:?} and stride {stride:?} differ in rank"
        ));
    }
    Ok(Value::Tensor(TensorRef {
        dtype,
        key,
        storage_numel: numel,
        offset,
        shape,
        stride,
    }))
}

fn call(func: Value, args: Value) -> Result<Value, PickleError> {
    let args = match args {
        Value::Tuple(a) => a,
        v => return err(format!("REDUCE arguments are not a tuple: {v:?}")),
    };
    match func {
        Value::Global(m, n) if m == "collections" && n == "OrderedDict" => {
            if args.is_empty() {
                Ok(Value::Dict(Vec::new()))
            } else {
                err("OrderedDict with arguments is not supported")
            }
        }
        Value::Global(m, n) if m == "torch._utils" && n == "_rebuild_tensor_v2" => {
            rebuild_tensor(args)
        }
        Value::Global(m, n) if m == "torch._utils" && n == "_rebuild_parameter" => {
            match args.into_iter().next() {
                Some(t @ Value::Tensor(_)) => Ok(t),
                _ => err("_rebuild_parameter without a tensor"),
            }
        }
        f => err(format!("calling {f:?} is not allowed")),
    }
}

fn persistent(pid: Value) -> Result<Value, PickleError> {
    let items = match pid {
        Value::Tuple(items) => items,
        v => return err(format!("persistent id is not a tuple: {v:?}")),
    };
    match items.as_slice() {
        [Value::Str(tag), Value::Global(m, n), Value::Str(key), _location, numel]
            if tag == "storage" && m == "torch" =>
        {
            let dtype = StorageType::from_name(n)
                .ok_or_else(|| PickleError(format!("unknown storage type torch.{n}")))?;
            let numel = u64::try_from(as_int(numel, "storage size")?)
                .map_err(|_| PickleError("negative storage size".into()))?;
            Ok(Value::Storage {
                dtype,
                key: key.clone(),
                numel,
            })
        }
        _ => err(format!("unsupported persistent id {items:?}")),
    }
}

/// Parses a pickle into a value, with the restrictions described at the top of this file.
pub fn parse(data: &[u8]) -> Result<Value, PickleError> {
    let mut r = Reader { data, pos: 0 };
    let mut stack: Vec<Slot> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();
    let pop = |stack: &mut Vec<Slot>| -> Result<Value, PickleError> {
        match stack.pop() {
            Some(Slot::V(v)) => Ok(v),
            Some(Slot::Mark) => err("unexpected MARK on the stack"),
            None => err("pickle stack underflow"),
        }
    };
    let pop_mark = |stack: &mut Vec<Slot>| -> Result<Vec<Value>, PickleError> {
        let mut items = Vec::new();
        loop {
            match stack.pop() {
                Some(Slot::V(v)) => items.push(v),
                Some(Slot::Mark) => break,
                None => return err("MARK not found"),
            }
        }
        items.reverse();
        Ok(items)
    };
    loop {
        if stack.len() > MAX_ITEMS || memo.len() > MAX_ITEMS {
            return err("pickle too large");
        }
        let at = r.pos;
        let op = r.u8()?;
        match op {
            0x80 => {
                let proto = r.u8()?;
                if proto > 5 {
                    return err(format!("unsupported pickle protocol {proto}"));
                }
            }
            0x95 => {
                r.take(8)?; // FRAME: length hint only
            }
            b'.' => return pop(&mut stack), // STOP
            b'(' => stack.push(Slot::Mark),
            b'}' => stack.push(Slot::V(Value::Dict(Vec::new()))),
            b']' => stack.push(Slot::V(Value::List(Vec::new()))),
            b')' => stack.push(Slot::V(Value::Tuple(Vec::new()))),
            b'N' => stack.push(Slot::V(Value::None)),
            0x88 => stack.push(Slot::V(Value::Bool(true))),
            0x89 => stack.push(Slot::V(Value::Bool(false))),
            b'K' => {
                let v = r.u8()?;
                stack.push(Slot::V(Value::Int(v as i64)))
            }
            b'M' => {
                let v = r.u16()?;
                stack.push(Slot::V(Value::Int(v as i64)))
            }
            b'J' => {
                let v = r.u32()? as i32;
                stack.push(Slot::V(Value::Int(v as i64)))
            }
            0x8a => {
                // LONG1: little-endian two's complement of n ≤ 8 bytes
                let n = r.u8()? as usize;
                if n > 8 {
                    return err("LONG1 wider than 64 bits");
                }
                let b = r.take(n)?;
                let mut v: i64 = 0;
                for (i, &byte) in b.iter().enumerate() {
                    v |= (byte as i64) << (8 * i);
                }
                if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Slot::V(Value::Int(v)))
            }
            b'G' => {
                let b: [u8; 8] = r.take(8)?.try_into().unwrap_or([0; 8]);
                stack.push(Slot::V(Value::Float(f64::from_be_bytes(b))))
            }
            b'X' => {
                let n = r.u32()? as usize;
                stack.push(Slot::V(Value::Str(r.utf8(n)?)))
            }
            0x8c => {
                let n = r.u8()? as usize;
                stack.push(Slot::V(Value::Str(r.utf8(n)?)))
            }
            b'C' => {
                let n = r.u8()? as usize;
                stack.push(Slot::V(Value::Bytes(r.take(n)?.to_vec())))
            }
            b'B' => {
                let n = r.u32()? as usize;
                stack.push(Slot::V(Value::Bytes(r.take(n)?.to_vec())))
            }
            b'c' => {
                let module = r.line()?.to_string();
                let name = r.line()?.to_string();
                if !allowed(&module, &name) {
                    return err(format!(
                        "global {module}.{name} is not allowed in a checkpoint (byte {at})"
                    ));
                }
                stack.push(Slot::V(Value::Global(module, name)))
            }
            0x93 => {
                // STACK_GLOBAL
                let name = pop(&mut stack)?;
                let module = pop(&mut stack)?;
                match (module, name) {
                    (Value::Str(m), Value::Str(n)) if allowed(&m, &n) => {
                        stack.push(Slot::V(Value::Global(m, n)))
                    }
                    (m, n) => {
                        return err(format!(
                            "global {m:?}.{n:?} is not allowed in a checkpoint (byte {at})"
                        ))
                    }
                }
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Slot::V(Value::Tuple(items)))
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(pop(&mut stack)?);
                }
                items.reverse();
                stack.push(Slot::V(Value::Tuple(items)))
            }
            b'q' => {
                let i = r.u8()? as u32;
                let v = match stack.last() {
                    Some(Slot::V(v)) => v.clone(),
                    _ => return err("BINPUT with nothing to store"),
                };
                memo.insert(i, v);
            }
            b'r' => {
                let i = r.u32()?;
                let v = match stack.last() {
                    Some(Slot::V(v)) => v.clone(),
                    _ => return err("LONG_BINPUT with nothing to store"),
                };
                memo.insert(i, v);
            }
            0x94 => {
                let v = match stack.last() {
                    Some(Slot::V(v)) => v.clone(),
                    _ => return err("MEMOIZE with nothing to store"),
                };
                let i = memo.len() as u32;
                memo.insert(i, v);
            }
            b'h' | b'j' => {
                let i = if op == b'h' { r.u8()? as u32 } else { r.u32()? };
                let v = memo
                    .get(&i)
                    .cloned()
                    .ok_or_else(|| PickleError(format!("memo entry {i} missing (byte {at})")))?;
                stack.push(Slot::V(v))
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                stack.push(Slot::V(persistent(pid)?))
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let func = pop(&mut stack)?;
                stack.push(Slot::V(call(func, args)?))
            }
            b'b' => {
                // BUILD: only the empty state torch writes for plain tensors is accepted.
                let state = pop(&mut stack)?;
                match state {
                    Value::None => {}
                    Value::Dict(d) if d.is_empty() => {}
                    Value::Tuple(t)
                        if t.iter().all(|v| {
                            matches!(v, Value::None) || matches!(v, Value::Dict(d) if d.is_empty())
                        }) => {}
                    s => return err(format!("BUILD with state {s:?} is not supported")),
                }
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let v = pop(&mut stack)?;
                    let k = pop(&mut stack)?;
                    vec![k, v]
                } else {
                    pop_mark(&mut stack)?
                };
                if items.len() % 2 != 0 {
                    return err("SETITEMS with an odd number of items");
                }
                match stack.last_mut() {
                    Some(Slot::V(Value::Dict(d))) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            d.push((k, v));
                        }
                    }
                    _ => return err("SETITEMS on something that is not a dict"),
                }
            }
            b'a' | b'e' => {
                let items = if op == b'a' {
                    vec![pop(&mut stack)?]
                } else {
                    pop_mark(&mut stack)?
                };
                match stack.last_mut() {
                    Some(Slot::V(Value::List(l))) => l.extend(items),
                    _ => return err("APPEND on something that is not a list"),
                }
            }
            _ => {
                return err(format!(
                    "pickle opcode 0x{op:02x} at byte {at} is not supported in a checkpoint"
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_disallowed_globals_and_opcodes() {
        let os_system = b"\x80\x02cos\nsystem\nq\x00X\x02\x00\x00\x00lsq\x01\x85q\x02Rq\x03.";
        let e = parse(os_system).unwrap_err();
        assert!(e.0.contains("os.system"), "{e}");
        let e = parse(b"\x80\x02ctorch\nload\n.").unwrap_err();
        assert!(e.0.contains("not allowed"), "{e}");
        // INST (b'i') is outside the subset.
        let e = parse(b"\x80\x02icollections\nOrderedDict\n.").unwrap_err();
        assert!(e.0.contains("0x69"), "{e}");
        assert!(parse(b"\x80\x02}q\x00(X\x01\x00\x00\x00aK\x01u")
            .unwrap_err()
            .0
            .contains("truncated"));
    }

    #[test]
    fn parses_dicts_ints_and_longs() {
        let v =
            parse(b"\x80\x02}q\x00(X\x01\x00\x00\x00aK\x07X\x01\x00\x00\x00b\x8a\x02\x00\xffu.")
                .unwrap();
        assert_eq!(
            v,
            Value::Dict(vec![
                (Value::Str("a".into()), Value::Int(7)),
                (Value::Str("b".into()), Value::Int(-256))
            ])
        );
    }
}
