//! A costmap for planners (beyond the paper): the terrain memory as a robot-centred rolling
//! grid, `nav_msgs/OccupancyGrid` in the odometry's frame (or `map_frame`; cost 0-100, -1
//! unknown), the form Nav2's
//! costmap layers and most planners consume, and the same window as
//! `grid_map_msgs/GridMap` (layers `cost` in [0, 1], NaN unknown, and `observations`), the
//! form grid_map and elevation_mapping consumers read. The grid's cells are fixed in `odom`
//! (its origin snaps to the cell size), so a cell keeps its place while the window rolls.

use glam::DVec3;

use super::cloud::CostPoint;
use crate::data::cdr::{CdrReader, CdrWriter};
use crate::data::messages::{Header, header, write_time};
use crate::error::Result;

pub const OCCUPANCY_GRID_SCHEMA: &str = "nav_msgs/msg/OccupancyGrid";
pub const GRID_MAP_SCHEMA: &str = "grid_map_msgs/msg/GridMap";
/// The GridMap's layers, in order.
pub const GRID_MAP_LAYERS: [&str; 2] = ["cost", "observations"];

/// `[costmap]` in the run config.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CostmapConfig {
    /// Cell edge, m.
    pub resolution: f64,
    /// Side of the square window centred on the base, m.
    pub size_m: f64,
}

impl Default for CostmapConfig {
    fn default() -> Self {
        CostmapConfig {
            resolution: 0.1,
            size_m: 20.0,
        }
    }
}

/// Cells row by row from (origin_x, origin_y), x fastest, as OccupancyGrid lays them out.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    pub width: u32,
    pub height: u32,
    pub resolution: f64,
    pub origin_x: f64,
    pub origin_y: f64,
    /// 0 (free) .. 100 (lethal), -1 unknown.
    pub data: Vec<i8>,
    /// The same cells' highest cost unrounded, in [0, 1], -1 unknown (`data` is this times
    /// 100, rounded; the GridMap says NaN for unknown). Empty in a grid read back from an
    /// OccupancyGrid.
    pub cost: Vec<f32>,
    /// How many of the cloud's points (remembered voxels) fell in each cell. Empty in a grid
    /// read back from an OccupancyGrid.
    pub observations: Vec<u32>,
}

impl Grid {
    /// The window around `base`: each cell the highest cost of the points in it (a planner
    /// should meet the worst of what was seen there), unknown where nothing was seen.
    pub fn from_points(points: &[CostPoint], base: DVec3, cfg: &CostmapConfig) -> Grid {
        let res = cfg.resolution;
        let n = (cfg.size_m / res).round().max(1.0) as u32;
        let half = n as f64 * res / 2.0;
        let origin_x = ((base.x - half) / res).floor() * res;
        let origin_y = ((base.y - half) / res).floor() * res;
        let cells = (n * n) as usize;
        let (mut data, mut cost, mut observations) =
            (vec![-1i8; cells], vec![-1f32; cells], vec![0u32; cells]);
        for p in points {
            // no number is no observation: the cell stays unknown, never free
            if !p.cost.is_finite() {
                continue;
            }
            let (cx, cy) = ((p.p.x - origin_x) / res, (p.p.y - origin_y) / res);
            if !(cx >= 0.0 && cy >= 0.0 && cx < n as f64 && cy < n as f64) {
                continue;
            }
            let i = cy as usize * n as usize + cx as usize;
            let c = p.cost.clamp(0.0, 1.0);
            let v = (c * 100.0).round() as i8;
            data[i] = data[i].max(v);
            cost[i] = cost[i].max(c);
            observations[i] += 1;
        }
        Grid {
            width: n,
            height: n,
            resolution: res,
            origin_x,
            origin_y,
            data,
            cost,
            observations,
        }
    }

    /// The centre of cell (i, j) in `odom`.
    pub fn centre(&self, i: u32, j: u32) -> (f64, f64) {
        (
            self.origin_x + (i as f64 + 0.5) * self.resolution,
            self.origin_y + (j as f64 + 0.5) * self.resolution,
        )
    }

    /// The grid as `nav_msgs/OccupancyGrid` CDR in `frame` (the odometry's, or
    /// `map_frame`), stamped with the image.
    pub fn encode(&self, stamp_ns: u64, frame: &str) -> Vec<u8> {
        let mut w = CdrWriter::default();
        write_time(&mut w, stamp_ns).string(frame);
        write_time(&mut w, stamp_ns); // map_load_time
        w.f32(self.resolution as f32)
            .u32(self.width)
            .u32(self.height);
        w.f64(self.origin_x).f64(self.origin_y).f64(0.0); // origin position
        w.f64(0.0).f64(0.0).f64(0.0).f64(1.0); // origin orientation
        let bytes: Vec<u8> = self.data.iter().map(|&v| v as u8).collect();
        w.bytes(&bytes);
        w.buf
    }

