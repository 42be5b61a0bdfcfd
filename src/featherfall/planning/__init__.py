"""Stylistic motion planning (§4): scenes to planned paths built from database segments."""

from .plan import Plan, PlanFileError, PlanningError, plan_object, plan_scene, read_plan, write_plan

__all__ = ["Plan", "PlanFileError", "PlanningError", "plan_object", "plan_scene", "read_plan", "write_plan"]
