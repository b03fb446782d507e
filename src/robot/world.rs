//! What the robot's messages say about the world, whichever source they come from: the
//! camera model, the odometry and TF buffers (bounded, like tf2's), the pairing of images
//! with depth, and the images waiting for their poses. The bag runner feeds it a bag's
//! messages in log order, the live node the network's as they arrive: one code path, so the
//! two cannot drift apart.
//!
//! Time is the caller's: `now_ns` is the bag's log time, the wall clock, or `/clock` under
//! `use_sim_time`; waits are measured in it. Stamps that jump back (a looped bag, a
//! restarted driver, a simulator reset) clear the buffers, as tf2 clears its own, and
//! start a new epoch, so no pose is interpolated across the jump and the terrain memory
//! of the old timeline is forgotten.
//!
//! Depth in the colour image's frame (or the same camera scaled) is aligned; depth in a
//! frame of its own (a RealSense's `depth/image_rect_raw`) is its own camera, and a frame
//! carries that camera (its CameraInfo, beside the depth topic, or `--depth-intrinsics`)
//! and colour_T_depth from TF at the image's stamp, for the pipeline to reproject it.

use std::collections::{BTreeMap, HashSet};
use std::time::Instant;

use super::cloud::DepthCamera;
use super::pipeline::{Frame, Reasons};
use super::sync::{Paired, Synchroniser};
use crate::data::cdr::CdrReader;
use crate::data::frames::{decode_depth, decode_rgb};
use crate::data::geometry::{Camera, MAX_TF_FRAMES, Rigid, TfTree, Trajectory};
use crate::data::messages::{
    CameraInfo, CompressedImage, Header, Image, Odometry, PoseStamped, TfMessage, header,
};
use crate::error::{Error, Result};

/// The inputs by role.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Input {
    Image,
    Depth,
    CameraInfo,
    /// The depth camera's own CameraInfo (needed when the depth has a frame of its own).
    DepthInfo,
    Odometry,
    Tf,
    TfStatic,
}

pub const INPUTS: [Input; 7] = [
    Input::Image,
    Input::Depth,
    Input::CameraInfo,
    Input::DepthInfo,
    Input::Odometry,
    Input::Tf,
    Input::TfStatic,
];

/// What the world listens to and how long it waits.
#[derive(Clone, Debug)]
pub struct WorldOptions {
    pub image_topic: String,
    pub depth_topic: String,
    pub camera_info_topic: String,
    pub odom_topic: String,
    /// `sensor_msgs/msg/Image` or `.../CompressedImage`.
    pub image_schema: &'static str,
    /// `nav_msgs/msg/Odometry` or `geometry_msgs/msg/PoseStamped`.
    pub odom_schema: &'static str,
    /// Instead of CameraInfo.
    pub intrinsics: Option<Camera>,
    /// The depth camera's CameraInfo (image_transport's: beside the depth topic).
    pub depth_camera_info_topic: String,
    /// Instead of the depth camera's CameraInfo.
    pub depth_intrinsics: Option<Camera>,
    /// Instead of TF: the camera optical frame in the odometry's child frame.
    pub extrinsic: Option<Rigid>,
    /// Largest RGB-to-depth stamp difference.
    pub tolerance_ns: u64,
    /// How long (in the caller's time) a paired image may wait for its poses.
    pub wait_ns: u64,
}

impl WorldOptions {
    pub fn topic(&self, input: Input) -> &str {
        match input {
            Input::Image => &self.image_topic,
            Input::Depth => &self.depth_topic,
            Input::CameraInfo => &self.camera_info_topic,
            Input::DepthInfo => &self.depth_camera_info_topic,
            Input::Odometry => &self.odom_topic,
            Input::Tf => "/tf",
            Input::TfStatic => "/tf_static",
        }
    }
}

/// What the world counted.
#[derive(Clone, Debug, Default)]
pub struct WorldCounts {
    pub images_in: usize,
    /// Images that could not be made into frames, by reason.
    pub skipped: Reasons,
    /// Messages that failed to decode, by topic.
    pub bad_messages: BTreeMap<Input, (usize, String)>,
    /// Times the stamps jumped back and the buffers were cleared.
    pub time_jumps: usize,
}

