//! `stepp synth`: synthetic walks, the project's answer to the paper's Unreal plugin. A
//! procedural outdoor scene (a trail through grass, boxes, posts, trees and water) is ray
//! cast on the CPU from a camera carried at human height along the trail, and written as a
//! ROS 2 MCAP with RGB, aligned depth (16UC1), CameraInfo, Odometry, TF and a ground-truth
//! traversability mask per frame. Deterministic for a seed. Optionally the depth comes from
//! a camera of its own, as a RealSense's `depth/image_rect_raw` (`SynthDepth::Raw`), and the
//! scene can be bare flat ground (`flat`).

use std::io::{Seek, Write};
use std::path::Path;

use glam::{DQuat, DVec3};

use super::geometry::{Rigid, optical_in_body};
use super::messages::{CameraInfo, Header, Image, Odometry, Pose, TfMessage, TransformStamped};
use super::schemas;
use crate::error::{Error, Result};

#[derive(Clone, Debug)]
pub struct SynthConfig {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub seed: u64,
    /// Image rate, Hz; odometry runs at three times this.
    pub rate: f64,
    pub speed: f64,
    pub camera_height: f64,
    /// Downward pitch of the camera, degrees.
    pub pitch_deg: f64,
    /// Where the depth comes from: the colour camera's (aligned) or a camera of its own.
    pub depth: SynthDepth,
    /// Bare ground: no boxes, posts or trees (trail, grass and water, all at z = 0).
    pub flat: bool,
    /// A second, backward-looking camera (`rear_in_base`): its colour image, aligned depth
    /// and CameraInfo on `REAR_IMAGE_TOPIC`, `REAR_DEPTH_TOPIC` and `REAR_INFO_TOPIC`, in
    /// `REAR_FRAME`, at the front camera's stamps.
    pub rear: bool,
}

/// The depth camera of a synthetic walk.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SynthDepth {
    /// Depth aligned to the colour camera: its frame, size and intrinsics, on `DEPTH_TOPIC`.
    #[default]
    Aligned,
    /// A depth camera of its own, as a RealSense's: 4/5 of the colour size (256x192 beside
    /// 320x240), a wider field of view, another principal point (`raw_depth_camera`), 5 cm
    /// to the colour camera's right, in `RAW_DEPTH_FRAME` (static TF from the colour
    /// optical frame), its image on `RAW_DEPTH_TOPIC` and its CameraInfo on
    /// `RAW_DEPTH_INFO_TOPIC`.
    Raw,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            frames: 64,
            width: 320,
            height: 240,
            seed: 1,
            rate: 10.0,
            speed: 1.2,
            camera_height: 1.6,
            pitch_deg: 18.0,
            depth: SynthDepth::Aligned,
            flat: false,
            rear: false,
        }
    }
}

pub const IMAGE_TOPIC: &str = "/camera/image_raw";
pub const DEPTH_TOPIC: &str = "/camera/depth/image_raw";
pub const INFO_TOPIC: &str = "/camera/camera_info";
pub const ODOM_TOPIC: &str = "/odom";
/// The colour camera's optical frame.
pub const CAMERA_FRAME: &str = "camera_optical";
/// `SynthConfig::rear`'s camera: its topics (image_transport's layout: the CameraInfo
/// beside the image) and optical frame.
pub const REAR_IMAGE_TOPIC: &str = "/rear/image_raw";
pub const REAR_DEPTH_TOPIC: &str = "/rear/depth/image_raw";
pub const REAR_INFO_TOPIC: &str = "/rear/camera_info";
pub const REAR_FRAME: &str = "rear_optical";
/// `SynthDepth::Raw`: the depth camera's image, CameraInfo and optical frame.
pub const RAW_DEPTH_TOPIC: &str = "/camera/depth/image_rect_raw";
pub const RAW_DEPTH_INFO_TOPIC: &str = "/camera/depth/camera_info";
pub const RAW_DEPTH_FRAME: &str = "camera_depth_optical_frame";
pub const MASK_TOPIC: &str = "/ground_truth/traversable";
/// Per-pixel scene classes (mono8), for per-class evaluation: see `Class`.
pub const CLASS_TOPIC: &str = "/ground_truth/class";

/// What a synthetic pixel shows (the values of `CLASS_TOPIC`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Class {
    Sky = 0,
    Trail = 1,
    Grass = 2,
    Water = 3,
    Box = 4,
    Post = 5,
    Tree = 6,
}

