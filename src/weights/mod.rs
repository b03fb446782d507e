//! Readers for the checkpoint formats the pipeline meets: PyTorch `.pth` (zip + pickle,
//! read without executing anything) and safetensors. Both give a `TensorMap` of f32 data
//! that remembers each tensor's stored dtype and the file it came from; the manifest of
//! known files and `fetch`, which downloads them.

pub mod fetch;
pub mod manifest;
pub mod pth;
pub mod safetensors;
pub mod seeded;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    F16,
    BF16,
    F32,
    F64,
    I64,
    I32,
    U8,
    Bool,
}

impl DType {
    pub fn is_float(self) -> bool {
        matches!(self, DType::F16 | DType::BF16 | DType::F32 | DType::F64)
    }
    pub fn size(self) -> usize {
        match self {
            DType::F16 | DType::BF16 => 2,
            DType::F32 | DType::I32 => 4,
            DType::F64 | DType::I64 => 8,
            DType::U8 | DType::Bool => 1,
        }
    }
    /// Decode little-endian elements to f32.
    pub fn decode(self, bytes: &[u8]) -> Vec<f32> {
        let n = bytes.len() / self.size();
        let mut out = Vec::with_capacity(n);
        for c in bytes.chunks_exact(self.size()) {
            out.push(match self {
                DType::F16 => half::f16::from_le_bytes([c[0], c[1]]).to_f32(),
                DType::BF16 => half::bf16::from_le_bytes([c[0], c[1]]).to_f32(),
                DType::F32 => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                DType::F64 => f64::from_le_bytes(c.try_into().unwrap()) as f32,
                DType::I64 => i64::from_le_bytes(c.try_into().unwrap()) as f32,
                DType::I32 => i32::from_le_bytes(c.try_into().unwrap()) as f32,
                DType::U8 | DType::Bool => c[0] as f32,
            });
        }
        out
    }
}

#[derive(Clone, Debug)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub dtype: DType,
    pub data: Vec<f32>,
}

impl Tensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Named tensors from one file.
#[derive(Clone, Debug, Default)]
pub struct TensorMap {
    pub path: PathBuf,
    pub tensors: BTreeMap<String, Tensor>,
}

impl TensorMap {
    /// Load a `.pth`/`.pt` or `.safetensors` file, chosen by its content.
    pub fn load(path: &Path) -> Result<TensorMap> {
        let mut magic = [0u8; 4];
        {
            use std::io::Read;
            let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
            let n = f.read(&mut magic).map_err(|e| Error::io(path, e))?;
            if n < 4 {
                return Err(Error::format(path, "file is too short to be a checkpoint"));
            }
        }
        if &magic == b"PK\x03\x04" {
            pth::load(path)
        } else {
            safetensors::load(path)
        }
    }

    /// The same from bytes in memory (what the fuzzer feeds; `path` names them in errors).
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<TensorMap> {
        if bytes.len() < 4 {
            return Err(Error::format(path, "file is too short to be a checkpoint"));
        }
        if &bytes[..4] == b"PK\x03\x04" {
            pth::parse(path, std::io::Cursor::new(bytes), bytes.len() as u64)
        } else {
            safetensors::parse(path, bytes)
        }
    }

    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| Error::tensor(&self.path, name, "is missing"))
    }

    /// A float tensor of exactly this shape, or an error naming it and the expectation.
    pub fn expect(&self, name: &str, shape: &[usize]) -> Result<&Tensor> {
        let t = self.get(name)?;
        if !t.dtype.is_float() {
            return Err(Error::tensor(
                &self.path,
                name,
                format!("has dtype {:?}, expected a floating-point tensor", t.dtype),
            ));
        }
        if t.shape != shape {
            return Err(Error::tensor(
                &self.path,
                name,
                format!("has shape {:?}, expected {:?}", t.shape, shape),
            ));
        }
        if let Some(bad) = t.data.iter().position(|v| !v.is_finite()) {
            return Err(Error::tensor(
                &self.path,
                name,
                format!(
                    "holds a non-finite value ({}) at flat index {bad}",
                    t.data[bad]
                ),
            ));
        }
        Ok(t)
    }
}
