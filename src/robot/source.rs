//! Synchronised frames from a recorded walk, in one streaming pass over the bag: every
//! message is handed on (for copying), and the camera, depth, odometry and TF messages go
//! into the same `World` the live node feeds from the network, with the bag's log time as
//! its clock: pairing, placing, waiting and time jumps behave as on the robot. A depth
//! camera of its own (depth in another frame than the colour image's) is checked when the
//! bag is opened: its TF to the colour camera, and its intrinsics (the CameraInfo beside
//! the depth topic, or given), which the World hands on with each frame.

use std::collections::HashSet;
use std::path::Path;

use super::pipeline::Reasons;
use super::world::{Input, Placed, World, WorldOptions, missing_depth_intrinsics, same_frame};
use crate::data::bag::{Bag, BagMessage};
use crate::data::cdr::CdrReader;
use crate::data::frames::decode_depth;
use crate::data::geometry::Camera;
use crate::data::messages::{CameraInfo, Image, TfMessage, header};
use crate::data::walk::{Walk, camera_info_beside};
use crate::error::{Error, Result};

/// What a pass saw besides the frames it produced.
#[derive(Clone, Debug, Default)]
pub struct SourceStats {
    /// Images with no depth frame within the tolerance.
    pub unmatched: usize,
    /// Images the odometry or TF could not place, by reason.
    pub unplaced: Reasons,
    /// Messages that could not be decoded (skipped), by topic: (count, last error).
    pub bad_messages: Vec<(String, usize, String)>,
    /// Times the stamps jumped back (the buffers and the terrain memory were cleared).
    pub time_jumps: usize,
    /// What to tell the user, once each (a time jump).
    pub notes: Vec<String>,
}

/// How long, in the bag's log time, an image may wait for the odometry and TF that place
/// it: a recorder logs them within milliseconds; more would only hold memory.
const BAG_WAIT_NS: u64 = 2_000_000_000;

/// Which depth topic, and the depth camera's intrinsics when it is a camera of its own.
#[derive(Clone, Debug, Default)]
pub struct DepthOptions {
    /// The depth topic (default: the only 16UC1/32FC1 image topic).
    pub topic: Option<String>,
    /// The depth camera's CameraInfo (default: `camera_info` beside the depth topic).
    pub camera_info_topic: Option<String>,
    /// Instead of the depth camera's CameraInfo.
    pub intrinsics: Option<Camera>,
}

pub struct BagSource<'a> {
    pub bag: Bag,
    walk: &'a Walk,
    pub depth_topic: String,
    /// The depth camera's CameraInfo topic, and its intrinsics (given, or read from it).
    pub depth_camera_info_topic: String,
    pub depth_intrinsics: Option<Camera>,
    tolerance_ns: u64,
    /// The image stamps to produce frames for.
    wanted: HashSet<u64>,
}

