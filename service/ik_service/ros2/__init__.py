"""The ROS 2 adapter: MoveIt's IK/FK services and ros2_control streams over rmw_zenoh.

No ROS installation is needed (``ik-service --ros2``; the optional extra ``ros2``).

Nothing outside this package imports it unless the adapter is enabled. Modules: ``idl`` (the
vendored definitions and their RIHS01 hashes), ``rmw`` (keys, liveliness tokens, attachments),
``cdr`` (payloads through rosbags), ``config`` (the ``[ros2]`` table), ``moveit`` (request and
reply mapping), ``adapter`` (the zenoh side: tokens, queryables), ``streams`` (session sinks).
"""