/// A paired image waiting to be placed.
struct Pending {
    pair: Paired,
    header: Header,
    arrived_ns: u64,
    arrived: Instant,
}

/// Why a paired image cannot be placed (yet).
struct Unplaced {
    reason: &'static str,
    detail: String,
    /// Waiting cannot change it: skip at once.
    for_good: bool,
}

/// The frame outputs are in, and for `map_frame` the odometry frame's pose in it.
pub type OutputFrame = (String, Option<Rigid>);

/// A frame ready for the pipeline, with when its image arrived (the caller's time, and
/// the wall clock for latency).
pub struct Placed {
    pub frame: Frame,
    pub header: Header,
    /// The frame the outputs are in (the odometry's, or `map_frame`) and, for
    /// `map_frame`, the odometry frame in it at the frame's stamp.
    pub output_frame: OutputFrame,
    pub arrived_ns: u64,
    pub arrived: Instant,
}

/// How far back the odometry and TF buffers reach (tf2's default cache is 10 s).
pub const BUFFER_NS: u64 = 10_000_000_000;
/// Images waiting for a depth frame at most (a stalled depth stream must not pile them up).
pub const MAX_UNPAIRED: usize = 8;
/// Images waiting for their poses at most.
pub const MAX_PENDING: usize = 16;
/// A stamp this far ahead of its topic's newest is held as suspect until a second one
/// agrees: one bad header must not move the clock (and make every later stamp look like a
/// jump back).
pub const FUTURE_NS: u64 = 10_000_000_000;

/// The caller's time when it does not know it yet (`use_sim_time` before the first
/// `/clock`): images that arrive then wait without a deadline, which starts at the first
/// known time, so none is skipped for a wait the clock never measured.
pub const UNKNOWN_TIME: u64 = u64::MAX;

/// Samples behind their topic's newest (by more than the tolerance), in order among
/// themselves, that confirm a jump back to a new timeline. Fewer are stale samples (a
/// reordered or delayed message, a second publisher on the topic), each skipped and
/// counted: one late message must not erase the robot's state.
pub const CONFIRM_BACK: usize = 3;

/// One stream's watermark: its newest stamp, a far-ahead stamp waiting for a second to
/// agree, and the samples behind it since its last in-order one (a jump back waiting to be
/// confirmed).
#[derive(Default)]
struct Mark {
    newest: Option<u64>,
    ahead: Option<u64>,
    behind: Vec<u64>,
}

/// What a stamp does to its stream's timeline.
#[derive(Debug, PartialEq)]
enum Stamp {
    /// In order (or late by less than the tolerance).
    Ok,
    /// Behind the newest by this many ns, not (yet) confirmed as a new timeline: skipped.
    Stale(u64),
    /// Back by `by` ns, confirmed by `CONFIRM_BACK` samples, the first of them at
    /// `first`: a new timeline.
    JumpedBack { by: u64, first: u64 },
    /// Far ahead of the stream's newest, not (yet) confirmed by a second: skipped.
    FarAhead,
}

impl Mark {
    fn observe(&mut self, t: u64, tolerance_ns: u64) -> Stamp {
        let Some(newest) = self.newest else {
            self.newest = Some(t);
            return Stamp::Ok;
        };
        if t.saturating_add(tolerance_ns) < newest {
            // behind: another sample of a streak that agrees (in order, near the last),
            // or the start of a new streak
            match self.behind.last() {
                Some(&l)
                    if t.saturating_add(tolerance_ns) >= l && t <= l.saturating_add(FUTURE_NS) =>
                {
                    self.behind.push(t);
                }
                _ => {
                    self.behind.clear();
                    self.behind.push(t);
                }
            }
            if self.behind.len() >= CONFIRM_BACK {
                let first = self.behind[0];
                return Stamp::JumpedBack {
                    by: newest - first,
                    first,
                };
            }
            return Stamp::Stale(newest - t);
        }
        self.behind.clear();
        if t > newest.saturating_add(FUTURE_NS) {
            // a second stamp near the first far one confirms a jump forward
            match self.ahead.replace(t) {
                Some(s) if t.abs_diff(s) <= FUTURE_NS => {
                    self.ahead = None;
                    self.newest = Some(t);
                    return Stamp::Ok;
                }
                _ => return Stamp::FarAhead,
            }
        }
        self.ahead = None;
        self.newest = Some(newest.max(t));
        Stamp::Ok
    }
}

