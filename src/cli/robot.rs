//! The paper's online half: a bag through the robot pipeline, and the demo (the main job).

use super::signals::stop_on_signals;
use super::{ModelArgs, WalkArgs, WeightsArgs, gpu, pinhole, print_run_summary};
use std::path::PathBuf;
use std::sync::Arc;
use stepp::autoencoder::Calibration;
use stepp::backend::{BackendChoice, BackendKind};
use stepp::data::walk::Walk;
use stepp::features::VitWeights;
use stepp::robot::adapt::Adaptation;
use stepp::robot::live::{NodeOptions, run_node};
use stepp::robot::network::NetworkOptions;
use stepp::robot::pipeline::{Pipeline, RunConfig};
use stepp::robot::play::{PlayOptions, play};
use stepp::robot::ros::args::RosArgs;
use stepp::robot::ros::node::RosSetup;
use stepp::robot::ros::params::{Declared, LiveSettings};
use stepp::robot::runner::{RunCamera, RunOptions, run_cameras};
use stepp::training::train::Split;
use stepp::{Result, weights};

#[derive(clap::Args)]
pub struct RunArgs {
    #[arg(long)]
    pub bag: PathBuf,
    #[command(flatten)]
    pub m: ModelArgs,
    #[command(flatten)]
    pub walk: WalkArgs,
    /// Depth image, 16UC1 mm or 32FC1 m (default: the only such topic). Aligned to the
    /// colour camera (its frame), or a camera of its own, reprojected into it. Repeated
    /// with --image-topic: one per camera, paired in order.
    #[arg(long)]
    pub depth_topic: Vec<String>,
    #[command(flatten)]
    pub depth_camera: DepthCameraArgs,
    /// A camera's name, repeated in --image-topic's order (default: the image topic's
    /// first segment, /front/color/image_raw -> front). With several cameras its outputs
    /// are /stepp/<name>/cost, /stepp/<name>/cloud and /stepp/<name>/overlay.
    #[arg(long)]
    pub camera_name: Vec<String>,
    /// With --realtime and several cameras: each camera's share of the engine (repeated in
    /// --image-topic's order, integers >= 1; default all 1: round-robin).
    #[arg(long)]
    pub camera_weight: Vec<u32>,
    /// TOML: tolerance_ms and a [cloud] table (see README).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Do not copy the input topics into the output.
    #[arg(long)]
    pub no_copy: bool,
    /// Also write an overlay image per frame.
    #[arg(long)]
    pub overlay: bool,
    /// Replay at the recorded rate like the live system (queue of one, newest wins).
    #[arg(long)]
    pub realtime: bool,
    /// Failed frames in a row that end the run (0: only unrecoverable failures do).
    #[arg(long, default_value_t = stepp::robot::pipeline::DEFAULT_FAILURE_LIMIT)]
    pub max_failures: usize,
    #[command(flatten)]
    pub adapt: super::adapt::AdaptArgs,
}

impl RunArgs {
    pub fn run(self, adapter: &Option<String>) -> Result<()> {
        let RunArgs {
            bag,
            m,
            walk,
            depth_topic,
            depth_camera,
            camera_name,
            camera_weight,
            config,
            out,
            no_copy,
            overlay,
            realtime,
            max_failures,
            adapt,
        } = self;
        let run_cfg = match &config {
            Some(p) => RunConfig::load(p)?,
            None => RunConfig::default(),
        };
        let cams = RunCameras::new(&walk, &depth_topic, &depth_camera, &camera_name)?;
        if !camera_weight.is_empty() && !realtime {
            return Err(stepp::Error::Config(
                "--camera-weight shares the engine under --realtime; without it every frame of every camera is processed".into(),
            ));
        }
        let (engine, start) = super::adapt::engine(&m, &adapt, adapter)?;
        let mut walks = vec![];
        for o in &cams.walks {
            walks.push(Walk::open(&bag, o)?);
        }
        let wk = &walks[0];
        let adaptation = match &start {
            Some((model, untrained)) => Some(Adaptation::new(
                adapt.config(wk.require_camera_height()?, realtime),
                wk.camera.clone(),
                model,
                *untrained,
                super::adapt::extractor(&engine),
            )?),
            None => None,
        };
        let mut pipeline = Pipeline::new(engine, wk.camera.clone(), run_cfg);
        if let Some(a) = adaptation {
            pipeline = pipeline.with_adaptation(a);
        }
        let pipeline = Arc::new(pipeline);
        let opts = RunOptions {
            copy_input: !no_copy,
            overlay,
            realtime,
            failure_limit: max_failures,
            camera_weights: camera_weight,
            ..Default::default()
        };
        let names = stepp::robot::cameras::camera_names(
            &walks
                .iter()
                .map(|w| w.image_topic.clone())
                .collect::<Vec<_>>(),
            &camera_name,
        )?;
        let cameras: Vec<RunCamera> = walks
            .iter()
            .zip(names)
            .zip(cams.depth)
            .map(|((walk, name), depth)| RunCamera { name, walk, depth })
            .collect();
        let mut bar: Option<super::progress::Progress> = None;
        let s = run_cameras(&bag, &out, pipeline, &cameras, &opts, |done, total| {
            bar.get_or_insert_with(|| {
                super::progress::Progress::new("run: frames", Some(total as u64), false, false)
            })
            .set(done as u64, Some(total as u64));
        })?;
        if let Some(b) = bar {
            b.finish();
        }
        print_run_summary(&s, &out);
        if let Some(a) = &s.adapt {
            println!("{}", super::adapt::status_line(a));
        }
        if let Some(p) = &s.saved_model {
            println!("adapted model -> {}", p.display());
        }
        Ok(())
    }
}

