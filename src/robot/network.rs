//! The ROS 2 network, through RustDDS (pure Rust: no ROS installation, no C toolchain).
//! Messages cross it as raw CDR: a pass-through adapter hands the node the same bytes a bag
//! holds (4-byte encapsulation header included), so a message read live and one read from
//! a bag go through the same decoders, and what the node publishes is encoded by the same
//! code that writes `stepp run`'s MCAP.

use std::net::{IpAddr, Ipv4Addr};
use std::sync::Mutex;
use std::time::Duration;

use ros2_client::dds::rustdds;
use rustdds::bytes::Bytes;
use rustdds::no_key::{Decode, DefaultDecoder, DeserializerAdapter, SerializerAdapter};
use rustdds::policy::{Durability, History, Reliability, ResourceLimits};
use rustdds::{QosPolicies, QosPolicyBuilder, RepresentationIdentifier, TopicKind};

use super::ros::interfaces::{
    Distro, NodeEntities, PARTICIPANT_ENTITIES_INFO, participant_entities_info,
};
use super::ros::names::{Names, Remap};
use crate::error::{Error, Result};
use crate::gpu::hold;

/// A message as raw CDR, encapsulation header first (exactly what an MCAP record holds).
/// `Bytes`, so that handing it to RustDDS (and its history) slices instead of copying.
#[derive(Clone, Debug)]
pub struct RawCdr(pub Bytes);

/// RustDDS strips the encapsulation header off incoming payloads and adds one to outgoing
/// ones; this adapter puts it back on the way in and takes ours off on the way out.
pub struct RawAdapter;

#[derive(Debug)]
pub struct RawError(String);

impl std::fmt::Display for RawError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for RawError {}

#[derive(Clone)]
pub struct RawDecoder;

impl<'de> Decode<'de, RawCdr> for RawDecoder {
    type Error = RawError;
    fn decode_bytes(
        self,
        input: &'de [u8],
        encoding: RepresentationIdentifier,
    ) -> std::result::Result<RawCdr, RawError> {
        let mut v = Vec::with_capacity(input.len() + 4);
        v.extend_from_slice(&encoding.to_bytes());
        v.extend_from_slice(&[0, 0]);
        v.extend_from_slice(input);
        Ok(RawCdr(v.into()))
    }
}

impl DeserializerAdapter<RawCdr> for RawAdapter {
    type Error = RawError;
    type Decoded = RawCdr;
    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &[
            RepresentationIdentifier::CDR_LE,
            RepresentationIdentifier::CDR_BE,
        ]
    }
    fn transform_decoded(d: RawCdr) -> RawCdr {
        d
    }
}

impl DefaultDecoder<RawCdr> for RawAdapter {
    type Decoder = RawDecoder;
    const DECODER: RawDecoder = RawDecoder;
}

impl SerializerAdapter<RawCdr> for RawAdapter {
    type Error = RawError;
    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }
    fn to_bytes(value: &RawCdr) -> std::result::Result<Bytes, RawError> {
        match value.0.get(..2) {
            Some([0, 1]) if value.0.len() >= 4 => Ok(value.0.slice(4..)),
            _ => Err(RawError(
                "only little-endian CDR (encapsulation 0x0001) is published".into(),
            )),
        }
    }
}

pub type RawReader = rustdds::no_key::SimpleDataReader<RawCdr, RawAdapter>;
pub type RawWriter = rustdds::no_key::DataWriter<RawCdr, RawAdapter>;

