//! Future-path projection (the paper's Sec. III-B, Fig. 3): where the walker went next,
//! drawn into the image it saw. For image i, the walker's future positions are moved down
//! to the ground by the camera height, expressed in the camera's optical frame at image
//! i's stamp, projected with the camera model, and kept if in front and inside the image;
//! optionally widened to a footprint and rasterised.

use glam::DVec3;

use super::geometry::{Camera, Rigid};

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Horizon {
    /// The walker's positions at the next n image stamps (the paper: 40).
    Frames(usize),
    /// Positions along the future trajectory up to this many metres walked.
    Metres(f64),
}

#[derive(Clone, Debug, PartialEq)]
pub struct PathConfig {
    pub horizon: Horizon,
    /// Camera height above the ground, m.
    pub camera_height: f64,
    /// Footprint width in metres, 0 = points only.
    pub footprint: f64,
    /// Points closer than this in front of the camera are dropped, m.
    pub z_min: f64,
}

impl Default for PathConfig {
    fn default() -> Self {
        PathConfig {
            horizon: Horizon::Frames(40),
            camera_height: 1.6,
            footprint: 0.3,
            z_min: 0.1,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct FramePath {
    pub stamp_ns: u64,
    /// Projected future ground points, in order, sub-pixel.
    pub points: Vec<[f64; 2]>,
    /// Rasterised footprint pixels [u, v].
    pub pixels: Vec<[u32; 2]>,
}

/// Ground points under the camera's future positions (world frame, z up).
pub fn future_ground_points(
    camera_pose: &dyn Fn(u64) -> Option<Rigid>,
    now: u64,
    future_stamps: &[u64],
    horizon: Horizon,
    height: f64,
) -> Vec<DVec3> {
    let ground = |p: Rigid| p.translation - DVec3::Z * height;
    match horizon {
        Horizon::Frames(n) => future_stamps
            .iter()
            .filter(|&&t| t > now)
            .take(n)
            .filter_map(|&t| camera_pose(t).map(ground))
            .collect(),
        Horizon::Metres(m) => {
            let mut out = vec![];
            let mut walked = 0.0;
            let mut last: Option<DVec3> = camera_pose(now).map(ground);
            for &t in future_stamps.iter().filter(|&&t| t > now) {
                let Some(g) = camera_pose(t).map(ground) else {
                    break;
                };
                if let Some(l) = last {
                    walked += (g - l).truncate().length();
                }
                if walked > m {
                    break;
                }
                out.push(g);
                last = Some(g);
            }
            out
        }
    }
}

/// Ground points under the camera's past positions, oldest first: the horizon's stamps (or
/// metres) before `now`, as `future_ground_points` takes them after it.
pub fn past_ground_points(
    camera_pose: &dyn Fn(u64) -> Option<Rigid>,
    now: u64,
    stamps: &[u64],
    horizon: Horizon,
    height: f64,
) -> Vec<DVec3> {
    let ground = |p: Rigid| p.translation - DVec3::Z * height;
    let mut out = vec![];
    let mut walked = 0.0;
    let mut last: Option<DVec3> = camera_pose(now).map(ground);
    for &t in stamps.iter().rev().filter(|&&t| t < now) {
        if let Horizon::Frames(n) = horizon
            && out.len() >= n
        {
            break;
        }
        let Some(g) = camera_pose(t).map(ground) else {
            break;
        };
        if let (Horizon::Metres(m), Some(l)) = (horizon, last) {
            walked += (g - l).truncate().length();
            if walked > m {
                break;
            }
        }
        out.push(g);
        last = Some(g);
    }
    out.reverse();
    out
}

/// The pixels the footprint's quads can cover, clipped to the image: columns
/// `x0..x0 + w`, rows `y0..y0 + h`. Its mask is this big, not the image's: a camera's
/// size (from a message) sets no allocation or scan here.
struct Window {
    x0: i64,
    y0: i64,
    w: usize,
    h: usize,
}

impl Window {
    fn around(quads: &[Vec<(f64, f64)>], w: u32, h: u32) -> Option<Window> {
        let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in quads.iter().flatten() {
            (xmin, xmax, ymin, ymax) = (xmin.min(x), xmax.max(x), ymin.min(y), ymax.max(y));
        }
        let x0 = (xmin - 0.5).ceil().max(0.0) as i64;
        let x1 = (xmax - 0.5).floor().min(w as f64 - 1.0) as i64;
        let y0 = (ymin - 0.5).ceil().max(0.0) as i64;
        let y1 = (ymax - 0.5).floor().min(h as f64 - 1.0) as i64;
        (x1 >= x0 && y1 >= y0).then(|| Window {
            x0,
            y0,
            w: (x1 - x0 + 1) as usize,
            h: (y1 - y0 + 1) as usize,
        })
    }
}

/// Fill a convex polygon (pixel centres inside) into `mask` (the window's pixels).
fn fill_convex(poly: &[(f64, f64)], win: &Window, mask: &mut [bool]) {
    let (ymin, ymax) = poly
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let (wx1, wy1) = (win.x0 + win.w as i64 - 1, win.y0 + win.h as i64 - 1);
    let y0 = ((ymin - 0.5).ceil() as i64).max(win.y0);
    let y1 = ((ymax - 0.5).floor() as i64).min(wy1);
    for y in y0..=y1 {
        let yc = y as f64 + 0.5;
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        for i in 0..poly.len() {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            if (a.1 <= yc && b.1 > yc) || (b.1 <= yc && a.1 > yc) {
                let x = a.0 + (yc - a.1) / (b.1 - a.1) * (b.0 - a.0);
                lo = lo.min(x);
                hi = hi.max(x);
            }
        }
        if lo > hi {
            continue;
        }
        let x0 = ((lo - 0.5).ceil() as i64).max(win.x0);
        let x1 = ((hi - 0.5).floor() as i64).min(wx1);
        let row = (y - win.y0) as usize * win.w;
        for x in x0..=x1 {
            mask[row + (x - win.x0) as usize] = true;
        }
    }
}

/// The walked path of the image at `t`, past and future: the walker's ground points at the
/// horizon's `stamps` on either side of `t` (oldest first), projected into the camera as it
/// was at `t`. A forward camera sees only the future part (the past lies behind it, and
/// is dropped as `project` drops every point behind the camera): `frame_path`'s rows. A
/// backward-looking camera sees the past: the footprints already made. None when `pose`
/// does not know `t`.
pub fn walked_path(
    cam: &Camera,
    pose: &dyn Fn(u64) -> Option<Rigid>,
    t: u64,
    stamps: &[u64],
    cfg: &PathConfig,
) -> Option<FramePath> {
    let now = pose(t)?;
    let mut ground = past_ground_points(pose, t, stamps, cfg.horizon, cfg.camera_height);
    ground.extend(future_ground_points(
        pose,
        t,
        stamps,
        cfg.horizon,
        cfg.camera_height,
    ));
    Some(project(cam, &now, &ground, cfg, t))
}

/// Project the ground points into the camera at `camera_now` (world_T_camera).
pub fn project(
    cam: &Camera,
    camera_now: &Rigid,
    ground: &[DVec3],
    cfg: &PathConfig,
    stamp_ns: u64,
) -> FramePath {
    let to_cam = camera_now.inverse();
    let proj = |g: DVec3| cam.project(to_cam.apply(g), cfg.z_min);
    let points: Vec<[f64; 2]> = ground
        .iter()
        .filter_map(|&g| proj(g))
        .filter(|&(u, v)| cam.inside(u, v))
        .map(|(u, v)| [u, v])
        .collect();
    let mut pixels = vec![];
    if cfg.footprint > 0.0 && ground.len() >= 2 {
        let mut quads = vec![];
        for seg in ground.windows(2) {
            let dir = (seg[1] - seg[0]).truncate();
            if dir.length() < 1e-6 {
                continue;
            }
            let lateral = DVec3::new(-dir.y, dir.x, 0.0).normalize() * (cfg.footprint / 2.0);
            let corners = [
                seg[0] + lateral,
                seg[1] + lateral,
                seg[1] - lateral,
                seg[0] - lateral,
            ];
            let quad: Option<Vec<(f64, f64)>> = corners.iter().map(|&c| proj(c)).collect();
            quads.extend(quad);
        }
        if let Some(win) = Window::around(&quads, cam.width, cam.height) {
            let mut mask = vec![false; win.w * win.h];
            for quad in &quads {
                fill_convex(quad, &win, &mut mask);
            }
            // row by row, as a mask of the whole image read in order
            for (i, &m) in mask.iter().enumerate() {
                if m {
                    let (x, y) = (win.x0 as usize + i % win.w, win.y0 as usize + i / win.w);
                    pixels.push([x as u32, y as u32]);
                }
            }
        }
    }
    FramePath {
        stamp_ns,
        points,
        pixels,
    }
}

/// The future path of every in-range image of a walk.
pub fn walk_paths(
    walk: &super::walk::Walk,
    cfg: &PathConfig,
) -> crate::error::Result<Vec<FramePath>> {
    let pose = |t| walk.camera_pose(t);
    // Frames: the next image stamps (the paper). Metres: the trajectory's own, denser samples.
    let trajectory_stamps: Vec<u64> = walk.trajectory.samples.iter().map(|s| s.0).collect();
    let future = match cfg.horizon {
        Horizon::Frames(_) => &walk.image_stamps,
        Horizon::Metres(_) => &trajectory_stamps,
    };
    Ok(walk
        .image_stamps
        .iter()
        .filter_map(|&t| frame_path(&walk.camera, &pose, t, future, cfg))
        .collect())
}

/// The future path of the image at `t`: the walker's ground points at `future` stamps
/// (world_T_camera from `pose`), projected into the camera as it was at `t`. None when
/// `pose` does not know `t`. Offline (`walk_paths`) and online adaptation alike.
pub fn frame_path(
    cam: &Camera,
    pose: &dyn Fn(u64) -> Option<Rigid>,
    t: u64,
    future: &[u64],
    cfg: &PathConfig,
) -> Option<FramePath> {
    let now = pose(t)?;
    let ground = future_ground_points(pose, t, future, cfg.horizon, cfg.camera_height);
    Some(project(cam, &now, &ground, cfg, t))
}