/// The watermarks: per topic, and per `/tf` edge (its child frame; tf2 also keeps a cache
/// per frame, and TF publishers of different edges run at different delays).
#[derive(Default)]
struct Watermarks {
    topics: BTreeMap<Input, Mark>,
    edges: std::collections::HashMap<String, Mark>,
    /// The newest `/tf` stamp on the timeline (what the TF buffer is bounded from).
    tf_newest: u64,
}

/// What a stamp belongs to.
#[derive(Clone, Copy)]
enum Stream<'a> {
    Topic(Input),
    /// A `/tf` edge, by its child frame.
    Edge(&'a str),
}

impl Watermarks {
    fn observe(&mut self, s: Stream, t: u64, tolerance_ns: u64) -> Stamp {
        match s {
            Stream::Topic(input) => self
                .topics
                .entry(input)
                .or_default()
                .observe(t, tolerance_ns),
            Stream::Edge(child) => {
                let child = child.trim_start_matches('/');
                if let Some(m) = self.edges.get_mut(child) {
                    return m.observe(t, tolerance_ns);
                }
                // a network naming ever new frames must not grow this without bound
                if self.edges.len() >= MAX_TF_FRAMES {
                    self.edges.clear();
                }
                let mut m = Mark::default();
                // a new edge's first stamp far ahead of every other edge's is held as
                // suspect too (it would bound the TF buffer from there: every edge gone)
                let stamp = if self.tf_newest > 0 && t > self.tf_newest.saturating_add(FUTURE_NS) {
                    m.ahead = Some(t);
                    Stamp::FarAhead
                } else {
                    m.observe(t, tolerance_ns)
                };
                self.edges.insert(child.to_string(), m);
                stamp
            }
        }
    }
}

/// A stale sample held while its stream's jump back is unconfirmed.
struct Held {
    input: Input,
    data: Vec<u8>,
    /// When it arrived (the caller's time), its stamp, and how far behind its stream's
    /// newest.
    now_ns: u64,
    stamp_ns: u64,
    behind_ns: u64,
}

/// Stale samples a stream holds at most while its jump back is unconfirmed: once
/// confirmed, they are read again on the new timeline, so a real jump loses nothing.
const HELD_PER_INPUT: usize = CONFIRM_BACK - 1;

pub struct World {
    pub opts: WorldOptions,
    pub camera: Option<Camera>,
    /// The depth camera's intrinsics and the frame its CameraInfo named ("" when given).
    depth_camera: Option<(Camera, String)>,
    /// The newest image's and depth's frames.
    image_frame: Option<String>,
    depth_frame: Option<String>,
    trajectory: Trajectory,
    child_frame: Option<String>,
    /// The odometry's own frame (its header.frame_id), and the frame outputs go out in
    /// instead when one is asked for (`map_frame`, through TF).
    odom_frame: Option<String>,
    pub map_frame: Option<String>,
    tf: TfTree,
    sync: Synchroniser,
    headers: BTreeMap<u64, (Header, u64, Instant)>,
    pending: Vec<Pending>,
    /// Inputs that have delivered at least one message.
    pub seen: HashSet<Input>,
    watermarks: Watermarks,
    /// Stale samples of streams whose jump back is not yet confirmed, in arrival order:
    /// read again when it is (`HELD_PER_INPUT` per input).
    held: Vec<Held>,
    /// The stamp of the message being decoded, and how far behind it is, when it was
    /// skipped as stale (for `receive` to hold).
    stale_now: Option<(u64, u64)>,
    /// Inputs whose first stale sample has been said.
    stale_said: HashSet<Input>,
    /// Bumped at every jump back: frames carry it, and the pipeline forgets the terrain
    /// of an older epoch.
    pub epoch: u64,
    pub counts: WorldCounts,
    /// Lines to say once (a time jump), for the caller to print or log.
    notes: Vec<String>,
}

