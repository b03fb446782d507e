//! `stepp node`: the paper's online system on a ROS 2 network. Camera, depth, CameraInfo,
//! odometry and TF come in as raw CDR and go into the same `World` the bag runner feeds
//! (decoders, pairing, placing, time jumps: one code path); placed frames go to the engine
//! on its own thread behind a `FrameQueue` (newest wins), and the encoded outputs go to a
//! publisher thread, so a subscriber that stops reading never delays the next frame.
//!
//! A node runs for days: one bad frame (bad data, a failed kernel, a failed publish) is
//! skipped and counted, never the end; it ends when asked (`stop`), after `max_frames`, on
//! a failure no later frame can escape (the GPU lost), or after `failure_limit` failures
//! in a row. Everything it keeps is bounded: buffers by time and count, reasons by the
//! code's own words, latencies by a window, engine plans by an LRU.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ros2_client::dds::rustdds::mio1::{Events, Interest, Poll, Token};

use super::adapt::{AdaptConfig, AdaptStatus, Adaptation};
use super::cameras::CameraQueue;
use super::cloud::CostPoint;
use super::costmap::{GRID_MAP_SCHEMA, Grid, OCCUPANCY_GRID_SCHEMA};
use super::foxglove::LiveView;
use super::network::{Network, NetworkOptions, Qos, RawReader, RawWriter, publish, take_all};
use super::pipeline::{
    DEFAULT_FAILURE_LIMIT, Failures, Frame, Pipeline, Reasons, RunConfig, each_frame_failed,
    percentile,
};
use super::queue::FrameQueue;
pub use super::ros::diagnostics::CameraCounts;
use super::ros::diagnostics::Snapshot;
use super::ros::names::private;
use super::ros::node::{RosNode, RosSetup, camera_info, in_output_frame};
use super::supervise;
use super::world::{INPUTS, Input, Placed, World, WorldOptions, image_schema};
use super::writer::{FrameMessages, POINTCLOUD2_SCHEMA, adapt_message};
use crate::autoencoder::Autoencoder;
use crate::data::cdr::CdrReader;
use crate::data::geometry::{Camera, Rigid};
use crate::data::messages::{
    CameraInfo, CompressedImage, DiagnosticArray, Image, Odometry, TfMessage,
};
use crate::data::walk::camera_info_beside;
use crate::engine::{CostFrame, Stepp};
use crate::error::{Error, Result};
use crate::gpu::hold;

/// What the node listens to and says.
#[derive(Clone, Debug)]
pub struct NodeOptions {
    pub image_topic: String,
    pub depth_topic: String,
    pub camera_info_topic: String,
    /// The depth camera's CameraInfo, for depth in a frame of its own (default: beside the
    /// depth topic).
    pub depth_camera_info_topic: String,
    pub odom_topic: String,
    pub cost_topic: String,
    pub cloud_topic: String,
    pub costmap_topic: String,
    /// `grid_map_msgs/GridMap` of the costmap's window.
    pub grid_map_topic: String,
    pub overlay_topic: String,
    pub overlay: bool,
    /// Frames waiting for the engine at most (1: the newest frame wins).
    pub queue_depth: usize,
    /// How long a paired image may wait for odometry and TF to reach its stamp, ms.
    pub wait_ms: f64,
    pub status_every: Duration,
    /// Instead of CameraInfo.
    pub intrinsics: Option<Camera>,
    /// Instead of the depth camera's CameraInfo.
    pub depth_intrinsics: Option<Camera>,
    /// Instead of TF: the camera optical frame in the odometry's child frame.
    pub extrinsic: Option<Rigid>,
    /// Stop after publishing this many frames (a bounded run, e.g. a benchmark).
    pub max_frames: Option<usize>,
    /// Serve the live view (camera, cost, overlay, cloud) to Foxglove on this address.
    pub foxglove: Option<std::net::SocketAddr>,
    /// Time is `/clock`'s (ROS's `use_sim_time`): waits follow it, not the wall clock.
    pub use_sim_time: bool,
    /// Failed frames in a row that end the node (0: only unrecoverable failures do).
    pub failure_limit: usize,
    /// Online adaptation (`--adapt`), and `/stepp/adapt` with it.
    pub adapt: Option<NodeAdapt>,
    /// Publish the cloud and maps in this frame (through TF from the odometry's frame)
    /// instead of the odometry's own.
    pub map_frame: Option<String>,
    /// The node's parameters and reporting (None: its live settings' values only).
    pub ros: Option<RosSetup>,
    /// Cameras after the first (whose topics are the fields above), served by the one
    /// engine: each its own pairing and placing, outputs `~/<name>/cost` and so on.
    pub more_cameras: Vec<NodeCamera>,
    /// Every camera's name, the first's first (`cameras::camera_names`); used with several
    /// cameras only (one keeps today's output names).
    pub camera_names: Vec<String>,
    /// Each camera's share of the engine (`cameras::Turns`; empty: all 1).
    pub camera_weights: Vec<u32>,
}

/// One more camera's inputs.
#[derive(Clone, Debug)]
pub struct NodeCamera {
    pub image_topic: String,
    pub depth_topic: String,
    pub camera_info_topic: String,
    pub depth_camera_info_topic: String,
}

/// What the node adapts with: the settings, the model the engine runs at the start
/// (`untrained`: `Stepp::untrained`'s, `--model none`) and the extraction settings saved
/// models record.
#[derive(Clone, Debug)]
pub struct NodeAdapt {
    pub config: AdaptConfig,
    pub start: Autoencoder,
    pub untrained: bool,
    pub extractor: serde_json::Value,
    /// Take the camera's height above the ground from TF, this frame (REP 120's
    /// `base_footprint`) to the camera's, instead of `config`'s (`--camera-height`).
    pub ground_frame: Option<String>,
}

impl NodeOptions {
    /// image_transport's convention: the CameraInfo beside the image, `<ns>/camera_info`.
    pub fn camera_info_beside(image_topic: &str) -> String {
        camera_info_beside(image_topic)
    }

    /// Refuse settings that cannot run: a non-finite or negative wait, an empty queue, no
    /// status period.
    pub fn check(&self) -> Result<()> {
        if !(self.wait_ms.is_finite() && self.wait_ms >= 0.0) {
            return Err(Error::Config(format!(
                "wait_ms = {} must be a finite number of milliseconds >= 0",
                self.wait_ms
            )));
        }
        if self.queue_depth == 0 {
            return Err(Error::Config("queue_depth must be at least 1".into()));
        }
        if self.status_every.is_zero() {
            return Err(Error::Config("status_every must be longer than 0".into()));
        }
        Ok(())
    }

    pub fn with_topics(image: &str, depth: &str, odom: &str) -> NodeOptions {
        NodeOptions {
            image_topic: image.into(),
            depth_topic: depth.into(),
            camera_info_topic: Self::camera_info_beside(image),
            depth_camera_info_topic: Self::camera_info_beside(depth),
            odom_topic: odom.into(),
            cost_topic: private("cost"),
            cloud_topic: private("cloud"),
            costmap_topic: private("costmap"),
            grid_map_topic: private("grid_map"),
            overlay_topic: private("overlay"),
            overlay: false,
            queue_depth: 1,
            wait_ms: 500.0,
            status_every: Duration::from_secs(5),
            intrinsics: None,
            depth_intrinsics: None,
            extrinsic: None,
            max_frames: None,
            foxglove: None,
            use_sim_time: false,
            failure_limit: DEFAULT_FAILURE_LIMIT,
            adapt: None,
            map_frame: None,
            ros: None,
            more_cameras: vec![],
            camera_names: vec![],
            camera_weights: vec![],
        }
    }

