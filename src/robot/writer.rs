//! The planner's messages: each frame's cost image (`sensor_msgs/Image` 32FC1), optional
//! overlay (`CompressedImage` PNG), pointcloud (`PointCloud2`), costmap (`OccupancyGrid`)
//! and the same window as a `grid_map_msgs/GridMap`, stamped with the camera image's stamp, encoded here once for every way out (`stepp run`'s MCAP file and the
//! live node's network), and `RunWriter`, which writes them and a byte-for-byte copy of
//! the input to MCAP.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};
use std::path::{Path, PathBuf};

use super::adapt::AdaptStatus;
use super::cameras::camera_topic;
use super::cloud::{CostPoint, pointcloud2};
use super::costmap::{GRID_MAP_SCHEMA, Grid, OCCUPANCY_GRID_SCHEMA};
use crate::data::bag::BagMessage;
use crate::data::messages::{CompressedImage, DiagnosticArray, DiagnosticStatus, Header, Image};
use crate::data::schemas;
use crate::engine::CostFrame;
use crate::error::{Error, Result};
use crate::features::preprocess::RgbImage;

pub const COST_TOPIC: &str = "/stepp/cost";
pub const OVERLAY_TOPIC: &str = "/stepp/overlay";
pub const CLOUD_TOPIC: &str = "/stepp/cloud";
pub const COSTMAP_TOPIC: &str = "/stepp/costmap";
pub const GRID_MAP_TOPIC: &str = "/stepp/grid_map";
/// Online adaptation's state with each frame (`diagnostic_msgs/DiagnosticArray`, stamped
/// with the frame's stamp: the cost message of that stamp came from `frame_model`).
pub const ADAPT_TOPIC: &str = "/stepp/adapt";
pub const POINTCLOUD2_SCHEMA: &str = "sensor_msgs/msg/PointCloud2";

/// The cost image as `sensor_msgs/Image` (32FC1, the camera's resolution).
pub fn cost_message(header: &Header, cost: &CostFrame) -> Vec<u8> {
    Image {
        header: header.clone(),
        height: cost.height as u32,
        width: cost.width as u32,
        encoding: "32FC1".into(),
        is_bigendian: false,
        step: cost.width as u32 * 4,
        data: cost.cost.iter().flat_map(|c| c.to_le_bytes()).collect(),
    }
    .encode()
}

/// The cost blended over the camera image, as a PNG `CompressedImage`.
pub fn overlay_message(
    header: &Header,
    rgb: &RgbImage,
    cost: &CostFrame,
    threshold: f32,
) -> Result<Vec<u8>> {
    let pic = crate::pictures::cost_overlay(rgb, &cost.cost, threshold);
    let png = crate::pictures::png_bytes(pic.width as u32, pic.height as u32, &pic.data)
        .map_err(|e| Error::Input(format!("overlay: {e}")))?;
    Ok(CompressedImage {
        header: header.clone(),
        format: "png".into(),
        data: png,
    }
    .encode())
}

/// Adaptation's state at one frame, as `diagnostic_msgs/DiagnosticArray`: one status named
/// "stepp adaptation" whose values say the model version the frame's cost came from
/// (`frame_model`), rows, updates, loss and calibration. WARN while the cost is unknown
/// (no model trained yet).
pub fn adapt_message(header: &Header, st: &AdaptStatus, frame_model: u64, known: bool) -> Vec<u8> {
    let opt = |v: Option<String>| v.unwrap_or_else(|| "none".into());
    let values = [
        ("frame_model_version", frame_model.to_string()),
        ("model_version", st.model_version.to_string()),
        ("cost_known", known.to_string()),
        ("updates", st.updates.to_string()),
        ("steps", st.steps.to_string()),
        ("rows", st.rows.to_string()),
        ("held_out_rows", st.held_out.to_string()),
        ("rows_added", st.rows_added.to_string()),
        ("frames_with_rows", st.frames_with_rows.to_string()),
        ("pending_frames", st.pending.to_string()),
        ("expired_frames", st.expired.to_string()),
        ("loss", opt(st.loss.map(|l| format!("{l:.6}")))),
        ("calibration_p95", opt(st.p95.map(|p| format!("{p:.6}")))),
        ("rejected_models", st.rejected.to_string()),
    ];
    DiagnosticArray {
        header: header.clone(),
        status: vec![DiagnosticStatus {
            level: if known { 0 } else { 1 },
            name: "stepp adaptation".into(),
            message: match (known, &st.last_error) {
                (_, Some(e)) => e.clone(),
                (false, None) => "no model trained yet: cost unknown".into(),
                (true, None) => format!("model {frame_model}"),
            },
            hardware_id: String::new(),
            values: values
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
        }],
    }
    .encode()
}

