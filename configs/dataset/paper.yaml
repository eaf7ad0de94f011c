# The published data set (design brief, section 3): one fixed configuration (Table 3), poses on a
# 0.5 cm / 0.5 deg grid over the wrench-closure workspace. That grid holds 561,148 poses inside
# the WCW (phi within the robot's +-90 deg); a seeded draw of 360,000 of them matches the
# published size. Split 8:1:1 per sample, as published (there is only one configuration).
name: paper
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
split:
  fractions: [0.8, 0.1, 0.1]
  group: sample
