//! `stepp run`: a recorded walk in, the planner's inputs out. Each RGB frame is paired with
//! the nearest depth frame and the odometry at its stamp, run through the engine, and
//! written with its pointcloud to a ROS 2 MCAP (schemas embedded), the input copied through.
//! `--realtime` replays at the recorded rate like the live system: a queue of one, the
//! newest frame wins, late frames are dropped and counted, latency from stamp to cloud.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use super::cloud::{CloudConfig, CostPoint, TerrainMemory, depth_points, pointcloud2};
use crate::data::bag::Bag;
use crate::data::cdr::CdrReader;
use crate::data::frames::{Depth, decode_depth, decode_rgb};
use crate::data::geometry::{Camera, Rigid};
use crate::data::messages::{CompressedImage, Header, Image, header};
use crate::data::schemas;
use crate::data::walk::Walk;
use crate::engine::{CostFrame, Stepp};
use crate::error::{Error, Result};
use crate::features::preprocess::RgbImage;

/// `--config C.toml`: pairing tolerance and the cloud's filters (all optional).
#[derive(Clone, Debug, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Largest RGB-to-depth (and odometry range) stamp difference, ms.
    pub tolerance_ms: f64,
    pub cloud: CloudConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            tolerance_ms: 50.0,
            cloud: CloudConfig::default(),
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
    pub depth: Depth,
    /// odom_T_camera at the frame's stamp.
    pub camera_pose: Rigid,
    /// odom_T_base at the frame's stamp (filters are relative to the base).
    pub base_pose: Rigid,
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

    fn cloud(&self, f: &Frame, cost: CostFrame) -> Result<(CostFrame, Vec<CostPoint>)> {
        let cfg = &self.config.cloud;
        let points = depth_points(
            &f.depth,
            &self.camera,
            &cost.cost,
            (cost.width, cost.height),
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
}

impl RunSummary {
    pub fn percentile(&self, q: f64) -> f64 {
        let mut v = self.latencies_ms.clone();
        if v.is_empty() {
            return 0.0;
        }
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[((v.len() - 1) as f64 * q).round() as usize]
    }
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

/// The realtime replay's queue of one: (frame waiting with its arrival time, feeder done,
/// frames dropped), and the worker's wake-up.
type Slot = (Mutex<(Option<(Frame, Instant)>, bool, usize)>, Condvar);

pub const COST_TOPIC: &str = "/stepp/cost";
pub const OVERLAY_TOPIC: &str = "/stepp/overlay";
pub const CLOUD_TOPIC: &str = "/stepp/cloud";

fn find_depth_topic(bag: &Bag, explicit: Option<&str>) -> Result<String> {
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

/// Run a bag through the pipeline into `out` (written to a temporary file, then renamed).
pub fn run_bag(
    input: &Path,
    out: &Path,
    pipeline: Arc<Pipeline>,
    walk: &Walk,
    opts: &RunOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<RunSummary> {
    let bag = Bag::open(input)?;
    let depth_topic = find_depth_topic(&bag, opts.depth_topic.as_deref())?;
    let tol = (pipeline.config.tolerance_ms * 1e6) as u64;
    // Pair every RGB stamp with the nearest depth stamp.
    let mut depth_stamps = vec![];
    let mut depth_frame = String::new();
    for m in bag.messages()? {
        let m = m?;
        if m.topic() == depth_topic {
            let h = header(&mut CdrReader::new(&m.data, &depth_topic)?)?;
            depth_stamps.push(h.stamp_ns);
            depth_frame = h.frame_id;
        }
    }
    depth_stamps.sort();
    let image_frame = {
        let mut f = String::new();
        if let Some(m) = bag.first_message(&walk.image_topic)? {
            f = header(&mut CdrReader::new(&m.data, &walk.image_topic)?)?.frame_id;
        }
        f
    };
    if !depth_frame.is_empty()
        && !image_frame.is_empty()
        && depth_frame != image_frame
        && walk
            .tf
            .lookup(&image_frame, &depth_frame, walk.image_stamps[0])
            .is_none()
    {
        return Err(Error::format(
            input,
            format!(
                "depth frame '{depth_frame}' differs from the image frame '{image_frame}' and no TF connects them; the depth must be aligned to the colour camera"
            ),
        ));
    }
    let mut pairs: HashMap<u64, u64> = HashMap::new(); // rgb stamp -> depth stamp
    let mut unmatched = 0;
    for &t in walk.image_stamps.iter().skip(opts.skip_frames) {
        let i = depth_stamps.partition_point(|&d| d < t);
        let best = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| depth_stamps.get(j))
            .min_by_key(|&&d| d.abs_diff(t));
        match best {
            Some(&d) if d.abs_diff(t) <= tol => {
                pairs.insert(t, d);
            }
            _ => unmatched += 1,
        }
    }
    // How many RGB frames use each depth frame: the last user takes it, earlier ones copy.
    let mut depth_users: HashMap<u64, usize> = HashMap::new();
    for &d in pairs.values() {
        *depth_users.entry(d).or_default() += 1;
    }
    let total = pairs.len();

    // Output MCAP.
    let tmp = crate::io::temporary(out);
    let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let result = (|| -> Result<RunSummary> {
        let mcap_err = |e: mcap::McapError| {
            Error::Input(format!(
                "writing {}: {}",
                out.display(),
                crate::error::with_causes(&e)
            ))
        };
        let mut w = mcap::Writer::new(std::io::BufWriter::new(file)).map_err(mcap_err)?;
        let meta = BTreeMap::new();
        let img_s = w
            .add_schema(Image::SCHEMA, "ros2msg", schemas::image().as_bytes())
            .map_err(mcap_err)?;
        let cimg_s = w
            .add_schema(
                CompressedImage::SCHEMA,
                "ros2msg",
                schemas::compressed_image().as_bytes(),
            )
            .map_err(mcap_err)?;
        let pc_s = w
            .add_schema(
                "sensor_msgs/msg/PointCloud2",
                "ros2msg",
                schemas::pointcloud2().as_bytes(),
            )
            .map_err(mcap_err)?;
        let cost_c = w
            .add_channel(img_s, COST_TOPIC, "cdr", &meta)
            .map_err(mcap_err)?;
        let overlay_c = w
            .add_channel(cimg_s, OVERLAY_TOPIC, "cdr", &meta)
            .map_err(mcap_err)?;
        let cloud_c = w
            .add_channel(pc_s, CLOUD_TOPIC, "cdr", &meta)
            .map_err(mcap_err)?;
        let mut copied: HashMap<u16, u16> = HashMap::new();
        let seq = std::cell::Cell::new(0u32);
        let mut stage: BTreeMap<&'static str, f64> = BTreeMap::new();
        let mut latencies = vec![];
        let mut costs: Vec<(u64, CostFrame)> = vec![];
        let mut processed = 0;
        let mut dropped = 0;
        let start = Instant::now();
        let mut pending_rgb: BTreeMap<u64, RgbImage> = BTreeMap::new();
        let mut depths: BTreeMap<u64, Depth> = BTreeMap::new();
        let mut frames: Vec<Frame> = vec![];
        let threshold = pipeline.engine.config.cost.threshold();

        let write_outputs = |w: &mut mcap::Writer<_>,
                             f: &Frame,
                             cost: &CostFrame,
                             cloud: &[CostPoint],
                             stage: &mut BTreeMap<&'static str, f64>|
         -> Result<()> {
            let t0 = Instant::now();
            let hdr = Header {
                stamp_ns: f.stamp_ns,
                frame_id: image_frame.clone(),
            };
            let data: Vec<u8> = cost.cost.iter().flat_map(|c| c.to_le_bytes()).collect();
            let img = Image {
                header: hdr.clone(),
                height: cost.height as u32,
                width: cost.width as u32,
                encoding: "32FC1".into(),
                is_bigendian: false,
                step: cost.width as u32 * 4,
                data,
            };
            let put = |w: &mut mcap::Writer<_>, c: u16, d: &[u8]| {
                seq.set(seq.get() + 1);
                w.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: c,
                        sequence: seq.get(),
                        log_time: f.stamp_ns,
                        publish_time: f.stamp_ns,
                    },
                    d,
                )
            };
            put(w, cost_c, &img.encode()).map_err(mcap_err)?;
            if opts.overlay {
                let pic = crate::pictures::cost_overlay(&f.rgb, &cost.cost, threshold);
                let mut png = Vec::new();
                image::write_buffer_with_format(
                    &mut std::io::Cursor::new(&mut png),
                    &pic.data,
                    pic.width as u32,
                    pic.height as u32,
                    image::ExtendedColorType::Rgb8,
                    image::ImageFormat::Png,
                )
                .map_err(|e| Error::Input(format!("overlay PNG: {e}")))?;
                put(
                    w,
                    overlay_c,
                    &CompressedImage {
                        header: hdr.clone(),
                        format: "png".into(),
                        data: png,
                    }
                    .encode(),
                )
                .map_err(mcap_err)?;
            }
            put(w, cloud_c, &pointcloud2(cloud, f.stamp_ns)).map_err(mcap_err)?;
            *stage.entry("mcap write").or_default() += t0.elapsed().as_secs_f64() * 1e3;
            Ok(())
        };

        for m in bag.messages()? {
            let m = m?;
            if opts.copy_input {
                let ch = m.channel_id();
                if let std::collections::hash_map::Entry::Vacant(e) = copied.entry(ch) {
                    let (name, enc, data) = m.schema_parts();
                    let s = w.add_schema(name, enc, data).map_err(mcap_err)?;
                    let c = w
                        .add_channel(s, m.topic(), m.message_encoding(), &meta)
                        .map_err(mcap_err)?;
                    e.insert(c);
                }
                seq.set(seq.get() + 1);
                w.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: copied[&ch],
                        sequence: seq.get(),
                        log_time: m.log_time,
                        publish_time: m.publish_time,
                    },
                    &m.data,
                )
                .map_err(mcap_err)?;
            }
            let what = format!("{}: {}", input.display(), m.describe());
            if m.topic() == walk.image_topic {
                let (img, h) = decode_rgb(m.schema(), &m.data, &what)?;
                if pairs.contains_key(&h.stamp_ns) {
                    pending_rgb.insert(h.stamp_ns, img);
                }
            } else if m.topic() == depth_topic {
                let t = header(&mut CdrReader::new(&m.data, &what)?)?.stamp_ns;
                if depth_users.contains_key(&t) {
                    depths.insert(t, decode_depth(&m.data, &what)?);
                }
            }
            // Frames whose RGB and depth have both arrived are ready.
            let ready: Vec<u64> = pending_rgb
                .keys()
                .copied()
                .filter(|t| depths.contains_key(&pairs[t]))
                .collect();
            for t in ready {
                let rgb = pending_rgb.remove(&t).unwrap();
                let d = pairs[&t];
                let users = depth_users.get_mut(&d).unwrap();
                *users -= 1;
                let depth = if *users > 0 {
                    depths[&d].clone()
                } else {
                    depths.remove(&d).unwrap()
                };
                let (Some(base), Some(camera_pose)) = (walk.trajectory.at(t), walk.camera_pose(t))
                else {
                    continue;
                };
                frames.push(Frame {
                    stamp_ns: t,
                    rgb,
                    depth,
                    camera_pose,
                    base_pose: base,
                });
            }
            if !opts.realtime {
                for f in frames.drain(..) {
                    let t0 = Instant::now();
                    let (cost, cloud) = pipeline.process_timed(&f, &mut stage)?;
                    latencies.push(t0.elapsed().as_secs_f64() * 1e3);
                    write_outputs(&mut w, &f, &cost, &cloud, &mut stage)?;
                    if opts.keep_costs {
                        costs.push((f.stamp_ns, cost));
                    }
                    processed += 1;
                    progress(processed, total);
                }
            }
        }
        if opts.realtime {
            // Replay at the recorded rate: a feeder thread offers each frame at its time; the
            // slot holds one frame and a newer one replaces an unprocessed older one.
            frames.sort_by_key(|f| f.stamp_ns);
            let t_first = frames.first().map(|f| f.stamp_ns).unwrap_or(0);
            let slot: Arc<Slot> = Arc::new((Mutex::new((None, false, 0)), Condvar::new()));
            let feeder_slot = slot.clone();
            let replay_start = Instant::now();
            let feeder = std::thread::spawn(move || {
                for f in frames {
                    let due = replay_start + Duration::from_nanos(f.stamp_ns - t_first);
                    if let Some(wait) = due.checked_duration_since(Instant::now()) {
                        std::thread::sleep(wait);
                    }
                    let (lock, cv) = &*feeder_slot;
                    let mut g = lock.lock().unwrap();
                    if g.0.is_some() {
                        g.2 += 1; // the worker is still busy: the older frame is dropped
                    }
                    g.0 = Some((f, due));
                    cv.notify_one();
                }
                let (lock, cv) = &*feeder_slot;
                lock.lock().unwrap().1 = true;
                cv.notify_one();
            });
            loop {
                let item = {
                    let (lock, cv) = &*slot;
                    let mut g = lock.lock().unwrap();
                    while g.0.is_none() && !g.1 {
                        g = cv.wait(g).unwrap();
                    }
                    g.0.take()
                };
                let Some((f, arrived)) = item else { break };
                let (cost, cloud) = pipeline.process(&f)?;
                latencies.push(arrived.elapsed().as_secs_f64() * 1e3);
                write_outputs(&mut w, &f, &cost, &cloud, &mut stage)?;
                if opts.keep_costs {
                    costs.push((f.stamp_ns, cost));
                }
                processed += 1;
                progress(processed, total);
            }
            feeder
                .join()
                .map_err(|_| Error::Input("the replay thread panicked".into()))?;
            dropped = slot.0.lock().unwrap().2;
        }
        w.finish().map_err(mcap_err)?;
        Ok(RunSummary {
            frames_in: walk.image_stamps.len() + walk.skipped,
            processed,
            unmatched,
            dropped,
            wall_s: start.elapsed().as_secs_f64(),
            latencies_ms: latencies,
            stage_ms: stage,
            costs,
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