impl<'a> BagSource<'a> {
    /// Frames of `walk`'s images after the first `skip`, paired with the depth topic (given,
    /// or the only 16UC1/32FC1 image topic) within `tolerance_ns`. Depth in a frame of its
    /// own needs a TF to the colour camera and its camera's intrinsics: without either the
    /// bag is refused here, before any frame (the bag is complete: waiting cannot help).
    pub fn open(
        input: &Path,
        walk: &'a Walk,
        depth: &DepthOptions,
        tolerance_ns: u64,
        skip: usize,
    ) -> Result<BagSource<'a>> {
        let bag = Bag::open(input)?;
        let depth_topic = find_depth_topic(&bag, depth.topic.as_deref())?;
        let info_topic = depth
            .camera_info_topic
            .clone()
            .unwrap_or_else(|| camera_info_beside(&depth_topic));
        let mut source = BagSource {
            depth_intrinsics: depth.intrinsics.clone(),
            depth_camera_info_topic: info_topic,
            bag,
            walk,
            depth_topic,
            tolerance_ns,
            wanted: walk.image_stamps.iter().skip(skip).copied().collect(),
        };
        source.check_depth_camera(depth.camera_info_topic.is_some())?;
        Ok(source)
    }

    /// Depth in another frame than the colour image's: a TF must join the two cameras, and
    /// the depth camera's intrinsics must be known (given, or its CameraInfo's first
    /// message, which must be for the depth's frame). `explicit`: the CameraInfo topic was
    /// named, and must exist.
    fn check_depth_camera(&mut self, explicit: bool) -> Result<()> {
        let path = self.bag.path.clone();
        let Some(m) = self.bag.first_message(&self.depth_topic)? else {
            return Ok(());
        };
        let what = format!("{}: {}", path.display(), m.describe());
        let depth_frame = header(&mut CdrReader::new(&m.data, &what)?)?.frame_id;
        let (walk, image_frame) = (self.walk, self.walk.image_frame.as_str());
        if same_frame(&depth_frame, image_frame) || image_frame.is_empty() {
            return Ok(());
        }
        if walk
            .tf
            .lookup(image_frame, &depth_frame, walk.image_stamps[0])
            .is_none()
        {
            return Err(Error::format(&path, unconnected(&depth_frame, image_frame)));
        }
        if self.depth_intrinsics.is_some() {
            return Ok(());
        }
        let topics = self.bag.topics()?;
        let info = &self.depth_camera_info_topic;
        let present = topics
            .iter()
            .any(|t| &t.topic == info && t.schema == CameraInfo::SCHEMA);
        let first = match present {
            true => self.bag.first_message(info)?,
            false if explicit => {
                return Err(Error::format(
                    &path,
                    format!(
                        "has no CameraInfo topic '{info}' (given by --depth-camera-info-topic)"
                    ),
                ));
            }
            false => None,
        };
        let Some(m) = first else {
            return Err(Error::format(
                &path,
                missing_depth_intrinsics(&self.world_options(), &depth_frame, image_frame),
            ));
        };
        let what = format!("{}: {}", path.display(), m.describe());
        let ci = CameraInfo::decode(&mut CdrReader::new(&m.data, &what)?)?;
        let f = &ci.header.frame_id;
        if !f.is_empty() && !same_frame(f, &depth_frame) {
            return Err(Error::format(
                &path,
                format!(
                    "the CameraInfo on {info} is for frame '{f}', not the depth's '{depth_frame}' on {}: name the depth camera's with --depth-camera-info-topic, or give --depth-intrinsics \"fx fy cx cy width height\"",
                    self.depth_topic
                ),
            ));
        }
        let cam =
            Camera::from_info(&ci).map_err(|e| Error::format(&path, format!("{info}: {e}")))?;
        log::info!(
            "depth on {} is a camera of its own (frame '{depth_frame}'): reprojected into the colour camera with the intrinsics on {info}",
            self.depth_topic
        );
        self.depth_intrinsics = Some(cam);
        Ok(())
    }

    fn world(&self) -> World {
        World::new(self.world_options())
    }

    fn world_options(&self) -> WorldOptions {
        let w = self.walk;
        WorldOptions {
            image_topic: w.image_topic.clone(),
            depth_topic: self.depth_topic.clone(),
            camera_info_topic: String::new(),
            // the depth camera's intrinsics, when needed, were read when opening
            depth_camera_info_topic: self.depth_camera_info_topic.clone(),
            depth_intrinsics: self.depth_intrinsics.clone(),
            odom_topic: w.odom_topic.clone(),
            image_schema: w.image_schema,
            odom_schema: w.odom_schema,
            // the walk read the camera model already (CameraInfo, or --intrinsics)
            intrinsics: Some(w.camera.clone()),
            extrinsic: w.extrinsic_given.then_some(w.extrinsic),
            tolerance_ns: self.tolerance_ns,
            wait_ns: BAG_WAIT_NS,
        }
    }

    /// Which input a bag message is, if any.
    fn input(&self, m: &BagMessage) -> Option<Input> {
        let t = m.topic();
        if t == self.walk.image_topic {
            Some(Input::Image)
        } else if t == self.depth_topic {
            Some(Input::Depth)
        } else if t == self.walk.odom_topic {
            Some(Input::Odometry)
        } else if m.schema() == TfMessage::SCHEMA {
            Some(if t.ends_with("tf_static") {
                Input::TfStatic
            } else {
                Input::Tf
            })
        } else {
            None
        }
    }

    /// One pass: each message to `on_message`, each placed frame to `on_frame`, in stamp
    /// order. An error from either stops the pass; a message that does not decode is
    /// skipped and counted.
    pub fn stream(
        &self,
        on_message: impl FnMut(&BagMessage) -> Result<()>,
        mut on_frame: impl FnMut(Placed) -> Result<()>,
    ) -> Result<SourceStats> {
        stream_cameras(std::slice::from_ref(self), on_message, |_, p| on_frame(p))
    }

    /// One bag message into this camera's world (`pass`), the frames it placed to
    /// `on_frame`.
    fn feed(
        &self,
        pass: &mut Pass,
        m: &BagMessage,
        on_frame: &mut impl FnMut(Placed) -> Result<()>,
    ) -> Result<()> {
        let Some(input) = self.input(m) else {
            return Ok(()); // only copied
        };
        let world = &mut pass.world;
        if input == Input::Image || input == Input::Depth {
            let what = format!("{}: {}", self.bag.path.display(), m.describe());
            let Ok(h) = CdrReader::new(&m.data, &what).and_then(|mut r| header(&mut r)) else {
                world.receive(input, &m.data, m.log_time); // counted as a bad message
                return Ok(());
            };
            // images before the first frame asked for (`skip`) are only copied
            if input == Input::Image && !self.wanted.contains(&h.stamp_ns) {
                return Ok(());
            }
            pass.frames.saw(input, &h.frame_id);
            pass.frames.check(self)?;
        }
        world.receive(input, &m.data, m.log_time);
        for p in world.place(m.log_time) {
            on_frame(p)?;
        }
        Ok(())
    }
}

/// One camera's state in a pass.
struct Pass {
    world: World,
    frames: FrameCheck,
}

