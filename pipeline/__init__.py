"""Versioned datasets from field logs and inverse-kinematics simulation, and geometry calibration."""
