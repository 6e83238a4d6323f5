"""Model-based control of the conveyor, on top of layer 1 (numpy/scipy and ``conveyor_ros.plant``
only: no ROS, no CAN).

- ``law``: the discrete control laws as they run in a node (state feedback with a steady-state
  Kalman filter and an integrator; the example PID), and the state-feedback node's settings.
- ``design``: LQR / pole placement and the Kalman filter from the paper's linear or linearized
  model, margins, and step responses on the design model and on the nonlinear plant.
- ``cli``: ``conveyor-model design``.
"""
