"""Errors raised by the estimation core."""

from __future__ import annotations


class EstimationError(ValueError):
    """The input cannot be estimated from (wrong shapes, too few nodes, invalid values)."""


class DegenerateGeometryError(EstimationError):
    """The geometry does not determine the quantity asked for (e.g. all points collinear or coincident)."""