impl World {
    pub fn new(opts: WorldOptions) -> World {
        World {
            camera: opts.intrinsics.clone(),
            depth_camera: opts.depth_intrinsics.clone().map(|c| (c, String::new())),
            image_frame: None,
            depth_frame: None,
            trajectory: Trajectory::default(),
            child_frame: None,
            odom_frame: None,
            map_frame: None,
            tf: TfTree::default(),
            sync: Synchroniser::new(opts.tolerance_ns),
            headers: BTreeMap::new(),
            pending: vec![],
            seen: HashSet::new(),
            watermarks: Watermarks::default(),
            held: vec![],
            stale_now: None,
            stale_said: HashSet::new(),
            epoch: 0,
            counts: WorldCounts::default(),
            notes: vec![],
            opts,
        }
    }

    /// Images with no depth frame within the tolerance, so far.
    pub fn unpaired(&self) -> usize {
        self.sync.unmatched
    }

    /// Why depth of a frame of its own cannot be reprojected yet: its camera's intrinsics
    /// are unknown (no depth CameraInfo so far, no `--depth-intrinsics`). None otherwise.
    pub fn depth_intrinsics_missing(&self) -> Option<String> {
        let (image, depth) = (self.image_frame.as_deref()?, self.depth_frame.as_deref()?);
        (self.depth_camera.is_none() && !same_frame(image, depth))
            .then(|| missing_depth_intrinsics(&self.opts, depth, image))
    }