/// `stepp run`'s cameras from its flags: each camera's walk options and depth, paired in
/// `--image-topic`'s order.
struct RunCameras {
    walks: Vec<stepp::data::walk::WalkOptions>,
    depth: Vec<stepp::robot::source::DepthOptions>,
}

impl RunCameras {
    fn new(
        walk: &WalkArgs,
        depth_topic: &[String],
        depth_camera: &DepthCameraArgs,
        names: &[String],
    ) -> Result<RunCameras> {
        let n = walk.image_topic.len().max(1);
        for (i, t) in walk.image_topic.iter().enumerate() {
            if walk.image_topic[..i].contains(t) {
                return Err(stepp::Error::Config(format!(
                    "--image-topic {t} is given twice: each camera once"
                )));
            }
        }
        let one_camera = [
            ("--extrinsic", walk.extrinsic.is_some()),
            ("--intrinsics", walk.intrinsics.is_some()),
            (
                "--depth-camera-info-topic",
                depth_camera.depth_camera_info_topic.is_some(),
            ),
            (
                "--depth-intrinsics",
                depth_camera.depth_intrinsics.is_some(),
            ),
        ];
        for (flag, given) in one_camera {
            if given && n > 1 {
                return Err(stepp::Error::Config(format!(
                    "{flag} describes one camera: with several cameras each one's comes from TF and its CameraInfo (beside its image or depth topic)"
                )));
            }
        }
        if n > 1 && depth_topic.len() != n {
            return Err(stepp::Error::Config(format!(
                "{} --depth-topic for {n} --image-topic: with several cameras give each its depth, in the same order",
                depth_topic.len()
            )));
        }
        if depth_topic.len() > n {
            return Err(stepp::Error::Config(format!(
                "{} --depth-topic for one camera: give one per --image-topic",
                depth_topic.len()
            )));
        }
        if !names.is_empty() && names.len() != n {
            return Err(stepp::Error::Config(format!(
                "{} --camera-name for {n} cameras: give one name per --image-topic, in the same order",
                names.len()
            )));
        }
        let images = stepp::robot::cameras::paired(&walk.image_topic, n, "--image-topic")?;
        let infos =
            stepp::robot::cameras::paired(&walk.camera_info_topic, n, "--camera-info-topic")?;
        let depths = stepp::robot::cameras::paired(depth_topic, n, "--depth-topic")?;
        let mut cams = RunCameras {
            walks: vec![],
            depth: vec![],
        };
        for i in 0..n {
            cams.walks
                .push(walk.camera_options(images[i].as_ref(), infos[i].as_ref())?);
            cams.depth.push(stepp::robot::source::DepthOptions {
                topic: depths[i].clone(),
                camera_info_topic: depth_camera.depth_camera_info_topic.clone(),
                intrinsics: depth_camera.intrinsics()?,
            });
        }
        Ok(cams)
    }
}

