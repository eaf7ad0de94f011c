"""The names of the model's quantities, in the order of every array that holds them (design brief, section 2):
q = (l1..l4, u1..u4, alpha, beta) in, the pose (x, y, phi) out, alike in the network, logs, datasets and replays."""

from __future__ import annotations

LENGTHS = ("l1", "l2", "l3", "l4")
CONFIGURATION = ("u1", "u2", "u3", "u4", "alpha", "beta")
INPUTS = LENGTHS + CONFIGURATION
POSE = ("x", "y", "phi")
