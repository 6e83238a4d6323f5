# Defaults for the conveyor: Table 1 of the paper plus the simulator node's settings.
# Load with:  ros2 run conveyor_ros simulator --ros-args --params-file config/conveyor.yaml
# Units are SI (kg, m, s, N, V, A, rad). Every value is range-checked at start.
conveyor_simulator:
  ros__parameters:
    # --- plant (Table 1) ---
    model: nonlinear          # nonlinear | linearized | linear
    sections: 1               # N belt sections, 1..500
    load_mass: 0.5            # M, kg
    section_mass: 0.01        # m_i, kg
    spring_k: 20.0            # k_i, N/m (every spring)
    spring_b: 20.0            # b_i, N/m^3 (every spring)
    hub_inertia: 0.01         # J, kg m^2
    torque_constant: 2.0      # K_m, N m/A
    back_emf_constant: 0.1    # K_b, V s/rad
    resistance: 1.0           # R, ohm
    inductance: 0.5           # L, H
    motor_radius: 0.1         # r, m
    lugre_sigma0: 10.0        # sigma_0, N/m
    lugre_sigma1: 3.1622776601683795  # sigma_1 = sqrt(10), N s/m
    viscous_friction: 0.5     # F_v, N s/m
    coulomb_per_kg: 1.0       # F_c = 1 N/kg * mass of each body
    stiction_ratio: 2.0       # F_s = 2 F_c
    stribeck_velocity: 0.001  # v_s, m/s
    # --- simulation ---
    integration_step: 0.001   # s, a whole fraction of 1/rate_hz
    linearization_alpha: 0.0  # m, equilibrium of the linearized model (eq. 15)
    linearization_q: 0.5      # generalized Jacobian weight
    actuation_delay: 0        # periods from a command to the plant (a rig's: conveyor-model fit)
    initial_load_position: 0.0   # m
    initial_motor_angle: 0.0     # rad
    initial_load_velocity: 0.0   # m/s
    initial_motor_velocity: 0.0  # rad/s
    initial_armature_current: 0.0  # A
    # initial_section_positions: [0.0]  # m, N values (omit: all 0)
    # --- sensor realism (0 = ideal) ---
    encoder_resolution: 0     # counts/rev
    motor_angle_noise: 0.0    # rad, std. dev.
    load_position_noise: 0.0  # m, std. dev.
    measurement_delay: 0.0    # s
    noise_seed: 0
    # --- the shared conveyor interface (simulator and driver alike) ---
    rate_hz: 1000.0           # Hz
    voltage_limit: 24.0       # V, voltage_cmd beyond +-this is clamped
    effort_limit: 10.0        # N m, joint_commands' motor effort (a torque) beyond +-this is clamped
    current_loop_bandwidth: 50.0  # Hz, the loop that turns a torque command into volts (<= a tenth of the current's measurement rate)
    command_timeout: 0.2      # s, 0 disables the watchdog
    load_position_min: -1.0e+9  # m, travel limit (end stop): below it 0 V and a fault; -1e9 = off
    load_position_max: 1.0e+9   # m, travel limit (end stop): above it 0 V and a fault; 1e9 = off
    diagnostics_period: 1.0   # s
    realtime_priority: 50     # SCHED_FIFO priority of the loop thread, 0 = normal (needs rtprio)
    motor_joint_name: motor
    load_joint_name: load
    record_file: ""           # MCAP file recording every control period; empty: off
    publish_clock: false      # publish /clock with the simulation time
    real_time_factor: 1.0     # 0 = as fast as possible (with publish_clock, for use_sim_time)

# The example controller (make run CONTROLLER=1).
pid_controller:
  ros__parameters:
    setpoint: 0.5             # m
    kp: 2.0                   # V/m
    ki: 1.0                   # V/(m s)
    kd: 0.0                   # V s/m
    derivative_filter: 0.02   # s
    output_limit: 24.0        # V
    measurement_timeout: 0.5  # s: no finite load_position for this long: 0 V and a warning
    applied_tolerance: 0.05   # V: integrate only while voltage_applied matches the output
    rate_hz: 100.0            # Hz
    best_effort: false
