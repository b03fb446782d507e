//! The node as a ROS 2 citizen, beside its pipeline: its parameters (declared, published
//! on `/parameter_events` at the start, served to `ros2 param` and set live), `/rosout`,
//! and `/diagnostics` once a second. The live node calls `spin` from its network thread
//! at every poll (at least every 50 ms): services are answered there, never on the
//! engine's thread.

use std::collections::HashSet;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use glam::DVec3;

use super::args::LogLevel;
use super::diagnostics::{DIAGNOSTICS_TOPIC, Diagnostics, Snapshot};
use super::interfaces::{LOG, PARAMETER_EVENT, parameter_event};
use super::params::{Declared, LiveSettings, Parameters, Value};
use super::rosout::{ROSOUT_TOPIC, Rosout, Tap, wall_ns};
use super::services::ParameterServices;
use crate::data::geometry::Rigid;
use crate::data::messages::DiagnosticArray;
use crate::error::Result;
use crate::gpu::hold;
use crate::robot::cloud::CostPoint;
use crate::robot::network::{Network, Qos, RawWriter, publish, track_matches};
use ros2_client::dds::rustdds;

pub const PARAMETER_EVENTS_TOPIC: &str = "/parameter_events";

/// What the node declares and how it reports (from the command line).
#[derive(Clone, Debug)]
pub struct RosSetup {
    /// Every parameter, with its value as resolved (flag > -p > params file > default).
    pub declared: Vec<Declared>,
    pub live: Arc<LiveSettings>,
    /// Whether the node was started adapting (`adapt` switches only then).
    pub adapting: bool,
    /// `/rosout` (`--disable-rosout-logs` turns it off) and its lowest level.
    pub rosout: bool,
    pub log_level: LogLevel,
    /// Said once at the start (ignored ROS arguments).
    pub warnings: Vec<String>,
}

impl RosSetup {
    /// A node declaring nothing but its live settings' values (library callers).
    pub fn minimal(threshold: f32, overlay: bool, status_s: f64, adapting: bool) -> RosSetup {
        RosSetup {
            declared: vec![],
            live: Arc::new(LiveSettings::new(threshold, overlay, status_s, adapting)),
            adapting,
            rosout: true,
            log_level: LogLevel::Info,
            warnings: vec![],
        }
    }
}

/// How long the start's `/parameter_events` waits for a subscriber to be matched (the
/// topic is volatile, as rclcpp's: an event written before discovery reaches nobody), and
/// then for the subscriber's side of the match (RustDDS matches first; a volatile reader
/// that has not matched yet drops what arrives).
const EVENT_GRACE: Duration = Duration::from_secs(3);
const EVENT_AFTER_MATCH: Duration = Duration::from_secs(1);

/// How often `/diagnostics` goes out.
pub const DIAGNOSTICS_PERIOD: Duration = Duration::from_secs(1);

pub struct RosNode {
    fqn: String,
    pub live: Arc<LiveSettings>,
    params: Mutex<Parameters>,
    services: Mutex<ParameterServices>,
    events: RawWriter,
    /// Since when the start's event waits to be published (None: it was), when a
    /// subscriber first matched, and the subscribers matched so far.
    start_event: Mutex<(Option<Instant>, Option<Instant>, HashSet<rustdds::GUID>)>,
    tap: Option<Tap>,
    diagnostics: RawWriter,
    status: Mutex<(Instant, Diagnostics)>,
}

impl RosNode {
    pub fn open(net: &Network, setup: RosSetup) -> Result<RosNode> {
        let events = net.writer(PARAMETER_EVENTS_TOPIC, PARAMETER_EVENT, Qos::Reliable(1000))?;
        let tap = match setup.rosout {
            true => Some(Tap::open(Rosout::new(
                net.writer(ROSOUT_TOPIC, LOG, Qos::Rosout)?,
                net.names.logger(),
                setup.log_level,
            ))),
            false => None,
        };
        let diagnostics = net.writer(
            DIAGNOSTICS_TOPIC,
            DiagnosticArray::SCHEMA,
            Qos::Reliable(10),
        )?;
        let services = ParameterServices::open(net)?;
        let node = RosNode {
            fqn: net.node_name(),
            live: setup.live.clone(),
            params: Mutex::new(Parameters::new(setup.declared, setup.live, setup.adapting)),
            services: Mutex::new(services),
            events,
            start_event: Mutex::new((Some(Instant::now()), None, HashSet::new())),
            tap,
            diagnostics,
            status: Mutex::new((Instant::now(), Diagnostics::new(&net.names.node))),
        };
        for w in &setup.warnings {
            log::warn!("stepp node: {w}");
        }
        Ok(node)
    }

