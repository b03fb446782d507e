//! Poses over time, the TF tree, and the pinhole camera with its distortion models.

use glam::{DMat3, DQuat, DVec3};

use super::messages::Pose;
use crate::error::{Error, Result};

/// A rigid transform (rotation then translation), f64.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rigid {
    pub rotation: DQuat,
    pub translation: DVec3,
}

impl Rigid {
    pub const IDENTITY: Rigid = Rigid {
        rotation: DQuat::IDENTITY,
        translation: DVec3::ZERO,
    };

    pub fn from_pose(p: &Pose) -> Result<Rigid> {
        let [x, y, z] = p.position;
        let [qx, qy, qz, qw] = p.orientation;
        let q = DQuat::from_xyzw(qx, qy, qz, qw);
        let vals = [x, y, z, qx, qy, qz, qw];
        if vals.iter().any(|v| !v.is_finite()) {
            return Err(Error::Input(format!("pose {vals:?} holds NaN or infinity")));
        }
        let n = q.length();
        if !(0.5..2.0).contains(&n) {
            return Err(Error::Input(format!(
                "pose orientation {:?} is not a unit quaternion (norm {n:.3})",
                p.orientation
            )));
        }
        Ok(Rigid {
            rotation: q / n,
            translation: DVec3::new(x, y, z),
        })
    }

    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }
    pub fn inverse(&self) -> Rigid {
        let r = self.rotation.inverse();
        Rigid {
            rotation: r,
            translation: -(r * self.translation),
        }
    }
    /// self * other: first `other`, then `self`.
    pub fn then_after(&self, other: &Rigid) -> Rigid {
        Rigid {
            rotation: self.rotation * other.rotation,
            translation: self.apply(other.translation),
        }
    }
    /// Linear position, spherical rotation.
    pub fn lerp(&self, other: &Rigid, t: f64) -> Rigid {
        Rigid {
            rotation: self.rotation.slerp(other.rotation, t),
            translation: self.translation.lerp(other.translation, t),
        }
    }
}

/// Poses by time stamp (ns), sorted; interpolated between samples.
#[derive(Clone, Debug, Default)]
pub struct Trajectory {
    pub samples: Vec<(u64, Rigid)>,
}

impl Trajectory {
    pub fn push(&mut self, stamp: u64, pose: Rigid) {
        self.samples.push((stamp, pose));
    }
    pub fn finish(&mut self) {
        self.samples.sort_by_key(|s| s.0);
        self.samples.dedup_by_key(|s| s.0);
    }
    pub fn range(&self) -> Option<(u64, u64)> {
        Some((self.samples.first()?.0, self.samples.last()?.0))
    }
    /// A sample arriving live: kept sorted (late ones are put in place, repeats replaced).
    pub fn insert(&mut self, stamp: u64, pose: Rigid) {
        let i = self.samples.partition_point(|s| s.0 < stamp);
        match self.samples.get_mut(i) {
            Some(s) if s.0 == stamp => s.1 = pose,
            _ => self.samples.insert(i, (stamp, pose)),
        }
    }
    /// Drop the samples before `t`, keeping the one at or just before it (interpolation
    /// at `t` still works): a live buffer stays bounded.
    pub fn forget_before(&mut self, t: u64) {
        let i = self.samples.partition_point(|s| s.0 <= t);
        if i > 1 {
            self.samples.drain(..i - 1);
        }
    }
    /// The pose at `t`, or None outside the recorded range.
    pub fn at(&self, t: u64) -> Option<Rigid> {
        let (first, last) = self.range()?;
        if t < first || t > last {
            return None;
        }
        let i = self.samples.partition_point(|s| s.0 <= t);
        if i == 0 {
            return Some(self.samples[0].1);
        }
        let (t0, p0) = self.samples[i - 1];
        if t0 == t || i == self.samples.len() {
            return Some(p0);
        }
        let (t1, p1) = self.samples[i];
        Some(p0.lerp(&p1, (t - t0) as f64 / (t1 - t0) as f64))
    }
}

/// Frames a TF tree holds at most.
pub const MAX_TF_FRAMES: usize = 1024;

/// A TF tree: static transforms and time-varying ones, parent -> child.
#[derive(Clone, Debug, Default)]
pub struct TfTree {
    /// child -> (parent, transform parent_T_child)
    statics: std::collections::HashMap<String, (String, Rigid)>,
    dynamics: std::collections::HashMap<String, (String, Trajectory)>,
}

