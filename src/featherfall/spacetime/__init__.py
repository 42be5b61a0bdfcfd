"""Spacetime optimisation (§5): cost terms first; the SPH predictor and the solver build on them."""

from .terms import (Predictor, SmoothnessTerm, TermValue, WeightedCost, dynamics_terms, spatial_mean_operator,
                    temporal_mean_operator)

__all__ = ["Predictor", "SmoothnessTerm", "TermValue", "WeightedCost", "dynamics_terms", "spatial_mean_operator",
           "temporal_mean_operator"]
