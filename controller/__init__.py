"""Sampling MPC on vision + touch world models: planners, predictors, marker pose, costs, QP
safety filter, controllers and the closed loop. See docs/controller.md."""

from controller.costs import CostConfig, GoalCost
from controller.mpc import (
    HeuristicConfig,
    HeuristicController,
    IdleController,
    MPCConfig,
    MPCController,
    RandomController,
    run_episode,
)
from controller.planners import (
    CEMConfig,
    CEMPlanner,
    MPPIConfig,
    MPPIPlanner,
    RandomShootingConfig,
    RandomShootingPlanner,
    make_planner,
)
from controller.predictors import OraclePredictor, WorldModelPredictor
from controller.safety import SafetyConfig, SafetyFilter
from worldmodel.pose import CameraCalibration, MarkerPoseEstimator, PoseConfig

__all__ = [
    "CEMConfig",
    "CEMPlanner",
    "CameraCalibration",
    "CostConfig",
    "GoalCost",
    "HeuristicConfig",
    "HeuristicController",
    "IdleController",
    "MPCConfig",
    "MPCController",
    "MPPIConfig",
    "MPPIPlanner",
    "MarkerPoseEstimator",
    "OraclePredictor",
    "PoseConfig",
    "RandomController",
    "RandomShootingConfig",
    "RandomShootingPlanner",
    "SafetyConfig",
    "SafetyFilter",
    "WorldModelPredictor",
    "make_planner",
    "run_episode",
]
