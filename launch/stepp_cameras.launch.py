"""Start one `stepp node` serving two cameras: `ros2 launch stepp stepp_cameras.launch.py`.

One engine (one model in GPU memory, one adaptation) for a front and a rear camera, one
costmap from both. Each camera's outputs are ~/<name>/cost, ~/<name>/cloud,
~/<name>/overlay and ~/<name>/camera_info; ~/costmap and ~/grid_map are shared. The camera
topics are string arrays, paired in order (a params file can list them instead:
`image_topic: [/front/color/image_raw, /rear/color/image_raw]`).

    ros2 launch stepp stepp_cameras.launch.py namespace:=robot1 \\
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
            description="stepp's parameters (model, cost and adaptation settings)",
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
                # one entry per camera, in the same order in every list
                "image_topic": ["/front/color/image_raw", "/rear/color/image_raw"],
                "depth_topic": [
                    "/front/aligned_depth_to_color/image_raw",
                    "/rear/aligned_depth_to_color/image_raw",
                ],
                "camera_name": ["front", "rear"],
                "odom_topic": LaunchConfiguration("odom_topic"),
                "use_sim_time": LaunchConfiguration("use_sim_time"),
            },
        ],
    )
    return LaunchDescription(args + [node])