    /// Whether several cameras share the node.
    pub fn several(&self) -> bool {
        !self.more_cameras.is_empty()
    }

    /// Every camera's inputs, the first's first.
    pub fn cameras(&self) -> Vec<NodeCamera> {
        let first = NodeCamera {
            image_topic: self.image_topic.clone(),
            depth_topic: self.depth_topic.clone(),
            camera_info_topic: self.camera_info_topic.clone(),
            depth_camera_info_topic: self.depth_camera_info_topic.clone(),
        };
        std::iter::once(first)
            .chain(self.more_cameras.iter().cloned())
            .collect()
    }

    /// Camera `i`'s name (with one camera: the image topic's first segment).
    pub fn camera_name(&self, i: usize) -> String {
        match self.camera_names.get(i) {
            Some(n) => n.clone(),
            None => super::cameras::default_name(&self.cameras()[i].image_topic),
        }
    }

    /// Camera `i`'s output `leaf` (cost, cloud, overlay): `given` with one camera,
    /// `~/<name>/<leaf>` with several.
    fn camera_output(&self, i: usize, leaf: &str, given: &str) -> String {
        match self.several() {
            false => given.to_string(),
            true => super::ros::names::camera_private(&self.camera_name(i), leaf),
        }
    }

    fn image_schema(&self) -> &'static str {
        image_schema(&self.image_topic)
    }

    /// Camera `i`'s world.
    fn world(&self, i: usize, tolerance_ns: u64) -> WorldOptions {
        let c = &self.cameras()[i];
        WorldOptions {
            image_topic: c.image_topic.clone(),
            depth_topic: c.depth_topic.clone(),
            camera_info_topic: c.camera_info_topic.clone(),
            odom_topic: self.odom_topic.clone(),
            image_schema: image_schema(&c.image_topic),
            odom_schema: Odometry::SCHEMA,
            intrinsics: self.intrinsics.clone(),
            depth_camera_info_topic: c.depth_camera_info_topic.clone(),
            depth_intrinsics: self.depth_intrinsics.clone(),
            extrinsic: self.extrinsic,
            tolerance_ns,
            wait_ns: (self.wait_ms * 1e6) as u64,
        }
    }
}

/// Latencies kept for the summary's percentiles (the most recent ones): a node running
/// for days must not keep one per frame.
pub const LATENCIES_KEPT: usize = 4096;

/// What a node did, for its last line and for tests.
#[derive(Clone, Debug, Default)]
pub struct NodeSummary {
    pub images_in: usize,
    pub published: usize,
    /// Frames dropped because the engine was busy (the queue was full).
    pub dropped: usize,
    /// With several cameras: frames handed to the engine in one call with another
    /// camera's (the frames due together; batched through the backbone where the engine
    /// measured that faster).
    pub due_together: usize,
    /// Messages DDS overwrote or lost before the node took them (sequence gaps per
    /// publisher): with `dropped`, the whole of what never reached the engine.
    pub lost_in_dds: usize,
    /// `lost_in_dds` by input topic (as named on the network), those with losses only.
    pub lost_by_topic: BTreeMap<String, usize>,
    /// Encoded frames dropped because publishing fell behind the engine.
    pub unpublished: usize,
    /// Messages a stalled subscriber's full send window dropped, by topic.
    pub undelivered: BTreeMap<String, usize>,
    /// Images that could not be made into frames, by reason.
    pub skipped: Reasons,
    /// Frames that failed in the pipeline or in publishing, by stage.
    pub failed: Reasons,
    /// Messages that failed to decode, by topic: (count, last error).
    pub bad_messages: BTreeMap<String, (usize, String)>,
    /// Times the stamps jumped back (buffers and terrain memory cleared).
    pub time_jumps: usize,
    /// Cloud points dropped because their cost was NaN or infinite.
    pub nonfinite_points: usize,
    /// Depth points dropped because the colour camera does not see them (a depth camera
    /// of its own): no cost to give them.
    pub outside_points: usize,
    /// The last `LATENCIES_KEPT` latencies, image arrival to cloud published, ms.
    pub latencies_ms: Vec<f64>,
    /// Online adaptation's state at the end, and where its model was saved.
    pub adapt: Option<AdaptStatus>,
    pub saved_model: Option<std::path::PathBuf>,
    /// Per camera, with several cameras (empty with one).
    pub cameras: Vec<CameraCounts>,
}

impl NodeSummary {
    /// Latency quantile (image arrival to cloud published), ms; 0 with no frame.
    pub fn percentile(&self, q: f64) -> f64 {
        percentile(&self.latencies_ms, q).unwrap_or(0.0)
    }
}

/// The node's outputs on the network: per camera its cost, overlay, cloud and CameraInfo,
/// and one costmap, grid map and (adapting) `~/adapt`.
struct Outputs {
    /// (topic as on the network, writer, messages a stalled subscriber's full window
    /// dropped).
    writers: Vec<(String, RawWriter, std::sync::atomic::AtomicUsize)>,
    /// Per camera: its cost, overlay, cloud and camera_info writers (indices).
    cameras: Vec<[usize; 4]>,
    costmap: usize,
    grid_map: usize,
    adapt: Option<usize>,
}

impl Outputs {
    fn open(net: &Network, opts: &NodeOptions) -> Result<Outputs> {
        let mut writers = vec![];
        let mut add = |topic: &str, schema: &str, qos: Qos| -> Result<usize> {
            let w = net.writer(topic, schema, qos)?;
            writers.push((net.resolve(topic)?, w, Default::default()));
            Ok(writers.len() - 1)
        };
        let mut cameras = vec![];
        for i in 0..opts.cameras().len() {
            let cost = opts.camera_output(i, "cost", &opts.cost_topic);
            cameras.push([
                add(&cost, Image::SCHEMA, Qos::Reliable(10))?,
                // always there: `overlay` can be switched on while the node runs
                add(
                    &opts.camera_output(i, "overlay", &opts.overlay_topic),
                    CompressedImage::SCHEMA,
                    Qos::Reliable(10),
                )?,
                add(
                    &opts.camera_output(i, "cloud", &opts.cloud_topic),
                    POINTCLOUD2_SCHEMA,
                    Qos::Reliable(10),
                )?,
                // beside the cost image (image_transport's convention), same stamp
                add(
                    &camera_info_beside(&cost),
                    CameraInfo::SCHEMA,
                    Qos::Reliable(10),
                )?,
            ]);
        }
        Ok(Outputs {
            cameras,
            // planners read maps latched, as Nav2's StaticLayer does: the newest at once
            costmap: add(&opts.costmap_topic, OCCUPANCY_GRID_SCHEMA, Qos::LatestMap)?,
            grid_map: add(&opts.grid_map_topic, GRID_MAP_SCHEMA, Qos::LatestMap)?,
            // one message per frame, as the cost image it describes
            adapt: match opts.adapt {
                Some(_) => Some(add(
                    &private("adapt"),
                    DiagnosticArray::SCHEMA,
                    Qos::Reliable(10),
                )?),
                None => None,
            },
            writers,
        })
    }