    /// What to say once, since the last call.
    pub fn take_notes(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notes)
    }

    /// One message in at `now_ns`. Decoding errors are counted by topic, not fatal: one bad
    /// message on a live network must not stop the robot's node. Returns the error for
    /// callers that say the first of each kind.
    pub fn receive(&mut self, input: Input, data: &[u8], now_ns: u64) -> Option<Error> {
        self.seen.insert(input);
        let what = format!("topic {}", self.opts.topic(input));
        self.stale_now = None;
        let r = self.decode(input, data, &what, now_ns);
        if let Some((stamp_ns, behind_ns)) = self.stale_now.take() {
            // it may be the first of a new timeline: kept until that is confirmed or not
            if self.held.iter().filter(|h| h.input == input).count() >= HELD_PER_INPUT
                && let Some(i) = self.held.iter().position(|h| h.input == input)
            {
                let h = self.held.remove(i);
                self.stale(h.input, h.behind_ns);
            }
            self.held.push(Held {
                input,
                data: data.to_vec(),
                now_ns,
                stamp_ns,
                behind_ns,
            });
        }
        match r {
            Ok(()) => None,
            Err(e) => {
                let entry = self.counts.bad_messages.entry(input).or_default();
                entry.0 += 1;
                entry.1 = e.to_string();
                Some(e)
            }
        }
    }

    /// Whether a stamp on `input` (`edge`: the `/tf` edge's child frame) belongs to the
    /// current timeline. A stale sample (behind its stream's newest) and a lone far-ahead
    /// stamp are skipped and counted; a jump back confirmed by `CONFIRM_BACK` samples that
    /// agree clears the buffers (and says so), and the stale samples held meanwhile are
    /// read again on the new timeline.
    fn on_timeline(&mut self, input: Input, edge: Option<&str>, t: u64) -> bool {
        let stream = match edge {
            Some(child) => Stream::Edge(child),
            None => Stream::Topic(input),
        };
        match self.watermarks.observe(stream, t, self.opts.tolerance_ns) {
            Stamp::Ok => {
                // an in-order sample ends its input's streak: what it held was stale
                if self.held.iter().any(|h| h.input == input) {
                    for h in self.take_held(|h| h.input == input) {
                        self.stale(h.input, h.behind_ns);
                    }
                }
                true
            }
            Stamp::FarAhead => {
                self.counts.skipped.add(
                    "a header stamp far ahead of its topic's others (held until another agrees)",
                    format!("{} at {:.3} s", self.opts.topic(input), t as f64 * 1e-9),
                );
                false
            }
            Stamp::Stale(by) => {
                // held, and counted as stale once that is sure (`stale`)
                self.stale_now.get_or_insert((t, by));
                false
            }
            Stamp::JumpedBack { by, first } => {
                let topic = self.opts.topic(input).to_string();
                self.jumped_back(by, &topic, first);
                // this sample starts the new timeline's watermark
                self.watermarks.observe(stream, t, self.opts.tolerance_ns);
                true
            }
        }
    }

    /// The stamps jumped back by `by_ns` to a timeline starting at `start_ns` (confirmed on
    /// `on`: a topic, or `/clock` going back): the buffers are cleared, said once, and the
    /// held stale samples near its start (the new timeline's first) are read again on it.
    pub fn jumped_back(&mut self, by_ns: u64, on: &str, start_ns: u64) {
        self.clear();
        self.counts.time_jumps += 1;
        self.notes.push(format!(
            "time jumped back by {:.1} s on {on}: cleared buffers",
            by_ns as f64 * 1e-9
        ));
        for h in std::mem::take(&mut self.held) {
            if h.stamp_ns.abs_diff(start_ns) <= FUTURE_NS {
                self.receive(h.input, &h.data, h.now_ns);
            } else {
                // a lone stale sample of the old timeline stays dropped
                self.stale(h.input, h.behind_ns);
            }
        }
    }

    /// The held samples `which` picks, out of the hold.
    fn take_held(&mut self, which: impl Fn(&Held) -> bool) -> Vec<Held> {
        let (out, keep) = std::mem::take(&mut self.held).into_iter().partition(which);
        self.held = keep;
        out
    }

    /// A sample on `input`, `behind_ns` behind its stream's newest, turned out stale (no
    /// jump back followed): skipped and counted, the first on each topic said.
    fn stale(&mut self, input: Input, behind_ns: u64) {
        let topic = self.opts.topic(input);
        let detail = format!("on {topic}, {:.3} s behind", behind_ns as f64 * 1e-9);
        if self.stale_said.insert(input) {
            self.notes.push(format!(
                "a stale sample {detail} its newest: skipped, not a new timeline \
                 ({CONFIRM_BACK} in a row that agree would be; counted, said once per topic)"
            ));
        }
        self.counts
            .skipped
            .add("a stale sample (older than its topic's newest)", detail);
    }

    /// Forget the old timeline: pairing, odometry, TF (not /tf_static), the waiting images,
    /// every topic's newest stamp; the next frames carry a new epoch.
    pub fn clear(&mut self) {
        self.sync = Synchroniser::new(self.opts.tolerance_ns);
        self.trajectory = Trajectory::default();
        self.tf.forget_dynamic();
        self.headers.clear();
        self.pending.clear();
        self.watermarks = Watermarks::default();
        self.epoch += 1;
    }

    fn decode(&mut self, input: Input, data: &[u8], what: &str, now_ns: u64) -> Result<()> {
        match input {
            Input::Image => {
                self.counts.images_in += 1;
                let (rgb, h) = decode_rgb(self.opts.image_schema, data, what)?;
                note_frame(&mut self.image_frame, &h.frame_id);
                if self.on_timeline(input, None, h.stamp_ns) {
                    self.headers
                        .insert(h.stamp_ns, (h.clone(), now_ns, Instant::now()));
                    self.sync.push_rgb(h.stamp_ns, rgb);
                }
            }
            Input::Depth => {
                let h = header(&mut CdrReader::new(data, what)?)?;
                note_frame(&mut self.depth_frame, &h.frame_id);
                if self.on_timeline(input, None, h.stamp_ns) && self.sync.wants_depth(h.stamp_ns) {
                    let depth = decode_depth(data, what)?;
                    self.sync.push_depth(h.stamp_ns, depth);
                }
            }
            // the newest wins, as for depth (a driver restarted with other intrinsics);
            // given intrinsics are never replaced
            Input::CameraInfo if self.opts.intrinsics.is_none() => {
                let info = CameraInfo::decode(&mut CdrReader::new(data, what)?)?;
                let cam =
                    Camera::from_info(&info).map_err(|e| Error::Input(format!("{what}: {e}")))?;
                if self.camera.as_ref() != Some(&cam) {
                    self.camera = Some(cam);
                }
            }
            Input::CameraInfo => {}
            // the newest wins (a driver restarted at another resolution); given
            // intrinsics are never replaced
            Input::DepthInfo if self.opts.depth_intrinsics.is_none() => {
                let info = CameraInfo::decode(&mut CdrReader::new(data, what)?)?;
                let cam =
                    Camera::from_info(&info).map_err(|e| Error::Input(format!("{what}: {e}")))?;
                self.depth_camera = Some((cam, info.header.frame_id));
            }
            Input::DepthInfo => {}
            Input::Odometry => {
                let mut r = CdrReader::new(data, what)?;
                let (h, pose, child) = if self.opts.odom_schema == PoseStamped::SCHEMA {
                    let p = PoseStamped::decode(&mut r)?;
                    (p.header, p.pose, None)
                } else {
                    let o = Odometry::decode(&mut r)?;
                    (o.header, o.pose, Some(o.child_frame_id))
                };
                let pose =
                    Rigid::from_pose(&pose).map_err(|e| Error::Input(format!("{what}: {e}")))?;
                if self.on_timeline(input, None, h.stamp_ns) {
                    note_frame(&mut self.odom_frame, &h.frame_id);
                    self.trajectory.insert(h.stamp_ns, pose);
                    if child.is_some() {
                        self.child_frame = child;
                    }
                    self.trajectory
                        .forget_before(h.stamp_ns.saturating_sub(BUFFER_NS));
                }
            }
            Input::Tf | Input::TfStatic => {
                let is_static = input == Input::TfStatic;
                for t in TfMessage::decode(&mut CdrReader::new(data, what)?)?.transforms {
                    let tr = Rigid::from_pose(&t.transform)
                        .map_err(|e| Error::Input(format!("{what}: {e}")))?;
                    let stamp = t.header.stamp_ns;
                    // static edges hold for all time; a dynamic one's stamp is watermarked
                    // per edge, as the other topics' are
                    if !is_static && !self.on_timeline(input, Some(&t.child_frame_id), stamp) {
                        continue;
                    }
                    self.tf
                        .insert(&t.header.frame_id, &t.child_frame_id, stamp, tr, is_static);
                    if !is_static {
                        // bounded from the newest stamp on the timeline: a far-future one
                        // is held above, never trusted to forget every edge
                        let w = &mut self.watermarks;
                        w.tf_newest = w.tf_newest.max(stamp);
                        self.tf.forget_before(w.tf_newest.saturating_sub(BUFFER_NS));
                    }
                }
            }
        }
        Ok(())
    }

    /// Pairs decided since the last call join the images waiting for their poses; the
    /// input has ended (`finish`): every image left is decided.
    fn pair(&mut self, finish: bool) {
        let mut pairs = if finish {
            self.sync.finish()
        } else {
            self.sync.ready()
        };
        pairs.extend(self.sync.expire(MAX_UNPAIRED));
        for pair in pairs {
            if let Some((header, arrived_ns, arrived)) = self.headers.remove(&pair.stamp_ns) {
                self.pending.push(Pending {
                    pair,
                    header,
                    arrived_ns,
                    arrived,
                });
            }
        }
        // forget the headers of images the synchroniser gave up on (no depth in tolerance)
        let sync = &self.sync;
        self.headers.retain(|&t, _| sync.holds(t));
        // a pose stream that stopped must not pile images up either
        let over = self.pending.len().saturating_sub(MAX_PENDING);
        for p in self.pending.drain(..over) {
            self.counts.skipped.add(
                "too many images waiting for their poses",
                format!("image at {:.3} s", p.pair.stamp_ns as f64 * 1e-9),
            );
        }
    }

    /// The camera's extrinsic at `t`: given, or TF from the odometry's child frame to the
    /// image's frame.
    fn extrinsic(&self, image_frame: &str, t: u64) -> Option<Rigid> {
        if let Some(e) = self.opts.extrinsic {
            return Some(e);
        }
        let child = self.child_frame.as_deref()?;
        if child.trim_start_matches('/') == image_frame.trim_start_matches('/') {
            return Some(Rigid::IDENTITY);
        }
        self.tf.lookup(child, image_frame, t)
    }

    /// The camera's extrinsic for an image at `t` in `frame` (and the depth's own camera,
    /// when its frame is another), once everything needed to place it is known; else why
    /// not, and whether waiting could still change that.
    fn placement(
        &self,
        frame: &str,
        depth: &str,
        t: u64,
    ) -> std::result::Result<(Rigid, Option<DepthCamera>, OutputFrame), Unplaced> {
        let wait = |reason: &'static str, detail: String| Unplaced {
            reason,
            detail,
            for_good: false,
        };
        let Some((t0, _)) = self.trajectory.range() else {
            return Err(wait("no odometry yet", String::new()));
        };
        if self.camera.is_none() {
            return Err(wait("no CameraInfo yet", String::new()));
        }
        if t < t0 {
            // odometry only moves forward within a timeline: this can never change
            return Err(Unplaced {
                reason: "before the first odometry",
                detail: format!("image at {:.3} s", t as f64 * 1e-9),
                for_good: true,
            });
        }
        if self.trajectory.at(t).is_none() {
            return Err(wait(
                "odometry did not reach the image stamp in time",
                format!("image at {:.3} s", t as f64 * 1e-9),
            ));
        }
        let Some(extrinsic) = self.extrinsic(frame, t) else {
            return Err(wait(
                "no TF from the odometry frame to the image frame",
                format!(
                    "'{}' to '{frame}'",
                    self.child_frame.as_deref().unwrap_or("?")
                ),
            ));
        };
        let output = self
            .output_frame(t)
            .map_err(|detail| wait("no TF from map_frame to the odometry's frame", detail))?;
        if same_frame(depth, frame) {
            return Ok((extrinsic, None, output));
        }
        let Some(colour_t_depth) = self.tf.lookup(frame, depth, t) else {
            return Err(wait(
                "the depth frame is not the image frame and no TF connects them",
                format!("depth '{depth}', image '{frame}'"),
            ));
        };
        match &self.depth_camera {
            None => Err(wait(
                "the depth camera's intrinsics are unknown (a depth frame of its own, no depth CameraInfo)",
                missing_depth_intrinsics(&self.opts, depth, frame),
            )),
            Some((_, info_frame)) if !info_frame.is_empty() && !same_frame(info_frame, depth) => {
                Err(wait(
                    "the depth CameraInfo is another frame's than the depth image's",
                    format!(
                        "CameraInfo on {} for '{info_frame}', depth in '{depth}'",
                        self.opts.depth_camera_info_topic
                    ),
                ))
            }
            Some((camera, _)) => Ok((
                extrinsic,
                Some(DepthCamera {
                    camera: camera.clone(),
                    colour_t_depth,
                }),
                output,
            )),
        }
    }

    /// Every image whose poses are known, placed; those that waited longer than the wait
    /// (or all left, when the input has ended) are skipped with the reason.
    pub fn place(&mut self, now_ns: u64) -> Vec<Placed> {
        self.pair(false);
        self.place_pending(now_ns, false)
    }

    /// The input ended (the end of a bag): decide and place everything still waiting (a
    /// stale sample still held is stale for good).
    pub fn finish(&mut self) -> Vec<Placed> {
        for h in std::mem::take(&mut self.held) {
            self.stale(h.input, h.behind_ns);
        }
        self.pair(true);
        self.place_pending(u64::MAX, true)
    }

    fn place_pending(&mut self, now_ns: u64, last: bool) -> Vec<Placed> {
        let mut out = vec![];
        for mut p in std::mem::take(&mut self.pending) {
            let t = p.pair.stamp_ns;
            if p.arrived_ns == UNKNOWN_TIME {
                p.arrived_ns = now_ns;
            }
            let waited =
                now_ns != UNKNOWN_TIME && now_ns.saturating_sub(p.arrived_ns) >= self.opts.wait_ns;
            let depth_frame = p.pair.depth.header.frame_id.clone();
            match self.placement(&p.header.frame_id, &depth_frame, t) {
                Err(u) if u.for_good || waited || last => {
                    self.counts.skipped.add(u.reason, u.detail);
                }
                Err(_) => self.pending.push(p),
                // `placement` checked that the odometry covers `t`
                Ok((extrinsic, depth_camera, output_frame)) => {
                    let (trajectory, epoch) = (&self.trajectory, self.epoch);
                    // `placement` checked that the camera is known
                    let camera = self.camera.clone().expect("placement needs the camera");
                    let rig = (camera, depth_camera);
                    match Frame::place(p.pair, trajectory, &extrinsic, rig, epoch) {
                        Some(frame) => out.push(Placed {
                            frame,
                            header: p.header,
                            output_frame,
                            arrived_ns: p.arrived_ns,
                            arrived: p.arrived,
                        }),
                        None => {
                            self.counts.skipped.add(
                                "odometry did not reach the image stamp in time",
                                format!("image at {:.3} s", t as f64 * 1e-9),
                            );
                        }
                    }
                }
            }
        }
        out
    }
}

