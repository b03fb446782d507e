//! The pictures people look at: superpixel boundaries and the cost overlay (the paper's
//! colours: blue traversable, red not), written as PNG atomically.

use std::path::Path;

use crate::error::{Error, Result};
use crate::features::preprocess::RgbImage;

pub fn save_png(path: &Path, img: &RgbImage) -> Result<()> {
    let bytes = png_bytes(img.width as u32, img.height as u32, &img.data)
        .map_err(|e| Error::format(path, e))?;
    crate::io::write_atomic(path, &bytes)
}

/// An RGB8 image as PNG bytes.
pub fn png_bytes(width: u32, height: u32, rgb: &[u8]) -> std::result::Result<Vec<u8>, String> {
    let mut bytes = Vec::new();
    image::write_buffer_with_format(
        &mut std::io::Cursor::new(&mut bytes),
        rgb,
        width,
        height,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|e| format!("PNG encoding failed: {e}"))?;
    Ok(bytes)
}

/// The image with segment boundaries (pixels whose right or lower neighbour differs) in yellow.
pub fn boundaries(img: &RgbImage, labels: &[u32]) -> RgbImage {
    let (w, h) = (img.width, img.height);
    let mut out = img.clone();
    for y in 0..h {
        for x in 0..w {
            let l = labels[y * w + x];
            let edge = (x + 1 < w && labels[y * w + x + 1] != l)
                || (y + 1 < h && labels[(y + 1) * w + x] != l);
            if edge {
                out.data[(y * w + x) * 3..][..3].copy_from_slice(&[255, 220, 0]);
            }
        }
    }
    out
}

/// The overlay colour of a cost and how strongly it is blended in: blue below the
/// traversability threshold, red at or above it, stronger the farther from it (at least 50%,
/// so the side of the threshold is always readable; a map centred at 0.5 left costs near a
/// 0.35 threshold almost white).
pub fn cost_colour(c: f32, threshold: f32) -> ([u8; 3], f32) {
    let c = c.clamp(0.0, 1.0);
    let t = threshold.clamp(1e-3, 1.0 - 1e-3);
    if c < t {
        ([49, 54, 149], 0.5 + 0.35 * (t - c) / t)
    } else {
        ([165, 0, 38], 0.5 + 0.35 * (c - t) / (1.0 - t))
    }
}

/// The camera image with the cost blended in (blue traversable, red not) and the
/// traversability threshold's contour drawn in black.
pub fn cost_overlay(img: &RgbImage, cost: &[f32], threshold: f32) -> RgbImage {
    let (w, h) = (img.width, img.height);
    let mut out = img.clone();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let (c, alpha) = cost_colour(cost[i], threshold);
            let px = &mut out.data[i * 3..i * 3 + 3];
            for k in 0..3 {
                px[k] = (px[k] as f32 * (1.0 - alpha) + c[k] as f32 * alpha).round() as u8;
            }
            let above = cost[i] >= threshold;
            let edge = (x + 1 < w && (cost[i + 1] >= threshold) != above)
                || (y + 1 < h && (cost[i + w] >= threshold) != above);
            if edge {
                px.copy_from_slice(&[0, 0, 0]);
            }
        }
    }
    out
}

/// The projected future path on its image (the paper's Fig. 3): footprint pixels tinted
/// green, projected points as red dots.
pub fn path_preview(img: &RgbImage, points: &[[f64; 2]], pixels: &[[u32; 2]]) -> RgbImage {
    let mut out = img.clone();
    let (w, h) = (img.width, img.height);
    for p in pixels {
        let i = (p[1] as usize * w + p[0] as usize) * 3;
        let px = &mut out.data[i..i + 3];
        px[0] /= 2;
        px[1] = px[1] / 2 + 127;
        px[2] /= 2;
    }
    for p in points {
        let (cx, cy) = (p[0] as i64, p[1] as i64);
        for dy in -1..=1 {
            for dx in -1..=1 {
                let (x, y) = (cx + dx, cy + dy);
                if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                    out.data[(y as usize * w + x as usize) * 3..][..3]
                        .copy_from_slice(&[230, 20, 20]);
                }
            }
        }
    }
    out
}

/// 3x5 glyphs for the characters a plot's tick labels need.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => [0; 5],
    }
}

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            img: RgbImage {
                width: w,
                height: h,
                data: vec![255; w * h * 3],
            },
        }
    }
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.img.width && (y as usize) < self.img.height {
            let i = (y as usize * self.img.width + x as usize) * 3;
            self.img.data[i..i + 3].copy_from_slice(&c);
        }
    }
    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3], thick: i64) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = ((x0 + (x1 - x0) * t) as i64, (y0 + (y1 - y0) * t) as i64);
            for d in 0..thick {
                self.put(x, y + d, c);
            }
        }
    }
    fn text(&mut self, x: i64, y: i64, s: &str, scale: i64) {
        for (k, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                self.put(
                                    x + (k as i64 * 4 + col) * scale + dx,
                                    y + row as i64 * scale + dy,
                                    [40, 40, 40],
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}

fn tick_label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 0.01 && v.abs() < 1000.0 {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.1e}")
    }
}

