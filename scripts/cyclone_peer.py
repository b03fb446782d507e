"""An independent ROS 2 peer for stepp's live-node tests: Cyclone DDS (pip `cyclonedds`).

Default mode: reads a walk dumped as JSON lines (topic, type, log time, CDR bytes), decodes
each message with Cyclone's own IDL types (an independent CDR decoder), republishes it at
half the recorded rate (camera and depth best-effort, as drivers do; /tf_static latched),
then publishes three 1280x720 rgb8 frames on /hd/image, and subscribes to /stepp/cloud,
checking each cloud's fields, frame and point count. Prints `cloud <stamp_ns> <points>` per
cloud.

`maps` mode: a planner joining late. Subscribes to /stepp/costmap (OccupancyGrid) and
/stepp/grid_map (GridMap) the way Nav2's StaticLayer does (reliable, transient-local, keep
last 1) and, beside them, volatile; checks the GridMap's layers, column-major dims and
window, and every cell of its `cost` layer against the costmap through grid_map's index
convention. Prints `costmap <stamp_ns> <width> <height> <ms>`, `grid_map <stamp_ns> <rows>
<cols> <ms> <cells known>` (ms from joining the domain to the map's arrival) and
`volatile <costmaps> <grid_maps> <writers matched> <writers matched>` (what the volatile
readers got, nothing old, and that they did match the node's writers).

`hold TOPIC` mode: a transient-local GridMap reader on TOPIC printing `got <stamp_ns>`
per map as it takes it (the stalled-subscriber test stops and resumes this process).
`hold TOPIC cloud`: the same with a reliable, volatile PointCloud2 reader (keep last 10),
as RViz subscribes to a cloud.

`citizen NODE DISTRO SECONDS [CLOUDS]` mode: what ROS 2 tools see of the node NODE
(/robot1/front_stepp) as an rmw_cyclonedds peer: its `ros_discovery_info` entry (ids of
DISTRO's size, humble 24 bytes, jazzy 16) with its endpoints checked against the DDS
publications discovered, `/parameter_events`, `/rosout`, `/diagnostics`, its cloud,
costmap, cost image, camera_info and overlay; and, as rmw_cyclonedds's client (its request
header in front of the payload), `list_parameters`, `get_parameters`, `describe_parameters`,
then, after 3 clouds, `set_parameters` overlay:=true and size:=1 (read-only: refused).
Prints one line per finding (`discovery`, `event`, `rosout`, `diag`, `cloud`, `costmap`,
`cost`, `camera_info`, `overlay`, `list`, `get`, `describe`, `set`).

Usage: cyclone_peer.py WALK.jsonl EXPECTED_CLOUDS | maps | hold TOPIC [cloud] | citizen NODE DISTRO SECONDS [CLOUDS]
(ROS_DOMAIN_ID selects the domain)
Loopback only: interface 127.0.0.1, no multicast, peer 127.0.0.1, 4 MB receive buffer.
"""

import json
import math
import os
import sys
import time
from dataclasses import dataclass

os.environ["CYCLONEDDS_URI"] = (
    "<CycloneDDS><Domain id='any'><General>"
    "<Interfaces><NetworkInterface address='127.0.0.1'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General>"
    "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>50</MaxAutoParticipantIndex>"
    "<Peers><Peer address='127.0.0.1'/></Peers></Discovery>"
    "<Internal><SocketReceiveBufferSize min='4MB'/></Internal>"
    "</Domain></CycloneDDS>"
)

from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import (  # noqa: E402
    array,
    float32,
    float64,
    int8,
    int32,
    int64,
    uint64,
    sequence,
    uint8,
    uint16,
    uint32,
)
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402


def ros(pkg, name):
    return f"{pkg}::msg::dds_::{name}_"


@dataclass
class Time(IdlStruct, typename=ros("builtin_interfaces", "Time")):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename=ros("std_msgs", "Header")):
    stamp: Time
    frame_id: str


@dataclass
class Image(IdlStruct, typename=ros("sensor_msgs", "Image")):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class RegionOfInterest(IdlStruct, typename=ros("sensor_msgs", "RegionOfInterest")):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool


@dataclass
class CameraInfo(IdlStruct, typename=ros("sensor_msgs", "CameraInfo")):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest


@dataclass
class Vector3(IdlStruct, typename=ros("geometry_msgs", "Vector3")):
    x: float64
    y: float64
    z: float64


@dataclass
class Point(IdlStruct, typename=ros("geometry_msgs", "Point")):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename=ros("geometry_msgs", "Quaternion")):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename=ros("geometry_msgs", "Pose")):
    position: Point
    orientation: Quaternion


@dataclass
class PoseWithCovariance(IdlStruct, typename=ros("geometry_msgs", "PoseWithCovariance")):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class Twist(IdlStruct, typename=ros("geometry_msgs", "Twist")):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistWithCovariance(IdlStruct, typename=ros("geometry_msgs", "TwistWithCovariance")):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename=ros("nav_msgs", "Odometry")):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class Transform(IdlStruct, typename=ros("geometry_msgs", "Transform")):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename=ros("geometry_msgs", "TransformStamped")):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename=ros("tf2_msgs", "TFMessage")):
    transforms: sequence[TransformStamped]


@dataclass
class PointField(IdlStruct, typename=ros("sensor_msgs", "PointField")):
    name: str
    offset: uint32
    datatype: uint8
    count: uint32


@dataclass
class PointCloud2(IdlStruct, typename=ros("sensor_msgs", "PointCloud2")):
    header: Header
    height: uint32
    width: uint32
    fields: sequence[PointField]
    is_bigendian: bool
    point_step: uint32
    row_step: uint32
    data: sequence[uint8]
    is_dense: bool


@dataclass
class MapMetaData(IdlStruct, typename=ros("nav_msgs", "MapMetaData")):
    map_load_time: Time
    resolution: float32
    width: uint32
    height: uint32
    origin: Pose


@dataclass
class OccupancyGrid(IdlStruct, typename=ros("nav_msgs", "OccupancyGrid")):
    header: Header
    info: MapMetaData
    data: sequence[int8]


@dataclass
class GridMapInfo(IdlStruct, typename=ros("grid_map_msgs", "GridMapInfo")):
    resolution: float64
    length_x: float64
    length_y: float64
    pose: Pose


@dataclass
class MultiArrayDimension(IdlStruct, typename=ros("std_msgs", "MultiArrayDimension")):
    label: str
    size: uint32
    stride: uint32


@dataclass
class MultiArrayLayout(IdlStruct, typename=ros("std_msgs", "MultiArrayLayout")):
    dim: sequence[MultiArrayDimension]
    data_offset: uint32


@dataclass
class Float32MultiArray(IdlStruct, typename=ros("std_msgs", "Float32MultiArray")):
    layout: MultiArrayLayout
    data: sequence[float32]


@dataclass
class GridMap(IdlStruct, typename=ros("grid_map_msgs", "GridMap")):
    header: Header
    info: GridMapInfo
    layers: sequence[str]
    basic_layers: sequence[str]
    data: sequence[Float32MultiArray]
    outer_start_index: uint16
    inner_start_index: uint16


TYPES = {
    "sensor_msgs/msg/Image": Image,
    "sensor_msgs/msg/CameraInfo": CameraInfo,
    "nav_msgs/msg/Odometry": Odometry,
    "tf2_msgs/msg/TFMessage": TFMessage,
}

XCDR1 = Policy.DataRepresentation(use_cdrv0_representation=True)


def qos_for(topic):
    if topic.endswith("tf_static"):
        return Qos(
            Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
            Policy.Durability.TransientLocal,
            Policy.History.KeepLast(100),
            XCDR1,
        )
    if topic.startswith("/camera/") and not topic.endswith("camera_info"):
        return Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), XCDR1)
    return Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)), Policy.History.KeepLast(10), XCDR1)


def stamp_ns(h):
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


# What Nav2's StaticLayer subscribes with (map_subscribe_transient_local: true).
LATCHED_1 = Qos(
    Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
    Policy.Durability.TransientLocal,
    Policy.History.KeepLast(1),
)
VOLATILE = Qos(
    Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
    Policy.Durability.Volatile,
    Policy.History.KeepLast(10),
)