impl TfTree {
    pub fn add(&mut self, parent: &str, child: &str, stamp: u64, t: Rigid, is_static: bool) {
        if let Some(tr) = self.edge(parent, child, t, is_static) {
            tr.push(stamp, t);
        }
    }
    /// A transform arriving live (kept sorted: no `finish` needed).
    pub fn insert(&mut self, parent: &str, child: &str, stamp: u64, t: Rigid, is_static: bool) {
        if let Some(tr) = self.edge(parent, child, t, is_static) {
            tr.insert(stamp, t);
        }
    }
    /// Records a static edge, or returns the time-varying edge's trajectory.
    fn edge(
        &mut self,
        parent: &str,
        child: &str,
        t: Rigid,
        is_static: bool,
    ) -> Option<&mut Trajectory> {
        let (parent, child) = (
            parent.trim_start_matches('/'),
            child.trim_start_matches('/'),
        );
        // A bound on frames (tf2 has none; a robot has tens): past it, new frames are
        // ignored rather than growing the tree without limit.
        let known = self.statics.contains_key(child) || self.dynamics.contains_key(child);
        if !known && self.frames() >= MAX_TF_FRAMES {
            return None;
        }
        if is_static {
            self.statics
                .insert(child.to_string(), (parent.to_string(), t));
            return None;
        }
        let e = self
            .dynamics
            .entry(child.to_string())
            .or_insert_with(|| (parent.to_string(), Trajectory::default()));
        Some(&mut e.1)
    }
    pub fn finish(&mut self) {
        for (_, tr) in self.dynamics.values_mut() {
            tr.finish();
        }
    }
    pub fn is_empty(&self) -> bool {
        self.statics.is_empty() && self.dynamics.is_empty()
    }
    /// Forget time-varying transforms before `t` (a live buffer stays bounded, as tf2's),
    /// and frames nothing has updated since: a network naming ever new frames must not
    /// grow the tree.
    pub fn forget_before(&mut self, t: u64) {
        self.dynamics.retain(|_, (_, tr)| {
            tr.forget_before(t);
            tr.range().is_some_and(|(_, last)| last >= t)
        });
    }
    /// Forget every time-varying transform (a jump back in time); statics stay.
    pub fn forget_dynamic(&mut self) {
        self.dynamics.clear();
    }
    /// Frames the tree holds, static and time-varying.
    pub fn frames(&self) -> usize {
        self.statics.len() + self.dynamics.len()
    }
    /// root_T_frame and the root's name, walking up the tree at time `t`.
    fn to_root(&self, frame: &str, t: u64) -> Option<(String, Rigid)> {
        let mut acc = Rigid::IDENTITY;
        let mut cur = frame.trim_start_matches('/').to_string();
        for _ in 0..64 {
            let step = if let Some((p, tr)) = self.statics.get(&cur) {
                Some((p.clone(), *tr))
            } else if let Some((p, traj)) = self.dynamics.get(&cur) {
                Some((p.clone(), traj.at(t)?))
            } else {
                None
            };
            match step {
                Some((p, tr)) => {
                    acc = tr.then_after(&acc);
                    cur = p;
                }
                None => return Some((cur, acc)),
            }
        }
        None
    }
    /// target_T_source at time t (maps points in `source` to `target`), if connected.
    pub fn lookup(&self, target: &str, source: &str, t: u64) -> Option<Rigid> {
        let (ra, a) = self.to_root(target, t)?;
        let (rb, b) = self.to_root(source, t)?;
        (ra == rb).then(|| a.inverse().then_after(&b))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Distortion {
    None,
    /// k1, k2, p1, p2, k3
    PlumbBob,
    /// k1, k2, p1, p2, k3, k4, k5, k6
    RationalPolynomial,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub model: Distortion,
    pub d: Vec<f64>,
}

/// A camera's side at most, in pixels: more than any camera has, and small enough that
/// `width * height` (and a mask of that many pixels) fits in 32 bits with room to spare.
pub const MAX_CAMERA_SIDE: u32 = 16384;

/// Distortion coefficients a model has at most (rational_polynomial: 8; OpenCV's most: 14).
pub const MAX_DISTORTION_COEFFICIENTS: usize = 14;

impl Camera {
    /// The camera a CameraInfo describes, checked (`check`): a message off the network is
    /// refused here, where it is decoded, never met later as a division by zero or an index
    /// out of bounds. P is checked too (finite), although the projection uses K and D.
    pub fn from_info(info: &super::messages::CameraInfo) -> Result<Camera> {
        let model = match info.distortion_model.as_str() {
            "" if info.d.iter().all(|&v| v == 0.0) => Distortion::None,
            "plumb_bob" => Distortion::PlumbBob,
            "rational_polynomial" => Distortion::RationalPolynomial,
            other => {
                return Err(Error::Input(format!(
                    "camera distortion model '{other}' is not supported (plumb_bob, rational_polynomial)"
                )));
            }
        };
        let k = info.k;
        if !(k[0] > 0.0 && k[4] > 0.0) || k.iter().any(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "camera matrix K {k:?} must be finite, with positive focal lengths"
            )));
        }
        if info.p.iter().any(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "projection matrix P {:?} is not finite",
                info.p
            )));
        }
        Camera {
            width: info.width,
            height: info.height,
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            model,
            d: info.d.clone(),
        }
        .check()
    }

    /// The camera, if it can be used: 1..=`MAX_CAMERA_SIDE` pixels a side, positive finite
    /// focal lengths, a finite principal point and finite distortion coefficients (at most
    /// `MAX_DISTORTION_COEFFICIENTS`); else an error naming what is wrong.
    pub fn check(self) -> Result<Camera> {
        let bad = |what: String| Err(Error::Input(format!("camera: {what}")));
        for (side, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 || v > MAX_CAMERA_SIDE {
                return bad(format!(
                    "{side} {v} must be between 1 and {MAX_CAMERA_SIDE} pixels"
                ));
            }
        }
        if !(self.fx.is_finite() && self.fx > 0.0 && self.fy.is_finite() && self.fy > 0.0) {
            return bad(format!(
                "focal lengths fx {} and fy {} must be finite and > 0",
                self.fx, self.fy
            ));
        }
        if !(self.cx.is_finite() && self.cy.is_finite()) {
            return bad(format!(
                "principal point ({}, {}) must be finite",
                self.cx, self.cy
            ));
        }
        if self.d.len() > MAX_DISTORTION_COEFFICIENTS || self.d.iter().any(|v| !v.is_finite()) {
            return bad(format!(
                "{} distortion coefficients {:?}: at most {MAX_DISTORTION_COEFFICIENTS}, each finite",
                self.d.len(),
                self.d
            ));
        }
        Ok(self)
    }

    fn coef(&self, i: usize) -> f64 {
        self.d.get(i).copied().unwrap_or(0.0)
    }

    /// Pixel (u, v) of a point in the optical frame (z forward), None behind z_min.
    pub fn project(&self, p: DVec3, z_min: f64) -> Option<(f64, f64)> {
        if p.z <= z_min {
            return None;
        }
        let (xd, yd) = self.distort(p.x / p.z, p.y / p.z);
        Some((self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// The normalised ray (x/z, y/z) seen at pixel (u, v): `project` undone, the distortion
    /// inverted by fixed-point iteration (as OpenCV's `undistortPoints`); exact without
    /// distortion.
    pub fn unproject(&self, u: f64, v: f64) -> (f64, f64) {
        let (xd, yd) = ((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        if self.model == Distortion::None || self.d.iter().all(|&c| c == 0.0) {
            return (xd, yd);
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let (px, py) = self.distort(x, y);
            x += xd - px;
            y += yd - py;
        }
        (x, y)
    }

    /// Normalised image coordinates through the distortion model.
    fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        match self.model {
            Distortion::None => (x, y),
            Distortion::PlumbBob | Distortion::RationalPolynomial => {
                let r2 = x * x + y * y;
                let (k1, k2, p1, p2, k3) = (
                    self.coef(0),
                    self.coef(1),
                    self.coef(2),
                    self.coef(3),
                    self.coef(4),
                );
                let num = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
                let den = if self.model == Distortion::RationalPolynomial {
                    1.0 + self.coef(5) * r2 + self.coef(6) * r2 * r2 + self.coef(7) * r2 * r2 * r2
                } else {
                    1.0
                };
                let radial = num / den;
                (
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
                )
            }
        }
    }

    pub fn inside(&self, u: f64, v: f64) -> bool {
        u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64
    }
}

/// Rotation of the camera optical frame (x right, y down, z forward) in a body frame
/// (x forward, y left, z up): for extrinsics given as "camera looks along body x".
pub fn optical_in_body() -> DQuat {
    DQuat::from_mat3(&DMat3::from_cols(
        DVec3::new(0.0, -1.0, 0.0),
        DVec3::new(0.0, 0.0, -1.0),
        DVec3::new(1.0, 0.0, 0.0),
    ))
}
