"""BrnoCompSpeed: its files, its evaluation, and distance measurement on its ground truth."""

from service.brno.data import (
    BrnoFormatError,
    DistanceMeasurement,
    GroundTruth,
    GroundTruthCar,
    ResultCar,
    SystemResult,
    ground_truth_from_dict,
    load_ground_truth,
    load_system_result,
    system_result_from_dict,
    system_result_to_dict,
)
from service.brno.evaluate import MODES, BrnoEvaluation, ErrorStats, EvalConfig, brno_plane_points, evaluate

__all__ = [
    "MODES",
    "BrnoEvaluation",
    "BrnoFormatError",
    "DistanceMeasurement",
    "ErrorStats",
    "EvalConfig",
    "GroundTruth",
    "GroundTruthCar",
    "ResultCar",
    "SystemResult",
    "brno_plane_points",
    "evaluate",
    "ground_truth_from_dict",
    "load_ground_truth",
    "load_system_result",
    "system_result_from_dict",
    "system_result_to_dict",
]
