//! What the bag runner and the live node share: the run's configuration, one synchronised
//! and placed `Frame`, and the embeddable per-frame `Pipeline` (engine, depth projection and
//! the remembered terrain). Both sources produce `Frame`s and hand them to a `Pipeline`.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use super::adapt::Adaptation;
use super::cloud::{CloudConfig, CostPoint, DepthCamera, DepthRig, TerrainMemory, cost_points};
use super::costmap::{CostmapConfig, Grid};
use super::sync::Paired;
use crate::data::frames::Depth;
use crate::data::geometry::{Camera, Rigid, Trajectory};
use crate::engine::{CostFrame, Stepp, Want};
use crate::error::{Error, Result};
use crate::features::preprocess::RgbImage;
use crate::gpu::hold;

/// `--config C.toml`: pairing tolerance and the cloud's filters (all optional).
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Largest RGB-to-depth (and odometry range) stamp difference, ms.
    pub tolerance_ms: f64,
    pub cloud: CloudConfig,
    /// The robot-centred rolling grid (`/stepp/costmap`).
    pub costmap: CostmapConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            tolerance_ms: 50.0,
            cloud: CloudConfig::default(),
            costmap: CostmapConfig::default(),
        }
    }
}

impl RunConfig {
    pub fn load(path: &Path) -> Result<RunConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse(path, &text)
    }

    /// A config from its TOML text, with every value checked for sense (`path` names it).
    pub fn parse(path: &Path, text: &str) -> Result<RunConfig> {
        let c: RunConfig =
            toml::from_str(text).map_err(|e| Error::format(path, format!("config: {e}")))?;
        let cl = &c.cloud;
        let checks = [
            (
                "tolerance_ms",
                c.tolerance_ms,
                c.tolerance_ms >= 0.0,
                ">= 0",
            ),
            ("cloud.min_range", cl.min_range, cl.min_range >= 0.0, ">= 0"),
            (
                "cloud.max_range",
                cl.max_range,
                cl.max_range > cl.min_range,
                "> min_range",
            ),
            ("cloud.voxel", cl.voxel, cl.voxel > 0.0, "> 0"),
            ("cloud.decay_s", cl.decay_s, cl.decay_s >= 0.0, ">= 0"),
            (
                "cloud.clearing_distance",
                cl.clearing_distance,
                cl.clearing_distance > 0.0,
                "> 0",
            ),
            ("cloud.max_height", cl.max_height, true, "finite"),
            (
                "costmap.resolution",
                c.costmap.resolution,
                c.costmap.resolution > 0.0,
                "> 0",
            ),
            (
                "costmap.size_m",
                c.costmap.size_m,
                c.costmap.size_m >= c.costmap.resolution
                    && c.costmap.size_m / c.costmap.resolution <= 4000.0,
                "between resolution and 4000 cells",
            ),
        ];
        for (key, v, ok, want) in checks {
            if !v.is_finite() || !ok {
                return Err(Error::format(
                    path,
                    format!("config: {key} = {v} must be {want}"),
                ));
            }
        }
        if !["latest", "max"].contains(&cl.voxel_cost.as_str()) {
            return Err(Error::format(
                path,
                format!(
                    "config: cloud.voxel_cost = '{}' must be \"latest\" or \"max\"",
                    cl.voxel_cost
                ),
            ));
        }
        Ok(c)
    }
}

/// One synchronised frame.
pub struct Frame {
    pub stamp_ns: u64,
    pub rgb: RgbImage,
    pub depth: Arc<Depth>,
    /// odom_T_camera at the frame's stamp.
    pub camera_pose: Rigid,
    /// odom_T_base at the frame's stamp (filters are relative to the base).
    pub base_pose: Rigid,
    /// The colour camera the image was taken with, when it is not the pipeline's own
    /// (`World` gives the newest CameraInfo's when it placed the frame: a driver restarted
    /// with other intrinsics is projected with its own). None: `Pipeline::camera`.
    pub camera: Option<Camera>,
    /// The depth's own camera when it is not the colour camera's (another frame): its
    /// intrinsics and colour_T_depth at the frame's stamp. None: aligned depth.
    pub depth_camera: Option<DepthCamera>,
    /// The timeline the frame belongs to: it changes when stamps jump back, and the
    /// pipeline then forgets the terrain remembered from the old one.
    pub epoch: u64,
    /// Which of the run's cameras took it (its index, 0 with one camera): its points are
    /// that camera's in the shared terrain memory.
    pub camera_index: usize,
}

