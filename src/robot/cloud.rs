//! Depth projection (the paper's Sec. III-E): the depth image back-projected (aligned
//! depth with the colour camera's intrinsics; a depth camera of its own with its own, then
//! reprojected into the colour camera), each point given its cost from the cost image,
//! moved to `odom` through the camera pose, filtered by range and height, voxelised, and
//! remembered for a while after it leaves the field of view (the feature the authors left
//! unfinished).

use std::collections::HashMap;

use glam::DVec3;

use crate::data::frames::Depth;
use crate::data::geometry::{Camera, Rigid};
use crate::engine::CostFrame;
use crate::error::{Error, Result};

/// Filters and memory, from the TOML config (`[cloud]`); defaults documented in the README.
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CloudConfig {
    /// Horizontal distance from the base below which points are dropped, m (the paper: 2.0).
    pub min_range: f64,
    pub max_range: f64,
    /// Points higher than the base plus this are dropped, m.
    pub max_height: f64,
    /// Voxel edge, m; each voxel keeps its most recent observation.
    pub voxel: f64,
    /// How long points out of view are remembered, s.
    pub decay_s: f64,
    /// Remembered points farther than this from the base are dropped, m.
    pub clearing_distance: f64,
    /// "latest" (the newest observation of a voxel wins) or "max" (the highest cost wins).
    pub voxel_cost: String,
}