impl World {
    /// The frame the outputs of a frame at `t` are in: the odometry's own (its
    /// header.frame_id, never assumed), or `map_frame` with the odometry frame in it from
    /// TF at `t`; Err names the missing transform.
    pub fn output_frame(&self, t: u64) -> std::result::Result<OutputFrame, String> {
        let odom = self.odom_frame.clone().unwrap_or_default();
        match &self.map_frame {
            Some(map) if !same_frame(map, &odom) => match self.tf.lookup(map, &odom, t) {
                Some(m) => Ok((map.clone(), Some(m))),
                None => Err(format!("'{map}' to '{odom}'")),
            },
            _ => Ok((odom, None)),
        }
    }

    /// The transform from `parent` to `child` at `t` from TF (static and dynamic).
    pub fn lookup(&self, parent: &str, child: &str, t: u64) -> Option<Rigid> {
        self.tf.lookup(parent, child, t)
    }

    /// The newest stamp seen on `input` (in the current timeline).
    pub fn newest(&self, input: Input) -> Option<u64> {
        self.watermarks.topics.get(&input).and_then(|m| m.newest)
    }

    /// The newest image's frame id.
    pub fn image_frame(&self) -> Option<&str> {
        self.image_frame.as_deref()
    }
}

/// Whether two frame ids name one frame (a leading '/' aside, as tf2 does).
pub fn same_frame(a: &str, b: &str) -> bool {
    a.trim_start_matches('/') == b.trim_start_matches('/')
}

