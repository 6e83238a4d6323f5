# CAN drive backend, VESC motor controller. Loaded by the driver node
#   ros2 run conveyor_ros driver --ros-args --params-file config/drive_vesc.yaml
# and by ROS-free tools (conveyor_ros.drive.backend.load_drive_config). One ROS parameter per
# field: bus.<name> (BusConfig) and drive.<name> (VescConfig). Units SI; ranges are checked.
# The VESC must send STATUS, STATUS_4 and STATUS_5 each at 1 / its period (VESC Tool: App
# Settings > General > CAN Status Rate 1 / 2 and CAN Messages Rate 1 / 2; docs/drive-setup.md);
# its app timeout stops the motor when commands stop.
/**:
  ros__parameters:
    protocol: 'vesc'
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
      resistance: 1.0  # Armature resistance R of the motor [ohm] (1e-06..10000.0)
      inductance: 0.5  # Armature inductance L of the motor [H] (1e-09..1000.0)
      back_emf_constant: 0.1  # Back-emf constant K_b of the motor [V s/rad] (0.0..100.0)
      connect_timeout: 2.0  # How long configure waits to find the drive (heartbeat or first status frame) [s] (0.01..60.0)
      state_timeout: 0.5  # How long enable, disable and recover wait for the drive to confirm a state change [s] (0.01..10.0)
      stale_periods: 3.0  # Feedback is stale (a fault) after this many feedback periods (or control periods, if longer) without a status frame, but never sooner than stale_min_time (1.0..1000.0)
      stale_min_time: 0.1  # Floor of the stale-feedback limit: stale after max(stale_periods periods, this); also the longest a frame may wait between reception and decoding while enabled. Shorter stops the motor sooner when feedback dies, but ordinary desktop stalls (tens of ms) would then fault the drive; the drive's own command timeout and heartbeat still stop the motor if the master dies [s] (0.0..10.0)
      controller_id: 1  # VESC controller id (App settings > General) (0..254)
      pole_pairs: 1  # Motor pole pairs (ERPM = RPM * pole pairs; 1 for a brushed DC motor) (1..100)
      gear_ratio: 1.0  # VESC rotor revolutions per motor_angle revolution (1e-06..1000000.0)
      tacho_counts_per_erev: 6  # Tachometer counts per electrical revolution (6 on a stock VESC) (1..1000000)
      angle_source: 'tachometer'  # motor_angle from the STATUS_5 tachometer, or unwrapped from the STATUS_4 PID position (needs an encoder, finer) (tachometer | pid_pos)
      command_mode: 'duty'  # What the command frame carries: duty (SET_DUTY, a voltage: duty = voltage / bus voltage) or current (SET_CURRENT, a torque: current = torque / torque_constant, held by the VESC's current controller) (duty | current)
      max_current: 10.0  # Current mode: largest current commanded, either sign: the VESC's motor current limit (VESC Tool, Motor Settings > General > Current: the smaller of Motor Current Max and the magnitude of Motor Current Max Brake); the torque is clamped to max_current * torque_constant [A] (0.001..500.0)
      current_loop_bandwidth: 100.0  # Current mode: bandwidth of the emulated VESC's current loop, which turns the commanded current into the armature voltage; a real VESC's is set by its FOC current controller tuning [Hz] (1.0..1000.0)
      max_duty: 0.95  # Largest duty cycle commanded; duty = voltage / bus voltage (0.0..0.95)
      min_bus_voltage: 18.0  # Fault below this VESC input voltage: the lower end of the plausible supply (24 V supply: 18 V); a reading outside [min_bus_voltage, max_bus_voltage] is a fault and is never used for the duty [V] (0.0..200.0)
      max_bus_voltage: 30.0  # Fault above this VESC input voltage: the upper end of the plausible supply (24 V supply: 30 V) [V] (0.0..200.0)
      max_bus_voltage_rate: 200.0  # Largest plausible change of the input voltage between two STATUS_5 frames, per second of their spacing (at least status5_period; plus 0.1 V, one count): a faster jump is a fault. 200 V/s allows 2 V per 10 ms frame; raise it for a supply that sags harder under load [V/s] (0.0..1000000.0)
      status_period: 0.01  # Period of the VESC STATUS frame (ERPM, motor current, duty: velocity and current feedback), the fast status rate (VESC: CAN Status Rate 1) [s] (0.001..1.0)
      status4_period: 0.01  # Period of the VESC STATUS_4 frame (temperatures, input current, PID position: motor_angle with angle_source pid_pos); equal to status_period or the second VESC status rate; 0: the VESC does not send it (tachometer only) [s] (0.0..1.0)
      status5_period: 0.01  # Period of the VESC STATUS_5 frame (tachometer: motor_angle with angle_source tachometer; input voltage: the duty); equal to status_period or the second VESC status rate [s] (0.001..1.0)
      quick_stop_brake_current: 5.0  # Brake current of a quick stop [A] (0.0..500.0)
      load_can_id: 0  # CAN id of a load position sensor frame; 0 = no sensor, load position is estimated as motor_radius * motor_angle (0..536870911)
      load_extended_id: false  # The load sensor frame uses a 29-bit id
      load_byte_offset: 0  # Byte offset of the load position in its frame (0..7)
      load_data_type: 'int32'  # Type of the load position value (int8 | uint8 | int16 | uint16 | int32 | uint32 | float32)
      load_byte_order: 'big'  # Byte order of the load position value (big | little)
      load_metres_per_count: 1.0e-06  # Load position per count [m] (1e-15..1000000.0)
