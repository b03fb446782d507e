//! `stepp run`: a recorded walk in, the planner's inputs out. Each RGB frame is paired with
//! the nearest depth frame and the odometry at its stamp, run through the engine, and
//! written with its pointcloud to a ROS 2 MCAP (schemas embedded), the input copied through.
//! `--realtime` replays at the recorded rate like the live system: a queue of one, the
//! newest frame wins, late frames are dropped and counted, latency from stamp to cloud.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::cloud::{CloudConfig, CostPoint, TerrainMemory, depth_points};
use super::costmap::{CostmapConfig, Grid};
use super::queue::{FrameQueue, Offer};
use super::source::{BagSource, SourceStats};
use super::sync::Paired;
use super::writer::{FrameMessages, RunWriter};
use crate::data::bag::BagMessage;
use crate::data::frames::Depth;
use crate::data::geometry::{Camera, Rigid, Trajectory};
use crate::data::messages::Header;
use crate::data::walk::Walk;
use crate::engine::{CostFrame, Stepp};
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
}

impl Frame {
    /// A paired image placed at its stamp: the base pose is the odometry interpolated there,
    /// the camera's is that composed with the camera's extrinsic (child_T_camera). One rule
    /// for the bag and the live node; None when the odometry does not cover the stamp.
    pub fn place(p: Paired, trajectory: &Trajectory, extrinsic: &Rigid) -> Option<Frame> {
        let base_pose = trajectory.at(p.stamp_ns)?;
        Some(Frame {
            stamp_ns: p.stamp_ns,
            rgb: p.rgb,
            depth: p.depth,
            camera_pose: base_pose.then_after(extrinsic),
            base_pose,
        })
    }
}

/// The embeddable per-frame pipeline: cost image and the remembered pointcloud.
pub struct Pipeline {
    pub engine: Stepp,
    pub camera: Camera,
    pub config: RunConfig,
    memory: Mutex<TerrainMemory>,
}

impl Pipeline {
    pub fn new(engine: Stepp, camera: Camera, config: RunConfig) -> Pipeline {
        Pipeline {
            engine,
            camera,
            config,
            memory: Mutex::new(TerrainMemory::default()),
        }
    }

    /// Cost image and pointcloud (in `odom`) of one frame; the memory carries over.
    pub fn process(&self, f: &Frame) -> Result<(CostFrame, Vec<CostPoint>)> {
        let cost = self.engine.process(&f.rgb)?;
        self.cloud(f, cost)
    }

    /// `process` with per-stage times (ms) added into `stages`.
    pub fn process_timed(
        &self,
        f: &Frame,
        stages: &mut BTreeMap<&'static str, f64>,
    ) -> Result<(CostFrame, Vec<CostPoint>)> {
        let (cost, t) = self.engine.process_timed(&f.rgb)?;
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
        Grid::from_points(cloud, f.base_pose.translation, &self.config.costmap)
    }

    fn cloud(&self, f: &Frame, cost: CostFrame) -> Result<(CostFrame, Vec<CostPoint>)> {
        let cfg = &self.config.cloud;
        let points = depth_points(
            &f.depth,
            &self.camera,
            &cost,
            &f.camera_pose,
            &f.base_pose,
            cfg,
            f.stamp_ns,
        )?;
        let to_cam = f.camera_pose.inverse();
        let cam = &self.camera;
        let base = f.base_pose.translation;
        let in_view = |p| {
            let q = to_cam.apply(p);
            let horizontal = (p - base).truncate().length();
            horizontal <= cfg.max_range
                && cam.project(q, 0.1).is_some_and(|(u, v)| cam.inside(u, v))
        };
        let mut mem = self.memory.lock().unwrap();
        mem.update(&points, in_view, base, f.stamp_ns, cfg);
        Ok((cost, mem.points()))
    }
}

pub struct RunSummary {
    pub frames_in: usize,
    pub processed: usize,
    pub unmatched: usize,
    pub dropped: usize,
    pub wall_s: f64,
    pub latencies_ms: Vec<f64>,
    /// (stamp, cost image) of each processed frame, with `RunOptions::keep_costs`.
    pub costs: Vec<(u64, CostFrame)>,
    pub stage_ms: BTreeMap<&'static str, f64>,
    /// The last frame's costmap and base position (for pictures).
    pub last_costmap: Option<(Grid, glam::DVec3)>,
}