/// Keep `slot` at the newest frame id seen (copied only when it changes).
fn note_frame(slot: &mut Option<String>, frame: &str) {
    if slot.as_deref() != Some(frame) {
        *slot = Some(frame.to_string());
    }
}

/// What is said when depth in a frame of its own meets no known intrinsics for its camera:
/// the depth topic, the CameraInfo topic looked for and the flags (the bag runner refuses
/// with it up front; the node says it once and skips those frames with it).
pub fn missing_depth_intrinsics(
    opts: &WorldOptions,
    depth_frame: &str,
    image_frame: &str,
) -> String {
    format!(
        "the depth on {} (frame '{depth_frame}') is not aligned to the colour image (frame '{image_frame}'): it is a camera of its own, reprojected into the colour camera, and its intrinsics are unknown: no CameraInfo on {} (image_transport's, beside the depth topic, unless --depth-camera-info-topic names another); record or publish it, or give --depth-intrinsics \"fx fy cx cy width height\"",
        opts.depth_topic, opts.depth_camera_info_topic
    )
}

/// The image schema a topic name implies: `.../compressed` is a `CompressedImage`.
pub fn image_schema(topic: &str) -> &'static str {
    if topic.ends_with("/compressed") {
        CompressedImage::SCHEMA
    } else {
        Image::SCHEMA
    }
}