    /// Camera `camera`'s cost topic, as on the network.
    fn cost_topic(&self, camera: usize) -> &str {
        &self.writers[self.cameras[camera][0]].0
    }

    /// Every message of camera `camera`'s frame; those a stalled subscriber's full window
    /// dropped are counted by topic (and said once per topic).
    fn publish(&self, camera: usize, m: FrameMessages) -> Result<()> {
        let [cost, overlay, cloud, info] = self.cameras[camera];
        let out = [
            (Some(info), m.camera_info),
            (Some(cost), Some(m.cost)),
            (Some(overlay), m.overlay),
            (Some(cloud), Some(m.cloud)),
            (Some(self.costmap), Some(m.costmap)),
            (Some(self.grid_map), Some(m.grid_map)),
            (self.adapt, m.adapt),
        ];
        for (i, data) in out {
            let (Some(i), Some(data)) = (i, data) else {
                continue;
            };
            let (topic, w, undelivered) = &self.writers[i];
            if !publish(w, data, topic)? {
                let n = undelivered.fetch_add(1, Ordering::Relaxed);
                if n == 0 {
                    log::warn!(
                        "stepp node: a subscriber of {topic} left the writer's send window \
                         unacknowledged: messages on {topic} are dropped, for every subscriber, \
                         rather than waited for, until it acknowledges or leaves (said once)"
                    );
                }
            }
        }
        Ok(())
    }

    /// Messages dropped because a subscriber's window was full, by topic.
    fn undelivered(&self) -> BTreeMap<String, usize> {
        self.writers
            .iter()
            .map(|(t, _, n)| (t.clone(), n.load(Ordering::Relaxed)))
            .filter(|(_, n)| *n > 0)
            .collect()
    }
}

/// Between the sources and the engine: with one camera a `FrameQueue` of the node's
/// depth; with several a slot per camera for its newest frame, served in turn.
enum Frames {
    One(FrameQueue<Placed>),
    Several(CameraQueue<Placed>),
}

impl Frames {
    fn offer(&self, camera: usize, p: Placed) {
        match self {
            Frames::One(q) => {
                q.offer(p);
            }
            Frames::Several(q) => {
                q.offer(camera, p);
            }
        }
    }
    /// The frames for the engine's next call: one, or with several cameras and `batch`
    /// the newest of every camera due together (`CameraQueue::take_due`).
    fn take_due(&self, batch: bool) -> Option<Vec<Placed>> {
        match self {
            Frames::One(q) => q.take(None).map(|p| vec![p]),
            Frames::Several(q) => q
                .take_due(None, batch)
                .map(|due| due.into_iter().map(|(_, p)| p).collect()),
        }
    }
    fn stop(&self) {
        match self {
            Frames::One(q) => q.stop(),
            Frames::Several(q) => q.stop(),
        }
    }
    fn close(&self) {
        match self {
            Frames::One(q) => q.close(),
            Frames::Several(q) => q.close(),
        }
    }
    /// Frames dropped per camera.
    fn dropped_per(&self) -> Vec<usize> {
        match self {
            Frames::One(q) => vec![q.dropped()],
            Frames::Several(q) => q.dropped(),
        }
    }
    fn dropped(&self) -> usize {
        self.dropped_per().iter().sum()
    }
}

/// The node's workers whose failures count toward `failure_limit`, each its own streak:
/// one worker's successes must not hide another's failing every frame (a publisher
/// failing while the engine succeeds would count 1, 0, 1, 0 on a shared streak).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Worker {
    Engine = 0,
    Publisher = 1,
    Reader = 2,
}

/// What the engine and publisher threads share with the status line and the summary.
#[derive(Default)]
struct Progress {
    published: usize,
    latencies_ms: VecDeque<f64>,
    /// Since the last status line.
    window: Vec<f64>,
    /// By `Worker`.
    failures: [Failures; 3],
    /// The error that ended the node (unrecoverable, or too many failures in a row).
    fatal: Option<Error>,
    /// The pipeline's count of depth points the colour camera does not see, so far.
    outside_points: usize,
    /// Online adaptation's state after the latest frame.
    adapt: Option<AdaptStatus>,
    /// Frames published per camera.
    published_by: Vec<usize>,
    /// Frames handed to the engine in one call with another camera's.
    due_together: usize,
}

impl Progress {
    fn published(&mut self, ms: f64) {
        self.published += 1;
        if self.latencies_ms.len() == LATENCIES_KEPT {
            self.latencies_ms.pop_front();
        }
        self.latencies_ms.push_back(ms);
        if self.window.len() < LATENCIES_KEPT {
            self.window.push(ms);
        }
    }

    /// A unit of `w`'s work succeeded: its streak of failures ends.
    fn ok(&mut self, w: Worker) {
        self.failures[w as usize].ok();
    }

    /// A unit of `w`'s work (a frame, a message) failed at `stage`: counted, or the node's
    /// end.
    fn failed(&mut self, w: Worker, stage: &'static str, e: Error) -> bool {
        match self.failures[w as usize].failed(stage, e) {
            Ok(()) => false,
            Err(fatal) => {
                self.fatal.get_or_insert(fatal);
                true
            }
        }
    }

    /// Every worker's failures, by reason.
    fn reasons(&self) -> Reasons {
        let mut all = Reasons::default();
        for f in &self.failures {
            for (reason, (n, detail)) in &f.by_reason.0 {
                let e = all.0.entry(reason).or_default();
                e.0 += n;
                e.1.clone_from(detail);
            }
        }
        all
    }
}

/// The node's clock: the wall clock since it started, or `/clock` under `use_sim_time`
/// (unknown until the first `/clock` arrives: ROS's time is 0 then, and no wait can be
/// measured in it).
struct Clock {
    start: Instant,
    sim_ns: Option<AtomicU64>,
}

impl Clock {
    fn now_ns(&self) -> u64 {
        match &self.sim_ns {
            Some(t) => t.load(Ordering::Relaxed),
            None => self.start.elapsed().as_nanos() as u64,
        }
    }
}

/// Per input and publisher, the last sequence number taken: a gap is messages DDS
/// overwrote (a keep-last history the node had not yet read) or lost on the wire.
#[derive(Default)]
struct Gaps {
    last: HashMap<(Input, ros2_client::dds::rustdds::GUID), i64>,
    lost: usize,
    /// The same, per input: a burst can overrun another input's history (depth, odometry,
    /// TF) while every image is taken, and "every image accounted for" needs the images'
    /// own.
    lost_by: BTreeMap<Input, usize>,
    /// Messages taken per input (the diagnostics' input rates).
    taken: BTreeMap<Input, usize>,
}

/// Publishers remembered for gap counting at most (publishers come and go).
const GAP_WRITERS_KEPT: usize = 64;