def check_grid_map(g, c):
    """The GridMap `g` against the OccupancyGrid `c` of the same frame; cells known."""
    assert g.header.frame_id == "odom" == c.header.frame_id, (g.header.frame_id, c.header.frame_id)
    assert stamp_ns(g.header) == stamp_ns(c.header), "the same frame"
    assert list(g.layers) == ["cost", "observations"], g.layers
    assert list(g.basic_layers) == ["cost"], g.basic_layers
    assert len(g.data) == 2 and (g.outer_start_index, g.inner_start_index) == (0, 0)
    res, w, h = g.info.resolution, c.info.width, c.info.height
    assert abs(res - c.info.resolution) < 1e-6, (res, c.info.resolution)
    rows, cols = w, h  # grid_map: rows along x, columns along y
    for layer in g.data:
        dims = [(d.label, d.size, d.stride) for d in layer.layout.dim]
        assert dims == [("column_index", cols, rows * cols), ("row_index", rows, rows)], dims
        assert layer.layout.data_offset == 0 and len(layer.data) == rows * cols
    assert abs(g.info.length_x - rows * res) < 1e-9 and abs(g.info.length_y - cols * res) < 1e-9
    ox, oy = c.info.origin.position.x, c.info.origin.position.y
    cx, cy = g.info.pose.position.x, g.info.pose.position.y
    assert abs(cx - (ox + g.info.length_x / 2)) < 1e-9 and abs(cy - (oy + g.info.length_y / 2)) < 1e-9
    cost, seen, known = g.data[0].data, g.data[1].data, 0
    for col in range(cols):
        for row in range(rows):
            # grid_map_core getPositionFromIndex, start index (0, 0): (0, 0) at max x, max y
            x = cx + g.info.length_x / 2 - (row + 0.5) * res
            y = cy + g.info.length_y / 2 - (col + 0.5) * res
            i, j = int((x - ox) // res), int((y - oy) // res)
            v, k = c.data[j * w + i], col * rows + row  # column-major storage
            if v < 0:
                assert math.isnan(cost[k]) and seen[k] == 0, (row, col, cost[k], seen[k])
            else:
                assert 0 <= cost[k] <= 1 and round(cost[k] * 100) == v, (row, col, cost[k], v)
                assert seen[k] >= 1, (row, col, seen[k])
                known += 1
    return known


def maps_main():
    start = time.monotonic()  # arrival times count discovery in
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    readers = {}
    for name, ty in [("costmap", OccupancyGrid), ("grid_map", GridMap)]:
        topic = Topic(dp, "rt/stepp/" + name, ty, qos=LATCHED_1)
        readers[name] = DataReader(dp, topic, qos=LATCHED_1)
        readers[name + "_volatile"] = DataReader(dp, topic, qos=VOLATILE)
    got, arrived = {}, {}
    volatile, matched = {"costmap": 0, "grid_map": 0}, {"costmap": 0, "grid_map": 0}
    deadline = start + 15
    while time.monotonic() < deadline:
        for name in ["costmap", "grid_map"]:
            for m in readers[name].take(N=10):
                got[name] = m
                arrived.setdefault(name, (time.monotonic() - start) * 1e3)
            v = readers[name + "_volatile"]
            volatile[name] += len(v.take(N=10))
            matched[name] = max(matched[name], len(v.get_matched_publications()))
        if len(arrived) == 2 and deadline > time.monotonic() + 2:
            deadline = time.monotonic() + 2  # the volatile readers' chance to get something old
        time.sleep(0.01)
    assert len(got) == 2, f"got only {sorted(got)} within 15 s"
    c, g = got["costmap"], got["grid_map"]
    known = check_grid_map(g, c)
    print(f"costmap {stamp_ns(c.header)} {c.info.width} {c.info.height} {arrived['costmap']:.0f}")
    print(f"grid_map {stamp_ns(g.header)} {c.info.width} {c.info.height} {arrived['grid_map']:.0f} {known}")
    print(f"volatile {volatile['costmap']} {volatile['grid_map']} {matched['costmap']} {matched['grid_map']}")


def hold_main(topic_name, kind="grid_map"):
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    if kind == "cloud":
        qos = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)), Policy.History.KeepLast(10))
        reader = DataReader(dp, Topic(dp, "rt" + topic_name, PointCloud2, qos=qos), qos=qos)
    else:
        reader = DataReader(dp, Topic(dp, "rt" + topic_name, GridMap, qos=LATCHED_1), qos=LATCHED_1)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        for m in reader.take(N=10):
            print(f"got {stamp_ns(m.header)}", flush=True)
        time.sleep(0.01)



