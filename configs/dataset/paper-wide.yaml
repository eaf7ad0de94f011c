# The published grid (paper.yaml) widened to where users evaluate: 70% of the 360,000 poses from
# the wrench-closure workspace, 30% from every pose whose cables are within their length limits
# (the published trajectory runs outside the WCW for 13 of its 50 points). Same configuration,
# grid steps, size and split as paper.yaml; the nightly trains on it, and benchmarks on paper.yaml.
name: paper-wide
robot: ../robot/paper-table3.yaml
seed: 0
configurations:
  kind: nominal
poses:
  kind: grid
  step_m: 0.005
  step_deg: 0.5
  min_tension_factor: 0.0
  min_cable_m: 0.0
  limit: 360000
  region:
    wrench-closure: 0.7
    cable-limits: 0.3
split:
  fractions: [0.8, 0.1, 0.1]
  group: sample