/// A depth camera of its own (depth in another frame than the colour image's).
#[derive(clap::Args)]
pub struct DepthCameraArgs {
    /// The depth camera's CameraInfo (default: camera_info beside the depth topic).
    #[arg(long)]
    pub depth_camera_info_topic: Option<String>,
    /// The depth camera's pinhole intrinsics instead: "fx fy cx cy width height".
    #[arg(long)]
    pub depth_intrinsics: Option<String>,
}

impl DepthCameraArgs {
    fn intrinsics(&self) -> Result<Option<stepp::data::geometry::Camera>> {
        self.depth_intrinsics
            .as_deref()
            .map(|s| pinhole(s, "--depth-intrinsics"))
            .transpose()
    }
}

/// Where on the ROS 2 network: ROS_DOMAIN_ID, ROS_LOCALHOST_ONLY=1 (Humble) and
/// ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (Jazzy) are honoured, `--localhost` forces it.
#[derive(clap::Args)]
pub struct Ros2Args {
    /// The node's name (default: stepp for the node, stepp_play for play; `--ros-args -r
    /// __node:=NAME` overrides it).
    #[arg(long)]
    pub node_name: Option<String>,
    /// The node's namespace (relative topic names resolve in it; `-r __ns:=/NS` overrides).
    #[arg(long, default_value = "/")]
    pub namespace: String,
    /// Discover and talk on 127.0.0.1 only (as ROS_LOCALHOST_ONLY=1).
    #[arg(long)]
    pub localhost: bool,
    /// The ROS 2 distribution to introduce the node as: humble or jazzy (default:
    /// ROS_DISTRO, else jazzy). They differ in the entity ids `ros2 node list` reads.
    #[arg(long)]
    pub ros_distro: Option<String>,
}

impl Ros2Args {
    fn options(&self, default_name: &str, ros: &RosArgs) -> Result<NetworkOptions> {
        let name = self.node_name.as_deref().unwrap_or(default_name);
        let mut o = NetworkOptions::from_env_as(name, &self.namespace, self.ros_distro.as_deref())?;
        o.localhost_only |= self.localhost;
        o.remaps = ros.remaps.clone();
        Ok(o)
    }
}