# rmw_dds_common and rcl_interfaces, as rmw_cyclonedds sees them
def gid_type(n):
    @dataclass
    class Gid(IdlStruct, typename=ros("rmw_dds_common", "Gid")):
        data: array[uint8, n]

    @dataclass
    class NodeEntitiesInfo(IdlStruct, typename=ros("rmw_dds_common", "NodeEntitiesInfo")):
        node_namespace: str
        node_name: str
        reader_gid_seq: sequence[Gid]
        writer_gid_seq: sequence[Gid]

    @dataclass
    class ParticipantEntitiesInfo(IdlStruct, typename=ros("rmw_dds_common", "ParticipantEntitiesInfo")):
        gid: Gid
        node_entities_info_seq: sequence[NodeEntitiesInfo]

    return ParticipantEntitiesInfo


@dataclass
class ParameterValue(IdlStruct, typename=ros("rcl_interfaces", "ParameterValue")):
    type: uint8
    bool_value: bool
    integer_value: int64
    double_value: float64
    string_value: str
    byte_array_value: sequence[uint8]
    bool_array_value: sequence[bool]
    integer_array_value: sequence[int64]
    double_array_value: sequence[float64]
    string_array_value: sequence[str]


@dataclass
class Parameter(IdlStruct, typename=ros("rcl_interfaces", "Parameter")):
    name: str
    value: ParameterValue


@dataclass
class ParameterEvent(IdlStruct, typename=ros("rcl_interfaces", "ParameterEvent")):
    stamp: Time
    node: str
    new_parameters: sequence[Parameter]
    changed_parameters: sequence[Parameter]
    deleted_parameters: sequence[Parameter]


@dataclass
class Log(IdlStruct, typename=ros("rcl_interfaces", "Log")):
    stamp: Time
    level: uint8
    name: str
    msg: str
    file: str
    function: str
    line: uint32


@dataclass
class KeyValue(IdlStruct, typename=ros("diagnostic_msgs", "KeyValue")):
    key: str
    value: str


@dataclass
class DiagnosticStatus(IdlStruct, typename=ros("diagnostic_msgs", "DiagnosticStatus")):
    level: uint8
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue]


@dataclass
class DiagnosticArray(IdlStruct, typename=ros("diagnostic_msgs", "DiagnosticArray")):
    header: Header
    status: sequence[DiagnosticStatus]


@dataclass
class CompressedImage(IdlStruct, typename=ros("sensor_msgs", "CompressedImage")):
    header: Header
    format: str
    data: sequence[uint8]


@dataclass
class FloatingPointRange(IdlStruct, typename=ros("rcl_interfaces", "FloatingPointRange")):
    from_value: float64
    to_value: float64
    step: float64


@dataclass
class IntegerRange(IdlStruct, typename=ros("rcl_interfaces", "IntegerRange")):
    from_value: int64
    to_value: int64
    step: uint64


@dataclass
class ParameterDescriptor(IdlStruct, typename=ros("rcl_interfaces", "ParameterDescriptor")):
    name: str
    type: uint8
    description: str
    additional_constraints: str
    read_only: bool
    dynamic_typing: bool
    floating_point_range: sequence[FloatingPointRange, 1]
    integer_range: sequence[IntegerRange, 1]


@dataclass
class SetParametersResult(IdlStruct, typename=ros("rcl_interfaces", "SetParametersResult")):
    successful: bool
    reason: str