impl Class {
    pub const ALL: [Class; 7] = [
        Class::Sky,
        Class::Trail,
        Class::Grass,
        Class::Water,
        Class::Box,
        Class::Post,
        Class::Tree,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Class::Sky => "sky",
            Class::Trail => "trail",
            Class::Grass => "grass",
            Class::Water => "water",
            Class::Box => "box",
            Class::Post => "post",
            Class::Tree => "tree",
        }
    }
    pub fn from_u8(v: u8) -> Option<Class> {
        Class::ALL.get(v as usize).copied()
    }
}

const TRAIL_HALF_WIDTH: f64 = 0.6;

/// The trail's centre line y(x) and its slope.
fn trail(x: f64) -> (f64, f64) {
    (
        1.2 * (x / 6.0).sin() + 0.4 * (x / 2.3).sin(),
        0.2 * (x / 6.0).cos() + 0.4 / 2.3 * (x / 2.3).cos(),
    )
}

fn hash(seed: u64, a: i64, b: i64) -> f64 {
    let mut z = seed
        ^ (a as u64).wrapping_mul(0x9E3779B97F4A7C15)
        ^ (b as u64).wrapping_mul(0xC2B2AE3D27D4EB4F);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
    ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1).
fn noise(seed: u64, x: f64, y: f64) -> f64 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = (x - xi, y - yi);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (a, b) = (xi as i64, yi as i64);
    let v00 = hash(seed, a, b);
    let v10 = hash(seed, a + 1, b);
    let v01 = hash(seed, a, b + 1);
    let v11 = hash(seed, a + 1, b + 1);
    let top = v00 + (v10 - v00) * s(fx);
    let bot = v01 + (v11 - v01) * s(fx);
    top + (bot - top) * s(fy)
}

#[derive(Clone, Copy)]
enum Shape {
    Box {
        min: DVec3,
        max: DVec3,
    },
    /// vertical cylinder on the ground
    Cylinder {
        x: f64,
        y: f64,
        r: f64,
        h: f64,
    },
    Sphere {
        c: DVec3,
        r: f64,
    },
}

#[derive(Clone, Copy)]
struct Object {
    shape: Shape,
    colour: [f64; 3],
    class: Class,
}

struct Scene {
    objects: Vec<Object>,
    /// water pools: (x, y, radius)
    pools: Vec<(f64, f64, f64)>,
    seed: u64,
}

impl Scene {
    /// `flat`: the same ground with nothing standing on it.
    fn new(seed: u64, length: f64, flat: bool) -> Scene {
        let mut objects = vec![];
        let mut pools = vec![];
        let mut i = 0;
        let mut x = 2.0;
        while x < length + 20.0 {
            let r = |k: i64| hash(seed, i, k);
            let side = if r(0) < 0.5 { -1.0 } else { 1.0 };
            let off = 1.6 + 3.0 * r(1);
            let (ty, _) = trail(x);
            let y = ty + side * off;
            match (r(2) * 4.0) as u32 {
                0 => {
                    let s = 0.3 + 0.5 * r(3);
                    objects.push(Object {
                        shape: Shape::Box {
                            min: DVec3::new(x - s, y - s, 0.0),
                            max: DVec3::new(x + s, y + s, 0.4 + 0.8 * r(4)),
                        },
                        colour: [0.45, 0.45, 0.5],
                        class: Class::Box,
                    });
                }
                1 => objects.push(Object {
                    shape: Shape::Cylinder {
                        x,
                        y,
                        r: 0.06,
                        h: 1.2,
                    },
                    colour: [0.25, 0.18, 0.12],
                    class: Class::Post,
                }),
                2 => {
                    let h = 1.5 + 1.5 * r(5);
                    objects.push(Object {
                        shape: Shape::Cylinder { x, y, r: 0.15, h },
                        colour: [0.35, 0.22, 0.1],
                        class: Class::Tree,
                    });
                    objects.push(Object {
                        shape: Shape::Sphere {
                            c: DVec3::new(x, y, h + 0.6),
                            r: 1.0,
                        },
                        colour: [0.1, 0.4, 0.12],
                        class: Class::Tree,
                    });
                }
                _ => pools.push((x, ty + side * (1.4 + 1.5 * r(6)), 0.5 + 0.6 * r(7))),
            }
            x += 1.0 + 1.5 * r(8);
            i += 1;
        }
        if flat {
            objects.clear();
        }
        Scene {
            objects,
            pools,
            seed,
        }
    }