#[derive(clap::Args)]
pub struct NodeArgs {
    #[command(flatten)]
    pub m: ModelArgs,
    /// Camera image (sensor_msgs/Image; a topic ending in /compressed: CompressedImage);
    /// repeated (or comma-separated; as a parameter a string array) for several cameras,
    /// one engine serving them all.
    #[arg(long, required = true, value_delimiter = ',')]
    pub image_topic: Vec<String>,
    /// Depth image (16UC1 mm or 32FC1 m): aligned to the camera (its frame), or a camera
    /// of its own, reprojected into it; one per --image-topic, paired in order.
    #[arg(long, required = true, value_delimiter = ',')]
    pub depth_topic: Vec<String>,
    /// A camera's name, one per --image-topic (default: the image topic's first segment);
    /// with several cameras its outputs are ~/<name>/cost, ~/<name>/cloud,
    /// ~/<name>/overlay and ~/<name>/camera_info.
    #[arg(long, value_delimiter = ',')]
    pub camera_name: Vec<String>,
    /// With several cameras: each camera's share of the engine, one per --image-topic
    /// (integers >= 1; default all 1: round-robin over each camera's newest frame).
    #[arg(long, value_delimiter = ',')]
    pub camera_weight: Vec<u32>,
    #[command(flatten)]
    pub depth_camera: DepthCameraArgs,
    /// CameraInfo (default: camera_info beside the image topic, image_transport's way).
    #[arg(long)]
    pub camera_info_topic: Option<String>,
    /// Odometry (nav_msgs/Odometry) of the base.
    #[arg(long)]
    pub odom_topic: String,
    /// Camera optical frame in the odometry's child frame: "x y z qx qy qz qw" (default: TF).
    #[arg(long)]
    pub extrinsic: Option<String>,
    /// Pinhole intrinsics instead of CameraInfo: "fx fy cx cy width height".
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// The cost image (sensor_msgs/Image 32FC1, the camera's frame; ~/camera_info beside it).
    #[arg(long, default_value = "~/cost")]
    pub cost_topic: String,
    /// The remembered cost pointcloud (PointCloud2, the odometry's frame or map_frame).
    #[arg(long, default_value = "~/cloud")]
    pub cloud_topic: String,
    /// The rolling costmap (nav_msgs/OccupancyGrid, latched, for Nav2's StaticLayer).
    #[arg(long, default_value = "~/costmap")]
    pub costmap_topic: String,
    /// grid_map_msgs/GridMap of the costmap's window (layers cost, observations).
    #[arg(long, default_value = "~/grid_map")]
    pub grid_map_topic: String,
    /// The cost over the camera image (PNG CompressedImage), while `overlay` is on.
    #[arg(long, default_value = "~/overlay")]
    pub overlay_topic: String,
    /// Also publish the cost blended over the camera image (PNG CompressedImage); live.
    #[arg(long)]
    pub overlay: bool,
    /// The traversability threshold the overlay is drawn at, a cost in [0, 1] (default:
    /// the cost mode's, 0.35; upstream 0.2); live.
    #[arg(long)]
    pub threshold: Option<f64>,
    /// Publish the cloud and maps in this frame (e.g. map), through TF from the
    /// odometry's frame (default: the odometry's own frame).
    #[arg(long)]
    pub map_frame: Option<String>,
    /// TOML: tolerance_ms and a [cloud] table, as for `stepp run`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Frames waiting for the engine at most: 1 (default) means the newest frame wins;
    /// larger loses nothing while the engine keeps up on average (more latency).
    #[arg(long, default_value_t = 1)]
    pub queue: usize,
    /// How long a paired image may wait for odometry/TF to reach its stamp, ms.
    #[arg(long, default_value_t = 500.0, value_parser = super::non_negative)]
    pub wait_ms: f64,
    /// Seconds between status lines; live.
    #[arg(long, default_value_t = 5.0, value_parser = super::positive)]
    pub status_s: f64,
    /// Exit after publishing this many frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Serve a live view to Foxglove (camera, cost, overlay, cloud) on this address, e.g.
    /// 127.0.0.1:8765 (port 0: any free port, printed).
    #[arg(long)]
    pub foxglove: Option<std::net::SocketAddr>,
    /// Take time from /clock (a simulator, `ros2 bag play --clock`): waits follow it.
    #[arg(long)]
    pub use_sim_time: bool,
    /// Failed frames in a row that end the node (0: only unrecoverable failures do).
    #[arg(long, default_value_t = stepp::robot::pipeline::DEFAULT_FAILURE_LIMIT)]
    pub max_failures: usize,
    #[command(flatten)]
    pub ros: Ros2Args,
    /// With --adapt: the camera's height above the ground, m (the future path is the
    /// camera's path moved down by it; default: from TF, ground_frame to the camera).
    #[arg(long, value_parser = super::positive)]
    pub camera_height: Option<f64>,
    /// With --adapt and no --camera-height: the frame on the ground under the robot (REP
    /// 120's base_footprint), the camera's height above it read from TF.
    #[arg(long, default_value = "base_footprint")]
    pub ground_frame: String,
    #[command(flatten)]
    pub adapt: super::adapt::AdaptArgs,
    /// Print the params file of every parameter with its default and description (what
    /// config/stepp.yaml holds), and exit.
    #[arg(long)]
    pub print_params_file: bool,
}

/// What `--ros-args` brought and the parameters as resolved (main parses them).
pub struct NodeRos {
    pub args: RosArgs,
    pub declared: Vec<Declared>,
}

