"""Stylistic motion planning (§4): scenes to planned paths built from database segments."""

from .plan import Plan, PlanningError, plan_object, plan_scene, write_plan

__all__ = ["Plan", "PlanningError", "plan_object", "plan_scene", "write_plan"]