/// One frame's outgoing messages, CDR-encoded once for every way out (MCAP or network),
/// each stamped with the camera image's stamp.
pub struct FrameMessages {
    pub stamp_ns: u64,
    pub cost: Vec<u8>,
    pub overlay: Option<Vec<u8>>,
    pub cloud: Vec<u8>,
    /// `nav_msgs/OccupancyGrid` around the base.
    pub costmap: Vec<u8>,
    /// `grid_map_msgs/GridMap` of the same window.
    pub grid_map: Vec<u8>,
    /// `/stepp/adapt`, when adapting (`adapt_message`).
    pub adapt: Option<Vec<u8>>,
    /// The live node's `~/camera_info`: the camera's CameraInfo under the cost image's
    /// header.
    pub camera_info: Option<Vec<u8>>,
}

impl FrameMessages {
    /// `overlay`: the camera image and the cost threshold, when an overlay is wanted;
    /// `frame`: the frame of the cloud and maps (the odometry's), the cost image keeping
    /// the camera's (`header`'s).
    pub fn encode(
        header: &Header,
        frame: &str,
        overlay: Option<(&RgbImage, f32)>,
        cost: &CostFrame,
        cloud: &[CostPoint],
        costmap: &Grid,
    ) -> Result<FrameMessages> {
        Ok(FrameMessages {
            stamp_ns: header.stamp_ns,
            cost: cost_message(header, cost),
            overlay: match overlay {
                Some((rgb, threshold)) => Some(overlay_message(header, rgb, cost, threshold)?),
                None => None,
            },
            cloud: pointcloud2(cloud, header.stamp_ns, frame),
            costmap: costmap.encode(header.stamp_ns, frame),
            grid_map: costmap.grid_map(header.stamp_ns, frame),
            adapt: None,
            camera_info: None,
        })
    }
}

/// The run's output MCAP: schemas embedded, the input copied through, our topics.
pub struct RunWriter<W: Write + Seek> {
    w: mcap::Writer<W>,
    out: PathBuf,
    /// Per camera (one with one camera, on today's names).
    cost_c: Vec<u16>,
    overlay_c: Vec<u16>,
    cloud_c: Vec<u16>,
    costmap_c: u16,
    grid_map_c: u16,
    /// `/stepp/adapt`, made with its first message (runs that do not adapt have none).
    adapt_c: Option<u16>,
    /// input channel id -> output channel id
    copied: HashMap<u16, u16>,
    seq: u32,
}

impl<W: Write + Seek> RunWriter<W> {
    /// `out` names the file in errors.
    pub fn new(sink: W, out: &Path) -> Result<RunWriter<W>> {
        Self::with_cameras(sink, out, &["camera".to_string()])
    }