impl NodeArgs {
    pub fn run(self, adapter: &Option<String>, ros: NodeRos) -> Result<()> {
        // the cameras' flags checked before anything loads
        let (first, more, names) = self.cameras()?;
        let run_cfg = match &self.config {
            Some(p) => RunConfig::load(p)?,
            None => RunConfig::default(),
        };
        let walk = WalkArgs {
            extrinsic: self.extrinsic.clone(),
            intrinsics: self.intrinsics.clone(),
            ..Default::default()
        }
        .options()?;
        let net = self.ros.options("stepp", &ros.args)?;
        let stop = stop_on_signals();
        super::signals::panics_in_one_line();
        // without --camera-height the height comes from TF once the node runs: checked
        // here with a stand-in (it only has to be positive)
        let adapt = match self.adapt.adapt {
            false => None,
            true => Some(self.adapt.config(self.camera_height.unwrap_or(1.0), true)),
        };
        if let Some(c) = &adapt {
            c.check()?;
        }
        let (engine, start) = super::adapt::engine(&self.m, &self.adapt, adapter)?;
        let adapt = match (adapt, start) {
            (Some(config), Some((start, untrained))) => Some(stepp::robot::live::NodeAdapt {
                config,
                start,
                untrained,
                extractor: super::adapt::extractor(&engine),
                ground_frame: match self.camera_height {
                    Some(_) => None,
                    None => Some(self.ground_frame.clone()),
                },
            }),
            _ => None,
        };
        let setup = self.ros_setup(&engine, &net, ros, adapt.is_some())?;
        let opts = NodeOptions {
            camera_info_topic: self
                .camera_info_topic
                .clone()
                .unwrap_or_else(|| NodeOptions::camera_info_beside(&first.image_topic)),
            cost_topic: self.cost_topic,
            cloud_topic: self.cloud_topic,
            costmap_topic: self.costmap_topic,
            grid_map_topic: self.grid_map_topic,
            overlay_topic: self.overlay_topic,
            overlay: self.overlay,
            queue_depth: self.queue,
            wait_ms: self.wait_ms,
            status_every: std::time::Duration::from_secs_f64(self.status_s),
            intrinsics: walk.intrinsics,
            depth_camera_info_topic: self
                .depth_camera
                .depth_camera_info_topic
                .clone()
                .unwrap_or_else(|| NodeOptions::camera_info_beside(&first.depth_topic)),
            depth_intrinsics: self.depth_camera.intrinsics()?,
            extrinsic: walk.extrinsic,
            max_frames: self.frames,
            foxglove: self.foxglove,
            use_sim_time: self.use_sim_time,
            failure_limit: self.max_failures,
            adapt,
            map_frame: self.map_frame.clone(),
            ros: Some(setup),
            more_cameras: more,
            camera_names: names,
            camera_weights: self.camera_weight.clone(),
            ..NodeOptions::with_topics(&first.image_topic, &first.depth_topic, &self.odom_topic)
        };
        let s = run_node(engine, run_cfg, net, opts, stop, &|line: &str| {
            eprintln!("{line}")
        })?;
        println!(
            "stopped: {} images in, {} frames published, {} dropped (engine busy), {} lost in DDS, {} not published (publishing behind); latency p50 {:.0} ms, p95 {:.0} ms, p99 {:.0} ms",
            s.images_in,
            s.published,
            s.dropped,
            s.lost_in_dds,
            s.unpublished,
            s.percentile(0.5),
            s.percentile(0.95),
            s.percentile(0.99)
        );
        for (topic, n) in &s.lost_by_topic {
            println!("{n} messages on {topic} lost in DDS (overwritten before the node took them)");
        }
        super::print_reasons("skipped", &s.skipped);
        super::print_reasons("failed", &s.failed);
        for (topic, (n, e)) in &s.bad_messages {
            println!("{n} undecodable messages on {topic} (last: {e})");
        }
        for (topic, n) in &s.undelivered {
            println!(
                "{n} messages on {topic} dropped: a subscriber left the send window unacknowledged"
            );
        }
        if s.due_together > 0 {
            println!(
                "{} frames went to the engine together with another camera's (one call each)",
                s.due_together
            );
        }
        if s.time_jumps > 0 {
            println!(
                "time jumped back {} times (buffers cleared each time)",
                s.time_jumps
            );
        }
        if s.nonfinite_points > 0 {
            println!(
                "{} cloud points dropped: NaN or infinite cost",
                s.nonfinite_points
            );
        }
        if s.outside_points > 0 {
            println!(
                "{} cloud points dropped: the depth camera saw them outside the colour image (no cost)",
                s.outside_points
            );
        }
        if let Some(a) = &s.adapt {
            println!("{}", super::adapt::status_line(a));
        }
        if let Some(p) = &s.saved_model {
            println!("adapted model -> {}", p.display());
        }
        Ok(())
    }
}

