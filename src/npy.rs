//! NumPy `.npy` (format 1.0) for the CLI's inputs and outputs.

use std::path::Path;

use crate::error::{Error, Result};

fn header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let shape_s = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(h.len() as u16).to_le_bytes());
    out.extend_from_slice(h.as_bytes());
    out
}

pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    assert_eq!(shape.iter().product::<usize>(), data.len());
    let mut out = header("<f4", shape);
    out.extend_from_slice(bytemuck::cast_slice(data));
    crate::io::write_atomic(path, &out)
}

pub fn write_i32(path: &Path, shape: &[usize], data: &[i32]) -> Result<()> {
    assert_eq!(shape.iter().product::<usize>(), data.len());
    let mut out = header("<i4", shape);
    out.extend_from_slice(bytemuck::cast_slice(data));
    crate::io::write_atomic(path, &out)
}

/// Read a little-endian f32 (or f64, converted) C-order array.
pub fn read_f32(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_f32(path, &bytes)
}

/// The header dict, e.g. `{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }`,
/// parsed strictly: anything else is an error, never a panic.
struct Header {
    descr: String,
    fortran_order: bool,
    shape: Vec<usize>,
}

fn parse_header(h: &str) -> std::result::Result<Header, String> {
    let mut descr = None;
    let mut fortran_order = None;
    let mut shape = None;
    let mut rest = h
        .trim()
        .strip_prefix('{')
        .ok_or("header does not start with '{'")?;
    loop {
        rest = rest.trim_start();
        if let Some(r) = rest.strip_prefix('}') {
            if !r.trim().is_empty() {
                return Err("text after the header's closing '}'".into());
            }
            break;
        }
        let r = rest.strip_prefix('\'').ok_or("expected a quoted key")?;
        let end = r.find('\'').ok_or("unterminated key")?;
        let key = &r[..end];
        rest = r[end + 1..]
            .trim_start()
            .strip_prefix(':')
            .ok_or("expected ':' after a key")?
            .trim_start();
        match key {
            "descr" => {
                let r = rest
                    .strip_prefix('\'')
                    .ok_or("descr is not a quoted string")?;
                let end = r.find('\'').ok_or("unterminated descr")?;
                descr = Some(r[..end].to_string());
                rest = &r[end + 1..];
            }
            "fortran_order" => {
                if let Some(r) = rest.strip_prefix("False") {
                    fortran_order = Some(false);
                    rest = r;
                } else if let Some(r) = rest.strip_prefix("True") {
                    fortran_order = Some(true);
                    rest = r;
                } else {
                    return Err("fortran_order is neither True nor False".into());
                }
            }
            "shape" => {
                let r = rest.strip_prefix('(').ok_or("shape is not a tuple")?;
                let end = r.find(')').ok_or("unterminated shape tuple")?;
                let dims = r[..end]
                    .split(',')
                    .map(str::trim)
                    .enumerate()
                    .filter(|(i, d)| !(d.is_empty() && *i > 0))
                    .map(|(_, d)| {
                        d.parse::<usize>()
                            .map_err(|_| format!("shape entry '{d}' is not a size"))
                    })
                    .collect::<std::result::Result<Vec<_>, _>>()?;
                shape = Some(if r[..end].trim().is_empty() {
                    vec![]
                } else {
                    dims
                });
                rest = &r[end + 1..];
            }
            other => return Err(format!("unknown header key '{other}'")),
        }
        rest = rest.trim_start();
        rest = rest.strip_prefix(',').unwrap_or(rest);
    }
    Ok(Header {
        descr: descr.ok_or("no descr")?,
        fortran_order: fortran_order.unwrap_or(false),
        shape: shape.ok_or("no shape")?,
    })
}

/// `read_f32` on bytes in memory (`path` names them in errors).
pub fn parse_f32(path: &Path, bytes: &[u8]) -> Result<(Vec<usize>, Vec<f32>)> {
    let bad = |m: String| Error::format(path, m);
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not a .npy file (bad magic)".into()));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated .npy header".into()));
            }
            (
                u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize,
                12,
            )
        }
        v => return Err(bad(format!("unsupported .npy version {v}"))),
    };
    let h = bytes
        .get(start..start.saturating_add(hlen))
        .ok_or_else(|| bad("truncated .npy header".into()))?;
    let h = std::str::from_utf8(h).map_err(|_| bad(".npy header is not text".into()))?;
    let header = parse_header(h).map_err(|m| bad(format!("bad .npy header: {m}")))?;
    if header.fortran_order {
        return Err(bad("Fortran-ordered arrays are not supported".into()));
    }
    let shape = header.shape;
    let elem = match header.descr.as_str() {
        "<f4" => 4,
        "<f8" => 8,
        other => return Err(bad(format!("dtype '{other}' where float32 was expected"))),
    };
    let body = &bytes[start + hlen..];
    let need = shape
        .iter()
        .try_fold(elem, |n: usize, &d| n.checked_mul(d))
        .filter(|&n| n <= body.len())
        .ok_or_else(|| {
            bad(format!(
                "data ({} bytes) is shorter than its shape {shape:?} needs (truncated?)",
                body.len()
            ))
        })?;
    let body = &body[..need];
    let data = if elem == 4 {
        bytemuck::pod_collect_to_vec::<u8, f32>(body)
    } else {
        body.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
            .collect()
    };
    Ok((shape, data))
}