/// One pass over the bag for every camera (`sources`, each reading the same bag): each
/// message to `on_message` once, then into every camera's own `World` (the odometry and TF
/// into each), each placed frame to `on_frame` with its camera's index, in log order.
/// The statistics add up the cameras' (the shared topics' counted once).
pub fn stream_cameras(
    sources: &[BagSource],
    mut on_message: impl FnMut(&BagMessage) -> Result<()>,
    mut on_frame: impl FnMut(usize, Placed) -> Result<()>,
) -> Result<SourceStats> {
    let Some(first) = sources.first() else {
        return Err(Error::Config("no camera to read".into()));
    };
    let mut passes: Vec<Pass> = sources
        .iter()
        .map(|s| Pass {
            world: s.world(),
            frames: FrameCheck::default(),
        })
        .collect();
    for m in first.bag.messages()? {
        let m = m?;
        on_message(&m)?;
        for (i, (s, pass)) in sources.iter().zip(&mut passes).enumerate() {
            s.feed(pass, &m, &mut |mut p: Placed| {
                p.frame.camera_index = i;
                on_frame(i, p)
            })?;
        }
    }
    let mut stats = SourceStats::default();
    let mut bad: std::collections::BTreeMap<String, (usize, String)> = Default::default();
    for (i, pass) in passes.iter_mut().enumerate() {
        for mut p in pass.world.finish() {
            p.frame.camera_index = i;
            on_frame(i, p)?;
        }
        let world = &mut pass.world;
        stats.unmatched += world.unpaired();
        for (reason, (n, detail)) in &world.counts.skipped.0 {
            let e = stats.unplaced.0.entry(reason).or_default();
            e.0 += n;
            e.1 = detail.clone();
        }
        // odometry and TF go into every camera's world: counted once, by topic
        for (input, (n, e)) in &world.counts.bad_messages {
            let b = bad.entry(world.opts.topic(*input).to_string()).or_default();
            if *n > b.0 {
                *b = (*n, e.clone());
            }
        }
        stats.time_jumps = stats.time_jumps.max(world.counts.time_jumps);
        for note in world.take_notes() {
            if !stats.notes.contains(&note) {
                stats.notes.push(note);
            }
        }
    }
    stats.bad_messages = bad.into_iter().map(|(t, (n, e))| (t, n, e)).collect();
    Ok(stats)
}

/// The image and depth frames a pass has seen, checked once both are known: the depth
/// must be aligned to the colour camera, in the same frame or one TF connects.
#[derive(Default)]
struct FrameCheck {
    image: Option<String>,
    depth: Option<String>,
    done: bool,
}

impl FrameCheck {
    fn saw(&mut self, input: Input, frame: &str) {
        let slot = match input {
            Input::Image => &mut self.image,
            _ => &mut self.depth,
        };
        slot.get_or_insert_with(|| frame.to_string());
    }

    fn check(&mut self, source: &BagSource) -> Result<()> {
        let (Some(img), Some(dep)) = (&self.image, &self.depth) else {
            return Ok(());
        };
        if self.done {
            return Ok(());
        }
        self.done = true;
        let walk = source.walk;
        if img != dep && walk.tf.lookup(img, dep, walk.image_stamps[0]).is_none() {
            return Err(Error::format(&source.bag.path, unconnected(dep, img)));
        }
        Ok(())
    }
}

/// Depth in a frame no TF joins to the colour image's.
fn unconnected(depth: &str, image: &str) -> String {
    format!(
        "depth frame '{depth}' differs from the image frame '{image}' and no TF connects them; a depth camera of its own needs its TF to the colour camera (it is reprojected through it), or use depth aligned to the colour camera"
    )
}

/// The depth topic: `explicit` (which must hold a depth encoding), else the only image
/// topic whose first message is 16UC1 or 32FC1.
pub fn find_depth_topic(bag: &Bag, explicit: Option<&str>) -> Result<String> {
    let topics = bag.topics()?;
    if let Some(t) = explicit {
        let t = bag
            .find_topic(&topics, &[Image::SCHEMA], Some(t), "depth", "--depth-topic")?
            .topic;
        if let Some(m) = bag.first_message(&t)? {
            // fails with the encoding named unless it is a depth encoding
            decode_depth(
                &m.data,
                &format!("{}: {}", bag.path.display(), m.describe()),
            )?;
        }
        return Ok(t);
    }
    let mut found = vec![];
    for t in topics.iter().filter(|t| t.schema == Image::SCHEMA) {
        if let Some(m) = bag.first_message(&t.topic)? {
            let img = Image::decode(&mut CdrReader::new(&m.data, &m.describe())?)?;
            if ["16UC1", "32FC1"].contains(&img.encoding.as_str()) {
                found.push(t.topic.clone());
            }
        }
    }
    match found.as_slice() {
        [one] => Ok(one.clone()),
        [] => Err(Error::format(
            &bag.path,
            "has no depth topic (sensor_msgs/msg/Image in 16UC1 or 32FC1); name one with --depth-topic",
        )),
        many => Err(Error::format(
            &bag.path,
            format!(
                "has several depth topics ({}); choose one with --depth-topic",
                many.join(", ")
            ),
        )),
    }
}
