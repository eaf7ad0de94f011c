"""Encoder streams from the robot into crash-safe MCAP logs, and the log reader other packages use."""