impl Gaps {
    fn saw(&mut self, input: Input, writer: ros2_client::dds::rustdds::GUID, seq: i64) {
        *self.taken.entry(input).or_default() += 1;
        if !self.last.contains_key(&(input, writer)) && self.last.len() >= GAP_WRITERS_KEPT {
            self.last.clear();
        }
        if let Some(prev) = self.last.insert((input, writer), seq)
            && seq > prev + 1
        {
            self.lost += (seq - prev - 1) as usize;
            *self.lost_by.entry(input).or_default() += (seq - prev - 1) as usize;
        }
    }
}

/// The ROS 2 topic of the simulation clock and its type.
const CLOCK_TOPIC: &str = "/clock";
const CLOCK_SCHEMA: &str = "rosgraph_msgs/msg/Clock";

/// Run the node until `stop` is set (the CLI sets it on SIGINT/SIGTERM), `max_frames` are
/// published, or a failure ends it. `say` gets the status and waiting lines.
pub fn run_node(
    engine: Stepp,
    config: RunConfig,
    net_opts: NetworkOptions,
    opts: NodeOptions,
    stop: &AtomicBool,
    say: &(dyn Fn(&str) + Sync),
) -> Result<NodeSummary> {
    opts.check()?;
    supervise::arm_from_env()?;
    let net = Network::join(net_opts)?;
    let mut readers = open_inputs(&net, &opts)?;
    let mut clock_reader = match opts.use_sim_time {
        true => Some(net.reader(CLOCK_TOPIC, CLOCK_SCHEMA, Qos::BestEffort(1))?),
        false => None,
    };
    let outputs = Outputs::open(&net, &opts)?;
    let setup = opts.ros.clone().unwrap_or_else(|| {
        let threshold = engine.config().cost.threshold();
        let status_s = opts.status_every.as_secs_f64();
        RosSetup::minimal(threshold, opts.overlay, status_s, opts.adapt.is_some())
    });
    let ros = Arc::new(RosNode::open(&net, setup)?);
    let rosout = ros.clone();
    let said = move |line: &str| {
        say(line);
        rosout.info(line);
    };
    let say: &(dyn Fn(&str) + Sync) = &said;
    let view = start_view(&net, &opts, say)?;
    let mut poll = Poll::new().map_err(|e| Error::Network(format!("mio poll: {e}")))?;
    for (i, (_, _, r)) in readers.iter_mut().enumerate() {
        poll.registry()
            .register(r, Token(i), Interest::READABLE)
            .map_err(|e| Error::Network(format!("registering a reader: {e}")))?;
    }
    if let Some(r) = clock_reader.as_mut() {
        poll.registry()
            .register(r, Token(readers.len()), Interest::READABLE)
            .map_err(|e| Error::Network(format!("registering the /clock reader: {e}")))?;
    }
    say(&announcement(&net, &opts));
    let tolerance_ns = (config.tolerance_ms * 1e6) as u64;
    let mut worlds = vec![];
    for i in 0..opts.cameras().len() {
        let mut world = World::new(opts.world(i, tolerance_ns));
        world.map_frame = opts.map_frame.clone();
        worlds.push(Mutex::new(world));
    }
    let frames = match opts.several() {
        false => Frames::One(FrameQueue::new(opts.queue_depth)),
        true => Frames::Several(CameraQueue::new(super::cameras::weights(
            &opts.camera_weights,
            worlds.len(),
        )?)),
    };
    let node = Node {
        worlds,
        frames,
        // two encoded frames (or one call's, with several cameras) may wait for the
        // publisher; older ones are dropped
        messages: FrameQueue::new(opts.cameras().len().max(2)),
        progress: Mutex::new(Progress {
            failures: [(); 3].map(|_| Failures::new(opts.failure_limit)),
            published_by: vec![0; opts.cameras().len()],
            ..Default::default()
        }),
        done: AtomicBool::new(false),
        panics_said: Default::default(),
        trainer_panic_said: AtomicBool::new(false),
        clock: Clock {
            start: Instant::now(),
            sim_ns: opts
                .use_sim_time
                .then(|| AtomicU64::new(super::world::UNKNOWN_TIME)),
        },
        opts,
        outputs,
        view,
        net,
        ros,
    };
    let mut engine = Some(engine);
    std::thread::scope(|scope| -> Result<NodeSummary> {
        let node = &node;
        let mut workers: Vec<std::thread::ScopedJoinHandle<()>> = vec![];
        let mut pipeline: Option<Arc<Pipeline>> = None;
        let mut lines = Lines::new();
        let mut events = Events::with_capacity(16);
        let mut gaps = Gaps::default();
        let result = loop {
            if stop.load(Ordering::Relaxed) || node.done.load(Ordering::Relaxed) {
                break Ok(());
            }
            if let Err(e) = poll.poll(&mut events, Some(Duration::from_millis(50)))
                && e.kind() != std::io::ErrorKind::Interrupted
            {
                break Err(Error::Network(format!("mio poll: {e}")));
            }
            if let Some(r) = &clock_reader {
                node.tick_clock(r);
            }
            node.receive_all(&readers, &mut gaps);
            node.ros.spin(|| node.snapshot(&gaps));
            // The pipeline needs the camera model (and, adapting, the camera's height
            // above the ground): it starts once CameraInfo (and TF) is known.
            let camera = match pipeline {
                None => hold(&node.worlds[0]).camera.clone(),
                Some(_) => None,
            };
            if let Some(cam) = camera
                && let Some(adapt_config) = node.adapt_config(&mut lines, say)
            {
                let mut p = Pipeline::new(engine.take().unwrap(), cam.clone(), config.clone());
                if let (Some(a), Some(c)) = (&node.opts.adapt, adapt_config) {
                    match Adaptation::new(c, cam, &a.start, a.untrained, a.extractor.clone()) {
                        Ok(a) => p = p.with_adaptation(a),
                        Err(e) => break Err(e),
                    }
                }
                let p = Arc::new(p);
                let w = p.clone();
                workers.push(scope.spawn(move || node.engine_thread(&w)));
                workers.push(scope.spawn(move || node.publisher_thread()));
                pipeline = Some(p);
            }
            let now = node.clock.now_ns();
            for (i, world) in node.worlds.iter().enumerate() {
                let placed = supervise::guard(|| hold(world).place(now)).unwrap_or_else(|why| {
                    node.reader_failed(node.panicked(Worker::Reader, "placing frames", why));
                    vec![]
                });
                for mut p in placed {
                    p.frame.camera_index = i;
                    node.frames.offer(i, p);
                }
            }
            lines.say(node, &gaps, say);
            if let Err(e) = node.check_workers(&workers, pipeline.as_deref()) {
                break Err(e);
            }
        };
        node.frames.stop();
        node.frames.close();
        node.messages.close();
        let panicked = workers.into_iter().any(|w| w.join().is_err());
        result?;
        if panicked {
            return Err(Error::Input(
                "an engine or publisher thread panicked".into(),
            ));
        }
        if let Some(e) = hold(&node.progress).fatal.take() {
            return Err(e);
        }
        let mut summary = node.summary(&gaps, pipeline.as_deref());
        // the adapted model as it stands when the node stops (`--save-model`)
        if let Some(a) = pipeline.as_deref().and_then(Pipeline::adaptation) {
            summary.adapt = Some(a.status());
            summary.saved_model = a.save()?;
        }
        Ok(summary)
    })
}