    /// What stands on the ground at (x, y): an object's footprint, else water, trail or
    /// grass (tree canopies overhang: their footprint is the trunk).
    fn ground_class(&self, x: f64, y: f64) -> Class {
        for ob in &self.objects {
            let inside = match ob.shape {
                Shape::Box { min, max } => {
                    (min.x..=max.x).contains(&x) && (min.y..=max.y).contains(&y)
                }
                Shape::Cylinder {
                    x: cx, y: cy, r, ..
                } => (x - cx).powi(2) + (y - cy).powi(2) <= r * r,
                Shape::Sphere { .. } => false,
            };
            if inside {
                return ob.class;
            }
        }
        if self
            .pools
            .iter()
            .any(|&(px, py, r)| (x - px).powi(2) + (y - py).powi(2) < r * r)
        {
            Class::Water
        } else if (y - trail(x).0).abs() < TRAIL_HALF_WIDTH {
            Class::Trail
        } else {
            Class::Grass
        }
    }

    /// (colour, hit distance along the ray, class)
    fn trace(&self, o: DVec3, d: DVec3) -> ([f64; 3], f64, Class) {
        let mut best = (f64::INFINITY, [0.0; 3], Class::Sky);
        if d.z < -1e-9 {
            let t = -o.z / d.z;
            let p = o + d * t;
            let (ty, _) = trail(p.x);
            let on_trail = (p.y - ty).abs() < TRAIL_HALF_WIDTH;
            let pool = self
                .pools
                .iter()
                .any(|&(x, y, r)| (p.x - x).powi(2) + (p.y - y).powi(2) < r * r);
            let n = noise(self.seed, p.x * 4.0, p.y * 4.0);
            let fine = noise(self.seed ^ 7, p.x * 20.0, p.y * 20.0);
            let c = if pool {
                [0.12, 0.25 + 0.1 * n, 0.55 + 0.1 * n]
            } else if on_trail {
                [
                    0.55 + 0.15 * n + 0.1 * fine,
                    0.42 + 0.1 * n,
                    0.28 + 0.08 * fine,
                ]
            } else {
                [
                    0.2 + 0.1 * fine,
                    0.45 + 0.2 * n + 0.1 * fine,
                    0.12 + 0.05 * n,
                ]
            };
            let class = if pool {
                Class::Water
            } else if on_trail {
                Class::Trail
            } else {
                Class::Grass
            };
            best = (t, c, class);
        }
        for ob in &self.objects {
            let t = match ob.shape {
                Shape::Box { min, max } => {
                    let inv = DVec3::ONE / d;
                    let (t0, t1) = ((min - o) * inv, (max - o) * inv);
                    let (tn, tf) = (t0.min(t1).max_element(), t0.max(t1).min_element());
                    (tn <= tf && tn > 0.0).then_some(tn)
                }
                Shape::Cylinder { x, y, r, h } => {
                    let (ox, oy) = (o.x - x, o.y - y);
                    let a = d.x * d.x + d.y * d.y;
                    let b = 2.0 * (ox * d.x + oy * d.y);
                    let c = ox * ox + oy * oy - r * r;
                    let disc = b * b - 4.0 * a * c;
                    (a > 1e-12 && disc >= 0.0)
                        .then(|| (-b - disc.sqrt()) / (2.0 * a))
                        .filter(|&t| t > 0.0 && (0.0..=h).contains(&(o.z + d.z * t)))
                }
                Shape::Sphere { c, r } => {
                    let oc = o - c;
                    let b = oc.dot(d);
                    let disc = b * b - (oc.length_squared() - r * r);
                    (disc >= 0.0).then(|| -b - disc.sqrt()).filter(|&t| t > 0.0)
                }
            };
            if let Some(t) = t.filter(|&t| t < best.0) {
                let shade =
                    0.8 + 0.2 * noise(self.seed ^ 3, (o.x + d.x * t) * 8.0, (o.z + d.z * t) * 8.0);
                best = (t, ob.colour.map(|v| v * shade), ob.class);
            }
        }
        if best.0.is_infinite() {
            let s = d.z.max(0.0);
            return (
                [0.6 + 0.2 * s, 0.75 + 0.15 * s, 0.95],
                f64::INFINITY,
                Class::Sky,
            );
        }
        (best.1, best.0, best.2)
    }
}

