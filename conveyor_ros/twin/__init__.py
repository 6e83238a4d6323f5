"""The digital twin: record a run, fit the plant model to it, prove the fit.

On top of layer 1, beside ``conveyor_ros.control``: uses ``conveyor_ros.plant`` and plain
Python packages (numpy, scipy, mcap, mcap-ros2-support, PyYAML, matplotlib), never ROS itself
nor the drive and node layers, so a record can be fitted on any machine.

- ``record_format``: the MCAP layout the recorders write (topics, schemas, metadata) and a
  ROS-free writer for it;
- ``record_reader``: an MCAP record read once into its raw per-topic series (what ``data`` and
  ``conveyorctl plot`` build on);
- ``data``: a record (MCAP or CSV) as arrays on the rate's grid, checked;
- ``excitation``: PRBS, chirp and step voltage profiles;
- ``replay``: records on the plant's step grid, and batched runs of a model over their segments;
- ``fit``: nonlinear least squares on the simulated output error (``fit_problem``: the cost;
  ``fit_solve``: multiple shooting, then a single-shooting polish and the covariance;
  ``fit_report``: what it prints);
- ``validate``: replay a record through a parameter set, fit per signal;
- ``cli``: the ``excite``, ``fit`` and ``validate`` subcommands of ``conveyor-model``.
"""