/// How a topic's messages travel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Qos {
    /// Camera drivers publish best-effort; a reliable reader would get nothing from them.
    /// Keep last `n` (ROS's sensor-data profile keeps 5; the node keeps its queue's depth).
    SensorData(usize),
    /// Best effort, keep last `n`: matches reliable and best-effort publishers alike.
    BestEffort(i32),
    /// Reliable, keep last `n` (ROS's default depth is 10).
    Reliable(i32),
    /// `/tf_static`: reliable and transient-local (latched), so late joiners get it.
    Latched,
    /// `ros_discovery_info` and `/rosout`: reliable, transient-local, keep last `n`
    /// (rmw_dds_common keeps 1; rcl's rosout 1000), so a tool that joins late gets them.
    Graph,
    Rosout,
    /// A planner's map (`/stepp/costmap`, `/stepp/grid_map`): reliable, transient-local,
    /// keep last 1, what Nav2's StaticLayer subscribes with, so it and any late joiner get
    /// the newest map at once. Published with `publish_latest`: it never waits.
    LatestMap,
}

/// How many maps a `Qos::LatestMap` writer holds. RustDDS keeps a transient-local writer's
/// samples, whatever its KeepLast depth, until every reader has acknowledged them, and
/// with no reader at all up to 8192 (its default ResourceLimits), trimming only on a 6 s
/// cache-cleaning timer, so maps published with nobody subscribed pile up in memory (the
/// book's Performance chapter has the measurement).
/// Its `max_samples` bounds that (each cleaning leaves this many + 1; in between, what was
/// published since) and is also the reliable send window (how many maps a reader may leave
/// unacknowledged before the writer is full), so it is small but not 1: one slow
/// acknowledgement must not cost a map.
pub const LATEST_MAP_HISTORY: i32 = 8;

/// How many messages a `Qos::Reliable` writer holds for a subscriber that has not
/// acknowledged them (its send window): a second of frames at 30 Hz. Past it, new messages
/// are dropped (`publish` says so) rather than waited for or piled up.
pub const RELIABLE_WINDOW: i32 = 32;

impl Qos {
    fn policies(self) -> QosPolicies {
        let reliable = Reliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(100),
        };
        let b = QosPolicyBuilder::new();
        match self {
            Qos::SensorData(n) => b
                .reliability(Reliability::BestEffort)
                .durability(Durability::Volatile)
                .history(History::KeepLast {
                    depth: n.clamp(1, 1000) as i32,
                }),
            Qos::BestEffort(depth) => b
                .reliability(Reliability::BestEffort)
                .durability(Durability::Volatile)
                .history(History::KeepLast { depth }),
            // no blocking, a bounded window: a subscriber that stops acknowledging must
            // neither hold the publisher nor make RustDDS keep up to 8192 messages for it
            Qos::Reliable(depth) => b
                .reliability(Reliability::Reliable {
                    max_blocking_time: rustdds::Duration::ZERO,
                })
                .durability(Durability::Volatile)
                .history(History::KeepLast { depth })
                .resource_limits(ResourceLimits {
                    max_samples: depth.max(RELIABLE_WINDOW),
                    max_instances: 1,
                    max_samples_per_instance: depth.max(RELIABLE_WINDOW),
                }),
            Qos::Graph => b
                .reliability(reliable)
                .durability(Durability::TransientLocal)
                .history(History::KeepLast { depth: 1 }),
            // rcl's rosout profile: keep last 1000, latched for 10 s (Humble and Jazzy)
            Qos::Rosout => b
                .reliability(reliable)
                .durability(Durability::TransientLocal)
                .history(History::KeepLast { depth: 1000 })
                .lifespan(rustdds::policy::Lifespan {
                    duration: rustdds::Duration::from_secs(10),
                }),
            Qos::Latched => b
                .reliability(reliable)
                .durability(Durability::TransientLocal)
                .history(History::KeepLast { depth: 100 }),
            // no blocking: a full window means a reader is LATEST_MAP_HISTORY maps behind,
            // and the engine must not wait for a planner; the next map replaces this one
            Qos::LatestMap => b
                .reliability(Reliability::Reliable {
                    max_blocking_time: rustdds::Duration::ZERO,
                })
                .durability(Durability::TransientLocal)
                .history(History::KeepLast { depth: 1 })
                .resource_limits(ResourceLimits {
                    max_samples: LATEST_MAP_HISTORY,
                    max_instances: 1,
                    max_samples_per_instance: LATEST_MAP_HISTORY,
                }),
        }
        .build()
    }
}

