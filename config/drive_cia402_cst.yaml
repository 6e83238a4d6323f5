# CAN drive backend, a CiA 402 (CANopen) drive in cyclic synchronous torque (CST, mode 10):
#   ros2 run conveyor_ros driver --ros-args --params-file config/drive_cia402_cst.yaml
# Loaded as config/drive_cia402.yaml is (one ROS parameter per field, bus.<name> and
# drive.<name>, units SI, ranges checked); only drive.command_mode differs: the command RPDO
# carries the target torque 0x6071, the master selects CST (0x6060 = 10, confirmed by 0x6061)
# and maps the torque actual 0x6077 and the mode display 0x6061. As shipped it drives the
# emulated drive (drive_emulator --protocol cia402 --drive-file config/drive_cia402_cst.yaml).
# For a real drive (docs/drive-setup.md, "CiA 402 drives in cyclic synchronous torque"):
#   from the drive's EDS: drive.eds_file (the file itself); the *_index, *_subindex and
#     *_data_type of every object in use where they differ from CiA 402's (position 0x6064,
#     velocity 0x606C, current 0x6078, target torque 0x6071, torque actual 0x6077, modes of
#     operation 0x6060 / display 0x6061, supported drive modes 0x6502, max torque 0x6072,
#     rated torque 0x6076, rated current 0x6075); an object the EDS lacks: its *_index 0
#     where that is allowed (torque_index, supported_modes_index, max_torque_index,
#     rated_current_index), else the value as a parameter (rated_torque for 0x6076);
#   from the drive's manual: drive.node_id and the bit rate; drive.position_counts_per_rev and
#     drive.velocity_counts_per_rev / velocity_time_unit (its position and velocity units: the
#     encoder's counts per revolution, any factor group 0x608F-0x6092 in between); whether it
#     takes SYNC (drive.feedback_mode: sync, else event) and its own SYNC watchdog;
#   from the motor's data sheet: drive.torque_constant (K_m) and its armature constants;
#     drive.rated_torque / rated_current only where the drive's 0x6076 / 0x6075 are missing
#     or 0; drive.max_torque to limit below the drive's 0x6072 (per mille of the rated torque;
#     written to the drive at configure).
# drive.sync_timeout and drive.current_loop_bandwidth are the emulated drive's own settings.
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
      resistance: 1.0  # Armature resistance R of the motor [ohm] (1e-06..10000.0)
      inductance: 0.5  # Armature inductance L of the motor [H] (1e-09..1000.0)
      back_emf_constant: 0.1  # Back-emf constant K_b of the motor [V s/rad] (0.0..100.0)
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
      feedback_mode: 'sync'  # How the drive sends feedback: sync = the command RPDO and the feedback TPDOs are synchronous, the master sends SYNC once per control period right after the command; event = the TPDOs go on the event timer tpdo_period (drives without SYNC) (sync | event)
      sync_cob_id: 128  # 0x080: COB-ID of the SYNC frame (set in the drive, 0x1005) (1..2047)
      tpdo1_sync_every: 1  # Sync mode: TPDO1 (position + velocity) is sent after every N-th SYNC (transmission type N) (1..240)
      tpdo2_sync_every: 2  # Sync mode: TPDO2 (statusword + current) is sent after every N-th SYNC (transmission type N) (1..240)
      sync_timeout: 0.1  # Sync mode: the emulated drive faults (sync loss, 0 V, EMCY) when SYNC is silent this long while enabled; a real drive's own setting is in its manual; 0 = off [s] (0.0..60.0)
      current_loop_bandwidth: 100.0  # Torque mode (CST): bandwidth of the emulated drive's current loop, which turns the target torque into the armature voltage; a real drive's is in its tuning [Hz] (1.0..1000.0)
      tpdo_period: 0.005  # Event mode: event timer of the feedback TPDOs [s] (0.001..1.0)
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
      command_mode: 'torque'  # What the command RPDO carries: voltage = the voltage command object (voltage_index) in the drive's power-up mode; torque = cyclic synchronous torque (CiA 402 mode 10): the master sets mode_index to 10 and maps target_torque_index, in per mille of the rated torque, and the mode display and torque actual into the statusword's TPDOs (voltage | torque)
      target_torque_index: 24689  # 0x6071: Torque mode: target torque object (CiA 402 0x6071, per mille of the rated torque), mapped in the command RPDO (0..65535)
      target_torque_subindex: 0  # Subindex of the target torque object (0..255)
      target_torque_data_type: 'INTEGER16'  # Data type of the target torque object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      torque_index: 24695  # 0x6077: Torque mode: torque actual object (CiA 402 0x6077, per mille of the rated torque), mapped beside the current; 0 = not mapped, motor_torque is torque_constant * current (0..65535)
      torque_subindex: 0  # Subindex of the torque actual object (0..255)
      torque_data_type: 'INTEGER16'  # Data type of the torque actual object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      mode_index: 24672  # 0x6060: Torque mode: modes of operation object (CiA 402 0x6060), written with 10 (CST) at configure (0..65535)
      mode_subindex: 0  # Subindex of the modes of operation object (0..255)
      mode_data_type: 'INTEGER8'  # Data type of the modes of operation object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      mode_display_index: 24673  # 0x6061: Torque mode: modes of operation display object (CiA 402 0x6061), mapped beside the statusword: enabling waits for 10, any other value while enabled is a fault (0..65535)
      mode_display_subindex: 0  # Subindex of the modes of operation display object (0..255)
      mode_display_data_type: 'INTEGER8'  # Data type of the modes of operation display object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      supported_modes_index: 25858  # 0x6502: Torque mode: supported drive modes object (CiA 402 0x6502), read at configure: bit 9 must be set (CST); 0 or a drive without it = not checked (0..65535)
      supported_modes_subindex: 0  # Subindex of the supported drive modes object (0..255)
      supported_modes_data_type: 'UNSIGNED32'  # Data type of the supported drive modes object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      rated_torque_index: 24694  # 0x6076: Torque mode: motor rated torque object (CiA 402 0x6076, mN m), read at configure when rated_torque is 0 (0..65535)
      rated_torque_subindex: 0  # Subindex of the motor rated torque object (0..255)
      rated_torque_data_type: 'UNSIGNED32'  # Data type of the motor rated torque object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      rated_torque: 0.0  # Torque mode: the rated torque the target torque and torque actual are per mille of (torque per count = rated_torque / 1000); 0 = read rated_torque_index from the drive [N m] (0.0..1000000.0)
      max_torque_index: 24690  # 0x6072: Torque mode: max torque object (CiA 402 0x6072, per mille of the rated torque): read at configure, or written with max_torque; 0 = the drive has none (0..65535)
      max_torque_subindex: 0  # Subindex of the max torque object (0..255)
      max_torque_data_type: 'UNSIGNED16'  # Data type of the max torque object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      max_torque: 0  # Torque mode: the largest target torque, in per mille of the rated torque, written to max_torque_index at configure (the master limits its commands to it too); 0 = the drive's own, read from max_torque_index (none without the object) (0..65535)
      rated_current_index: 24693  # 0x6075: Torque mode: motor rated current object (CiA 402 0x6075, mA) the current actual is per mille of, read at configure when rated_current is 0; 0 or a drive without it = current_amps_per_count scales the current (0..65535)
      rated_current_subindex: 0  # Subindex of the motor rated current object (0..255)
      rated_current_data_type: 'UNSIGNED32'  # Data type of the motor rated current object (INTEGER8 | INTEGER16 | INTEGER32 | UNSIGNED8 | UNSIGNED16 | UNSIGNED32 | REAL32)
      rated_current: 0.0  # Torque mode: the rated current the current actual is per mille of (current per count = rated_current / 1000, in place of current_amps_per_count); 0 = read rated_current_index from the drive [A] (0.0..1000000.0)