    /// The grid as `grid_map_msgs/GridMap` CDR in `frame`, stamped with the image: the
    /// same window, pose at its centre, layers `cost` (NaN unknown; the only basic layer,
    /// so grid_map treats unseen cells as invalid) and `observations`. Stored the way
    /// grid_map's converter writes and insists on reading back: column-major (Eigen's
    /// order), dim[0] "column_index", dim[1] "row_index", `data[c * rows + r]`, with rows
    /// along x and columns along y, and index (0, 0) the cell at max x, max y.
    pub fn grid_map(&self, stamp_ns: u64, frame: &str) -> Vec<u8> {
        let (rows, cols) = (self.width, self.height);
        let (length_x, length_y) = (rows as f64 * self.resolution, cols as f64 * self.resolution);
        let mut w = CdrWriter::default();
        write_time(&mut w, stamp_ns).string(frame);
        w.f64(self.resolution).f64(length_x).f64(length_y);
        w.f64(self.origin_x + length_x / 2.0)
            .f64(self.origin_y + length_y / 2.0)
            .f64(0.0); // pose position: the window's centre
        w.f64(0.0).f64(0.0).f64(0.0).f64(1.0); // pose orientation (grid_map ignores it)
        w.u32(GRID_MAP_LAYERS.len() as u32);
        for l in GRID_MAP_LAYERS {
            w.string(l);
        }
        w.u32(1).string(GRID_MAP_LAYERS[0]); // basic_layers
        // grid_map index (r, c) is OccupancyGrid cell (i, j) = (width-1-r, height-1-c)
        let layer = |v: &dyn Fn(usize) -> f32| -> Vec<f32> {
            let mut out = Vec::with_capacity((rows * cols) as usize);
            for c in 0..cols {
                for r in 0..rows {
                    let (i, j) = (rows - 1 - r, cols - 1 - c);
                    out.push(v((j * rows + i) as usize));
                }
            }
            out
        };
        // a grid read back from an OccupancyGrid has only its rounded cost
        let cost = layer(&|k| {
            let c = self
                .cost
                .get(k)
                .copied()
                .unwrap_or(self.data[k] as f32 / 100.0);
            if c < 0.0 { f32::NAN } else { c }
        });
        let seen = layer(&|k| self.observations.get(k).map_or(0.0, |&n| n as f32));
        w.u32(2);
        for values in [cost, seen] {
            w.u32(2)
                .string("column_index")
                .u32(cols)
                .u32(rows * cols)
                .string("row_index")
                .u32(rows)
                .u32(rows);
            w.u32(0); // data_offset
            w.f32_seq(&values);
        }
        w.u16(0).u16(0); // outer_start_index, inner_start_index
        w.buf
    }

    /// Read an OccupancyGrid back (the grid and its header; it carries no `cost` or
    /// `observations`, which come back empty).
    pub fn decode(data: &[u8], what: &str) -> Result<(Grid, Header)> {
        let mut r = CdrReader::new(data, what)?;
        let h = header(&mut r)?;
        let (_sec, _nsec) = (r.i32()?, r.u32()?);
        let resolution = r.f32()? as f64;
        let (width, height) = (r.u32()?, r.u32()?);
        let (origin_x, origin_y, _z) = (r.f64()?, r.f64()?, r.f64()?);
        let _q = r.f64_array::<4>()?;
        let cells = r.bytes()?;
        if cells.len() as u64 != width as u64 * height as u64 {
            return Err(r.error(&format!(
                "{} cells for a {width}x{height} grid",
                cells.len()
            )));
        }
        let grid = Grid {
            width,
            height,
            resolution,
            origin_x,
            origin_y,
            data: cells.iter().map(|&b| b as i8).collect(),
            cost: vec![],
            observations: vec![],
        };
        Ok((grid, h))
    }

    /// A picture (RGB8, north up: +y at the top): unknown grey, cost from blue (0) to red
    /// (100), the base's cell in black.
    pub fn picture(&self, base: Option<DVec3>) -> crate::features::preprocess::RgbImage {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut data = vec![0u8; w * h * 3];
        for j in 0..h {
            for i in 0..w {
                let v = self.data[j * w + i];
                let px = if v < 0 {
                    [128, 128, 128]
                } else {
                    let t = v as f32 / 100.0;
                    [(255.0 * t) as u8, 40, (255.0 * (1.0 - t)) as u8]
                };
                let row = h - 1 - j;
                data[(row * w + i) * 3..(row * w + i) * 3 + 3].copy_from_slice(&px);
            }
        }
        if let Some(b) = base {
            let (i, j) = (
                ((b.x - self.origin_x) / self.resolution) as isize,
                ((b.y - self.origin_y) / self.resolution) as isize,
            );
            for dj in -1..=1 {
                for di in -1..=1 {
                    let (x, y) = (i + di, j + dj);
                    if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                        let row = h - 1 - y as usize;
                        data[(row * w + x as usize) * 3..(row * w + x as usize) * 3 + 3]
                            .copy_from_slice(&[0, 0, 0]);
                    }
                }
            }
        }
        crate::features::preprocess::RgbImage {
            width: w,
            height: h,
            data,
        }
    }
}