# rmw_cyclonedds's request wrapper: the client's id and a sequence number, then the request
def srv(name, suffix):
    return f"rcl_interfaces::srv::dds_::{name}_{suffix}_"


@dataclass
class ListRq(IdlStruct, typename=srv("ListParameters", "Request")):
    guid: uint64
    seq: int64
    prefixes: sequence[str]
    depth: uint64


@dataclass
class ListRp(IdlStruct, typename=srv("ListParameters", "Response")):
    guid: uint64
    seq: int64
    names: sequence[str]
    prefixes: sequence[str]


@dataclass
class GetRq(IdlStruct, typename=srv("GetParameters", "Request")):
    guid: uint64
    seq: int64
    names: sequence[str]


@dataclass
class GetRp(IdlStruct, typename=srv("GetParameters", "Response")):
    guid: uint64
    seq: int64
    values: sequence[ParameterValue]


@dataclass
class DescribeRq(IdlStruct, typename=srv("DescribeParameters", "Request")):
    guid: uint64
    seq: int64
    names: sequence[str]


@dataclass
class DescribeRp(IdlStruct, typename=srv("DescribeParameters", "Response")):
    guid: uint64
    seq: int64
    descriptors: sequence[ParameterDescriptor]


@dataclass
class SetRq(IdlStruct, typename=srv("SetParameters", "Request")):
    guid: uint64
    seq: int64
    parameters: sequence[Parameter]


@dataclass
class SetRp(IdlStruct, typename=srv("SetParameters", "Response")):
    guid: uint64
    seq: int64
    results: sequence[SetParametersResult]


def pvalue(v):
    """A ParameterValue as text: the set member of its type."""
    return {
        0: "unset", 1: v.bool_value, 2: v.integer_value, 3: v.double_value, 4: repr(v.string_value),
        9: repr(list(v.string_array_value)),
    }.get(v.type, f"type{v.type}")


def value_of(**kw):
    base = dict(type=0, bool_value=False, integer_value=0, double_value=0.0, string_value="",
                byte_array_value=[], bool_array_value=[], integer_array_value=[],
                double_array_value=[], string_array_value=[])
    base.update(kw)
    return ParameterValue(**base)


# rmw_cyclonedds's service QoS (reliable, volatile, keep last 10), in XCDR1 as ROS 2 sends
SERVICE_QOS = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
                  Policy.Durability.Volatile, Policy.History.KeepLast(10), XCDR1)


class Client:
    """An rmw_cyclonedds client of one of the node's services."""

    def __init__(self, dp, node, service, rq, rp, guid):
        self.w = DataWriter(dp, Topic(dp, f"rq{node}/{service}Request", rq, qos=SERVICE_QOS), qos=SERVICE_QOS)
        self.r = DataReader(dp, Topic(dp, f"rr{node}/{service}Reply", rp, qos=SERVICE_QOS), qos=SERVICE_QOS)
        self.rq, self.guid, self.seq = rq, guid, 0

    def matched(self):
        return self.w.get_matched_subscriptions() and self.r.get_matched_publications()

    def call(self, timeout=5.0, **kw):
        self.seq += 1
        self.w.write(self.rq(guid=self.guid, seq=self.seq, **kw))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in valid(self.r.take(N=10)):
                if m.guid == self.guid and m.seq == self.seq:
                    return m
            time.sleep(0.01)
        raise AssertionError(f"no reply to {self.rq.__name__} within {timeout} s")


def valid(samples):
    """The samples with data (a writer that leaves sends invalid ones)."""
    return [m for m in samples if type(m).__name__ != "InvalidSample"]


