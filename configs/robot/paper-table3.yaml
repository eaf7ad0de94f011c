# The published configuration of the trajectory experiment (design brief, section 2), in SI units.
# Lengths are metres, angles degrees. Anchors 1 and 4 ride the stay cable inclined at beta,
# anchors 2 and 3 the one inclined at alpha; both base points lie on the x axis (s1, s2).
name: paper-table3
stay_cables:
  beta:
    base_m: [0.125, 0.0]      # s1 = 12.5 cm
    anchors: [1, 4]
  alpha:
    base_m: [0.23, 0.0]       # s2 = 23 cm
    anchors: [2, 3]
attachments_m:                # B_1..B_4 in the platform frame {l}
  - [-0.095, -0.095]
  - [0.095, -0.095]
  - [0.095, 0.095]
  - [-0.095, 0.095]
cable_length_m: [0.0, 3.0]    # [min, max] of every driving cable
configuration_limits:
  u_m: [0.0, 3.0]             # anchor travel along its stay cable
  alpha_deg: [10.0, 80.0]
  beta_deg: [10.0, 80.0]
pose_limits:
  phi_deg: [-90.0, 90.0]
platform_mass_kg: 2.0         # not published; a plausible value for the laboratory platform
encoders:                     # ideal encoders: the published data is noise-free IK
  winch:
    ticks_per_m: [100000.0, 100000.0, 100000.0, 100000.0]
    offset_ticks: [0.0, 0.0, 0.0, 0.0]
  wheel:
    ticks_per_m: [100000.0, 100000.0, 100000.0, 100000.0]
    offset_ticks: [0.0, 0.0, 0.0, 0.0]
  inclinometer_offset_deg: [0.0, 0.0]   # alpha, beta
nominal:                      # Table 3: u = (0, 74.0, 164.1, 88.3) cm, alpha 33.1 deg, beta 45 deg
  u_m: [0.0, 0.74, 1.641, 0.883]
  alpha_deg: 33.1
  beta_deg: 45.0