impl Frame {
    /// A paired image placed at its stamp: the base pose is the odometry interpolated there,
    /// the camera's is that composed with the camera's extrinsic (child_T_camera). One rule
    /// for the bag and the live node; None when the odometry does not cover the stamp.
    /// `rig`: the colour camera, and the depth's own camera when it is not the colour
    /// camera's.
    pub fn place(
        p: Paired,
        trajectory: &Trajectory,
        extrinsic: &Rigid,
        rig: (Camera, Option<DepthCamera>),
        epoch: u64,
    ) -> Option<Frame> {
        let base_pose = trajectory.at(p.stamp_ns)?;
        Some(Frame {
            stamp_ns: p.stamp_ns,
            rgb: p.rgb,
            depth: p.depth,
            camera_pose: base_pose.then_after(extrinsic),
            base_pose,
            camera: Some(rig.0),
            depth_camera: rig.1,
            epoch,
            camera_index: 0,
        })
    }
}

/// The embeddable per-frame pipeline: cost image and the remembered pointcloud.
pub struct Pipeline {
    pub engine: Stepp,
    /// The camera at the start (each frame carries its own: `Frame::camera`).
    pub camera: Camera,
    pub config: RunConfig,
    terrain: Terrain,
    /// Learning from the robot's footprints while it walks (`--adapt`).
    adaptation: Option<Adaptation>,
    /// Whether the adaptation takes in new frames and installs new models (the live
    /// node's `adapt` parameter); off, the engine keeps the model it has.
    learning: std::sync::atomic::AtomicBool,
}

/// The pipeline after the engine: a frame's depth projected with its cost image, the
/// remembered terrain (of one timeline), and the rolling costmap. `Pipeline` runs it after
/// its engine; it runs alone for a cost image from elsewhere (the stateful fuzz target
/// feeds it hostile frames this way).
pub struct Terrain {
    config: RunConfig,
    /// The remembered terrain and the epoch (timeline) it belongs to.
    memory: Mutex<(u64, TerrainMemory)>,
    /// Points dropped because their cost was NaN or infinite, so far.
    nonfinite: std::sync::atomic::AtomicUsize,
    /// Depth points the colour camera does not see (a depth camera of its own), so far.
    outside: std::sync::atomic::AtomicUsize,
}

impl Pipeline {
    pub fn new(engine: Stepp, camera: Camera, config: RunConfig) -> Pipeline {
        Pipeline {
            engine,
            camera,
            terrain: Terrain::new(config.clone()),
            config,
            adaptation: None,
            learning: std::sync::atomic::AtomicBool::new(true),
        }
    }

    /// The pipeline adapting its engine's model online (see `robot::adapt`).
    pub fn with_adaptation(mut self, a: Adaptation) -> Pipeline {
        self.adaptation = Some(a);
        self
    }

    pub fn adaptation(&self) -> Option<&Adaptation> {
        self.adaptation.as_ref()
    }

