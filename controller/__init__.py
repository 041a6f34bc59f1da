"""Sampling MPC on vision + touch world models: planners, predictors, marker pose, costs, QP
safety filter, controllers and the closed loop. See docs/controller.md."""

from controller.base import Controller
from controller.baselines import (
    HeuristicConfig,
    HeuristicController,
    IdleController,
    RandomController,
)
from controller.costs import CostConfig, GoalCost
from controller.loop import EpisodeLog, run_episode
from controller.mpc import MPCConfig, MPCController
from controller.planner_configs import (
    PLANNER_CONFIGS,
    CEMConfig,
    MPPIConfig,
    PlannerConfig,
    RandomShootingConfig,
)
from controller.planners import CEMPlanner, MPPIPlanner, RandomShootingPlanner, make_planner
from controller.predictors import OraclePredictor, WorldModelPredictor
from controller.safety import SafetyConfig, SafetyFilter
from core.pose import CameraCalibration, MarkerPoseEstimator, PoseConfig

__all__ = [
    "PLANNER_CONFIGS",
    "CEMConfig",
    "CEMPlanner",
    "CameraCalibration",
    "Controller",
    "CostConfig",
    "EpisodeLog",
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
    "PlannerConfig",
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