/// The scene's ground-truth map: what stands at (x, y) in `odom` of the walk `cfg` makes
/// (for checking costmaps and drawing their pictures).
pub fn ground_class(cfg: &SynthConfig) -> impl Fn(f64, f64) -> Class + use<> {
    let scene = Scene::new(cfg.seed, scene_length(cfg), cfg.flat);
    move |x, y| scene.ground_class(x, y)
}

/// How far the scene reaches: the walk and the future path of its last frame.
fn scene_length(cfg: &SynthConfig) -> f64 {
    cfg.speed * (cfg.frames as f64 + 45.0) / cfg.rate
}

/// Pose of the walker's base (on the ground, facing along the trail) at time t.
fn base_pose(cfg: &SynthConfig, t: f64) -> Rigid {
    let x = cfg.speed * t;
    let (y, slope) = trail(x);
    Rigid {
        rotation: DQuat::from_rotation_z(slope.atan()),
        translation: DVec3::new(x, y, 0.0),
    }
}

/// base_T_camera-optical: up by the camera height, pitched down.
pub fn camera_in_base(cfg: &SynthConfig) -> Rigid {
    Rigid {
        rotation: DQuat::from_rotation_y(cfg.pitch_deg.to_radians()) * optical_in_body(),
        translation: DVec3::new(0.0, 0.0, cfg.camera_height),
    }
}

/// base_T_rear-optical: the front camera turned to look back (half a turn about the
/// base's z axis), 20 cm behind the base.
pub fn rear_in_base(cfg: &SynthConfig) -> Rigid {
    let front = camera_in_base(cfg);
    Rigid {
        rotation: DQuat::from_rotation_z(std::f64::consts::PI) * front.rotation,
        translation: DVec3::new(-0.2, 0.0, cfg.camera_height),
    }
}

pub fn intrinsics(cfg: &SynthConfig) -> (f64, f64, f64, f64) {
    let f = cfg.width as f64 * 0.78;
    (f, f, cfg.width as f64 / 2.0, cfg.height as f64 / 2.0)
}

/// `SynthDepth::Raw`'s depth camera: its size (4/5 of the colour camera's, at least 16x16)
/// and intrinsics (fx, fy, cx, cy): focal length 0.66 of its width (74 degrees across,
/// against the colour camera's 65), the principal point 3% of the width right of the
/// centre and 2% of the height below it. Projected as if aligned (the colour camera's
/// intrinsics) its view of flat ground lands up to 12 cm off it, median 5 cm: the
/// RealSense case of the issue.
pub fn raw_depth_camera(cfg: &SynthConfig) -> ((u32, u32), (f64, f64, f64, f64)) {
    let (w, h) = ((cfg.width * 4 / 5).max(16), (cfg.height * 4 / 5).max(16));
    let f = w as f64 * 0.66;
    ((w, h), (f, f, w as f64 * 0.53, h as f64 * 0.52))
}

/// `SynthDepth::Raw`: the depth camera's optical frame in the colour camera's
/// (colour_T_depth): 5 cm along the colour camera's x axis (to its right), not rotated.
pub fn raw_depth_in_colour() -> Rigid {
    Rigid {
        rotation: DQuat::IDENTITY,
        translation: DVec3::new(0.05, 0.0, 0.0),
    }
}

/// Millimetre z-depth (16UC1; 0 where nothing is hit within 65 m) seen from `pose` with
/// pinhole intrinsics (fx, fy, cx, cy), as `render_in` renders the aligned depth.
fn render_depth(
    scene: &Scene,
    pose: &Rigid,
    (w, h): (u32, u32),
    (fx, fy, cx, cy): (f64, f64, f64, f64),
) -> Vec<u16> {
    let (w, h) = (w as usize, h as usize);
    let mut out = vec![0; w * h];
    for v in 0..h {
        for u in 0..w {
            let dir_cam = DVec3::new((u as f64 + 0.5 - cx) / fx, (v as f64 + 0.5 - cy) / fy, 1.0);
            let d = (pose.rotation * dir_cam).normalize();
            let (_, dist, _) = scene.trace(pose.translation, d);
            let z = dist / dir_cam.length();
            out[v * w + u] = if z.is_finite() && z < 65.0 {
                (z * 1000.0).round() as u16
            } else {
                0
            };
        }
    }
    out
}