/// The node's shared state: the world (fed by the network thread), the queues between the
/// threads, and what they count.
struct Node {
    opts: NodeOptions,
    /// Per camera: its pairing and placing (each fed the shared odometry and TF).
    worlds: Vec<Mutex<World>>,
    frames: Frames,
    /// (camera, its frame's messages, when its image arrived)
    messages: FrameQueue<(usize, FrameMessages, Instant)>,
    progress: Mutex<Progress>,
    /// Set when a thread ends the node (max_frames, a fatal failure).
    done: AtomicBool,
    /// By `Worker`: its first panic has been said.
    panics_said: [AtomicBool; 3],
    trainer_panic_said: AtomicBool,
    clock: Clock,
    outputs: Outputs,
    view: Option<LiveView>,
    net: Network,
    /// Parameters, `/rosout`, `/diagnostics`.
    ros: Arc<RosNode>,
}

impl Node {
    /// Every message waiting on every reader, into the world (and the camera to the view).
    fn receive_all(&self, readers: &[(usize, Input, RawReader)], gaps: &mut Gaps) {
        let now = self.clock.now_ns();
        for (camera, input, r) in readers {
            let topic = hold(&self.worlds[*camera]).opts.topic(*input).to_string();
            let msgs = match take_all(r, &topic) {
                Ok(msgs) => msgs,
                Err(e) => {
                    log::warn!("stepp node: {e}");
                    continue;
                }
            };
            // odometry and TF go into every camera's world, the rest into its camera's
            let shared = matches!(input, Input::Odometry | Input::Tf | Input::TfStatic);
            for m in &msgs {
                gaps.saw(*input, m.writer, m.sequence);
                if let (Some(v), Input::Image, 0) = (&self.view, input, camera) {
                    v.camera(&m.data);
                }
                for (i, world) in self.worlds.iter().enumerate() {
                    if !shared && i != *camera {
                        continue;
                    }
                    let mut world = hold(world);
                    let received = supervise::guard(|| {
                        supervise::point("reader");
                        world.receive(*input, &m.data, now)
                    });
                    match received {
                        Ok(r) => {
                            hold(&self.progress).ok(Worker::Reader);
                            if let Some(e) = r
                                && world.counts.bad_messages[input].0 == 1
                            {
                                log::warn!("stepp node: skipping a bad message: {e}");
                            }
                        }
                        Err(why) => self.reader_panicked(&world, *input, &m.data, why),
                    }
                }
            }
        }
    }

    /// The world panicked on a message: counted as the reader's failure (the node ends
    /// after `failure_limit` in a row), said once with the topic and the message's stamp.
    fn reader_panicked(&self, world: &World, input: Input, data: &[u8], why: String) {
        let topic = world.opts.topic(input);
        // the stamp where the message has a header first (every input but TF's)
        let stamp = CdrReader::new(data, topic)
            .and_then(|mut r| crate::data::messages::header(&mut r))
            .map_or(0, |h| h.stamp_ns);
        let e = self.panicked(Worker::Reader, &message(topic, stamp), why);
        self.reader_failed(e);
    }

    /// The reader's failure: counted, or the node's end.
    fn reader_failed(&self, e: Error) {
        if hold(&self.progress).failed(Worker::Reader, "reading a message failed", e) {
            self.done.store(true, Ordering::Relaxed);
        }
    }

    /// Never alive and silent: a worker thread that ended while the node runs (a panic
    /// past its guard) ends the node, and so does the adaptation trainer panicking
    /// `failure_limit` steps in a row (said once at its first panic).
    fn check_workers(
        &self,
        workers: &[std::thread::ScopedJoinHandle<()>],
        pipeline: Option<&Pipeline>,
    ) -> Result<()> {
        if workers.iter().any(|w| w.is_finished()) && !self.done.load(Ordering::Relaxed) {
            return Err(Error::Input(
                "the engine or publisher thread ended while the node ran".into(),
            ));
        }
        let Some(st) = pipeline
            .and_then(Pipeline::adaptation)
            .map(Adaptation::status)
        else {
            return Ok(());
        };
        let limit = self.opts.failure_limit;
        let last = st.last_panic.as_deref().unwrap_or("");
        if st.panics > 0 && !self.trainer_panic_said.swap(true, Ordering::Relaxed) {
            log::warn!(
                "stepp node: the adaptation trainer panicked: {last}; that step is lost and \
                 the trainer goes on ({limit} in a row end the node; said once)"
            );
        }
        if limit > 0 && st.panics_in_a_row >= limit {
            return Err(Error::Input(format!(
                "the adaptation trainer panicked {} steps in a row; the last: {last}",
                st.panics_in_a_row
            )));
        }
        Ok(())
    }

    /// The newest `/clock` message, as the node's time. `/clock` going back is a new
    /// timeline at once (a simulator reset, a looped `ros2 bag play --clock`), as tf2 takes
    /// it: no topic's samples need to confirm it.
    fn tick_clock(&self, r: &RawReader) {
        let Some(sim) = &self.clock.sim_ns else {
            return;
        };
        if let Ok(msgs) = take_all(r, CLOCK_TOPIC)
            && let Some(m) = msgs.last()
            && let Ok(mut c) = CdrReader::new(&m.data, "topic /clock")
            && let (Ok(sec), Ok(nsec)) = (c.i32(), c.u32())
            && sec >= 0
        {
            let t = sec as u64 * 1_000_000_000 + nsec as u64;
            let before = sim.swap(t, Ordering::Relaxed);
            for world in &self.worlds {
                let mut world = hold(world);
                if before != super::world::UNKNOWN_TIME
                    && t.saturating_add(world.opts.tolerance_ns) < before
                {
                    world.jumped_back(before - t, CLOCK_TOPIC, t);
                }
            }
        }
    }

