"""Robot model, inverse and forward kinematics, workspace (numpy and scipy only)."""

from kinematics.fk import FKResult, Verdict
from kinematics.robot import Robot
from kinematics.robot_config import RobotConfig, load_robot_config
from kinematics.yamlconfig import ConfigError

__all__ = ["ConfigError", "FKResult", "Robot", "RobotConfig", "Verdict", "load_robot_config"]
