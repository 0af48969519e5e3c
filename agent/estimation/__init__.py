"""The estimation core: pure numpy/scipy, no I/O.

Ranges between N nodes in, one relative layout, per-node anomaly scores and exclusions out. Every other
part of uwb-swarm (replay, the agents, the simulator, the benchmarks) calls this package.
"""

from .detect import BiasTest, DispersionScores, dispersion_scores, node_bias_test
from .errors import DegenerateGeometryError, EstimationError
from .geometry import (
    align_rigid,
    align_rigid_batch,
    aligned_errors,
    apply_rigid,
    crb_position_rmse,
    pairwise_distances,
)
from .layouts import Alignment, Layouts, align_layouts, build_layouts
from .pipeline import AUTO, Estimate, EstimatorConfig, Method, estimate, gradient_descent
from .rangetable import RangeTable
from .refine import Fit, Loss, Solver, fault_observability, fit

__all__ = [
    "AUTO",
    "Alignment",
    "BiasTest",
    "DegenerateGeometryError",
    "DispersionScores",
    "Estimate",
    "EstimationError",
    "EstimatorConfig",
    "Fit",
    "Layouts",
    "Loss",
    "Method",
    "RangeTable",
    "Solver",
    "align_layouts",
    "align_rigid",
    "align_rigid_batch",
    "aligned_errors",
    "apply_rigid",
    "build_layouts",
    "crb_position_rmse",
    "dispersion_scores",
    "estimate",
    "fault_observability",
    "fit",
    "gradient_descent",
    "node_bias_test",
    "pairwise_distances",
]