    /// Pause (false) or resume (true) the adaptation's learning, from the next frame.
    pub fn set_learning(&self, on: bool) {
        self.learning
            .store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// The engine's part of a frame. Adapting: the newest model is installed first
    /// (between frames), the frame's superpixels go to the adaptation, and a frame of the
    /// untrained start has no cost (NaN: unknown, never a guess).
    fn engine_frame(&self, f: &Frame) -> Result<CostFrame> {
        let mut costs = self.engine_frames(&[f])?;
        Ok(costs.pop().expect("one frame, one cost"))
    }

    /// `engine_frame` for frames due together (the cameras' newest), in one engine call:
    /// the engine runs them through the backbone as one batch where that measures faster
    /// (`engine::batching`), in turn otherwise. One model serves the whole call.
    fn engine_frames(&self, frames: &[&Frame]) -> Result<Vec<CostFrame>> {
        let rgb: Vec<&RgbImage> = frames.iter().map(|f| &f.rgb).collect();
        let Some(a) = &self.adaptation else {
            let out = self.engine.process(rgb.as_slice(), Want::COST)?;
            return Ok(out
                .into_iter()
                .map(|o| o.cost.expect("asked for"))
                .collect());
        };
        let learning = self.learning.load(std::sync::atomic::Ordering::Relaxed);
        if learning && let Some(m) = a.take_handover() {
            let v = self.engine.set_model(&m);
            a.installed(m, v);
        }
        let out = self
            .engine
            .process(rgb.as_slice(), Want::COST.with_features())?;
        let mut costs = vec![];
        for (f, o) in frames.iter().zip(out) {
            let (mut cost, seg) = (o.cost.expect("asked for"), o.features.expect("asked for"));
            if learning {
                let cam = self.camera_of(f);
                a.observe_from(
                    f.camera_index,
                    cam,
                    f.epoch,
                    f.stamp_ns,
                    &f.camera_pose,
                    seg,
                );
            }
            if !a.knows(cost.model) {
                cost.cost.fill(f32::NAN);
            }
            costs.push(cost);
        }
        Ok(costs)
    }

    /// Points dropped so far because their cost was NaN or infinite (never given to the
    /// planner as free).
    pub fn nonfinite_points(&self) -> usize {
        self.terrain.nonfinite_points()
    }

    /// Points dropped so far because a depth camera of its own saw them where the colour
    /// camera does not (outside its image, or behind it): no cost to give them.
    pub fn outside_points(&self) -> usize {
        self.terrain.outside_points()
    }

    /// The pointcloud of a frame whose cost image was computed elsewhere (and what
    /// `process` does after the engine): depth projection, then the terrain memory.
    pub fn with_cost(&self, f: &Frame, cost: CostFrame) -> Result<(CostFrame, Vec<CostPoint>)> {
        self.cloud(f, cost)
    }

    /// Cost image and pointcloud (in `odom`) of one frame; the memory carries over.
    pub fn process(&self, f: &Frame) -> Result<(CostFrame, Vec<CostPoint>)> {
        let cost = self.engine_frame(f)?;
        self.cloud(f, cost)
    }

    /// `process` for frames due together (the cameras' newest): one engine call (see
    /// `engine_frames`), then each frame's cloud in order, as `process` would give them
    /// one after another.
    pub fn process_due(&self, frames: &[&Frame]) -> Result<Vec<(CostFrame, Vec<CostPoint>)>> {
        let costs = self.engine_frames(frames)?;
        frames
            .iter()
            .zip(costs)
            .map(|(f, cost)| self.cloud(f, cost))
            .collect()
    }

    /// Whether frames due together (`n` of them) should be handed to the engine in one
    /// call: unless the engine has measured (or been told) that a batch gains nothing, in
    /// which case each frame alone is served sooner.
    pub fn takes_batches(&self, n: usize) -> bool {
        n > 1 && !matches!(self.engine.batches(n), Ok(Some(false)))
    }

    /// `process` with per-stage times (ms) added into `stages`.
    pub fn process_timed(
        &self,
        f: &Frame,
        stages: &mut BTreeMap<&'static str, f64>,
    ) -> Result<(CostFrame, Vec<CostPoint>)> {
        if self.adaptation.is_some() {
            // the features path has no per-stage times: one stage for the engine
            let c = Instant::now();
            let cost = self.engine_frame(f)?;
            *stages.entry("engine + adaptation").or_default() += c.elapsed().as_secs_f64() * 1e3;
            let c = Instant::now();
            let r = self.cloud(f, cost)?;
            *stages.entry("depth projection").or_default() += c.elapsed().as_secs_f64() * 1e3;
            return Ok(r);
        }
        let out = self.engine.process(&f.rgb, Want::COST.with_times())?;
        let (cost, t) = (out.cost.expect("asked for"), out.times.expect("asked for"));
        for (k, v) in [
            ("preprocess", t.preprocess),
            ("backbone", t.backbone),
            ("SLIC", t.slic),
            ("pooling + autoencoder + cost", t.head),
            ("readback", t.readback),
        ] {
            *stages.entry(k).or_default() += v;
        }
        let c = Instant::now();
        let r = self.cloud(f, cost)?;
        *stages.entry("depth projection").or_default() += c.elapsed().as_secs_f64() * 1e3;
        Ok(r)
    }

    /// The rolling costmap around the frame's base, from the cloud `process` returned.
    pub fn costmap(&self, f: &Frame, cloud: &[CostPoint]) -> Grid {
        self.terrain.costmap(f, cloud)
    }

    /// Every camera's terrain in the shared memory (see `Terrain::fused_points`).
    pub fn fused_points(&self) -> Vec<CostPoint> {
        self.terrain.fused_points()
    }

    fn cloud(&self, f: &Frame, cost: CostFrame) -> Result<(CostFrame, Vec<CostPoint>)> {
        // a frame without a cost (adaptation's untrained start) adds no points
        let known = self.adaptation.as_ref().is_none_or(|a| a.knows(cost.model));
        self.terrain.cloud(f, self.camera_of(f), cost, known)
    }

    /// The colour camera a frame was taken with: its own, else the pipeline's.
    pub fn camera_of<'a>(&'a self, f: &'a Frame) -> &'a Camera {
        f.camera.as_ref().unwrap_or(&self.camera)
    }
}

impl Terrain {
    pub fn new(config: RunConfig) -> Terrain {
        Terrain {
            config,
            memory: Mutex::new((0, TerrainMemory::default())),
            nonfinite: Default::default(),
            outside: Default::default(),
        }
    }

