//! PyTorch `.pth` checkpoints (the zip format torch.save writes since 1.6) read without
//! executing anything. The pickle is interpreted by a small stack machine that knows only
//! the opcodes a tensor state dict uses, and only these globals:
//! `collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`,
//! `torch._utils._rebuild_parameter` and the typed storage classes. Any other global is
//! refused by name, so a malicious checkpoint cannot run code.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;

use super::{DType, Tensor, TensorMap};
use crate::error::{Error, Result};

#[derive(Clone, Debug)]
enum Value {
    None,
    #[allow(dead_code)]
    Bool(bool),
    Int(i64),
    #[allow(dead_code)]
    Float(f64),
    Str(String),
    #[allow(dead_code)]
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(Global),
    Storage {
        dtype: DType,
        key: String,
    },
    Tensor(TensorRef),
    Mark,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    StorageType(DType),
}

#[derive(Clone, Debug)]
struct TensorRef {
    dtype: DType,
    key: String,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

fn allowed_global(module: &str, name: &str) -> Option<Global> {
    Some(match (module, name) {
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
        ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
        ("torch", "FloatStorage") => Global::StorageType(DType::F32),
        ("torch", "HalfStorage") => Global::StorageType(DType::F16),
        ("torch", "BFloat16Storage") => Global::StorageType(DType::BF16),
        ("torch", "DoubleStorage") => Global::StorageType(DType::F64),
        ("torch", "LongStorage") => Global::StorageType(DType::I64),
        ("torch", "IntStorage") => Global::StorageType(DType::I32),
        ("torch", "ByteStorage") => Global::StorageType(DType::U8),
        ("torch", "BoolStorage") => Global::StorageType(DType::Bool),
        _ => return None,
    })
}

struct Machine<'a> {
    path: &'a Path,
    data: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    memo: HashMap<u32, Value>,
}

