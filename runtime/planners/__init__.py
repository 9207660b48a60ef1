"""Planner backends behind one interface. Each backend declares what it supports.

A backend turns a `Task` into a sequence of ground steps; it knows nothing about cells. The
planning strategy (`runtime.planning`) decides which backend to call on which task.
"""

from __future__ import annotations

from runtime.planners.base import Backend, BackendResult, Step
from runtime.planners.fast_downward import FastDownward
from runtime.planners.popf import Popf

BACKENDS: dict[str, type[Backend]] = {"fast-downward": FastDownward, "popf": Popf}

__all__ = ["BACKENDS", "Backend", "BackendResult", "FastDownward", "Popf", "Step"]