impl NodeArgs {
    /// The cameras from the flags: the first, the others, every name. Flags that describe
    /// one camera are refused with several.
    fn cameras(
        &self,
    ) -> Result<(
        stepp::robot::live::NodeCamera,
        Vec<stepp::robot::live::NodeCamera>,
        Vec<String>,
    )> {
        let n = self.image_topic.len();
        if self.depth_topic.len() != n {
            return Err(stepp::Error::Config(format!(
                "{} --depth-topic for {n} --image-topic: give each camera its depth, in the same order",
                self.depth_topic.len()
            )));
        }
        let one_camera = [
            ("--camera-info-topic", self.camera_info_topic.is_some()),
            ("--extrinsic", self.extrinsic.is_some()),
            ("--intrinsics", self.intrinsics.is_some()),
            (
                "--depth-camera-info-topic",
                self.depth_camera.depth_camera_info_topic.is_some(),
            ),
            (
                "--depth-intrinsics",
                self.depth_camera.depth_intrinsics.is_some(),
            ),
            ("--foxglove", self.foxglove.is_some()),
            ("--queue", self.queue != 1),
        ];
        for (flag, given) in one_camera {
            if given && n > 1 {
                return Err(stepp::Error::Config(format!(
                    "{flag} is for one camera: with several, each camera's CameraInfo and depth CameraInfo are the ones beside its image and depth topics, its extrinsic comes from TF, and each keeps its newest frame for the engine"
                )));
            }
        }
        for (i, t) in self.image_topic.iter().enumerate() {
            if self.image_topic[..i].contains(t) {
                return Err(stepp::Error::Config(format!(
                    "--image-topic {t} is given twice: each camera once"
                )));
            }
        }
        let names = stepp::robot::cameras::camera_names(&self.image_topic, &self.camera_name)?;
        stepp::robot::cameras::weights(&self.camera_weight, n)?;
        let mut cams: Vec<stepp::robot::live::NodeCamera> = self
            .image_topic
            .iter()
            .zip(&self.depth_topic)
            .map(|(image, depth)| stepp::robot::live::NodeCamera {
                image_topic: image.clone(),
                depth_topic: depth.clone(),
                camera_info_topic: NodeOptions::camera_info_beside(image),
                depth_camera_info_topic: NodeOptions::camera_info_beside(depth),
            })
            .collect();
        let first = cams.remove(0);
        Ok((first, cams, names))
    }

    /// The node's parameters and reporting: the resolved parameters with the threshold's
    /// value filled in, the live settings, `/rosout`'s level (`--log-level [logger:=]level`,
    /// the logger being rcl's name for the node).
    fn ros_setup(
        &self,
        engine: &stepp::engine::Stepp,
        net: &NetworkOptions,
        ros: NodeRos,
        adapting: bool,
    ) -> Result<RosSetup> {
        // the cost mode's, as the decimal it is (not its f32's expansion)
        let threshold = self
            .threshold
            .unwrap_or_else(|| (engine.config().cost.threshold() as f64 * 1e6).round() / 1e6);
        if !(threshold.is_finite() && (0.0..=1.0).contains(&threshold)) {
            return Err(stepp::Error::Config(format!(
                "--threshold {threshold} must be a cost in [0, 1]"
            )));
        }
        // `--log-level robot1.front_stepp:=debug` names the node's logger (rcl's name)
        let logger = stepp::robot::ros::names::Names::new(
            &net.node_name,
            &net.namespace,
            net.remaps.clone(),
        )?
        .logger();
        let log_level = match ros
            .args
            .logger_levels
            .iter()
            .rev()
            .find(|(l, _)| *l == logger)
        {
            Some((_, l)) => {
                log::set_max_level(l.filter());
                *l
            }
            None => ros
                .args
                .log_level
                .unwrap_or(stepp::robot::ros::args::LogLevel::Info),
        };
        let mut declared = ros.declared;
        for d in &mut declared {
            if d.descriptor.name == "threshold" {
                d.value = stepp::robot::ros::params::Value::Double(threshold);
            }
        }
        Ok(RosSetup {
            declared,
            live: Arc::new(LiveSettings::new(
                threshold as f32,
                self.overlay,
                self.status_s,
                adapting,
            )),
            adapting,
            rosout: ros.args.rosout != Some(false),
            log_level,
            warnings: ros.args.warnings.clone(),
        })
    }
}

#[derive(clap::Args)]
pub struct PlayArgs {
    pub bag: PathBuf,
    /// Playback speed (1: the recorded rate).
    #[arg(long, default_value_t = 1.0, value_parser = super::positive)]
    pub rate: f64,
    /// Start again at the end, until interrupted.
    #[arg(long = "loop")]
    pub looped: bool,
    /// Only these topics (comma-separated; default: all).
    #[arg(long, value_delimiter = ',')]
    pub topics: Vec<String>,
    /// Seconds for discovery before the first message.
    #[arg(long, default_value_t = 1.0, value_parser = super::non_negative)]
    pub delay_s: f64,
    #[command(flatten)]
    pub ros: Ros2Args,
}

