"""``conveyorctl``: operate and see a conveyor from outside, through the shared ROS interface only.

Layer 3 (a ROS client): it imports rclpy, the interface's message types, the record format and
reader of ``conveyor_ros.twin`` and the figures of ``conveyor_ros.plant.plotting``; never the
drive layer.
It works the same against the simulator and the CAN driver, which it finds by their services.

- ``client``: the ROS side (finding the node, services, parameters, batched topic reads);
- ``samples``: one row per control period from the 1 kHz topics (CSV, ring buffer);
- ``status``, ``record``, ``runfile``: the terminal view, the recorder, reading a recorded run;
- ``scope``: the live page (HTTP + one WebSocket), its files in ``static/``;
- ``cli``: the ``conveyorctl`` command.
"""
