//! `stepp run`: a recorded walk in, the planner's inputs out. Each RGB frame is paired with
//! the nearest depth frame and the odometry at its stamp, run through the engine, and
//! written with its pointcloud to a ROS 2 MCAP (schemas embedded), the input copied through.
//! `--realtime` replays at the recorded rate like the live system: a queue of one, the
//! newest frame wins, late frames are dropped and counted, latency from stamp to cloud.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::adapt::AdaptStatus;
use super::cameras::CameraQueue;
use super::cloud::CostPoint;
use super::costmap::Grid;
use super::pipeline::{
    DEFAULT_FAILURE_LIMIT, Failures, Frame, Pipeline, Reasons, each_frame_failed, percentile,
};
use super::source::{BagSource, DepthOptions, SourceStats, stream_cameras};
use super::world::Placed;
use super::writer::{FrameMessages, RunWriter, adapt_message};
use crate::data::bag::BagMessage;
use crate::data::geometry::Camera;
use crate::data::walk::Walk;
use crate::engine::CostFrame;
use crate::error::{Error, Result};
use crate::gpu::hold;

pub struct RunSummary {
    pub frames_in: usize,
    pub processed: usize,
    /// Images without a depth frame within the tolerance, or that could not be placed.
    pub unmatched: usize,
    /// Why images could not be placed, and frames that failed, by reason.
    pub skipped: Reasons,
    /// Messages that did not decode: (topic, count, last error).
    pub bad_messages: Vec<(String, usize, String)>,
    /// Times the stamps jumped back (buffers and terrain memory cleared), and what was
    /// said about each.
    pub time_jumps: usize,
    pub notes: Vec<String>,
    /// Points dropped because their cost was NaN or infinite.
    pub nonfinite_points: usize,
    /// Depth points dropped because the colour camera does not see them (a depth camera
    /// of its own): no cost to give them.
    pub outside_points: usize,
    pub dropped: usize,
    /// With several cameras in `--realtime`: frames handed to the engine in one call with
    /// another camera's (batched through the backbone where the engine measured that
    /// faster).
    pub due_together: usize,
    pub wall_s: f64,
    pub latencies_ms: Vec<f64>,
    /// (stamp, cost image) of each processed frame, with `RunOptions::keep_costs`.
    pub costs: Vec<(u64, CostFrame)>,
    pub stage_ms: BTreeMap<&'static str, f64>,
    /// The last frame's costmap and base position (for pictures).
    pub last_costmap: Option<(Grid, glam::DVec3)>,
    /// Online adaptation's state at the end (`--adapt`), and where its model was saved.
    pub adapt: Option<AdaptStatus>,
    pub saved_model: Option<std::path::PathBuf>,
    /// Per camera, in the order given.
    pub cameras: Vec<CameraCounts>,
}

/// One camera's share of a run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraCounts {
    pub name: String,
    /// Its images within the odometry's range.
    pub frames_in: usize,
    pub processed: usize,
    /// Frames dropped because a newer one of the same camera arrived first (`--realtime`).
    pub dropped: usize,
}

/// One camera of a run: its name (its outputs' topics with several cameras), its walk (the
/// images, their CameraInfo and extrinsic) and its depth.
pub struct RunCamera<'a> {
    pub name: String,
    pub walk: &'a Walk,
    pub depth: DepthOptions,
}

impl RunSummary {
    pub fn percentile(&self, q: f64) -> f64 {
        percentile(&self.latencies_ms, q).unwrap_or(0.0)
    }
}

pub struct RunOptions {
    pub depth_topic: Option<String>,
    /// The depth camera's CameraInfo, for depth in a frame of its own (default: beside the
    /// depth topic).
    pub depth_camera_info_topic: Option<String>,
    /// Instead of the depth camera's CameraInfo.
    pub depth_intrinsics: Option<Camera>,
    pub copy_input: bool,
    pub overlay: bool,
    pub realtime: bool,
    /// Process only the frames after the first `skip_frames` (the rest is still copied).
    pub skip_frames: usize,
    /// Also return each processed frame's cost image (`RunSummary::costs`), for callers
    /// that evaluate them (the demo) without decoding the output again.
    pub keep_costs: bool,
    /// Consecutive failed frames that end the run (`Failures`).
    pub failure_limit: usize,
    /// With several cameras and `realtime`: each camera's share of the engine
    /// (`cameras::Turns`; empty: all equal).
    pub camera_weights: Vec<u32>,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            depth_topic: None,
            depth_camera_info_topic: None,
            depth_intrinsics: None,
            copy_input: true,
            overlay: false,
            realtime: false,
            skip_frames: 0,
            keep_costs: false,
            failure_limit: DEFAULT_FAILURE_LIMIT,
            camera_weights: vec![],
        }
    }
}

pub use super::writer::{CLOUD_TOPIC, COST_TOPIC, COSTMAP_TOPIC, GRID_MAP_TOPIC, OVERLAY_TOPIC};