impl<'a> Machine<'a> {
    fn err(&self, msg: impl std::fmt::Display) -> Error {
        Error::format(self.path, format!("data.pkl at byte {}: {msg}", self.pos))
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.pos + n > self.data.len() {
            return Err(self.err("pickle ends early (truncated file?)"));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes(b.try_into().unwrap()))
    }
    fn line(&mut self) -> Result<String> {
        let start = self.pos;
        while self.pos < self.data.len() && self.data[self.pos] != b'\n' {
            self.pos += 1;
        }
        if self.pos >= self.data.len() {
            return Err(self.err("pickle ends inside a GLOBAL"));
        }
        let s = String::from_utf8_lossy(&self.data[start..self.pos]).into_owned();
        self.pos += 1;
        Ok(s)
    }
    fn pop(&mut self) -> Result<Value> {
        self.stack.pop().ok_or_else(|| self.err("stack underflow"))
    }
    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let at = self
            .stack
            .iter()
            .rposition(|v| matches!(v, Value::Mark))
            .ok_or_else(|| self.err("MARK expected"))?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items)
    }
    fn string(&mut self, n: usize) -> Result<Value> {
        let b = self.take(n)?;
        Ok(Value::Str(
            std::str::from_utf8(b)
                .map_err(|_| self.err("string is not UTF-8"))?
                .to_string(),
        ))
    }
    fn global(&mut self, module: &str, name: &str) -> Result<Value> {
        allowed_global(module, name)
            .map(Value::Global)
            .ok_or_else(|| Error::ForbiddenGlobal {
                path: self.path.to_path_buf(),
                global: format!("{module}.{name}"),
            })
    }

    fn run(&mut self) -> Result<Value> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    self.u8()?; // PROTO
                }
                0x95 => {
                    self.take(8)?; // FRAME
                }
                b'.' => return self.pop(),
                b'(' => self.stack.push(Value::Mark),
                b')' => self.stack.push(Value::Tuple(vec![])),
                b']' => self.stack.push(Value::List(vec![])),
                b'}' => self.stack.push(Value::Dict(vec![])),
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'K' => {
                    let v = self.u8()? as i64;
                    self.stack.push(Value::Int(v))
                }
                b'M' => {
                    let v = self.u16()? as i64;
                    self.stack.push(Value::Int(v))
                }
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.stack.push(Value::Int(v))
                }
                0x8a => {
                    // LONG1: little-endian two's complement of n bytes
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    if n > 8 {
                        return Err(self.err("integer too large"));
                    }
                    let mut v: i64 = 0;
                    for (i, &x) in b.iter().enumerate() {
                        v |= (x as i64) << (8 * i);
                    }
                    if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n);
                    }
                    self.stack.push(Value::Int(v))
                }
                b'G' => {
                    let b = self.take(8)?;
                    self.stack
                        .push(Value::Float(f64::from_be_bytes(b.try_into().unwrap())))
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let s = self.string(n)?;
                    self.stack.push(s)
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let s = self.string(n)?;
                    self.stack.push(s)
                }
                b'U' => {
                    let n = self.u8()? as usize;
                    let s = self.string(n)?;
                    self.stack.push(s)
                }
                b'T' => {
                    let n = self.u32()? as usize;
                    let s = self.string(n)?;
                    self.stack.push(s)
                }
                b'C' => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.stack.push(Value::Bytes(b))
                }
                b'B' => {
                    let n = self.u32()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.stack.push(Value::Bytes(b))
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Tuple(items))
                }
                0x85 => {
                    let a = self.pop()?;
                    self.stack.push(Value::Tuple(vec![a]))
                }
                0x86 => {
                    let b = self.pop()?;
                    let a = self.pop()?;
                    self.stack.push(Value::Tuple(vec![a, b]))
                }
                0x87 => {
                    let c = self.pop()?;
                    let b = self.pop()?;
                    let a = self.pop()?;
                    self.stack.push(Value::Tuple(vec![a, b, c]))
                }
                b'q' => {
                    let i = self.u8()? as u32;
                    self.put(i)?
                }
                b'r' => {
                    let i = self.u32()?;
                    self.put(i)?
                }
                0x94 => {
                    let i = self.memo.len() as u32;
                    self.put(i)?
                }
                b'h' => {
                    let i = self.u8()? as u32;
                    self.get(i)?
                }
                b'j' => {
                    let i = self.u32()?;
                    self.get(i)?
                }
                b'0' => {
                    self.pop()?;
                }
                b'2' => {
                    let v = self
                        .stack
                        .last()
                        .cloned()
                        .ok_or_else(|| self.err("DUP on empty stack"))?;
                    self.stack.push(v)
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let g = self.global(&module, &name)?;
                    self.stack.push(g)
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => {
                            let g = self.global(&m, &n)?;
                            self.stack.push(g)
                        }
                        _ => return Err(self.err("STACK_GLOBAL needs two strings")),
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.persistent(pid)?;
                    self.stack.push(v)
                }
                b'R' => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let v = self.reduce(func, args)?;
                    self.stack.push(v)
                }
                b'b' => {
                    // BUILD: state for an OrderedDict or a tensor; tensors carry none we need.
                    let _state = self.pop()?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    match self.stack.last_mut() {
                        Some(Value::Dict(d)) => d.push((k, v)),
                        _ => return Err(self.err("SETITEM on a non-dict")),
                    }
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    if items.len() % 2 != 0 {
                        return Err(self.err("SETITEMS with an odd number of items"));
                    }
                    let mut it = items.into_iter();
                    let mut pairs = vec![];
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        pairs.push((k, v));
                    }
                    match self.stack.last_mut() {
                        Some(Value::Dict(d)) => d.extend(pairs),
                        _ => return Err(self.err("SETITEMS on a non-dict")),
                    }
                }
                b'a' => {
                    let v = self.pop()?;
                    match self.stack.last_mut() {
                        Some(Value::List(l)) => l.push(v),
                        _ => return Err(self.err("APPEND on a non-list")),
                    }
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    match self.stack.last_mut() {
                        Some(Value::List(l)) => l.extend(items),
                        _ => return Err(self.err("APPENDS on a non-list")),
                    }
                }
                other => {
                    return Err(self.err(format!(
                        "pickle opcode 0x{other:02x} is not one a tensor state dict uses"
                    )));
                }
            }
        }
    }

    fn put(&mut self, i: u32) -> Result<()> {
        let v = self
            .stack
            .last()
            .cloned()
            .ok_or_else(|| self.err("PUT on empty stack"))?;
        self.memo.insert(i, v);
        Ok(())
    }
    fn get(&mut self, i: u32) -> Result<()> {
        let v = self
            .memo
            .get(&i)
            .cloned()
            .ok_or_else(|| self.err(format!("memo {i} is undefined")))?;
        self.stack.push(v);
        Ok(())
    }

    fn persistent(&self, pid: Value) -> Result<Value> {
        // ('storage', storage_type, key, location, numel)
        match pid {
            Value::Tuple(t) if t.len() >= 3 => match (&t[0], &t[1], &t[2]) {
                (Value::Str(tag), Value::Global(Global::StorageType(dtype)), Value::Str(key))
                    if tag == "storage" =>
                {
                    Ok(Value::Storage {
                        dtype: *dtype,
                        key: key.clone(),
                    })
                }
                _ => Err(self.err("persistent id is not a typed tensor storage")),
            },
            _ => Err(self.err("persistent id is not a typed tensor storage")),
        }
    }

    fn reduce(&self, func: Value, args: Value) -> Result<Value> {
        let Value::Tuple(args) = args else {
            return Err(self.err("REDUCE arguments are not a tuple"));
        };
        match func {
            Value::Global(Global::OrderedDict) => Ok(Value::Dict(vec![])),
            Value::Global(Global::RebuildParameter) => args
                .into_iter()
                .next()
                .ok_or_else(|| self.err("_rebuild_parameter without data")),
            Value::Global(Global::RebuildTensorV2) => {
                if args.len() < 4 {
                    return Err(self.err("_rebuild_tensor_v2 needs 4+ arguments"));
                }
                let Value::Storage { dtype, key } = &args[0] else {
                    return Err(self.err("_rebuild_tensor_v2 without a storage"));
                };
                let ints = |v: &Value| -> Result<Vec<usize>> {
                    match v {
                        Value::Tuple(t) => t
                            .iter()
                            .map(|x| match x {
                                Value::Int(i) if *i >= 0 => Ok(*i as usize),
                                _ => Err(self.err("tensor size/stride is not a tuple of ints")),
                            })
                            .collect(),
                        _ => Err(self.err("tensor size/stride is not a tuple")),
                    }
                };
                let offset = match &args[1] {
                    Value::Int(i) if *i >= 0 => *i as usize,
                    _ => return Err(self.err("tensor storage offset is not an int")),
                };
                Ok(Value::Tensor(TensorRef {
                    dtype: *dtype,
                    key: key.clone(),
                    offset,
                    shape: ints(&args[2])?,
                    stride: ints(&args[3])?,
                }))
            }
            Value::Global(g) => Err(self.err(format!("{g:?} cannot be called"))),
            _ => Err(self.err("REDUCE on something that is not an allowed global")),
        }
    }
}