impl Default for CloudConfig {
    fn default() -> Self {
        CloudConfig {
            min_range: 2.0,
            max_range: 5.0,
            max_height: 0.5,
            voxel: 0.1,
            decay_s: 8.0,
            clearing_distance: 10.0,
            voxel_cost: "latest".into(),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CostPoint {
    /// Position in `odom`.
    pub p: DVec3,
    pub cost: f32,
    pub stamp_ns: u64,
}

/// Intrinsics rescaled to another image size (depth at a different resolution than RGB).
/// A camera of no pixels (which `Camera::check` refuses at the edge) scales by 1, never
/// by infinity.
pub fn scale_camera(cam: &Camera, w: usize, h: usize) -> Camera {
    let ratio = |to: usize, from: u32| {
        if from == 0 {
            1.0
        } else {
            to as f64 / from as f64
        }
    };
    let (sx, sy) = (ratio(w, cam.width), ratio(h, cam.height));
    Camera {
        width: w as u32,
        height: h as u32,
        fx: cam.fx * sx,
        fy: cam.fy * sy,
        cx: cam.cx * sx,
        cy: cam.cy * sy,
        model: cam.model,
        d: cam.d.clone(),
    }
}

/// Back-project every depth pixel with a return into `odom`, with its cost, filtered.
/// `cost` is (cost_h, cost_w) at the RGB camera's resolution; `base` is odom_T_base.
pub fn depth_points(
    depth: &Depth,
    rgb_camera: &Camera,
    cost: &CostFrame,
    odom_t_camera: &Rigid,
    base: &Rigid,
    cfg: &CloudConfig,
    stamp_ns: u64,
) -> Result<Vec<CostPoint>> {
    depth_points_counted(depth, rgb_camera, cost, odom_t_camera, base, cfg, stamp_ns)
        .map(|(points, _)| points)
}

/// `depth_points`, and how many points were dropped for a NaN or infinite cost: a cost
/// that is no number is not "free", so such a point is not given to the planner at all.
pub fn depth_points_counted(
    depth: &Depth,
    rgb_camera: &Camera,
    cost: &CostFrame,
    odom_t_camera: &Rigid,
    base: &Rigid,
    cfg: &CloudConfig,
    stamp_ns: u64,
) -> Result<(Vec<CostPoint>, usize)> {
    let rig = DepthRig::Aligned(rgb_camera);
    cost_points(depth, rig, cost, odom_t_camera, base, cfg, stamp_ns)
        .map(|(points, dropped)| (points, dropped.nonfinite))
}

/// A depth camera of its own (a RealSense's `depth/image_rect_raw`): its intrinsics (from
/// the CameraInfo beside its image, or `--depth-intrinsics`) and its optical frame in the
/// colour camera's (colour_T_depth, from TF at the image's stamp).
#[derive(Clone, Debug, PartialEq)]
pub struct DepthCamera {
    pub camera: Camera,
    pub colour_t_depth: Rigid,
}

/// How a depth image's pixels reach the colour camera, whose cost image they sample.
#[derive(Clone, Copy, Debug)]
pub enum DepthRig<'a> {
    /// The depth is the colour camera's own (the same frame; at any size, the colour
    /// intrinsics rescaled): each depth pixel samples the cost at the same place.
    Aligned(&'a Camera),
    /// A depth camera of its own: each pixel back-projected with its intrinsics, moved into
    /// the colour camera's frame and projected there to find its cost.
    Own {
        depth: &'a DepthCamera,
        colour: &'a Camera,
    },
}

/// Points a projection dropped besides the range and height filters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Dropped {
    /// Their cost was NaN or infinite.
    pub nonfinite: usize,
    /// They passed the filters, but the colour camera does not see them (outside its image
    /// or behind it), so they have no cost (only a depth camera of its own has these).
    pub outside: usize,
}

/// Every depth pixel with a return back-projected into `odom` with its cost, filtered;
/// `cost` is (cost_h, cost_w) at the colour camera's resolution, `odom_t_camera` the colour
/// camera's pose and `base` odom_T_base.
pub fn cost_points(
    depth: &Depth,
    rig: DepthRig,
    cost: &CostFrame,
    odom_t_camera: &Rigid,
    base: &Rigid,
    cfg: &CloudConfig,
    stamp_ns: u64,
) -> Result<(Vec<CostPoint>, Dropped)> {
    if cost.cost.len() != cost.width * cost.height || cost.cost.is_empty() {
        return Err(Error::Input(format!(
            "cost image holds {} values, expected {}x{}",
            cost.cost.len(),
            cost.width,
            cost.height
        )));
    }
    let at = Placing {
        odom_t_camera,
        base,
        cfg,
        stamp_ns,
    };
    Ok(match rig {
        DepthRig::Aligned(rgb_camera) => aligned_points(depth, rgb_camera, cost, &at),
        DepthRig::Own { depth: dc, colour } => reprojected_points(depth, dc, colour, cost, &at),
    })
}

/// Where a frame's points go and which are kept.
struct Placing<'a> {
    odom_t_camera: &'a Rigid,
    base: &'a Rigid,
    cfg: &'a CloudConfig,
    stamp_ns: u64,
}

impl Placing<'_> {
    /// Within the range ring and below the height limit (`p` in `odom`). Said as what is
    /// kept, so that a NaN point (NaN depth, a degenerate camera) fails every comparison
    /// and is dropped: the cloud is published `is_dense`.
    fn keeps(&self, p: DVec3) -> bool {
        let (base, cfg) = (self.base, self.cfg);
        let horizontal = (p - base.translation).truncate().length();
        horizontal >= cfg.min_range
            && horizontal <= cfg.max_range
            && p.z <= base.translation.z + cfg.max_height
    }
}

/// The aligned depth: the colour camera's intrinsics rescaled to the depth's size, and
/// the cost at the same relative place.
fn aligned_points(
    depth: &Depth,
    rgb_camera: &Camera,
    cost: &CostFrame,
    at: &Placing,
) -> (Vec<CostPoint>, Dropped) {
    let (cost_w, cost_h) = (cost.width, cost.height);
    let cost = &cost.cost;
    let cam = scale_camera(rgb_camera, depth.width, depth.height);
    let mut out = Vec::new();
    let mut nonfinite = 0;
    for v in 0..depth.height {
        for u in 0..depth.width {
            let z = depth.metres[v * depth.width + u] as f64;
            if z <= 0.0 {
                continue;
            }
            let p_cam = DVec3::new(
                (u as f64 + 0.5 - cam.cx) / cam.fx * z,
                (v as f64 + 0.5 - cam.cy) / cam.fy * z,
                z,
            );
            let p = at.odom_t_camera.apply(p_cam);
            if !at.keeps(p) {
                continue;
            }
            let cu = ((u * cost_w) / depth.width).min(cost_w - 1);
            let cv = ((v * cost_h) / depth.height).min(cost_h - 1);
            let c = cost[cv * cost_w + cu];
            if !c.is_finite() {
                nonfinite += 1;
                continue;
            }
            out.push(CostPoint {
                p,
                cost: c,
                stamp_ns: at.stamp_ns,
            });
        }
    }
    let dropped = Dropped {
        nonfinite,
        outside: 0,
    };
    (out, dropped)
}