    /// A writer for the cameras `names`: with one camera the topics are `COST_TOPIC`,
    /// `OVERLAY_TOPIC` and `CLOUD_TOPIC`; with several each camera's are
    /// `/stepp/<name>/cost`, `.../overlay` and `.../cloud`. One costmap and grid map.
    pub fn with_cameras(sink: W, out: &Path, names: &[String]) -> Result<RunWriter<W>> {
        let mut w = mcap::Writer::new(sink).map_err(|e| write_error(out, e))?;
        // one schema and one channel per output topic, schemas embedded for Foxglove and ROS
        let mut channel = |schema: &str, text: String, topic: &str| -> Result<u16> {
            let s = w
                .add_schema(schema, "ros2msg", text.as_bytes())
                .map_err(|e| write_error(out, e))?;
            w.add_channel(s, topic, "cdr", &BTreeMap::new())
                .map_err(|e| write_error(out, e))
        };
        let costmap_c = channel(
            OCCUPANCY_GRID_SCHEMA,
            schemas::occupancy_grid(),
            COSTMAP_TOPIC,
        )?;
        let grid_map_c = channel(GRID_MAP_SCHEMA, schemas::grid_map(), GRID_MAP_TOPIC)?;
        let several = names.len() > 1;
        let topic = |leaf: &str, name: &str| camera_topic("/stepp", leaf, name, several);
        let (mut cost_c, mut overlay_c, mut cloud_c) = (vec![], vec![], vec![]);
        for name in names {
            cost_c.push(channel(
                Image::SCHEMA,
                schemas::image(),
                &topic("cost", name),
            )?);
            overlay_c.push(channel(
                CompressedImage::SCHEMA,
                schemas::compressed_image(),
                &topic("overlay", name),
            )?);
            cloud_c.push(channel(
                POINTCLOUD2_SCHEMA,
                schemas::pointcloud2(),
                &topic("cloud", name),
            )?);
        }
        Ok(RunWriter {
            w,
            out: out.to_path_buf(),
            cost_c,
            overlay_c,
            cloud_c,
            costmap_c,
            grid_map_c,
            adapt_c: None,
            copied: HashMap::new(),
            seq: 0,
        })
    }

    fn put(&mut self, channel: u16, stamp_ns: u64, publish_ns: u64, data: &[u8]) -> Result<()> {
        self.seq += 1;
        self.w
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: self.seq,
                    log_time: stamp_ns,
                    publish_time: publish_ns,
                },
                data,
            )
            .map_err(|e| write_error(&self.out, e))
    }

    /// An input message, byte for byte, on its own topic with its own schema.
    pub fn copy(&mut self, m: &BagMessage) -> Result<()> {
        let ch = m.channel_id();
        if !self.copied.contains_key(&ch) {
            let (name, enc, data) = m.schema_parts();
            let err = |e| write_error(&self.out, e);
            let s = self.w.add_schema(name, enc, data).map_err(err)?;
            let c = self
                .w
                .add_channel(s, m.topic(), m.message_encoding(), &BTreeMap::new())
                .map_err(err)?;
            self.copied.insert(ch, c);
        }
        self.put(self.copied[&ch], m.log_time, m.publish_time, &m.data)
    }

    /// One frame's outputs, stamped with the camera image's stamp (never the wall clock).
    pub fn frame(&mut self, m: &FrameMessages) -> Result<()> {
        self.camera_frame(0, m)
    }

    /// Camera `camera`'s frame (its index in `with_cameras`' names): its cost, overlay
    /// and cloud on its topics, the fused maps on the one costmap and grid map.
    pub fn camera_frame(&mut self, camera: usize, m: &FrameMessages) -> Result<()> {
        let t = m.stamp_ns;
        self.put(self.cost_c[camera], t, t, &m.cost)?;
        if let Some(o) = &m.overlay {
            self.put(self.overlay_c[camera], t, t, o)?;
        }
        self.put(self.cloud_c[camera], t, t, &m.cloud)?;
        self.put(self.costmap_c, t, t, &m.costmap)?;
        self.put(self.grid_map_c, t, t, &m.grid_map)?;
        if let Some(a) = &m.adapt {
            let c = match self.adapt_c {
                Some(c) => c,
                None => {
                    let err = |e| write_error(&self.out, e);
                    let text = schemas::diagnostic_array();
                    let s = self
                        .w
                        .add_schema(DiagnosticArray::SCHEMA, "ros2msg", text.as_bytes())
                        .map_err(err)?;
                    let c = self
                        .w
                        .add_channel(s, ADAPT_TOPIC, "cdr", &BTreeMap::new())
                        .map_err(err)?;
                    *self.adapt_c.insert(c)
                }
            };
            self.put(c, t, t, a)?;
        }
        Ok(())
    }

    pub fn finish(mut self) -> Result<()> {
        self.w.finish().map_err(|e| write_error(&self.out, e))?;
        Ok(())
    }
}

fn write_error(out: &Path, e: mcap::McapError) -> Error {
    Error::Input(format!(
        "writing {}: {}",
        out.display(),
        crate::error::with_causes(&e)
    ))
}
