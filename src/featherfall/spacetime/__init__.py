"""Spacetime optimisation (§5): cost terms and the SPH predictor with exact gradients; the solver builds on them."""

from .predictor import SPHPredictor
from .terms import (Predictor, SmoothnessTerm, TermValue, WeightedCost, dynamics_terms, spatial_mean_operator,
                    temporal_mean_operator)

__all__ = ["Predictor", "SPHPredictor", "SmoothnessTerm", "TermValue", "WeightedCost", "dynamics_terms", "spatial_mean_operator",
           "temporal_mean_operator"]