/// A depth camera of its own: each pixel back-projected with the depth camera's intrinsics
/// (rescaled to the image's size; distortion inverted, `Camera::unproject`), moved into the
/// colour camera's optical frame, and given the cost at the colour pixel it projects to
/// (the colour camera's model, distortion included); a point the colour camera does not
/// see has no cost and is dropped and counted.
fn reprojected_points(
    depth: &Depth,
    dc: &DepthCamera,
    colour: &Camera,
    cost: &CostFrame,
    at: &Placing,
) -> (Vec<CostPoint>, Dropped) {
    let (cost_w, cost_h) = (cost.width, cost.height);
    let (sx, sy) = (
        cost_w as f64 / colour.width as f64,
        cost_h as f64 / colour.height as f64,
    );
    let cam = scale_camera(&dc.camera, depth.width, depth.height);
    let mut out = Vec::new();
    let mut dropped = Dropped::default();
    for v in 0..depth.height {
        for u in 0..depth.width {
            let z = depth.metres[v * depth.width + u] as f64;
            if z <= 0.0 {
                continue;
            }
            let (x, y) = cam.unproject(u as f64 + 0.5, v as f64 + 0.5);
            let p_colour = dc.colour_t_depth.apply(DVec3::new(x * z, y * z, z));
            let p = at.odom_t_camera.apply(p_colour);
            if !at.keeps(p) {
                continue;
            }
            let seen = colour
                .project(p_colour, 1e-3)
                .filter(|&(cu, cv)| colour.inside(cu, cv));
            let Some((cu, cv)) = seen else {
                dropped.outside += 1;
                continue;
            };
            let cu = ((cu * sx) as usize).min(cost_w - 1);
            let cv = ((cv * sy) as usize).min(cost_h - 1);
            let c = cost.cost[cv * cost_w + cu];
            if !c.is_finite() {
                dropped.nonfinite += 1;
                continue;
            }
            out.push(CostPoint {
                p,
                cost: c,
                stamp_ns: at.stamp_ns,
            });
        }
    }
    (out, dropped)
}

/// The terrain the planner sees: voxelised points, the newest observation of each voxel,
/// with memory of what is out of view.
#[derive(Default)]
pub struct TerrainMemory {
    /// Each voxel's newest observation and the camera (its index) that made it.
    voxels: HashMap<(i64, i64, i64), (CostPoint, usize)>,
}

impl TerrainMemory {
    pub fn len(&self) -> usize {
        self.voxels.len()
    }
    pub fn is_empty(&self) -> bool {
        self.voxels.is_empty()
    }

    /// Replace what is in view by the new observation, keep the rest while young and near.
    pub fn update(
        &mut self,
        points: &[CostPoint],
        in_view: impl Fn(DVec3) -> bool,
        base: DVec3,
        now_ns: u64,
        cfg: &CloudConfig,
    ) {
        self.update_from(0, points, in_view, base, now_ns, cfg)
    }

