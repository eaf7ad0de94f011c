# An operating envelope around the published configuration, as the squad sees it while it
# climbs: each u_i within 0.25 m of the published value, alpha 28..38 deg, beta 40..50 deg;
# poses uniform in each configuration's workspace with tension factor >= 0.05 and every cable
# at least 5 cm long. No configuration lands on both sides of a split.
name: envelope
robot: ../robot/paper-table3.yaml
seed: 0
configurations:
  kind: random
  count: 2000
  u_offset_m: [-0.25, 0.25]
  alpha_deg: [28.0, 38.0]
  beta_deg: [40.0, 50.0]
poses:
  kind: random
  per_configuration: 180
  min_tension_factor: 0.05
  min_cable_m: 0.05
split:
  fractions: [0.8, 0.1, 0.1]
  group: configuration