    /// A line the node says (its status and waiting lines), on `/rosout` too.
    pub fn info(&self, line: &str) {
        if let Some(t) = &self.tap {
            t.rosout()
                .log(LogLevel::Info, line, file!(), "stepp node", line!());
        }
    }

    /// Answer the parameter services, publish the start's parameters once a subscriber is
    /// matched (or the grace has passed), and `/diagnostics` once a second from
    /// `snapshot`.
    pub fn spin(&self, snapshot: impl FnOnce() -> Snapshot) {
        let changed = {
            let mut p = hold(&self.params);
            hold(&self.services).spin(&mut p)
        };
        if !changed.is_empty() {
            let list: Vec<(&str, &Value)> = changed.iter().map(|(k, v)| (k.as_str(), v)).collect();
            self.event(&[], &list);
            for (k, v) in &changed {
                log::info!("stepp node: parameter {k} set to {}", v.describe());
            }
        }
        let mut start = hold(&self.start_event);
        let (since, first_match, matched) = &mut *start;
        if since.is_some() {
            track_matches(&self.events, matched);
            if !matched.is_empty() {
                first_match.get_or_insert_with(Instant::now);
            }
        }
        let due = since.is_some_and(|t| t.elapsed() >= EVENT_GRACE)
            || first_match.is_some_and(|t| t.elapsed() >= EVENT_AFTER_MATCH);
        if since.is_some() && due {
            *since = None;
            let p = hold(&self.params);
            let all: Vec<(&str, &Value)> = p
                .all()
                .map(|d| (d.descriptor.name.as_str(), &d.value))
                .collect();
            self.event(&all, &[]);
        }
        drop(start);
        let mut st = hold(&self.status);
        if st.0.elapsed() >= DIAGNOSTICS_PERIOD {
            let now = Instant::now();
            st.0 = now;
            let (_, m) = st.1.message(now, wall_ns(), snapshot());
            let _ = publish(&self.diagnostics, m, DIAGNOSTICS_TOPIC);
        }
    }

    fn event(&self, new: &[(&str, &Value)], changed: &[(&str, &Value)]) {
        let m = parameter_event(wall_ns(), &self.fqn, new, changed);
        if let Err(e) = publish(&self.events, m, PARAMETER_EVENTS_TOPIC) {
            log::warn!("stepp node: {e}");
        }
    }

    /// Requests served so far by mapping (rmw_fastrtps's, rmw_cyclonedds's).
    pub fn served(&self) -> [usize; 2] {
        hold(&self.services).served
    }
}

/// A frame's cloud and base in the output frame: as they are in the odometry's frame, or
/// moved by `map_t_odom` into `map_frame`.
pub fn in_output_frame(
    cloud: Vec<CostPoint>,
    base: DVec3,
    map_t_odom: Option<&Rigid>,
) -> (Vec<CostPoint>, DVec3) {
    match map_t_odom {
        None => (cloud, base),
        Some(m) => (
            cloud
                .into_iter()
                .map(|p| CostPoint {
                    p: m.apply(p.p),
                    ..p
                })
                .collect(),
            m.apply(base),
        ),
    }
}

/// The camera's `sensor_msgs/CameraInfo` under `header` (the cost image's stamp and frame),
/// so that RViz and Foxglove can project the cost image (`~/camera_info` beside it).
pub fn camera_info(
    cam: &crate::data::geometry::Camera,
    header: &crate::data::messages::Header,
) -> Vec<u8> {
    use crate::data::geometry::Distortion;
    crate::data::messages::CameraInfo {
        header: header.clone(),
        height: cam.height,
        width: cam.width,
        distortion_model: match cam.model {
            Distortion::None => "plumb_bob",
            Distortion::PlumbBob => "plumb_bob",
            Distortion::RationalPolynomial => "rational_polynomial",
        }
        .into(),
        d: match cam.model {
            Distortion::None => vec![0.0; 5],
            _ => cam.d.clone(),
        },
        k: [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    }
    .encode()
}