/// Where and as whom the node joins: ROS's conventions, read from the environment.
#[derive(Clone, Debug)]
pub struct NetworkOptions {
    pub domain_id: u16,
    /// Loopback only (ROS_LOCALHOST_ONLY=1, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).
    pub localhost_only: bool,
    pub node_name: String,
    pub namespace: String,
    /// `--ros-args -r` rules: `__node`, `__ns`, and topic names.
    pub remaps: Vec<Remap>,
    /// The distribution whose graph format the node speaks (`--ros-distro`, ROS_DISTRO).
    pub distro: Distro,
}

impl Default for NetworkOptions {
    fn default() -> Self {
        NetworkOptions {
            domain_id: 0,
            localhost_only: false,
            node_name: super::ros::names::DEFAULT_NODE.into(),
            namespace: "/".into(),
            remaps: vec![],
            distro: Distro::Jazzy,
        }
    }
}

impl NetworkOptions {
    /// `ROS_DOMAIN_ID` (0 when unset), the two localhost switches of Humble and Jazzy,
    /// and `ROS_DISTRO`.
    pub fn from_env(node_name: &str, namespace: &str) -> Result<NetworkOptions> {
        Self::from_env_as(node_name, namespace, None)
    }

    /// `from_env` with `--ros-distro` (which beats ROS_DISTRO).
    pub fn from_env_as(
        node_name: &str,
        namespace: &str,
        distro: Option<&str>,
    ) -> Result<NetworkOptions> {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let domain_id = match var("ROS_DOMAIN_ID") {
            None => 0,
            Some(v) => v
                .trim()
                .parse::<u16>()
                .ok()
                .filter(|d| *d <= 232)
                .ok_or_else(|| {
                    Error::Config(format!(
                        "ROS_DOMAIN_ID='{v}' must be a whole number from 0 to 232"
                    ))
                })?,
        };
        let localhost_only = var("ROS_LOCALHOST_ONLY").as_deref() == Some("1")
            || var("ROS_AUTOMATIC_DISCOVERY_RANGE")
                .is_some_and(|v| v.eq_ignore_ascii_case("LOCALHOST"));
        Ok(NetworkOptions {
            domain_id,
            localhost_only,
            node_name: node_name.to_string(),
            namespace: namespace.to_string(),
            remaps: vec![],
            distro: Distro::choose(distro, var("ROS_DISTRO").as_deref())?,
        })
    }
}

/// The node's endpoints as `ros_discovery_info` lists them.
#[derive(Default)]
struct Entities {
    readers: Vec<[u8; 16]>,
    writers: Vec<[u8; 16]>,
}

/// A joined ROS 2 network: a DDS participant with one publisher and one subscriber, and
/// the node registered in the ROS graph: every reader and writer made here is listed in
/// `ros_discovery_info` (rmw_dds_common's `ParticipantEntitiesInfo`, published by stepp
/// itself in the distribution's format), which `ros2 node list`, `ros2 node info` and
/// `ros2 topic info -v` read.
pub struct Network {
    participant: rustdds::DomainParticipant,
    publisher: rustdds::Publisher,
    subscriber: rustdds::Subscriber,
    pub names: Names,
    entities: Mutex<Entities>,
    discovery: RawWriter,
    pub options: NetworkOptions,
}

/// `sensor_msgs/msg/Image` -> the DDS type name ROS 2 uses, `sensor_msgs::msg::dds_::Image_`
/// (services: `rcl_interfaces/srv/GetParameters_Request` -> `..::srv::dds_::..`).
pub fn dds_type(schema: &str) -> Result<String> {
    let mut parts = schema.split('/');
    match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some(pkg), Some(kind @ ("msg" | "srv")), Some(ty), None)
            if !pkg.is_empty() && !ty.is_empty() =>
        {
            Ok(format!("{pkg}::{kind}::dds_::{ty}_"))
        }
        (Some(pkg), Some(ty), None, None) if !pkg.is_empty() && !ty.is_empty() => {
            Ok(format!("{pkg}::msg::dds_::{ty}_"))
        }
        _ => Err(Error::Config(format!(
            "'{schema}' is not a ROS 2 message type (package/msg/Type)"
        ))),
    }
}