/// A line plot of several series over shared x: axes with tick labels, one colour each.
/// One line of a plot: its (x, y) points and colour.
pub type Series<'a> = (&'a [(f64, f64)], [u8; 3]);

pub fn line_plot(series: &[Series], log_y: bool) -> RgbImage {
    let (w, h, left, bottom, pad) = (720usize, 420usize, 70.0, 40.0, 20.0);
    let mut cv = Canvas::new(w, h);
    let pts = series
        .iter()
        .flat_map(|(s, _)| s.iter())
        .filter(|p| p.1.is_finite() && (!log_y || p.1 > 0.0));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts {
        let y = if log_y { y.log10() } else { y };
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        return cv.img;
    }
    if x1 == x0 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-12 {
        y1 = y0 + 1.0;
    }
    let (pw, ph) = (w as f64 - left - pad, h as f64 - bottom - pad);
    let px = |x: f64| left + (x - x0) / (x1 - x0) * pw;
    let py = |y: f64| pad + (1.0 - (y - y0) / (y1 - y0)) * ph;
    for i in 0..=4 {
        let fy = y0 + (y1 - y0) * i as f64 / 4.0;
        cv.line((left, py(fy)), (left + pw, py(fy)), [225, 225, 225], 1);
        let v = if log_y { 10f64.powf(fy) } else { fy };
        cv.text(4, py(fy) as i64 - 5, &tick_label(v), 2);
        let fx = x0 + (x1 - x0) * i as f64 / 4.0;
        cv.line((px(fx), pad), (px(fx), pad + ph), [225, 225, 225], 1);
        cv.text(
            px(fx) as i64 - 10,
            (pad + ph + 10.0) as i64,
            &tick_label(fx),
            2,
        );
    }
    cv.line((left, pad + ph), (left + pw, pad + ph), [0, 0, 0], 2);
    cv.line((left, pad), (left, pad + ph), [0, 0, 0], 2);
    for (s, c) in series {
        let mapped: Vec<(f64, f64)> = s
            .iter()
            .filter(|p| p.1.is_finite() && (!log_y || p.1 > 0.0))
            .map(|&(x, y)| (px(x), py(if log_y { y.log10() } else { y })))
            .collect();
        for seg in mapped.windows(2) {
            cv.line(seg[0], seg[1], *c, 2);
        }
        for &(x, y) in &mapped {
            for d in -2..=2 {
                cv.put(x as i64 + d, y as i64, *c);
                cv.put(x as i64, y as i64 + d, *c);
            }
        }
    }
    cv.img
}

/// `img` with the boundary of `mask` (pixels whose right or lower neighbour differs) drawn in
/// `colour`: ground truth over a prediction.
pub fn outline(img: &RgbImage, mask: &[bool], colour: [u8; 3]) -> RgbImage {
    let (w, h) = (img.width, img.height);
    let mut out = img.clone();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let edge =
                (x + 1 < w && mask[i + 1] != mask[i]) || (y + 1 < h && mask[i + w] != mask[i]);
            if edge {
                out.data[i * 3..i * 3 + 3].copy_from_slice(&colour);
            }
        }
    }
    out
}

/// Pictures placed left to right (top-aligned) on white, `gap` pixels apart.
pub fn side_by_side(parts: &[&RgbImage], gap: usize) -> RgbImage {
    let w = parts.iter().map(|p| p.width).sum::<usize>() + gap * parts.len().saturating_sub(1);
    let h = parts.iter().map(|p| p.height).max().unwrap_or(0);
    let mut out = RgbImage {
        width: w,
        height: h,
        data: vec![255; w * h * 3],
    };
    let mut x0 = 0;
    for p in parts {
        blit(&mut out, p, x0, 0);
        x0 += p.width + gap;
    }
    out
}

/// Pictures placed top to bottom (left-aligned) on white, `gap` pixels apart.
pub fn stacked(parts: &[&RgbImage], gap: usize) -> RgbImage {
    let w = parts.iter().map(|p| p.width).max().unwrap_or(0);
    let h = parts.iter().map(|p| p.height).sum::<usize>() + gap * parts.len().saturating_sub(1);
    let mut out = RgbImage {
        width: w.max(1),
        height: h.max(1),
        data: vec![255; w.max(1) * h.max(1) * 3],
    };
    let mut y0 = 0;
    for p in parts {
        blit(&mut out, p, 0, y0);
        y0 += p.height + gap;
    }
    out
}

fn blit(dst: &mut RgbImage, src: &RgbImage, x0: usize, y0: usize) {
    for y in 0..src.height {
        let d = ((y0 + y) * dst.width + x0) * 3;
        dst.data[d..d + src.width * 3]
            .copy_from_slice(&src.data[y * src.width * 3..(y + 1) * src.width * 3]);
    }
}
