//! Image messages to pixels: `sensor_msgs/Image` (rgb8, bgr8, rgba8, bgra8, mono8) and
//! `sensor_msgs/CompressedImage` (jpeg, png) to RGB; depth (16UC1 mm, 32FC1 m) to metres.

use super::cdr::CdrReader;
use super::messages::{CompressedImage, Image};
use crate::error::{Error, Result};
use crate::features::preprocess::RgbImage;

/// Decode an image message (either schema) to RGB, with its header stamp and frame.
pub fn decode_rgb(
    schema: &str,
    data: &[u8],
    what: &str,
) -> Result<(RgbImage, super::messages::Header)> {
    let mut r = CdrReader::new(data, what)?;
    match schema {
        Image::SCHEMA => {
            let m = Image::decode(&mut r)?;
            let img = raw_to_rgb(&m, what)?;
            Ok((img, m.header))
        }
        CompressedImage::SCHEMA => {
            let m = CompressedImage::decode(&mut r)?;
            let img = RgbImage::decode(&m.data).map_err(|e| {
                Error::Input(format!("{what}: compressed image ({}) {e}", m.format))
            })?;
            Ok((img, m.header))
        }
        other => Err(Error::Input(format!(
            "{what}: schema {other} is not an image"
        ))),
    }
}

/// Whether `h` rows of `w` pixels of `bpp` bytes, `step` bytes apart, lie within `len`
/// bytes (checked arithmetic: the sizes come from the message).
fn layout_fits(w: usize, h: usize, step: usize, bpp: usize, len: usize) -> bool {
    let Some(row) = w.checked_mul(bpp) else {
        return false;
    };
    w > 0
        && h > 0
        && step >= row
        && step
            .checked_mul(h - 1)
            .and_then(|b| b.checked_add(row))
            .is_some_and(|need| need <= len)
}

/// Why `layout_fits` refused a layout, in words: no pixels, a step shorter than a row, or
/// fewer bytes than the rows need.
fn layout_error(
    what: &str,
    kind: &str,
    w: usize,
    h: usize,
    step: usize,
    bpp: usize,
    len: usize,
) -> Error {
    let row = w.saturating_mul(bpp);
    Error::Input(if w == 0 || h == 0 {
        format!("{what}: a {w}x{h} {kind} has no pixels")
    } else if step < row {
        format!("{what}: {w}x{h} {kind} with step {step}: a row of {w} pixels takes {row} bytes")
    } else {
        let need = step.saturating_mul(h - 1).saturating_add(row);
        format!("{what}: {w}x{h} {kind} with step {step} needs {need} bytes, has {len}")
    })
}

fn raw_to_rgb(m: &Image, what: &str) -> Result<RgbImage> {
    let (w, h) = (m.width as usize, m.height as usize);
    let ch = match m.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" => 1,
        other => {
            return Err(Error::Input(format!(
                "{what}: image encoding '{other}' is not supported (rgb8, bgr8, rgba8, bgra8, mono8)"
            )));
        }
    };
    let step = m.step as usize;
    if !layout_fits(w, h, step, ch, m.data.len()) {
        let kind = format!("{} image", m.encoding);
        return Err(layout_error(what, &kind, w, h, step, ch, m.data.len()));
    }
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &m.data[y * step..y * step + w * ch];
        for px in row.chunks_exact(ch) {
            match m.encoding.as_str() {
                "rgb8" | "rgba8" => data.extend_from_slice(&px[..3]),
                "bgr8" | "bgra8" => data.extend_from_slice(&[px[2], px[1], px[0]]),
                _ => data.extend_from_slice(&[px[0], px[0], px[0]]),
            }
        }
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

/// A depth image in metres; 0 where there is no return (0, NaN, inf in the message).
#[derive(Clone, Debug)]
pub struct Depth {
    pub width: usize,
    pub height: usize,
    pub metres: Vec<f32>,
    pub header: super::messages::Header,
}

pub fn decode_depth(data: &[u8], what: &str) -> Result<Depth> {
    let mut r = CdrReader::new(data, what)?;
    let m = Image::decode(&mut r)?;
    let (w, h, step) = (m.width as usize, m.height as usize, m.step as usize);
    let bpp = match m.encoding.as_str() {
        "16UC1" | "mono16" => 2,
        "32FC1" => 4,
        other => {
            return Err(Error::Input(format!(
                "{what}: depth encoding '{other}' is not supported (16UC1 millimetres, 32FC1 metres)"
            )));
        }
    };
    if !layout_fits(w, h, step, bpp, m.data.len()) {
        let kind = format!("{} depth image", m.encoding);
        return Err(layout_error(what, &kind, w, h, step, bpp, m.data.len()));
    }
    let mut metres = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let o = y * step + x * bpp;
            let v = if bpp == 2 {
                let b = [m.data[o], m.data[o + 1]];
                (if m.is_bigendian {
                    u16::from_be_bytes(b)
                } else {
                    u16::from_le_bytes(b)
                }) as f32
                    / 1000.0
            } else {
                let b = [m.data[o], m.data[o + 1], m.data[o + 2], m.data[o + 3]];
                if m.is_bigendian {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            };
            metres.push(if v.is_finite() && v > 0.0 { v } else { 0.0 });
        }
    }
    Ok(Depth {
        width: w,
        height: h,
        metres,
        header: m.header,
    })
}