impl RunSummary {
    pub fn percentile(&self, q: f64) -> f64 {
        percentile(&self.latencies_ms, q).unwrap_or(0.0)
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

pub struct RunOptions {
    pub depth_topic: Option<String>,
    pub copy_input: bool,
    pub overlay: bool,
    pub realtime: bool,
    /// Process only the frames after the first `skip_frames` (the rest is still copied).
    pub skip_frames: usize,
    /// Also return each processed frame's cost image (`RunSummary::costs`), for callers
    /// that evaluate them (the demo) without decoding the output again.
    pub keep_costs: bool,
}

pub use super::writer::{CLOUD_TOPIC, COST_TOPIC, COSTMAP_TOPIC, OVERLAY_TOPIC};

/// What the worker side of a run accumulates.
#[derive(Default)]
struct Results {
    processed: usize,
    latencies_ms: Vec<f64>,
    costs: Vec<(u64, CostFrame)>,
    stage_ms: BTreeMap<&'static str, f64>,
    last_costmap: Option<(Grid, glam::DVec3)>,
}

/// Run a bag through the pipeline into `out` (written to a temporary file, then renamed):
/// the bag's `BagSource` yields synchronised frames in one streaming pass, the `Pipeline`
/// turns each into a cost image and a cloud, and the `RunWriter` writes them (with the
/// input copied through). `--realtime` puts a queue of one between the source, paced at
/// the recorded rate on its own thread, and the pipeline: the newest frame wins.
pub fn run_bag(
    input: &Path,
    out: &Path,
    pipeline: Arc<Pipeline>,
    walk: &Walk,
    opts: &RunOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<RunSummary> {
    let tolerance_ns = (pipeline.config.tolerance_ms * 1e6) as u64;
    let source = BagSource::open(
        input,
        walk,
        opts.depth_topic.as_deref(),
        tolerance_ns,
        opts.skip_frames,
    )?;
    let total = walk.image_stamps.len().saturating_sub(opts.skip_frames);
    let tmp = crate::io::temporary(out);
    let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let result = (|| -> Result<RunSummary> {
        let writer = Mutex::new(RunWriter::new(std::io::BufWriter::new(file), out)?);
        let copy = |m: &BagMessage| -> Result<()> {
            if opts.copy_input {
                hold(&writer).copy(m)?;
            }
            Ok(())
        };
        let threshold = pipeline.engine.config.cost.threshold();
        let mut res = Results::default();
        // The pipeline's side: one frame in, its outputs written.
        let mut work = |f: Frame, h: Header, arrived: Instant, res: &mut Results| -> Result<()> {
            let (cost, cloud) = if opts.realtime {
                pipeline.process(&f)?
            } else {
                pipeline.process_timed(&f, &mut res.stage_ms)?
            };
            res.latencies_ms.push(arrived.elapsed().as_secs_f64() * 1e3);
            let t0 = Instant::now();
            let overlay = opts.overlay.then_some((&f.rgb, threshold));
            let grid = pipeline.costmap(&f, &cloud);
            let messages = FrameMessages::encode(&h, overlay, &cost, &cloud, &grid)?;
            hold(&writer).frame(&messages)?;
            res.last_costmap = Some((grid, f.base_pose.translation));
            *res.stage_ms.entry("mcap write").or_default() += t0.elapsed().as_secs_f64() * 1e3;
            if opts.keep_costs {
                res.costs.push((f.stamp_ns, cost));
            }
            res.processed += 1;
            progress(res.processed, total);
            Ok(())
        };
        let start = Instant::now();
        let (stats, dropped) = if opts.realtime {
            realtime(&source, copy, |f, h, t| work(f, h, t, &mut res))?
        } else {
            let stats = source.stream(copy, |f, h| work(f, h, Instant::now(), &mut res))?;
            (stats, 0)
        };
        writer
            .into_inner()
            .unwrap_or_else(|e| e.into_inner())
            .finish()?;
        Ok(RunSummary {
            frames_in: walk.image_stamps.len() + walk.skipped,
            processed: res.processed,
            unmatched: stats.unmatched + stats.unplaced,
            dropped,
            wall_s: start.elapsed().as_secs_f64(),
            latencies_ms: res.latencies_ms,
            costs: res.costs,
            stage_ms: res.stage_ms,
            last_costmap: res.last_costmap,
        })
    })();
    match result {
        Ok(s) => {
            std::fs::rename(&tmp, out).map_err(|e| Error::io(out, e))?;
            Ok(s)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// The source on a feeder thread, offering each frame at its recorded time (relative to
/// the first) to a queue of one; `work` takes the newest on this thread. Returns the
/// source's statistics and the frames dropped because the worker was still busy.
fn realtime(
    source: &BagSource,
    copy: impl FnMut(&BagMessage) -> Result<()> + Send,
    mut work: impl FnMut(Frame, Header, Instant) -> Result<()>,
) -> Result<(SourceStats, usize)> {
    let queue = FrameQueue::new(1);
    std::thread::scope(|scope| {
        let feeder = scope.spawn(|| {
            let replay_start = Instant::now();
            let mut first: Option<u64> = None;
            let stats = source.stream(copy, |f, h| {
                let t0 = *first.get_or_insert(f.stamp_ns);
                let due = replay_start + Duration::from_nanos(f.stamp_ns.saturating_sub(t0));
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                match queue.offer((f, h, due)) {
                    Offer::Refused => Err(Error::Input("the pipeline stopped".into())),
                    _ => Ok(()),
                }
            });
            queue.close();
            stats
        });
        let worked = (|| -> Result<()> {
            while let Some((f, h, arrived)) = queue.take(None) {
                work(f, h, arrived)?;
            }
            Ok(())
        })();
        if worked.is_err() {
            queue.stop();
        }
        let stats = feeder
            .join()
            .map_err(|_| Error::Input("the replay thread panicked".into()))?;
        // The worker's error is the cause; the feeder's then only says it stopped.
        worked?;
        Ok((stats?, queue.dropped()))
    })
}
