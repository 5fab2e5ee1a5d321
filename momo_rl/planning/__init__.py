"""Planning by inference: the Gauss-Markov waypoint posterior, nearest-neighbour decoding, `MoMoPlanner`,
the support-graph planner (`SupportGraphPlanner`), and plan repair for execution (`refine_plans`)."""

from momo_rl.planning.decoding import (
    DeltaGridIndex,
    GridIndexConfig,
    SupportEmbeddings,
    SupportIndex,
    nearest_neighbours,
)
from momo_rl.planning.gauss_markov import (
    GaussMarkovFactor,
    apply_operator,
    dense_precision,
    gauss_markov_covariance,
    gauss_markov_factor,
    gauss_markov_mean,
    gauss_markov_operator,
    gauss_markov_samples,
    gauss_markov_waypoints,
    information_vector,
)
from momo_rl.planning.planner import LatentPlanner, MoMoPlanner, check_positions
from momo_rl.planning.refine import Demonstrations, PlanRepair, RefineConfig, RefinedPlans, refine_plans
from momo_rl.planning.support_graph import GraphConfig, GraphPlanner, SupportGraph, SupportGraphPlanner
from momo_rl.preference import check_delta

__all__ = [
    "DeltaGridIndex",
    "Demonstrations",
    "GaussMarkovFactor",
    "GraphConfig",
    "GraphPlanner",
    "GridIndexConfig",
    "LatentPlanner",
    "MoMoPlanner",
    "PlanRepair",
    "RefineConfig",
    "RefinedPlans",
    "SupportEmbeddings",
    "SupportGraph",
    "SupportGraphPlanner",
    "SupportIndex",
    "check_delta",
    "check_positions",
    "dense_precision",
    "gauss_markov_covariance",
    "gauss_markov_factor",
    "gauss_markov_mean",
    "gauss_markov_operator",
    "apply_operator",
    "gauss_markov_samples",
    "gauss_markov_waypoints",
    "information_vector",
    "nearest_neighbours",
    "refine_plans",
]