fn pose_msg(r: &Rigid) -> Pose {
    let q = r.rotation;
    Pose {
        position: r.translation.to_array(),
        orientation: [q.x, q.y, q.z, q.w],
    }
}

/// One rendered frame: RGB, depth in mm, ground-truth mask (255 = traversable) and class.
pub struct Rendered {
    pub rgb: Vec<u8>,
    pub depth_mm: Vec<u16>,
    pub mask: Vec<u8>,
    pub class: Vec<u8>,
}

/// The scene at time t through the camera at `in_base` (base_T_optical).
fn render_in(scene: &Scene, cfg: &SynthConfig, t: f64, in_base: &Rigid) -> Rendered {
    let cam = base_pose(cfg, t).then_after(in_base);
    let (fx, fy, cx, cy) = intrinsics(cfg);
    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let mut out = Rendered {
        rgb: vec![0; w * h * 3],
        depth_mm: vec![0; w * h],
        mask: vec![0; w * h],
        class: vec![0; w * h],
    };
    for v in 0..h {
        for u in 0..w {
            let dir_cam = DVec3::new((u as f64 + 0.5 - cx) / fx, (v as f64 + 0.5 - cy) / fy, 1.0);
            let d = (cam.rotation * dir_cam).normalize();
            let (c, dist, class) = scene.trace(cam.translation, d);
            let i = v * w + u;
            for (o, v) in out.rgb[i * 3..i * 3 + 3].iter_mut().zip(c) {
                *o = (v.clamp(0.0, 1.0) * 255.0) as u8;
            }
            // z-depth in the optical frame: distance times the cosine to the optical axis
            let z = dist / dir_cam.length();
            out.depth_mm[i] = if z.is_finite() && z < 65.0 {
                (z * 1000.0).round() as u16
            } else {
                0
            };
            out.mask[i] = if class == Class::Trail { 255 } else { 0 };
            out.class[i] = class as u8;
        }
    }
    out
}

/// Render a walk and write it as a ROS 2 MCAP, atomically.
pub fn write_walk(path: &Path, cfg: &SynthConfig, mut progress: impl FnMut(usize)) -> Result<()> {
    if cfg.frames == 0 || cfg.width < 16 || cfg.height < 16 {
        return Err(Error::Input(
            "synth needs at least 1 frame of at least 16x16 pixels".into(),
        ));
    }
    let tmp = crate::io::temporary(path);
    let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let res = write_to(
        std::io::BufWriter::new(file),
        cfg,
        mcap::WriteOptions::new(),
        &mut progress,
    );
    match res {
        Ok(()) => std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e)),
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// One frame's camera messages, encoded: colour, depth (16UC1 mm), the traversability
/// mask, the class image and the CameraInfo; with a depth camera of its own, the depth is
/// its image and `depth_info` its CameraInfo.
struct CameraMessages {
    rgb: Vec<u8>,
    depth: Vec<u8>,
    mask: Vec<u8>,
    class: Vec<u8>,
    info: Vec<u8>,
    depth_info: Option<Vec<u8>>,
}

