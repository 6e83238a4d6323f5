# CAN drive backend, CiA 402 (CANopen) drive. Loaded by the driver node
#   ros2 run conveyor_ros driver --ros-args --params-file config/drive_cia402.yaml
# and by ROS-free tools (conveyor_ros.drive.backend.load_drive_config). One ROS parameter per
# field: bus.<name> (BusConfig) and drive.<name> (Cia402Config). Units SI; ranges are checked.
# The defaults match the emulated drive (config/cia402_drive.eds, drive_emulator).
/**:
  ros__parameters:
    protocol: 'cia402'
    bus:
      interface: 'socketcan'  # python-can interface name (socketcan for real drives; virtual or udp_multicast for emulation)
      channel: 'can0'  # python-can channel, e.g. the SocketCAN device name
      bitrate: 0  # Bit rate to request when opening; 0 leaves the interface as configured (SocketCAN: set with ip link) [bit/s] (0..8000000)
      receive_timeout: 0.05  # Longest block in bus.recv before the receive thread checks for shutdown [s] (0.001..1.0)
      send_timeout: 0.005  # Timeout passed to bus.send [s] (0.0..1.0)
      send_retries: 3  # Retries of one frame when the transmit queue is full (ENOBUFS) before a send failure is reported (0..100)
      send_retry_delay: 0.0005  # Pause between those retries [s] (0.0..0.1)
      reopen_delay_min: 0.05  # First back-off before reopening a vanished interface [s] (0.001..10.0)
      reopen_delay_max: 2.0  # Longest back-off between reopen attempts [s] (0.001..60.0)
    drive:
      motor_radius: 0.1  # Radius r of the motor pulley driving the belt; the load position estimate is r * motor_angle when there is no load sensor [m] (0.0001..10.0)
      torque_constant: 2.0  # Motor torque constant K_m used for motor_torque = K_m * motor_current [N m/A] (0.0..100.0)
      connect_timeout: 2.0  # How long configure waits to find the drive (heartbeat or first status frame) [s] (0.01..60.0)
      state_timeout: 0.5  # How long enable, disable and recover wait for the drive to confirm a state change [s] (0.01..10.0)
      stale_periods: 3.0  # Feedback is stale (a fault) after this many feedback periods (or control periods, if longer) without a status frame, but never sooner than stale_min_time (1.0..1000.0)
      stale_min_time: 0.1  # Floor of the stale-feedback limit: stale after max(stale_periods periods, this); also the longest a frame may wait between reception and decoding while enabled. Shorter stops the motor sooner when feedback dies, but ordinary desktop stalls (tens of ms) would then fault the drive; the drive's own command timeout and heartbeat still stop the motor if the master dies [s] (0.0..10.0)
      node_id: 1  # CANopen node id of the drive (1..127)
      master_node_id: 127  # Node id this master produces its heartbeat with (COB-ID 0x700 + id); the drive consumes it (1..127)
      eds_file: ''  # EDS of the drive; empty: config/cia402_drive.eds of this package (the source tree, else the share folder of the colcon install)
      master_heartbeat_period: 0.05  # Period of the master heartbeat [s] (0.005..10.0)
      drive_heartbeat_period: 0.05  # Heartbeat period set in the drive (0x1017) [s] (0.005..10.0)
      drive_heartbeat_timeout: 0.25  # The drive is lost when its heartbeat is silent this long [s] (0.01..60.0)
      master_heartbeat_timeout: 0.25  # Set in the drive (0x1016:01): it faults and stops when the master heartbeat is silent this long [s] (0.01..60.0)
      sdo_timeout: 0.3  # Wait for each SDO reply (up to 3 attempts) while configuring [s] (0.01..10.0)
      tpdo_period: 0.005  # Event timer of the feedback TPDOs [s] (0.001..1.0)
      command_timeout: 0.1  # RPDO deadline set in the drive (0x1400:05): it faults when no command arrives this long while enabled; 0 = off [s] (0.0..60.0)
      voltage_index: 8192  # 0x2000: Object the voltage command is written to (vendor specific for brushed DC drives) (0..65535)
      voltage_subindex: 0  # Subindex of the voltage command object (0..255)
      voltage_data_type: 'INTEGER16'  # Data type of the voltage command object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      voltage_counts_per_volt: 1000.0  # Voltage command counts per volt (e.g. 32767 / bus voltage for a fraction-of-bus command) [1/V] (1e-09..1000000000.0)
      position_index: 24676  # 0x6064: Position feedback object (0..65535)
      position_subindex: 0  # Subindex of the position object (0..255)
      position_data_type: 'INTEGER32'  # Data type of the position object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      position_counts_per_rev: 16384.0  # Position counts per motor revolution [1/rev] (1e-09..1000000000000.0)
      velocity_index: 24684  # 0x606C: Velocity feedback object (0..65535)
      velocity_subindex: 0  # Subindex of the velocity object (0..255)
      velocity_data_type: 'INTEGER32'  # Data type of the velocity object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      velocity_counts_per_rev: 16384.0  # Velocity counts per motor revolution per velocity_time_unit [1/rev] (1e-09..1000000000000.0)
      velocity_time_unit: 1.0  # Time unit of the velocity object (1 for counts/s, 60 for counts/min) [s] (1e-06..3600.0)
      current_index: 24696  # 0x6078: Armature current feedback object (0..65535)
      current_subindex: 0  # Subindex of the current object (0..255)
      current_data_type: 'INTEGER16'  # Data type of the current object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      current_amps_per_count: 0.01  # Current per count (0x6078 is per mille of the rated current: rated current / 1000) [A] (1e-12..1000000.0)
      load_index: 0  # Load position sensor object mapped in TPDO3; 0 = no sensor, load position is estimated as motor_radius * motor_angle (0..65535)
      load_subindex: 0  # Subindex of the load position object (0..255)
      load_data_type: 'INTEGER32'  # Data type of the load position object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      load_metres_per_count: 1.0e-06  # Load position per count [m] (1e-15..1000000.0)
