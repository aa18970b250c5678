"""The five-bar robot model: parameters, kinematics and dynamics (no I/O, SI units)."""
from .kinematics import KinematicsError
from .params import TABLE1, MotorFriction, MotorParams, RobotConfig, RobotParams, load_robot_config
from .robot import FiveBar

__all__ = ["FiveBar", "KinematicsError", "RobotParams", "MotorParams", "MotorFriction", "RobotConfig",
           "load_robot_config", "TABLE1"]
