"""omniwheel as a ROS 2 citizen: robots as rmw_zenoh nodes on the deployment's own router
(``omniwheel ros2``, docs/ros2.md). ``graph``: rmw_zenoh's keys, attachments and graph tokens;
``messages``: the ROS 2 messages, through rosbags; ``node``: the process."""