    /// The engine's thread: the oldest waiting frame (the newest, at depth 1) through the
    /// pipeline, its messages encoded and handed to the publisher; a failed frame is
    /// counted and skipped, and so is one that panicked (supervised: said once, with the
    /// frame).
    ///
    /// With several cameras the frames due together (each camera's newest) go to the
    /// engine in one call, which batches them through the backbone where that measures
    /// faster; once the engine has found that a batch gains nothing here, each frame is
    /// served alone, so that the first is published without waiting for the others.
    fn engine_thread(&self, pipeline: &Pipeline) {
        let cameras = self.opts.cameras().len();
        'frames: while let Some(due) = self.frames.take_due(pipeline.takes_batches(cameras)) {
            let encoded = supervise::guard(|| {
                supervise::point("engine");
                self.encode_frames(pipeline, &due)
            })
            .unwrap_or_else(|why| {
                let units: Vec<String> = due
                    .iter()
                    .map(|p| {
                        let image = &self.opts.cameras()[p.frame.camera_index].image_topic;
                        message(&self.on_network(image), p.header.stamp_ns)
                    })
                    .collect();
                Err(self.panicked(Worker::Engine, &units.join(" and "), why))
            });
            match encoded {
                Ok(done) => {
                    let mut progress = hold(&self.progress);
                    progress.ok(Worker::Engine);
                    progress.outside_points = pipeline.outside_points();
                    if due.len() > 1 {
                        progress.due_together += due.len();
                    }
                    for (_, adapt) in &done {
                        progress.adapt = adapt.clone();
                    }
                    drop(progress);
                    for (p, (m, _)) in due.iter().zip(done) {
                        self.messages.offer((p.frame.camera_index, m, p.arrived));
                    }
                }
                Err(e) => {
                    // every frame of the one call failed
                    for why in each_frame_failed(e, due.len()) {
                        if hold(&self.progress).failed(
                            Worker::Engine,
                            "processing the frame failed",
                            why,
                        ) {
                            break 'frames;
                        }
                    }
                }
            }
        }
        // `done` first: a worker seen ended while `done` is unset died (`check_workers`)
        if hold(&self.progress).fatal.is_some() {
            self.done.store(true, Ordering::Relaxed);
        }
        self.frames.stop();
        self.messages.close();
    }

    /// Frames due together through the pipeline in one call, with the live parameters as
    /// they stand for them, each one's messages encoded in its output frame (and
    /// adaptation's status after it).
    fn encode_frames(
        &self,
        pipeline: &Pipeline,
        due: &[Placed],
    ) -> Result<Vec<(FrameMessages, Option<AdaptStatus>)>> {
        pipeline.set_learning(self.ros.live.adapt());
        let frames: Vec<&Frame> = due.iter().map(|p| &p.frame).collect();
        let done = pipeline.process_due(&frames)?;
        due.iter()
            .zip(done)
            .map(|(p, (cost, cloud))| self.encode_frame(pipeline, p, cost, cloud))
            .collect()
    }

    /// One frame's messages from its cost and cloud, in its output frame.
    fn encode_frame(
        &self,
        pipeline: &Pipeline,
        p: &Placed,
        cost: CostFrame,
        cloud: Vec<CostPoint>,
    ) -> Result<(FrameMessages, Option<AdaptStatus>)> {
        let (f, h) = (&p.frame, &p.header);
        let live = &self.ros.live;
        let (frame, map_t_odom) = &p.output_frame;
        let base = f.base_pose.translation;
        let (cloud, base) = in_output_frame(cloud, base, map_t_odom.as_ref());
        // one costmap from every camera's terrain
        let grid = match self.opts.several() {
            true => {
                let (all, _) = in_output_frame(pipeline.fused_points(), base, map_t_odom.as_ref());
                Grid::from_points(&all, base, &pipeline.config.costmap)
            }
            false => Grid::from_points(&cloud, base, &pipeline.config.costmap),
        };
        let mut m = FrameMessages::encode(
            h,
            frame,
            live.overlay().then_some((&f.rgb, live.threshold())),
            &cost,
            &cloud,
            &grid,
        )?;
        m.camera_info = Some(camera_info(pipeline.camera_of(f), h));
        let adapt = pipeline.adaptation().map(|a| {
            let st = a.status();
            m.adapt = Some(adapt_message(h, &st, cost.model, a.knows(cost.model)));
            st
        });
        Ok((m, adapt))
    }

    /// A worker's unit of work panicked on `unit` (a message: its topic and stamp): said
    /// once per worker (each later one is counted with the failures), and the failure to
    /// count.
    fn panicked(&self, w: Worker, unit: &str, why: String) -> Error {
        let who = match w {
            Worker::Engine => "the engine",
            Worker::Publisher => "the publisher",
            Worker::Reader => "the reader",
        };
        let what = format!("{who} panicked on {unit}: {why}");
        if !self.panics_said[w as usize].swap(true, Ordering::Relaxed) {
            log::warn!(
                "stepp node: {what}; counted as a failure, and {who} goes on ({} failures \
                 in a row end the node; said once)",
                self.opts.failure_limit
            );
        }
        Error::Input(what)
    }

    /// A topic as it is named on the network (relative and `~/` names resolved, remaps
    /// applied), for what the node says.
    fn on_network(&self, topic: &str) -> String {
        self.net
            .resolve(topic)
            .unwrap_or_else(|_| topic.to_string())
    }

    /// The counters `/diagnostics` reports, now.
    fn snapshot(&self, gaps: &Gaps) -> Snapshot {
        let merged = self.merged();
        let cameras = self.per_camera();
        let world = hold(&self.worlds[0]);
        let p = hold(&self.progress);
        let topic = |i: Input| self.on_network(world.opts.topic(i));
        Snapshot {
            inputs: gaps.taken.iter().map(|(i, n)| (topic(*i), *n)).collect(),
            images_in: merged.images_in,
            published: p.published,
            dropped: self.frames.dropped(),
            due_together: p.due_together,
            lost_in_dds: gaps.lost,
            skipped: merged.skipped,
            failed: p.reasons(),
            latencies_ms: p.latencies_ms.iter().copied().collect(),
            adapt: p.adapt.clone(),
            adapt_on: self.ros.live.adapt(),
            cameras,
        }
    }

    /// Every camera's world's counts together (the shared inputs' bad messages once).
    fn merged(&self) -> Merged {
        let mut m = Merged::default();
        for w in &self.worlds {
            let w = hold(w);
            m.images_in += w.counts.images_in;
            m.unpaired += w.unpaired();
            for (reason, (n, detail)) in &w.counts.skipped.0 {
                let e = m.skipped.0.entry(reason).or_default();
                e.0 += n;
                e.1.clone_from(detail);
            }
            for (i, (n, e)) in &w.counts.bad_messages {
                let b = m.bad.entry(w.opts.topic(*i).to_string()).or_default();
                if *n > b.0 {
                    *b = (*n, e.clone());
                }
            }
            m.time_jumps = m.time_jumps.max(w.counts.time_jumps);
        }
        m
    }

    /// Per camera, with several (empty with one).
    fn per_camera(&self) -> Vec<CameraCounts> {
        if !self.opts.several() {
            return vec![];
        }
        let dropped = self.frames.dropped_per();
        let published = hold(&self.progress).published_by.clone();
        (0..self.worlds.len())
            .map(|i| CameraCounts {
                name: self.opts.camera_name(i),
                images_in: hold(&self.worlds[i]).counts.images_in,
                published: published[i],
                dropped: dropped[i],
            })
            .collect()
    }

    /// The adaptation's settings once they can be had: Some(None) without `--adapt`;
    /// with a ground frame (no `--camera-height`), None until TF gives the camera's
    /// height above it (REP 120's `base_footprint` is the robot's projection on the
    /// ground), said once while it waits.
    fn adapt_config(
        &self,
        lines: &mut Lines,
        say: &(dyn Fn(&str) + Sync),
    ) -> Option<Option<AdaptConfig>> {
        let Some(a) = &self.opts.adapt else {
            return Some(None);
        };
        let Some(ground) = &a.ground_frame else {
            return Some(Some(a.config.clone()));
        };
        let world = hold(&self.worlds[0]);
        let image = world.image_frame()?.to_string();
        let t = world.newest(Input::Image)?;
        match world.lookup(ground, &image, t) {
            Some(g) if g.translation.z > 0.0 => {
                let mut c = a.config.clone();
                c.path.camera_height = g.translation.z;
                say(&format!(
                    "adaptation: the camera ('{image}') is {:.3} m above the ground ('{ground}', from TF)",
                    g.translation.z
                ));
                Some(Some(c))
            }
            found => {
                if lines.said.insert("camera height".into()) {
                    say(&format!(
                        "waiting: {} for the camera's height above the ground, which \
                         adaptation needs (--camera-height gives it instead)",
                        match found {
                            Some(g) => format!(
                                "TF puts the camera ('{image}') {:.3} m above '{ground}', not above it",
                                g.translation.z
                            ),
                            None =>
                                format!("no TF from '{ground}' to the camera's frame '{image}'"),
                        }
                    ));
                }
                None
            }
        }
    }

    /// The publisher's thread: each encoded frame onto the network (and the live view). A
    /// reliable subscriber that stops acknowledging can hold this thread, never the engine.
    fn publisher_thread(&self) {
        while let Some((camera, m, arrived)) = self.messages.take(None) {
            let stamp = m.stamp_ns;
            let r = supervise::guard(|| {
                supervise::point("publisher");
                if let (Some(v), 0) = (&self.view, camera) {
                    v.frame(&m);
                }
                self.outputs.publish(camera, m)
            })
            .unwrap_or_else(|why| {
                let unit = message(self.outputs.cost_topic(camera), stamp);
                Err(self.panicked(Worker::Publisher, &unit, why))
            });
            let mut p = hold(&self.progress);
            let end = match r {
                Ok(()) => {
                    p.ok(Worker::Publisher);
                    p.published(arrived.elapsed().as_secs_f64() * 1e3);
                    p.published_by[camera] += 1;
                    self.opts.max_frames.is_some_and(|n| p.published >= n)
                }
                Err(e) => p.failed(Worker::Publisher, "publishing the frame failed", e),
            };
            if end {
                self.done.store(true, Ordering::Relaxed);
                break;
            }
        }
        self.done.store(true, Ordering::Relaxed);
        self.messages.stop();
        self.frames.stop();
    }

    fn summary(&self, gaps: &Gaps, pipeline: Option<&Pipeline>) -> NodeSummary {
        let merged = self.merged();
        let cameras = self.per_camera();
        let world = hold(&self.worlds[0]);
        let p = hold(&self.progress);
        let mut skipped = merged.skipped;
        let unpaired = merged.unpaired;
        if unpaired > 0 {
            let e = skipped
                .0
                .entry("no depth frame within the tolerance")
                .or_default();
            e.0 += unpaired;
        }
        NodeSummary {
            images_in: merged.images_in,
            published: p.published,
            dropped: self.frames.dropped(),
            due_together: p.due_together,
            lost_in_dds: gaps.lost,
            lost_by_topic: gaps
                .lost_by
                .iter()
                .map(|(i, n)| (self.on_network(world.opts.topic(*i)), *n))
                .collect(),
            unpublished: self.messages.dropped(),
            undelivered: self.outputs.undelivered(),
            skipped,
            failed: p.reasons(),
            bad_messages: merged.bad,
            time_jumps: merged.time_jumps,
            nonfinite_points: pipeline.map_or(0, Pipeline::nonfinite_points),
            outside_points: pipeline.map_or(0, Pipeline::outside_points),
            latencies_ms: p.latencies_ms.iter().copied().collect(),
            adapt: None,
            saved_model: None,
            cameras,
        }
    }
}

