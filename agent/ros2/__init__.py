"""ROS 2 over rmw_zenoh, with no rclpy: an agent meets a ROS 2 graph directly on its Zenoh session.

- :mod:`agent.ros2.typehash` — REP-2011 type descriptions and RIHS01 hashes from message definitions.
- :mod:`agent.ros2.rmw` — rmw_zenoh's key expressions, liveliness tokens, GIDs and attachments (pure).
- :mod:`agent.ros2.messages` — the CDR messages in and out (``Range``; ``PoseArray``, ``DiagnosticArray``).
- :mod:`agent.ros2.graph` — a ROS node's tokens and publishers on a session.
- :mod:`agent.ros2.source` — ``--source ros2[:REGEX]``: an agent's ranges from ``Range`` topics.
- :mod:`agent.ros2.sink` — an agent's frames as ROS 2 topics.
"""
