"""Start `stepp node` as a ROS 2 node: `ros2 launch stepp stepp.launch.py`.

Launch arguments: the node's name and namespace, its params file (default: the installed
config/stepp.yaml, every parameter with its default), the camera topics and the odometry,
and use_sim_time. The topics given here beat the params file's (launch_ros writes them to a
params file of their own, under the node's full name, after the first one).

    ros2 launch stepp stepp.launch.py namespace:=robot1 name:=front_stepp \\
        image_topic:=/front/color/image_raw depth_topic:=/front/aligned_depth_to_color/image_raw \\
        params_file:=/path/to/my_stepp.yaml
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    share = get_package_share_directory("stepp")
    args = [
        DeclareLaunchArgument("name", default_value="stepp", description="the node's name"),
        DeclareLaunchArgument("namespace", default_value="", description="the node's namespace"),
        DeclareLaunchArgument(
            "params_file",
            default_value=os.path.join(share, "config", "stepp.yaml"),
            description="stepp's parameters (model, topics, cost and adaptation settings)",
        ),
        DeclareLaunchArgument(
            "image_topic",
            default_value="/camera/camera/color/image_raw",
            description="camera image (sensor_msgs/Image; ending in /compressed: CompressedImage)",
        ),
        DeclareLaunchArgument(
            "depth_topic",
            default_value="/camera/camera/aligned_depth_to_color/image_raw",
            description="depth image (16UC1 mm or 32FC1 m)",
        ),
        DeclareLaunchArgument(
            "camera_info_topic",
            default_value="",
            description="CameraInfo (empty: camera_info beside the image topic)",
        ),
        DeclareLaunchArgument("odom_topic", default_value="/odom", description="nav_msgs/Odometry"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="time from /clock"),
    ]
    node = Node(
        package="stepp",
        executable="stepp",
        arguments=["node"],
        name=LaunchConfiguration("name"),
        namespace=LaunchConfiguration("namespace"),
        output="screen",
        parameters=[
            LaunchConfiguration("params_file"),
            {
                "image_topic": LaunchConfiguration("image_topic"),
                "depth_topic": LaunchConfiguration("depth_topic"),
                "camera_info_topic": LaunchConfiguration("camera_info_topic"),
                "odom_topic": LaunchConfiguration("odom_topic"),
                "use_sim_time": LaunchConfiguration("use_sim_time"),
            },
        ],
    )
    return LaunchDescription(args + [node])
