"""An independent ROS 2 peer for stepp's live-node tests: Cyclone DDS (pip `cyclonedds`).

Reads a walk dumped as JSON lines (topic, type, log time, CDR bytes), decodes each message
with Cyclone's own IDL types (an independent CDR decoder), republishes it at half the
recorded rate (camera and depth best-effort, as drivers do; /tf_static latched), then
publishes three 1280x720 rgb8 frames on /hd/image, and subscribes to /stepp/cloud, checking
each cloud's fields, frame and point count. Prints `cloud <stamp_ns> <points>` per cloud.

Usage: cyclone_peer.py WALK.jsonl EXPECTED_CLOUDS   (ROS_DOMAIN_ID selects the domain)
Loopback only: interface 127.0.0.1, no multicast, peer 127.0.0.1, 4 MB receive buffer.
"""

import json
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
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32  # noqa: E402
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


def main():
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