def citizen_main(node, distro, seconds, expected=None):
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    latched = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
                  Policy.Durability.TransientLocal, Policy.History.KeepLast(1))
    rosout_qos = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
                     Policy.Durability.TransientLocal, Policy.History.KeepLast(1000))
    events_qos = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
                     Policy.History.KeepLast(1000))
    pei = gid_type(24 if distro == "humble" else 16)
    readers = {
        # keyless: one history for every participant's entry, so deeper than rmw's 1
        "discovery": DataReader(dp, Topic(dp, "ros_discovery_info", pei, qos=latched), qos=rosout_qos),
        "event": DataReader(dp, Topic(dp, "rt/parameter_events", ParameterEvent), qos=events_qos),
        "rosout": DataReader(dp, Topic(dp, "rt/rosout", Log, qos=rosout_qos), qos=rosout_qos),
        "diag": DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=VOLATILE),
        "cloud": DataReader(dp, Topic(dp, f"rt{node}/cloud", PointCloud2), qos=VOLATILE),
        "costmap": DataReader(dp, Topic(dp, f"rt{node}/costmap", OccupancyGrid, qos=LATCHED_1), qos=LATCHED_1),
        "grid_map": DataReader(dp, Topic(dp, f"rt{node}/grid_map", GridMap, qos=LATCHED_1), qos=LATCHED_1),
        "cost": DataReader(dp, Topic(dp, f"rt{node}/cost", Image), qos=VOLATILE),
        "camera_info": DataReader(dp, Topic(dp, f"rt{node}/camera_info", CameraInfo), qos=VOLATILE),
        "overlay": DataReader(dp, Topic(dp, f"rt{node}/overlay", CompressedImage), qos=VOLATILE),
    }
    guid = 0x5EED0000 + os.getpid()
    clients = {
        "list": Client(dp, node, "list_parameters", ListRq, ListRp, guid),
        "get": Client(dp, node, "get_parameters", GetRq, GetRp, guid),
        "describe": Client(dp, node, "describe_parameters", DescribeRq, DescribeRp, guid),
        "set": Client(dp, node, "set_parameters", SetRq, SetRp, guid),
    }
    print("ready", flush=True)
    publications, entities, clouds, asked, was_set = {}, None, 0, False, False
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        # the writers our readers matched, as `ros2 topic info -v` finds them (this
        # cyclonedds's builtin-topic reader crashes, so from the matches)
        for r in readers.values():
            for h in r.get_matched_publications():
                d = r.get_matched_publication_data(h)
                if d is not None:
                    publications[d.key.bytes] = d.topic_name
        for m in valid(readers["discovery"].take(N=10)):
            for n in m.node_entities_info_seq:
                if f"{n.node_namespace}/{n.node_name}".replace("//", "/") == node:
                    entities = n
        for m in valid(readers["event"].take(N=100)):
            if m.node == node:
                kinds = [("new", m.new_parameters), ("changed", m.changed_parameters)]
                for kind, ps in kinds:
                    for p in ps:
                        print(f"event {kind} {p.name}={pvalue(p.value)}", flush=True)
        for m in valid(readers["rosout"].take(N=100)):
            print(f"rosout {m.level} {m.name} {m.msg}", flush=True)
        for m in valid(readers["diag"].take(N=10)):
            for st in m.status:
                keys = ",".join(kv.key for kv in st.values)
                print(f"diag {st.level} {st.name} | {st.message} | {keys}", flush=True)
        for name in ["cloud", "costmap", "grid_map", "cost", "camera_info", "overlay"]:
            for m in valid(readers[name].take(N=100)):
                print(f"{name} {m.header.frame_id} {stamp_ns(m.header)}", flush=True)
                clouds += name == "cloud"
        if not asked and all(c.matched() for c in clients.values()):
            asked = True
            r = clients["list"].call(prefixes=[], depth=0)
            print(f"list {' '.join(r.names)}", flush=True)
            r = clients["get"].call(names=["queue", "overlay", "image_topic", "use_sim_time"])
            print(f"get {' '.join(str(pvalue(v)) for v in r.values)}", flush=True)
            r = clients["describe"].call(names=["threshold", "size"])
            for d in r.descriptors:
                print(f"describe {d.name} type={d.type} read_only={d.read_only} | {d.description}", flush=True)
        if asked and not was_set and clouds >= 3:
            was_set = True
            r = clients["set"].call(parameters=[
                Parameter("overlay", value_of(type=1, bool_value=True)),
                Parameter("size", value_of(type=2, integer_value=1)),
            ])
            for res in r.results:
                print(f"set {res.successful} {res.reason}", flush=True)
        if expected is not None and was_set and clouds >= expected:
            deadline = min(deadline, time.monotonic() + 1.0)  # the last messages' chance
        time.sleep(0.01)
    assert entities is not None, f"{node} never in ros_discovery_info"
    for kind, gids in [("reader", entities.reader_gid_seq), ("writer", entities.writer_gid_seq)]:
        for g in gids:
            b = bytes(g.data)
            assert distro != "humble" or b[16:] == bytes(8), "humble's ids: 16 bytes of GUID, 8 of zeros"
            if kind == "writer" and b[:16] in publications:
                print(f"discovery writer {publications[b[:16]]}", flush=True)
    print(f"discovery {len(entities.reader_gid_seq)} readers {len(entities.writer_gid_seq)} writers", flush=True)