/// What the worker side of a run accumulates.
#[derive(Default)]
struct Results {
    processed: usize,
    failures: Failures,
    latencies_ms: Vec<f64>,
    costs: Vec<(u64, CostFrame)>,
    stage_ms: BTreeMap<&'static str, f64>,
    last_costmap: Option<(Grid, glam::DVec3)>,
    /// Frames processed per camera.
    per_camera: Vec<usize>,
    /// Frames handed to the engine in one call with another camera's.
    due_together: usize,
    /// `RunOptions::skip_frames`: each camera's first images left out.
    skip_frames: usize,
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
    progress: impl FnMut(usize, usize),
) -> Result<RunSummary> {
    let camera = RunCamera {
        name: super::cameras::default_name(&walk.image_topic),
        walk,
        depth: DepthOptions {
            topic: opts.depth_topic.clone(),
            camera_info_topic: opts.depth_camera_info_topic.clone(),
            intrinsics: opts.depth_intrinsics.clone(),
        },
    };
    run_cameras(input, out, pipeline, &[camera], opts, progress)
}

/// `run_bag` for several cameras in one pass over the bag and one pipeline (one model, one
/// terrain memory): each camera's cost, overlay and cloud on its own topics, one costmap
/// and grid map fused from all of them. `--realtime` gives each camera a slot for its
/// newest frame, served in turn (`cameras::CameraQueue`). `opts`' depth fields are
/// unused: each camera has its own.
pub fn run_cameras(
    input: &Path,
    out: &Path,
    pipeline: Arc<Pipeline>,
    cameras: &[RunCamera],
    opts: &RunOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<RunSummary> {
    let tolerance_ns = (pipeline.config.tolerance_ms * 1e6) as u64;
    let mut sources = vec![];
    for c in cameras {
        sources.push(BagSource::open(
            input,
            c.walk,
            &c.depth,
            tolerance_ns,
            opts.skip_frames,
        )?);
    }
    let names: Vec<String> = cameras.iter().map(|c| c.name.clone()).collect();
    let several = cameras.len() > 1;
    let weights = super::cameras::weights(&opts.camera_weights, cameras.len())?;
    let frames_in: Vec<usize> = cameras
        .iter()
        .map(|c| c.walk.image_stamps.len().saturating_sub(opts.skip_frames))
        .collect();
    let total = frames_in.iter().sum();
    let tmp = crate::io::temporary(out);
    let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let result = (|| -> Result<RunSummary> {
        let sink = std::io::BufWriter::new(file);
        let writer = Mutex::new(RunWriter::with_cameras(sink, out, &names)?);
        let copy = |m: &BagMessage| -> Result<()> {
            if opts.copy_input {
                hold(&writer).copy(m)?;
            }
            Ok(())
        };
        let threshold = pipeline.engine.config().cost.threshold();
        let mut res = Results {
            failures: Failures::new(opts.failure_limit),
            per_camera: vec![0; cameras.len()],
            skip_frames: opts.skip_frames,
            ..Default::default()
        };
        // One frame's outputs written, once the engine has given its cost and cloud.
        let mut write = |i: usize,
                         p: Placed,
                         arrived: Instant,
                         cost: CostFrame,
                         cloud: Vec<CostPoint>,
                         res: &mut Results|
         -> Result<()> {
            let (f, h, frame) = (p.frame, p.header, p.output_frame.0);
            res.latencies_ms.push(arrived.elapsed().as_secs_f64() * 1e3);
            let t0 = Instant::now();
            let overlay = opts.overlay.then_some((&f.rgb, threshold));
            // one costmap from every camera's terrain
            let grid = match several {
                true => pipeline.costmap(&f, &pipeline.fused_points()),
                false => pipeline.costmap(&f, &cloud),
            };
            let mut messages = FrameMessages::encode(&h, &frame, overlay, &cost, &cloud, &grid)?;
            if let Some(a) = pipeline.adaptation() {
                messages.adapt = Some(adapt_message(
                    &h,
                    &a.status(),
                    cost.model,
                    a.knows(cost.model),
                ));
            }
            hold(&writer).camera_frame(i, &messages)?;
            res.last_costmap = Some((grid, f.base_pose.translation));
            *res.stage_ms.entry("mcap write").or_default() += t0.elapsed().as_secs_f64() * 1e3;
            if opts.keep_costs {
                res.costs.push((f.stamp_ns, cost));
            }
            res.processed += 1;
            res.per_camera[i] += 1;
            progress(res.processed, total);
            Ok(())
        };
        // The pipeline's side: frames in (one, or the cameras' newest due together in one
        // engine call), their outputs written; a frame that fails is counted and skipped
        // (`Failures`), as on the robot.
        let mut work = |due: Vec<(usize, Placed, Instant)>, res: &mut Results| -> Result<()> {
            crate::robot::supervise::point("engine");
            let frames: Vec<&Frame> = due.iter().map(|(_, p, _)| &p.frame).collect();
            if due.len() > 1 {
                res.due_together += due.len();
            }
            let done = match (opts.realtime, frames.as_slice()) {
                (false, [f]) => pipeline
                    .process_timed(f, &mut res.stage_ms)
                    .map(|r| vec![r]),
                _ => pipeline.process_due(&frames),
            };
            let done = match done {
                Ok(r) => r,
                Err(e) => {
                    // every frame of the one call failed
                    for why in each_frame_failed(e, due.len()) {
                        res.failures.failed("processing the frame failed", why)?;
                    }
                    return Ok(());
                }
            };
            res.failures.ok();
            for ((i, p, arrived), (cost, cloud)) in due.into_iter().zip(done) {
                write(i, p, arrived, cost, cloud, res)?;
            }
            Ok(())
        };
        let start = Instant::now();
        let (stats, dropped) = if opts.realtime {
            let batch = || pipeline.takes_batches(cameras.len());
            realtime(&sources, weights, copy, batch, |due| work(due, &mut res))?
        } else {
            let on_frame = |i, p| work(vec![(i, p, Instant::now())], &mut res);
            let stats = stream_cameras(&sources, copy, on_frame)?;
            (stats, vec![0; cameras.len()])
        };
        writer
            .into_inner()
            .unwrap_or_else(|e| e.into_inner())
            .finish()?;
        // the adapted model, as it stands at the end of the walk (`--save-model`)
        let saved_model = match pipeline.adaptation() {
            Some(a) => a.save()?,
            None => None,
        };
        Ok(summary(
            res,
            stats,
            dropped,
            cameras,
            &pipeline,
            start.elapsed().as_secs_f64(),
            saved_model,
        ))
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

/// What a run did, from its results and its sources' statistics.
fn summary(
    res: Results,
    stats: SourceStats,
    dropped: Vec<usize>,
    cameras: &[RunCamera],
    pipeline: &Pipeline,
    wall_s: f64,
    saved_model: Option<std::path::PathBuf>,
) -> RunSummary {
    let mut skipped = stats.unplaced.clone();
    for (reason, (n, detail)) in &res.failures.by_reason.0 {
        let e = skipped.0.entry(reason).or_default();
        e.0 += n;
        e.1 = detail.clone();
    }
    let per_camera = cameras
        .iter()
        .enumerate()
        .map(|(i, c)| CameraCounts {
            name: c.name.clone(),
            frames_in: c.walk.image_stamps.len().saturating_sub(res.skip_frames),
            processed: res.per_camera[i],
            dropped: dropped[i],
        })
        .collect();
    RunSummary {
        due_together: res.due_together,
        frames_in: cameras
            .iter()
            .map(|c| c.walk.image_stamps.len() + c.walk.skipped)
            .sum(),
        processed: res.processed,
        unmatched: stats.unmatched + stats.unplaced.total(),
        skipped,
        bad_messages: stats.bad_messages,
        time_jumps: stats.time_jumps,
        notes: stats.notes,
        nonfinite_points: pipeline.nonfinite_points(),
        outside_points: pipeline.outside_points(),
        dropped: dropped.iter().sum(),
        wall_s,
        latencies_ms: res.latencies_ms,
        costs: res.costs,
        stage_ms: res.stage_ms,
        last_costmap: res.last_costmap,
        adapt: pipeline.adaptation().map(|a| a.status()),
        saved_model,
        cameras: per_camera,
    }
}

/// The sources on a feeder thread, offering each frame at its recorded time (relative to
/// the first) to its camera's slot of one (`CameraQueue`: the newest frame of each camera,
/// served in turn); `work` takes them on this thread, the frames due together in one
/// call while `batch()` says so. Returns the sources' statistics and the frames dropped per
/// camera because the worker was still busy.
fn realtime(
    sources: &[BagSource],
    weights: Vec<u32>,
    copy: impl FnMut(&BagMessage) -> Result<()> + Send,
    batch: impl Fn() -> bool,
    mut work: impl FnMut(Vec<(usize, Placed, Instant)>) -> Result<()>,
) -> Result<(SourceStats, Vec<usize>)> {
    let queue = CameraQueue::new(weights);
    std::thread::scope(|scope| {
        let feeder = scope.spawn(|| {
            let replay_start = Instant::now();
            let mut first: Option<u64> = None;
            // paced by the bag's log time, which only moves forward even where the
            // stamps jump back
            let stats = stream_cameras(sources, copy, |i, p| {
                let t0 = *first.get_or_insert(p.arrived_ns);
                let due = replay_start + Duration::from_nanos(p.arrived_ns.saturating_sub(t0));
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                match queue.offer(i, (p, due)) {
                    false => Err(Error::Input("the pipeline stopped".into())),
                    true => Ok(()),
                }
            });
            queue.close();
            stats
        });
        let worked = (|| -> Result<()> {
            while let Some(due) = queue.take_due(None, batch()) {
                work(due.into_iter().map(|(i, (p, t))| (i, p, t)).collect())?;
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
