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