/// An undistorted camera's CameraInfo (plumb_bob, zero coefficients).
fn camera_info(
    header: &Header,
    (w, h): (u32, u32),
    (fx, fy, cx, cy): (f64, f64, f64, f64),
) -> Vec<u8> {
    CameraInfo {
        header: header.clone(),
        height: h,
        width: w,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
    .encode()
}

/// A 16UC1 image message of millimetre depth.
fn depth_image(header: &Header, (w, h): (u32, u32), mm: &[u16]) -> Vec<u8> {
    Image {
        header: header.clone(),
        height: h,
        width: w,
        encoding: "16UC1".into(),
        is_bigendian: false,
        step: w * 2,
        data: mm.iter().flat_map(|d| d.to_le_bytes()).collect(),
    }
    .encode()
}

/// `rear`: the backward-looking camera's (aligned depth only).
fn camera_messages(
    scene: &Scene,
    cfg: &SynthConfig,
    t: f64,
    stamp: u64,
    rear: bool,
) -> CameraMessages {
    let (in_base, frame) = match rear {
        false => (camera_in_base(cfg), CAMERA_FRAME),
        true => (rear_in_base(cfg), REAR_FRAME),
    };
    let r = render_in(scene, cfg, t, &in_base);
    let (w, h) = (cfg.width, cfg.height);
    let header = Header {
        stamp_ns: stamp,
        frame_id: frame.into(),
    };
    let img = |enc: &str, step: u32, data: Vec<u8>| {
        Image {
            header: header.clone(),
            height: h,
            width: w,
            encoding: enc.into(),
            is_bigendian: false,
            step,
            data,
        }
        .encode()
    };
    let mut m = CameraMessages {
        rgb: img("rgb8", w * 3, r.rgb),
        depth: depth_image(&header, (w, h), &r.depth_mm),
        mask: img("mono8", w, r.mask),
        class: img("mono8", w, r.class),
        info: camera_info(&header, (w, h), intrinsics(cfg)),
        depth_info: None,
    };
    if cfg.depth == SynthDepth::Raw && !rear {
        let pose = base_pose(cfg, t)
            .then_after(&camera_in_base(cfg))
            .then_after(&raw_depth_in_colour());
        let (size, k) = raw_depth_camera(cfg);
        let header = Header {
            stamp_ns: stamp,
            frame_id: RAW_DEPTH_FRAME.into(),
        };
        m.depth = depth_image(&header, size, &render_depth(scene, &pose, size, k));
        m.depth_info = Some(camera_info(&header, size, k));
    }
    m
}

/// A synthetic walk as MCAP bytes in memory, written with `options` (chunking, compression).
pub fn walk_bytes(cfg: &SynthConfig, options: mcap::WriteOptions) -> Result<Vec<u8>> {
    let mut buf = std::io::Cursor::new(Vec::new());
    write_to(&mut buf, cfg, options, &mut |_| {})?;
    Ok(buf.into_inner())
}

fn write_to<W: Write + Seek>(
    w: W,
    cfg: &SynthConfig,
    options: mcap::WriteOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<()> {
    let mcap_err = |e: mcap::McapError| {
        Error::Input(format!("writing MCAP: {}", crate::error::with_causes(&e)))
    };
    let mut out = options.create(w).map_err(mcap_err)?;
    let schema = |out: &mut mcap::Writer<W>, name: &str, text: String| {
        out.add_schema(name, "ros2msg", text.as_bytes())
    };
    let image_s = schema(&mut out, Image::SCHEMA, schemas::image()).map_err(mcap_err)?;
    let info_s = schema(&mut out, CameraInfo::SCHEMA, schemas::camera_info()).map_err(mcap_err)?;
    let odom_s = schema(&mut out, Odometry::SCHEMA, schemas::odometry()).map_err(mcap_err)?;
    let tf_s = schema(&mut out, TfMessage::SCHEMA, schemas::tf_message()).map_err(mcap_err)?;
    let meta = std::collections::BTreeMap::new();
    let ch =
        |out: &mut mcap::Writer<W>, topic: &str, s: u16| out.add_channel(s, topic, "cdr", &meta);
    let image_c = ch(&mut out, IMAGE_TOPIC, image_s).map_err(mcap_err)?;
    let raw = cfg.depth == SynthDepth::Raw;
    let depth_topic = if raw { RAW_DEPTH_TOPIC } else { DEPTH_TOPIC };
    let depth_c = ch(&mut out, depth_topic, image_s).map_err(mcap_err)?;
    let mask_c = ch(&mut out, MASK_TOPIC, image_s).map_err(mcap_err)?;
    let class_c = ch(&mut out, CLASS_TOPIC, image_s).map_err(mcap_err)?;
    let info_c = ch(&mut out, INFO_TOPIC, info_s).map_err(mcap_err)?;
    let odom_c = ch(&mut out, ODOM_TOPIC, odom_s).map_err(mcap_err)?;
    let tf_c = ch(&mut out, "/tf", tf_s).map_err(mcap_err)?;
    let tf_static_c = ch(&mut out, "/tf_static", tf_s).map_err(mcap_err)?;
    let depth_info_c = match raw {
        true => Some(ch(&mut out, RAW_DEPTH_INFO_TOPIC, info_s).map_err(mcap_err)?),
        false => None,
    };
    let rear_c = match cfg.rear {
        true => Some([
            ch(&mut out, REAR_IMAGE_TOPIC, image_s).map_err(mcap_err)?,
            ch(&mut out, REAR_DEPTH_TOPIC, image_s).map_err(mcap_err)?,
            ch(&mut out, REAR_INFO_TOPIC, info_s).map_err(mcap_err)?,
        ]),
        false => None,
    };
    let mut seq = 0u32;
    let mut put = |out: &mut mcap::Writer<W>, c: u16, t: u64, data: &[u8]| -> Result<()> {
        seq += 1;
        out.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: c,
                sequence: seq,
                log_time: t,
                publish_time: t,
            },
            data,
        )
        .map_err(mcap_err)
    };
    let t0: u64 = 1_700_000_000_000_000_000;
    let hdr = |t: u64, f: &str| Header {
        stamp_ns: t,
        frame_id: f.into(),
    };
    let cam = camera_in_base(cfg);
    let mut statics = vec![TransformStamped {
        header: hdr(t0, "base_link"),
        child_frame_id: CAMERA_FRAME.into(),
        transform: pose_msg(&cam),
    }];
    if cfg.rear {
        statics.push(TransformStamped {
            header: hdr(t0, "base_link"),
            child_frame_id: REAR_FRAME.into(),
            transform: pose_msg(&rear_in_base(cfg)),
        });
    }
    if raw {
        statics.push(TransformStamped {
            header: hdr(t0, CAMERA_FRAME),
            child_frame_id: RAW_DEPTH_FRAME.into(),
            transform: pose_msg(&raw_depth_in_colour()),
        });
    }
    let tf_static = TfMessage {
        transforms: statics,
    };
    put(&mut out, tf_static_c, t0, &tf_static.encode())?;
    let scene = Scene::new(cfg.seed, scene_length(cfg), cfg.flat);
    let odom_dt = 1.0 / (3.0 * cfg.rate);
    // odometry covers the frames and the 40 future frames of the last one
    let odom_n = ((cfg.frames + 41) as f64 / cfg.rate / odom_dt) as usize;
    // Odometry and the matching dynamic TF at three times the image rate.
    let odom_at = |i: usize| {
        let to = i as f64 * odom_dt;
        let stamp = t0 + (to * 1e9).round() as u64;
        let pose = pose_msg(&base_pose(cfg, to));
        let odom = Odometry {
            header: hdr(stamp, "odom"),
            child_frame_id: "base_link".into(),
            pose,
        }
        .encode();
        let tf = TfMessage {
            transforms: vec![TransformStamped {
                header: hdr(stamp, "odom"),
                child_frame_id: "base_link".into(),
                transform: pose,
            }],
        }
        .encode();
        (stamp, odom, tf)
    };
    let mut next_odom = 0usize;
    for f in 0..cfg.frames {
        let t = f as f64 / cfg.rate;
        while next_odom <= odom_n && next_odom as f64 * odom_dt <= t + 1e-9 {
            let (stamp, odom, tf) = odom_at(next_odom);
            put(&mut out, odom_c, stamp, &odom)?;
            put(&mut out, tf_c, stamp, &tf)?;
            next_odom += 1;
        }
        let stamp = t0 + (t * 1e9).round() as u64;
        let m = camera_messages(&scene, cfg, t, stamp, false);
        for (c, data) in [
            (image_c, m.rgb),
            (depth_c, m.depth),
            (mask_c, m.mask),
            (class_c, m.class),
            (info_c, m.info),
        ] {
            put(&mut out, c, stamp, &data)?;
        }
        if let (Some(c), Some(data)) = (depth_info_c, m.depth_info) {
            put(&mut out, c, stamp, &data)?;
        }
        if let Some([image_c, depth_c, info_c]) = rear_c {
            let r = camera_messages(&scene, cfg, t, stamp, true);
            for (c, data) in [(image_c, r.rgb), (depth_c, r.depth), (info_c, r.info)] {
                put(&mut out, c, stamp, &data)?;
            }
        }
        progress(f + 1);
    }
    // the rest of the odometry (future poses of the last frames)
    while next_odom <= odom_n {
        let (stamp, odom, tf) = odom_at(next_odom);
        put(&mut out, odom_c, stamp, &odom)?;
        put(&mut out, tf_c, stamp, &tf)?;
        next_odom += 1;
    }
    out.finish().map_err(mcap_err)?;
    Ok(())
}