/// Find the state dict: the top-level dict, or a nested `state_dict`/`model_state_dict`/`model`.
fn state_dict(path: &Path, v: Value) -> Result<Vec<(String, TensorRef)>> {
    let Value::Dict(items) = v else {
        return Err(Error::format(path, "checkpoint is not a dict of tensors"));
    };
    let mut tensors = vec![];
    let mut nested = None;
    for (k, v) in items {
        let Value::Str(k) = k else { continue };
        match v {
            Value::Tensor(t) => tensors.push((k, t)),
            d @ Value::Dict(_)
                if ["state_dict", "model_state_dict", "model", "teacher"].contains(&k.as_str()) =>
            {
                nested.get_or_insert(d);
            }
            _ => {}
        }
    }
    if tensors.is_empty() {
        if let Some(d) = nested {
            return state_dict(path, d);
        }
        return Err(Error::format(path, "checkpoint holds no tensors"));
    }
    Ok(tensors)
}

pub fn load(path: &Path) -> Result<TensorMap> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut zip = zip::ZipArchive::new(file).map_err(|e| {
        Error::format(
            path,
            format!("not a readable torch zip checkpoint ({e}); legacy pre-1.6 .pth files are not supported"),
        )
    })?;
    let names: Vec<String> = zip
        .file_names()
        .map(|s| s.map(|s| s.to_string()))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| Error::format(path, format!("zip directory is corrupt: {e}")))?;
    let pkl = names
        .iter()
        .find(|n| n.ends_with("data.pkl") && n.matches('/').count() == 1)
        .ok_or_else(|| {
            Error::format(
                path,
                "zip has no <archive>/data.pkl: not a torch checkpoint",
            )
        })?
        .clone();
    let prefix = pkl.trim_end_matches("data.pkl").to_string();
    let read_entry = |zip: &mut zip::ZipArchive<std::fs::File>, name: &str| -> Result<Vec<u8>> {
        let mut e = zip
            .by_name(name)
            .map_err(|e| Error::format(path, format!("entry '{name}': {e}")))?;
        let mut buf = Vec::with_capacity(e.size() as usize);
        e.read_to_end(&mut buf)
            .map_err(|e| Error::format(path, format!("entry '{name}' is corrupt: {e}")))?;
        Ok(buf)
    };
    if names.contains(&format!("{prefix}byteorder")) {
        let bo = read_entry(&mut zip, &format!("{prefix}byteorder"))?;
        if bo != b"little" {
            return Err(Error::format(
                path,
                "big-endian tensor data is not supported",
            ));
        }
    }
    let data = read_entry(&mut zip, &pkl)?;
    let mut m = Machine {
        path,
        data: &data,
        pos: 0,
        stack: vec![],
        memo: HashMap::new(),
    };
    let root = m.run()?;
    let refs = state_dict(path, root)?;
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut tensors = BTreeMap::new();
    for (name, r) in refs {
        if !storages.contains_key(&r.key) {
            let bytes = read_entry(&mut zip, &format!("{prefix}data/{}", r.key))?;
            storages.insert(r.key.clone(), bytes);
        }
        let bytes = &storages[&r.key];
        let es = r.dtype.size();
        let numel: usize = r.shape.iter().product();
        if r.shape.len() != r.stride.len() {
            return Err(Error::tensor(path, &name, "has mismatched size and stride"));
        }
        let mut contiguous_stride = vec![1usize; r.shape.len()];
        for d in (0..r.shape.len().saturating_sub(1)).rev() {
            contiguous_stride[d] = contiguous_stride[d + 1] * r.shape[d + 1];
        }
        if r.stride == contiguous_stride || numel <= 1 {
            let b = bytes
                .get(r.offset * es..(r.offset + numel) * es)
                .ok_or_else(|| {
                    Error::tensor(
                        path,
                        &name,
                        "points past the end of its storage (truncated file?)",
                    )
                })?;
            let data = r.dtype.decode(b);
            tensors.insert(
                name,
                Tensor {
                    shape: r.shape,
                    dtype: r.dtype,
                    data,
                },
            );
            continue;
        }
        // Gather by strides (state dicts are nearly always contiguous, but need not be).
        let mut data = Vec::with_capacity(numel);
        let mut idx = vec![0usize; r.shape.len()];
        for _ in 0..numel {
            let off = r.offset + idx.iter().zip(&r.stride).map(|(i, s)| i * s).sum::<usize>();
            let b = bytes.get(off * es..(off + 1) * es).ok_or_else(|| {
                Error::tensor(
                    path,
                    &name,
                    "points past the end of its storage (truncated file?)",
                )
            })?;
            data.push(r.dtype.decode(b)[0]);
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < r.shape[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        tensors.insert(
            name,
            Tensor {
                shape: r.shape,
                dtype: r.dtype,
                data,
            },
        );
    }
    Ok(TensorMap {
        path: path.to_path_buf(),
        tensors,
    })
}