impl PlayArgs {
    pub fn run(self, ros: &RosArgs) -> Result<()> {
        if !ros.overrides.files.is_empty() || !ros.overrides.rules.is_empty() {
            return Err(stepp::Error::Config(
                "stepp play has no parameters: --ros-args takes only -r remap rules here".into(),
            ));
        }
        let stop = stop_on_signals();
        let s = play(
            &self.bag,
            self.ros.options("stepp_play", ros)?,
            &PlayOptions {
                rate: self.rate,
                looped: self.looped,
                topics: self.topics,
                delay: std::time::Duration::from_secs_f64(self.delay_s),
            },
            stop,
            &|line: &str| eprintln!("{line}"),
        )?;
        let total: usize = s.published.values().sum();
        println!("published {total} messages on {} topics", s.published.len());
        for (reason, n) in &s.skipped {
            println!("not published {n}: {reason}");
        }
        Ok(())
    }
}

/// `stepp demo`: synth -> extract (first two thirds) -> train -> run + eval (the rest).
pub fn demo(adapter: &Option<String>, a: &DemoArgs) -> Result<()> {
    let (out, weights) = (&a.out, &a.weights);
    let gpu = gpu(adapter)?;
    let seeded = weights.seeded_weights
        || (weights.weights.is_none() && weights::manifest::backbone_path(None).is_err());
    let (w, label) = if seeded {
        println!(
            "No DINOv2 weights found in weights/: using seeded random ViT-S/14 weights. The engine runs exactly as with real ones (same shapes, same cost), but the features carry no learned meaning, so the accuracy below says little about STEPP; `stepp weights fetch` downloads the real ones (84 MiB) into weights/."
        );
        (
            VitWeights::seeded_vits14(),
            "seeded random ViT-S/14".to_string(),
        )
    } else {
        weights.load()?
    };
    let (backend, why) = a.backend.resolve(&gpu);
    println!("{why}");
    // On a CPU adapter the largest input that keeps the demo within about three minutes on
    // a 2-core machine (README "Demo"): 448 with ONNX Runtime's backbone, 168 with WGSL's.
    let cpu_size = if backend == BackendKind::Wgpu {
        168
    } else {
        448
    };
    let size = a
        .size
        .unwrap_or(if gpu.is_cpu_adapter() { cpu_size } else { 700 });
    if gpu.is_cpu_adapter() && a.size.is_none() {
        println!(
            "Adapter '{}' is a CPU adapter: using a {size}x{size} backbone input to finish in minutes.",
            gpu.info.name
        );
    }
    let w = std::sync::Arc::new(w);
    let report = stepp::demo::run(
        gpu,
        &w,
        &label,
        &stepp::demo::DemoOptions {
            out: out.to_path_buf(),
            frames: a.frames.unwrap_or(if a.adapt { 96 } else { 64 }),
            size,
            seed: a.seed,
            split: a.split,
            calibration: a.calibration,
            epochs: 150,
            backend,
            adapt: a.adapt,
        },
        &mut super::progress::Bars::default(),
    )?;
    for line in report.summary_lines() {
        println!("{line}");
    }
    println!("summary -> {}", out.join("summary.json").display());
    Ok(())
}

#[derive(clap::Args)]
pub struct DemoArgs {
    #[arg(long, default_value = "stepp-demo")]
    pub out: PathBuf,
    #[command(flatten)]
    pub weights: WeightsArgs,
    /// Frames of the synthetic walk (default 64; with --adapt 96, so that the robot has
    /// walked the 40-frame horizon well before the last third).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Also learn the whole walk online from an untrained model (no offline training) and
    /// report its first and last third beside the offline model (README "Online adaptation").
    #[arg(long)]
    pub adapt: bool,
    /// Backbone input size (default: 700; on a CPU adapter 448 with ONNX Runtime, else 168).
    #[arg(long)]
    pub size: Option<usize>,
    /// Who runs the backbone: auto (the fastest here), wgpu, onnx or cpu.
    #[arg(long, default_value = "auto")]
    pub backend: BackendChoice,
    /// Seed of the synthetic scene.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Validation split: time (hold out the last frames) or rows (random rows; optimistic).
    #[arg(long, default_value = "time")]
    pub split: Split,
    /// Calibration rule: p95 (cost 0.35 at the 95th percentile of held-out walked-terrain
    /// error) or mean+3std (the rule before it, kept for comparison).
    #[arg(long, default_value = "p95")]
    pub calibration: Calibration,
}