def main():
    if sys.argv[1] == "citizen":
        expected = int(sys.argv[5]) if len(sys.argv) > 5 else None
        return citizen_main(sys.argv[2], sys.argv[3], float(sys.argv[4]), expected)
    if sys.argv[1] == "maps":
        return maps_main()
    if sys.argv[1] == "hold":
        return hold_main(*sys.argv[2:4])
    walk, expected = sys.argv[1], int(sys.argv[2])
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    msgs = [json.loads(line) for line in open(walk)]
    writers = {}
    for m in msgs:
        if m["topic"] not in writers:
            ty = TYPES[m["type"]]
            topic = Topic(dp, "rt" + m["topic"], ty, qos=qos_for(m["topic"]))
            writers[m["topic"]] = DataWriter(dp, topic, qos=qos_for(m["topic"]))
    cloud_topic = Topic(dp, "rt/stepp/cloud", PointCloud2)
    cloud_reader = DataReader(
        dp,
        cloud_topic,
        qos=Qos(Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)), Policy.History.KeepLast(1000)),
    )
    hd_topic = Topic(dp, "rt/hd/image", Image)
    hd_writer = DataWriter(
        dp, hd_topic, qos=Qos(Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)), Policy.History.KeepLast(10), XCDR1)
    )
    time.sleep(2.0)  # discovery

    clouds = {}

    def read_clouds():
        for c in cloud_reader.take(N=100):
            names = [f.name for f in c.fields]
            assert names == ["x", "y", "z", "intensity"], names
            assert all(f.datatype == 7 and f.count == 1 for f in c.fields), c.fields
            assert c.header.frame_id == "odom", c.header.frame_id
            assert c.point_step == 16 and c.height == 1, (c.point_step, c.height)
            assert len(c.data) == c.width * 16 == c.row_step, (len(c.data), c.width)
            stamp = c.header.stamp.sec * 1_000_000_000 + c.header.stamp.nanosec
            clouds[stamp] = c.width

    t0 = msgs[0]["t"]
    start = time.monotonic()
    for m in msgs:
        due = start + (m["t"] - t0) * 1e-9 / 0.5
        while time.monotonic() < due:
            time.sleep(min(0.01, max(0.0, due - time.monotonic())))
        data = bytes.fromhex(m["cdr"])
        sample = TYPES[m["type"]].deserialize(data)
        # Cyclone's encoder must give back the very bytes (modulo trailing padding).
        again = sample.serialize()
        assert again[4:].rstrip(b"\0") == data[4:].rstrip(b"\0"), m["topic"]
        writers[m["topic"]].write(sample)
        read_clouds()
    for k in range(3):
        n = 1280 * 720 * 3
        data = bytes(((i * 7) ^ k) & 0xFF for i in range(n))
        hd_writer.write(
            Image(Header(Time(1_700_000_000, k), "camera"), 720, 1280, "rgb8", 0, 1280 * 3, data)
        )
        time.sleep(0.3)
    deadline = time.monotonic() + 20
    while len(clouds) < expected and time.monotonic() < deadline:
        read_clouds()
        time.sleep(0.05)
    for stamp in sorted(clouds):
        print(f"cloud {stamp} {clouds[stamp]}")
    print(f"{len(clouds)} of {expected} clouds", file=sys.stderr)
    time.sleep(1.0)  # let the reliable HD frames be acknowledged


if __name__ == "__main__":
    main()