    /// Points dropped so far because their cost was NaN or infinite.
    pub fn nonfinite_points(&self) -> usize {
        self.nonfinite.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Points dropped so far because the colour camera does not see them.
    pub fn outside_points(&self) -> usize {
        self.outside.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The rolling costmap around the frame's base, from the cloud `cloud` returned.
    pub fn costmap(&self, f: &Frame, cloud: &[CostPoint]) -> Grid {
        Grid::from_points(cloud, f.base_pose.translation, &self.config.costmap)
    }

    /// The frame's depth with `cost` (the cost image of `camera`, the colour camera it was
    /// taken with) into the remembered terrain, and the terrain's points (in `odom`);
    /// `known`: false for a frame with no cost (it adds no points, and the terrain in its
    /// view is kept).
    pub fn cloud(
        &self,
        f: &Frame,
        camera: &Camera,
        cost: CostFrame,
        known: bool,
    ) -> Result<(CostFrame, Vec<CostPoint>)> {
        let cfg = &self.config.cloud;
        let rig = match &f.depth_camera {
            None => DepthRig::Aligned(camera),
            Some(dc) => DepthRig::Own {
                depth: dc,
                colour: camera,
            },
        };
        let (points, dropped) = if known {
            cost_points(
                &f.depth,
                rig,
                &cost,
                &f.camera_pose,
                &f.base_pose,
                cfg,
                f.stamp_ns,
            )?
        } else {
            Default::default()
        };
        let relaxed = std::sync::atomic::Ordering::Relaxed;
        self.nonfinite.fetch_add(dropped.nonfinite, relaxed);
        self.outside.fetch_add(dropped.outside, relaxed);
        let to_cam = f.camera_pose.inverse();
        let cam = camera;
        let base = f.base_pose.translation;
        let in_view = |p| {
            let q = to_cam.apply(p);
            let horizontal = (p - base).truncate().length();
            horizontal <= cfg.max_range
                && cam.project(q, 0.1).is_some_and(|(u, v)| cam.inside(u, v))
        };
        let mut mem = hold(&self.memory);
        // a new timeline (stamps jumped back): the old terrain's times mean nothing now
        if mem.0 != f.epoch {
            *mem = (f.epoch, TerrainMemory::default());
        }
        mem.1
            .update_from(f.camera_index, &points, in_view, base, f.stamp_ns, cfg);
        Ok((cost, mem.1.points_of(f.camera_index)))
    }

    /// Every camera's terrain in the memory (of the newest timeline): what the one
    /// costmap is made of when several cameras share it.
    pub fn fused_points(&self) -> Vec<CostPoint> {
        hold(&self.memory).1.points()
    }
}

/// The `q` quantile (0..=1, nearest rank) of `v`; None when it is empty. The bag runner's
/// and the live node's latency figures both come from here.
pub fn percentile(v: &[f64], q: f64) -> Option<f64> {
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len().checked_sub(1)?) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    Some(v[i])
}

/// Counts by reason, with the latest detail of each: the reasons are the code's own words,
/// never strings off the network, so the map stays as small as the code's vocabulary.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Reasons(pub BTreeMap<&'static str, (usize, String)>);

impl Reasons {
    pub fn add(&mut self, reason: &'static str, detail: String) -> usize {
        let e = self.0.entry(reason).or_default();
        e.0 += 1;
        e.1 = detail;
        e.0
    }
    pub fn total(&self) -> usize {
        self.0.values().map(|(n, _)| n).sum()
    }
    pub fn count(&self, reason: &str) -> usize {
        self.0.get(reason).map_or(0, |(n, _)| *n)
    }
}

/// What a long run does with a frame that fails: a frame's own trouble (bad data, a
/// failed publish, a kernel error on odd input) is skipped and counted under its reason,
/// and the run goes on; a run of `limit` failures in a row, or a failure no later frame
/// can escape (the GPU lost or hung, the output's disk), ends it with that error.
#[derive(Clone, Debug)]
pub struct Failures {
    /// Consecutive failures that end a run (0: none does, only the unrecoverable kind).
    pub limit: usize,
    in_a_row: usize,
    pub by_reason: Reasons,
}

/// Consecutive failed frames that end a run or a node by default: a node that fails
/// this often is not recovering, and saying so beats publishing nothing forever.
pub const DEFAULT_FAILURE_LIMIT: usize = 25;

impl Default for Failures {
    fn default() -> Self {
        Failures::new(DEFAULT_FAILURE_LIMIT)
    }
}

impl Failures {
    pub fn new(limit: usize) -> Failures {
        Failures {
            limit,
            in_a_row: 0,
            by_reason: Default::default(),
        }
    }

