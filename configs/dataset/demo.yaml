# The demo's synthetic part (`make demo`): 400 configurations around the published one, as the
# squad sees while it climbs, x 150 poses each (60,000 samples), whole configurations per split.
# The recorded run is mixed in by `pipeline build-dataset --log`.
name: demo
robot: ../robot/paper-table3.yaml
seed: 0
configurations:
  kind: random
  count: 400
  u_offset_m: [-0.25, 0.25]
  alpha_deg: [28.0, 38.0]
  beta_deg: [40.0, 50.0]
poses:
  kind: random
  per_configuration: 150
  min_tension_factor: 0.05
  min_cable_m: 0.05
split:
  fractions: [0.8, 0.1, 0.1]
  group: configuration
