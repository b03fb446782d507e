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

/// A line plot: a title, axis labels, one named and coloured series per line.
pub struct Plot<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    /// log10 y axis (values <= 0 are left out).
    pub log_y: bool,
    pub series: Vec<Series<'a>>,
}

/// One line of a plot: its name (for the legend), its (x, y) points and its colour.
pub type Series<'a> = (&'a str, &'a [(f64, f64)], [u8; 3]);

/// The font the plots are labelled with, bundled (DejaVu Sans, its licence beside it in
/// `assets/`) so that drawing needs no fontconfig.
fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let font: &'static [u8] = include_bytes!("../assets/DejaVuSans.ttf");
        let _ =
            plotters::style::register_font("sans-serif", plotters::style::FontStyle::Normal, font);
    });
}

/// `p` drawn with plotters into a 760x440 picture: axes with ticks and labels, a legend.
pub fn line_plot(p: &Plot) -> Result<RgbImage> {
    use plotters::prelude::*;
    register_font();
    let (w, h) = (760usize, 440usize);
    let keep = |y: f64| y.is_finite() && (!p.log_y || y > 0.0);
    let map = |y: f64| if p.log_y { y.log10() } else { y };
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in p
        .series
        .iter()
        .flat_map(|s| s.1.iter())
        .filter(|q| keep(q.1))
    {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(map(y)), y1.max(map(y)));
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.05).max(1e-9);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let mut buf = vec![255u8; w * h * 3];
    let err = |e: String| Error::Input(format!("drawing the plot '{}': {e}", p.title));
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w as u32, h as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(p.title, ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(76)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| err(e.to_string()))?;
        let log_y = p.log_y;
        let y_fmt = move |v: &f64| {
            let v = if log_y { 10f64.powf(*v) } else { *v };
            if v != 0.0 && (v.abs() < 0.01 || v.abs() >= 1e4) {
                format!("{v:.1e}")
            } else {
                format!("{v:.3}")
            }
        };
        let x_fmt = |v: &f64| {
            if v.fract().abs() < 1e-9 {
                format!("{v:.0}")
            } else {
                format!("{v:.2}")
            }
        };
        chart
            .configure_mesh()
            .x_desc(p.x_label)
            .x_label_formatter(&x_fmt)
            .y_desc(if p.log_y {
                format!("{} (log scale)", p.y_label)
            } else {
                p.y_label.to_string()
            })
            .y_label_formatter(&y_fmt)
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 15))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for &(name, pts, [r, g, b]) in &p.series {
            let colour = RGBColor(r, g, b);
            let line: Vec<(f64, f64)> = pts
                .iter()
                .filter(|q| keep(q.1))
                .map(|&(x, y)| (x, map(y)))
                .collect();
            chart
                .draw_series(LineSeries::new(line.clone(), colour.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], colour.stroke_width(3))
                });
            chart
                .draw_series(line.iter().map(|&q| Circle::new(q, 2, colour.filled())))
                .map_err(|e| err(e.to_string()))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data: buf,
    })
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
