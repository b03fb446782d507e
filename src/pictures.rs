//! The pictures people look at: superpixel boundaries and the cost overlay (the paper's
//! colours: blue traversable, red not), written as PNG atomically.

use std::path::Path;

use crate::error::{Error, Result};
use crate::features::preprocess::RgbImage;

pub fn save_png(path: &Path, img: &RgbImage) -> Result<()> {
    let mut bytes = Vec::new();
    image::write_buffer_with_format(
        &mut std::io::Cursor::new(&mut bytes),
        &img.data,
        img.width as u32,
        img.height as u32,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|e| Error::format(path, format!("PNG encoding failed: {e}")))?;
    crate::npy::write_atomic(path, &bytes)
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

/// Blue (0) -> white (0.5) -> red (1), a diverging map like the paper's figures.
pub fn cost_colour(c: f32) -> [u8; 3] {
    let c = c.clamp(0.0, 1.0);
    let (lo, mid, hi) = (
        [49.0, 54.0, 149.0],
        [255.0, 255.0, 191.0],
        [165.0, 0.0, 38.0],
    );
    let (a, b, t) = if c < 0.5 {
        (lo, mid, c * 2.0)
    } else {
        (mid, hi, (c - 0.5) * 2.0)
    };
    [0, 1, 2].map(|i| (a[i] + (b[i] - a[i]) * t) as u8)
}

/// The camera image with the cost blended at 50% and the traversability threshold's
/// contour drawn in black.
pub fn cost_overlay(img: &RgbImage, cost: &[f32], threshold: f32) -> RgbImage {
    let (w, h) = (img.width, img.height);
    let mut out = img.clone();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let c = cost_colour(cost[i]);
            let px = &mut out.data[i * 3..i * 3 + 3];
            for k in 0..3 {
                px[k] = ((px[k] as u16 + c[k] as u16) / 2) as u8;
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