fn net_error(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Network(format!("ROS 2 network: {what}: {e}"))
}

/// The graph's own topic: reliable, transient-local, keep last 1, as rmw_dds_common has it.
const DISCOVERY_TOPIC: &str = "ros_discovery_info";

impl Network {
    pub fn join(options: NetworkOptions) -> Result<Network> {
        let names = Names::new(
            &options.node_name,
            &options.namespace,
            options.remaps.clone(),
        )?;
        let mut b = rustdds::DomainParticipantBuilder::new(options.domain_id);
        if options.localhost_only {
            b = b.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
        }
        let participant = b.build().map_err(|e| {
            net_error(
                &format!("joining DDS domain {}", options.domain_id),
                format!("{e:?}"),
            )
        })?;
        let publisher = participant
            .create_publisher(&QosPolicies::qos_none())
            .map_err(|e| net_error("creating a publisher", format!("{e:?}")))?;
        let subscriber = participant
            .create_subscriber(&QosPolicies::qos_none())
            .map_err(|e| net_error("creating a subscriber", format!("{e:?}")))?;
        let topic = participant
            .create_topic(
                DISCOVERY_TOPIC.into(),
                dds_type(PARTICIPANT_ENTITIES_INFO)?,
                &Qos::Graph.policies(),
                TopicKind::NoKey,
            )
            .map_err(|e| net_error("topic ros_discovery_info", format!("{e:?}")))?;
        let discovery = publisher
            .create_datawriter_no_key::<RawCdr, RawAdapter>(&topic, Some(Qos::Graph.policies()))
            .map_err(|e| net_error("publishing ros_discovery_info", format!("{e:?}")))?;
        let net = Network {
            participant,
            publisher,
            subscriber,
            names,
            entities: Mutex::new(Entities::default()),
            discovery,
            options,
        };
        {
            use rustdds::RTPSEntity;
            hold(&net.entities)
                .writers
                .push(net.discovery.guid().to_bytes());
        }
        net.announce()?;
        Ok(net)
    }

    /// The node's fully qualified name (`/robot1/front_stepp`).
    pub fn node_name(&self) -> String {
        self.names.fully_qualified()
    }

    /// This participant's GUID.
    pub fn guid(&self) -> [u8; 16] {
        use rustdds::RTPSEntity;
        self.participant.guid().to_bytes()
    }

    /// Publish the node's entities on `ros_discovery_info` (after each new endpoint, as
    /// rmw does; keep last 1, latched, so late joiners see the newest).
    fn announce(&self) -> Result<()> {
        let e = hold(&self.entities);
        let node = NodeEntities {
            namespace: self.names.namespace.clone(),
            name: self.names.node.clone(),
            readers: e.readers.clone(),
            writers: e.writers.clone(),
        };
        let info = participant_entities_info(&self.guid(), &[node], self.options.distro);
        drop(e);
        publish(&self.discovery, info, DISCOVERY_TOPIC).map(|_| ())
    }

    /// A ROS topic name as this node resolves it (expanded, remapped).
    pub fn resolve(&self, ros_topic: &str) -> Result<String> {
        self.names.resolve(ros_topic)
    }

    /// The DDS topic for a ROS topic name (relative names resolve in the node's namespace,
    /// `~/x` under the node's name, remap rules applied).
    fn topic(&self, ros_topic: &str, schema: &str, qos: Qos) -> Result<rustdds::Topic> {
        let name = self.resolve(ros_topic)?;
        self.dds_topic(&format!("rt{name}"), &dds_type(schema)?, qos)
    }