/// The cameras' worlds' counts together.
#[derive(Default)]
struct Merged {
    images_in: usize,
    unpaired: usize,
    skipped: Reasons,
    bad: BTreeMap<String, (usize, String)>,
    time_jumps: usize,
}

/// A message, as a panic's line names it.
fn message(topic: &str, stamp_ns: u64) -> String {
    format!(
        "the message on {topic} stamped {:.3} s",
        stamp_ns as f64 * 1e-9
    )
}

/// The readers of every input, with the QoS each kind of publisher needs to be heard.
fn open_inputs(net: &Network, opts: &NodeOptions) -> Result<Vec<(usize, Input, RawReader)>> {
    let mut readers = vec![];
    for (i, c) in opts.cameras().iter().enumerate() {
        for input in INPUTS {
            let (topic, schema, qos) = match input {
                // as deep as the engine's queue: a burst of up to that many frames is not
                // overwritten in DDS before the node takes it
                Input::Image => (
                    c.image_topic.as_str(),
                    image_schema(&c.image_topic),
                    Qos::SensorData(opts.queue_depth),
                ),
                Input::Depth => (
                    c.depth_topic.as_str(),
                    Image::SCHEMA,
                    Qos::SensorData(opts.queue_depth),
                ),
                Input::CameraInfo => (
                    c.camera_info_topic.as_str(),
                    CameraInfo::SCHEMA,
                    Qos::BestEffort(10),
                ),
                Input::DepthInfo => (
                    c.depth_camera_info_topic.as_str(),
                    CameraInfo::SCHEMA,
                    Qos::BestEffort(10),
                ),
                Input::Odometry => (
                    opts.odom_topic.as_str(),
                    Odometry::SCHEMA,
                    Qos::BestEffort(100),
                ),
                Input::Tf => ("/tf", TfMessage::SCHEMA, Qos::BestEffort(100)),
                Input::TfStatic => ("/tf_static", TfMessage::SCHEMA, Qos::Latched),
            };
            let shared = matches!(input, Input::Odometry | Input::Tf | Input::TfStatic);
            if (input == Input::CameraInfo && opts.intrinsics.is_some())
                || (input == Input::DepthInfo && opts.depth_intrinsics.is_some())
                || (shared && i > 0)
            {
                continue;
            }
            readers.push((i, input, net.reader(topic, schema, qos)?));
        }
    }
    Ok(readers)
}

/// The live view, when asked for, and the line that says where to find it.
fn start_view(
    net: &Network,
    opts: &NodeOptions,
    say: &(dyn Fn(&str) + Sync),
) -> Result<Option<LiveView>> {
    let Some(addr) = opts.foxglove else {
        return Ok(None);
    };
    // the names as on the network (`~/cost` is `/stepp/cost`)
    let [image, cost, overlay, cloud, costmap] = [
        &opts.image_topic,
        &opts.cost_topic,
        &opts.overlay_topic,
        &opts.cloud_topic,
        &opts.costmap_topic,
    ]
    .map(|t| net.resolve(t));
    let v = LiveView::start(
        addr,
        [&image?, &cost?, &overlay?, &cloud?, &costmap?].map(String::as_str),
        opts.image_schema(),
    )?;
    say(&format!(
        "live view for Foxglove on ws://{}:{} (Open connection -> Foxglove WebSocket)",
        addr.ip(),
        v.port
    ));
    Ok(Some(v))
}