    /// Whether no later frame can succeed after `e`.
    pub fn unrecoverable(e: &Error) -> bool {
        matches!(
            e,
            Error::DeviceLost(_)
                | Error::Timeout { .. }
                | Error::Device { .. }
                | Error::NoAdapter { .. }
                | Error::Io { .. }
        )
    }

    /// A frame succeeded.
    pub fn ok(&mut self) {
        self.in_a_row = 0;
    }

    /// A frame failed at `stage` ("processing", "publishing"): Ok to go on (counted), or
    /// the error that ends the run.
    pub fn failed(&mut self, stage: &'static str, e: Error) -> Result<()> {
        if Self::unrecoverable(&e) {
            return Err(e);
        }
        self.in_a_row += 1;
        self.by_reason.add(stage, e.to_string());
        if self.limit > 0 && self.in_a_row >= self.limit {
            return Err(Error::Input(format!(
                "{} frames in a row failed; the last, {stage}: {e}",
                self.in_a_row
            )));
        }
        Ok(())
    }

    pub fn total(&self) -> usize {
        self.by_reason.total()
    }
}

/// One failure for each of the `n` frames of a call that failed as a whole: the first is
/// the error itself (it may be unrecoverable, which ends the run), the others its words.
pub fn each_frame_failed(e: Error, n: usize) -> impl Iterator<Item = Error> {
    let text = e.to_string();
    std::iter::once(e).chain((1..n).map(move |_| Error::Input(text.clone())))
}