    fn dds_topic(&self, dds_name: &str, dds_type: &str, qos: Qos) -> Result<rustdds::Topic> {
        self.participant
            .create_topic(
                dds_name.to_string(),
                dds_type.to_string(),
                &qos.policies(),
                TopicKind::NoKey,
            )
            .map_err(|e| net_error(&format!("topic {dds_name}"), format!("{e:?}")))
    }

    fn register(&self, guid: rustdds::GUID, reader: bool) -> Result<()> {
        let mut e = hold(&self.entities);
        match reader {
            true => e.readers.push(guid.to_bytes()),
            false => e.writers.push(guid.to_bytes()),
        }
        drop(e);
        self.announce()
    }

    pub fn reader(&self, ros_topic: &str, schema: &str, qos: Qos) -> Result<RawReader> {
        let topic = self.topic(ros_topic, schema, qos)?;
        self.make_reader(&topic, qos, ros_topic)
    }

    pub fn writer(&self, ros_topic: &str, schema: &str, qos: Qos) -> Result<RawWriter> {
        let topic = self.topic(ros_topic, schema, qos)?;
        self.make_writer(&topic, qos, ros_topic)
    }

    /// A reader of a DDS topic named as DDS sees it (`rq/.../get_parametersRequest`),
    /// registered with the node like any other.
    pub fn dds_reader(&self, dds_name: &str, dds_type: &str, qos: Qos) -> Result<RawReader> {
        let topic = self.dds_topic(dds_name, dds_type, qos)?;
        self.make_reader(&topic, qos, dds_name)
    }

    pub fn dds_writer(&self, dds_name: &str, dds_type: &str, qos: Qos) -> Result<RawWriter> {
        let topic = self.dds_topic(dds_name, dds_type, qos)?;
        self.make_writer(&topic, qos, dds_name)
    }

    fn make_reader(&self, topic: &rustdds::Topic, qos: Qos, what: &str) -> Result<RawReader> {
        let r = self
            .subscriber
            .create_simple_datareader_no_key::<RawCdr, RawAdapter>(topic, Some(qos.policies()))
            .map_err(|e| net_error(&format!("subscribing to {what}"), format!("{e:?}")))?;
        self.register(r.guid(), true)?;
        Ok(r)
    }

    fn make_writer(&self, topic: &rustdds::Topic, qos: Qos, what: &str) -> Result<RawWriter> {
        use rustdds::RTPSEntity;
        let w = self
            .publisher
            .create_datawriter_no_key::<RawCdr, RawAdapter>(topic, Some(qos.policies()))
            .map_err(|e| net_error(&format!("publishing {what}"), format!("{e:?}")))?;
        self.register(w.guid(), false)?;
        Ok(w)
    }

    /// The ROS topics other participants publish, with their types (our own writers and
    /// readers left out: a waiting node should name what the network has, not itself).
    pub fn topics_seen(&self) -> Vec<(String, String)> {
        use rustdds::RTPSEntity;
        let me = self.participant.guid().prefix;
        let mut seen: Vec<(String, String)> = self
            .participant
            .discovered_writers()
            .iter()
            .map(|w| &w.publication_topic_data)
            .filter(|p| p.key.prefix != me)
            .filter_map(|p| {
                let name = p.topic_name.strip_prefix("rt")?;
                Some((name.to_string(), ros_type(&p.type_name)))
            })
            .collect();
        seen.sort();
        seen.dedup();
        seen
    }
}

/// `sensor_msgs::msg::dds_::Image_` -> `sensor_msgs/msg/Image`.
pub fn ros_type(dds: &str) -> String {
    match dds.split("::").collect::<Vec<_>>().as_slice() {
        [pkg, "msg", "dds_", ty] => format!("{pkg}/msg/{}", ty.trim_end_matches('_')),
        _ => dds.to_string(),
    }
}