    /// `update` with camera `camera`'s observation. Several cameras share one memory: what
    /// a camera sees replaces what is in its view, whichever camera saw it before, so a
    /// voxel two cameras see holds the newer look (the terrain as it is now: a footprint
    /// made since, an object moved); out of its view the other cameras' terrain stays.
    pub fn update_from(
        &mut self,
        camera: usize,
        points: &[CostPoint],
        in_view: impl Fn(DVec3) -> bool,
        base: DVec3,
        now_ns: u64,
        cfg: &CloudConfig,
    ) {
        let decay_ns = (cfg.decay_s * 1e9) as u64;
        self.voxels.retain(|_, (q, _)| {
            !in_view(q.p)
                && now_ns.saturating_sub(q.stamp_ns) <= decay_ns
                && (q.p - base).truncate().length() <= cfg.clearing_distance
        });
        let key = |p: DVec3| {
            (
                (p.x / cfg.voxel).floor() as i64,
                (p.y / cfg.voxel).floor() as i64,
                (p.z / cfg.voxel).floor() as i64,
            )
        };
        let max = cfg.voxel_cost == "max";
        let mut fresh: HashMap<(i64, i64, i64), (CostPoint, usize)> = HashMap::new();
        for &pt in points {
            fresh
                .entry(key(pt.p))
                .and_modify(|(e, _)| {
                    if !max || pt.cost > e.cost {
                        *e = pt;
                    }
                })
                .or_insert((pt, camera));
        }
        self.voxels.extend(fresh);
    }

    /// The cloud, sorted by voxel for a stable output.
    pub fn points(&self) -> Vec<CostPoint> {
        self.points_where(|_| true)
    }

    /// The voxels camera `camera` made the newest observation of, sorted by voxel.
    pub fn points_of(&self, camera: usize) -> Vec<CostPoint> {
        self.points_where(|c| c == camera)
    }

    fn points_where(&self, which: impl Fn(usize) -> bool) -> Vec<CostPoint> {
        let mut v: Vec<_> = self.voxels.iter().filter(|(_, (_, c))| which(*c)).collect();
        v.sort_by_key(|(k, _)| **k);
        v.into_iter().map(|(_, (p, _))| *p).collect()
    }
}

/// `sensor_msgs/PointCloud2` (x, y, z, intensity = cost; float32) in `frame` (the
/// odometry's), CDR encoded.
pub fn pointcloud2(points: &[CostPoint], stamp_ns: u64, frame: &str) -> Vec<u8> {
    let mut w = crate::data::cdr::CdrWriter::default();
    crate::data::messages::write_time(&mut w, stamp_ns).string(frame);
    w.u32(1).u32(points.len() as u32);
    w.u32(4);
    for (i, name) in ["x", "y", "z", "intensity"].iter().enumerate() {
        w.string(name).u32(4 * i as u32).u8(7).u32(1); // FLOAT32, count 1
    }
    w.u8(0); // is_bigendian
    w.u32(16).u32(16 * points.len() as u32);
    let mut data = Vec::with_capacity(points.len() * 16);
    for p in points {
        for v in [p.p.x as f32, p.p.y as f32, p.p.z as f32, p.cost] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    w.bytes(&data);
    w.u8(1); // is_dense
    w.buf
}

/// Decode a PointCloud2 written by `pointcloud2` (x, y, z, intensity).
pub fn decode_pointcloud2(data: &[u8]) -> Result<Vec<[f32; 4]>> {
    let mut r = crate::data::cdr::CdrReader::new(data, "PointCloud2")?;
    crate::data::messages::header(&mut r)?;
    let (_h, _w) = (r.u32()?, r.u32()?);
    let nf = r.seq_len(13)?; // name length, offset, datatype, count
    for _ in 0..nf {
        let (_n, _off, _dt, _c) = (r.string()?, r.u32()?, r.u8()?, r.u32()?);
    }
    let _be = r.u8()?;
    let (step, _row) = (r.u32()?, r.u32()?);
    let bytes = r.bytes()?;
    if step != 16 {
        return Err(Error::Input(format!(
            "PointCloud2 point step {step}, expected 16"
        )));
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|c| [0, 1, 2, 3].map(|i| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().unwrap())))
        .collect())
}

/// ASCII PLY with x, y, z, intensity.
pub fn ply(points: &[CostPoint]) -> Vec<u8> {
    let mut s = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n",
        points.len()
    );
    for p in points {
        s.push_str(&format!(
            "{} {} {} {}\n",
            p.p.x as f32, p.p.y as f32, p.p.z as f32, p.cost
        ));
    }
    s.into_bytes()
}