/// The node's first line: who it is, where, and what it turns into what.
fn announcement(net: &Network, opts: &NodeOptions) -> String {
    // the names as on the network (remapped, `~/cost` under the node's name)
    let name = |t: &str| net.resolve(t).unwrap_or_else(|_| t.to_string());
    let cameras: Vec<String> = opts
        .cameras()
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let out = |leaf: &str, given: &str| name(&opts.camera_output(i, leaf, given));
            format!(
                "{}{} + {} -> {}, {}{}",
                match opts.several() {
                    true => format!("camera {}: ", opts.camera_name(i)),
                    false => String::new(),
                },
                name(&c.image_topic),
                name(&c.depth_topic),
                out("cost", &opts.cost_topic),
                out("cloud", &opts.cloud_topic),
                if opts.overlay {
                    format!(", {}", out("overlay", &opts.overlay_topic))
                } else {
                    String::new()
                },
            )
        })
        .collect();
    format!(
        "stepp node '{}' on ROS domain {}{}{}: {}{}",
        net.node_name(),
        net.options.domain_id,
        if net.options.localhost_only {
            " (localhost only)"
        } else {
            ""
        },
        if opts.use_sim_time {
            ", time from /clock"
        } else {
            ""
        },
        cameras.join("; "),
        match opts.several() {
            true => format!("; one {} from all", name(&opts.costmap_topic)),
            false => String::new(),
        }
    )
}

/// The node's lines besides results: notes from the world (a time jump), waiting states
/// (each said once) and the periodic status line.
struct Lines {
    started: Instant,
    status: Status,
    /// What was said once already (bounded: inputs and the code's reasons).
    said: HashSet<String>,
}

impl Lines {
    fn new() -> Lines {
        Lines {
            started: Instant::now(),
            status: Status::new(),
            said: HashSet::new(),
        }
    }

    fn say(&mut self, node: &Node, gaps: &Gaps, say: &(dyn Fn(&str) + Sync)) {
        // the shared inputs' notes (a time jump) come from every camera's world at once:
        // said once
        let mut notes: Vec<String> = vec![];
        for world in &node.worlds {
            for n in hold(world).take_notes() {
                if !notes.contains(&n) {
                    notes.push(n);
                }
            }
        }
        for n in notes {
            say(&n);
        }
        if self.started.elapsed() >= Duration::from_secs(3) {
            for world in &node.worlds {
                say_waiting(&hold(world), &node.net, &mut self.said, say);
            }
        }
        if self.status.due(node.ros.live.status_every()) {
            self.status.say(node, gaps, &mut self.said, say);
        }
    }
}

/// Waiting states, each said once: an input with no message yet, naming what the network
/// does publish.
fn say_waiting(
    world: &World,
    net: &Network,
    said: &mut HashSet<String>,
    say: &(dyn Fn(&str) + Sync),
) {
    for input in INPUTS {
        let needed = match input {
            Input::CameraInfo => world.opts.intrinsics.is_none(),
            // only a depth camera of its own needs it: said below when one is seen
            Input::DepthInfo | Input::Tf | Input::TfStatic => false,
            _ => true,
        };
        if !needed || world.seen.contains(&input) {
            continue;
        }
        let topic = world.opts.topic(input);
        if said.contains(topic) {
            continue;
        }
        said.insert(topic.to_string());
        let seen: Vec<String> = net
            .topics_seen()
            .into_iter()
            .map(|(n, t)| format!("{n} ({t})"))
            .collect();
        say(&format!(
            "waiting: no messages on {topic} yet{}; topics seen: {}",
            if input == Input::CameraInfo {
                " (for CameraInfo)"
            } else {
                ""
            },
            if seen.is_empty() {
                "none".to_string()
            } else {
                seen.join(", ")
            }
        ));
    }
    if let Some(why) = world.depth_intrinsics_missing()
        && said.insert("depth camera intrinsics".into())
    {
        say(&format!(
            "waiting: {why}; until then its frames are skipped (said once)"
        ));
    }
}

/// The periodic status line: rates since the last one, drops, losses, skips, failures,
/// latency percentiles.
struct Status {
    last: Instant,
    images_in: usize,
    published: usize,
    /// Per camera at the last line (several cameras).
    cameras: Vec<CameraCounts>,
}

impl Status {
    fn new() -> Status {
        Status {
            last: Instant::now(),
            images_in: 0,
            published: 0,
            cameras: vec![],
        }
    }

    fn due(&self, every: Duration) -> bool {
        self.last.elapsed() >= every
    }

    fn say(
        &mut self,
        node: &Node,
        gaps: &Gaps,
        said: &mut HashSet<String>,
        say: &(dyn Fn(&str) + Sync),
    ) {
        let dt = self.last.elapsed().as_secs_f64();
        let (window, published, failed, outside, adapt) = {
            let mut p = hold(&node.progress);
            (
                std::mem::take(&mut p.window),
                p.published,
                p.reasons(),
                p.outside_points,
                p.adapt.clone(),
            )
        };
        let q = |x| percentile(&window, x);
        let latency = match (q(0.5), q(0.95), q(0.99)) {
            (Some(a), Some(b), Some(c)) => {
                format!("latency p50 {a:.0} ms, p95 {b:.0} ms, p99 {c:.0} ms")
            }
            _ => "no frame published".into(),
        };
        let merged = node.merged();
        let images_in = merged.images_in;
        let cameras = node.per_camera();
        let each: Vec<String> = cameras
            .iter()
            .map(|c| {
                let before = self.cameras.iter().find(|p| p.name == c.name);
                let d = |f: fn(&CameraCounts) -> usize| {
                    f(c).saturating_sub(before.map_or(0, f)) as f64 / dt
                };
                format!(
                    "{} in {:.1}/s, processed {:.1}/s, {} dropped",
                    c.name,
                    d(|c| c.images_in),
                    d(|c| c.published),
                    c.dropped
                )
            })
            .collect();
        let per_camera = match each.is_empty() {
            true => String::new(),
            false => format!("; cameras: {}", each.join(", ")),
        };
        let outside = match outside {
            0 => String::new(),
            n => format!(", {n} depth points outside the colour image"),
        };
        let adapt = match adapt {
            None => String::new(),
            Some(a) => format!(
                "; adapting: {} rows, {} steps, {} models (version {}{}), loss {}",
                a.rows,
                a.steps,
                a.updates,
                a.model_version,
                if a.updates == 0 && node.opts.adapt.as_ref().is_some_and(|n| n.untrained) {
                    ", cost unknown until the first"
                } else {
                    ""
                },
                a.loss.map_or("-".into(), |l| format!("{l:.4}"))
            ),
        };
        say(&format!(
            "in {:.1} images/s, processed {:.1} frames/s, {} dropped (engine busy), {} lost in DDS, {} skipped, {} unpaired, {} failed, {} undelivered (stalled subscriber){outside}; {latency}{adapt}{per_camera}",
            (images_in - self.images_in) as f64 / dt,
            (published - self.published) as f64 / dt,
            node.frames.dropped(),
            gaps.lost,
            merged.skipped.total(),
            merged.unpaired,
            failed.total(),
            node.outputs.undelivered().values().sum::<usize>(),
        ));
        for (kind, reasons) in [("skipping frames", &merged.skipped), ("failed", &failed)] {
            for (reason, (n, detail)) in &reasons.0 {
                if said.insert(format!("{kind}:{reason}")) {
                    say(&format!("{kind}: {reason} ({n} so far; latest: {detail})"));
                }
            }
        }
        *self = Status {
            last: Instant::now(),
            images_in,
            published,
            cameras,
        };
    }
}