/// Publish one raw message without waiting: Ok(false), at once, when a reliable reader has
/// left the writer's window unacknowledged (a stalled or still-joining subscriber), which
/// drops this message for every reader (the window is the writer's, in RustDDS); messages
/// go out again once it acknowledges or leaves.
pub fn publish(w: &RawWriter, data: Vec<u8>, topic: &str) -> Result<bool> {
    match w.write(RawCdr(data.into()), None) {
        Ok(()) => Ok(true),
        Err(rustdds::dds::WriteError::WouldBlock { .. }) => Ok(false),
        Err(e) => Err(net_error(
            &format!("publishing on {topic}"),
            format!("{e:?}"),
        )),
    }
}

/// Publish a reply that names its request (DDS-RPC's enhanced mapping, as rmw_fastrtps
/// reads it): `related` travels as the RTPS related-sample-identity.
pub fn publish_related(
    w: &RawWriter,
    data: Vec<u8>,
    related: rustdds::SampleIdentity,
    topic: &str,
) -> Result<bool> {
    let opts = rustdds::WriteOptionsBuilder::new()
        .related_sample_identity(related)
        .build();
    match w.write_with_options(RawCdr(data.into()), opts) {
        Ok(_) => Ok(true),
        Err(rustdds::dds::WriteError::WouldBlock { .. }) => Ok(false),
        Err(e) => Err(net_error(
            &format!("publishing on {topic}"),
            format!("{e:?}"),
        )),
    }
}

/// Keep `matched` at the readers `w` is matched with, from the writer's status events
/// (RustDDS has no query for them).
pub fn track_matches(w: &RawWriter, matched: &mut std::collections::HashSet<rustdds::GUID>) {
    use rustdds::StatusEvented;
    while let Some(s) = w.try_recv_status() {
        if let rustdds::DataWriterStatus::PublicationMatched {
            current, reader, ..
        } = s
        {
            match current.count_change() {
                c if c > 0 => matched.insert(reader),
                c if c < 0 => matched.remove(&reader),
                _ => false,
            };
        }
    }
}

/// One message taken from a reader: its raw CDR, and which publisher sent it with which
/// sequence number (gaps are messages lost before they were taken).
pub struct Received {
    pub data: Vec<u8>,
    pub writer: rustdds::GUID,
    pub sequence: i64,
    /// The RTPS related-sample-identity the writer sent with it (DDS-RPC's enhanced
    /// mapping: rmw_fastrtps's service requests carry one), if any.
    pub related: Option<rustdds::SampleIdentity>,
}

/// Everything waiting on `r`, oldest first.
pub fn take_all(r: &RawReader, topic: &str) -> Result<Vec<Received>> {
    r.drain_read_notifications();
    let mut out = vec![];
    loop {
        match r.try_take_one() {
            Ok(Some(m)) => out.push(Received {
                writer: m.writer_guid,
                sequence: i64::from(m.sequence_number),
                related: m.related_sample_identity(),
                data: Vec::from(m.sample.0),
            }),
            Ok(None) => return Ok(out),
            Err(e) => return Err(net_error(&format!("reading {topic}"), format!("{e:?}"))),
        }
    }
}

/// How long a reader waits between polls when nothing is registered to wake it.
pub const POLL: Duration = Duration::from_millis(2);

#[cfg(test)]
mod tests {
    use super::*;

    /// The writers the node publishes frames and maps through never wait for a reader: a
    /// full window gives `WouldBlock` at once (`publish` counts it as dropped), so a
    /// stalled planner cannot hold the engine. (tests/live.rs checks the behaviour on the
    /// network; this is the design it rests on, checked without a clock.)
    #[test]
    fn frame_and_map_writers_never_block() {
        for q in [Qos::Reliable(10), Qos::LatestMap] {
            let p = q.policies();
            assert!(p.is_reliable(), "{q:?}");
            assert_eq!(
                p.reliable_max_blocking_time(),
                Some(rustdds::Duration::ZERO),
                "{q:?} would wait for a reader"
            );
            let limit = p.resource_limits().expect("a bounded window").max_samples;
            assert!(
                (1..=RELIABLE_WINDOW).contains(&limit),
                "{q:?}: window {limit}"
            );
        }
    }
}
