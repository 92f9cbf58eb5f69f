"""Plants: one module per family. Importing this package registers them all."""

from ..registry import Registry

PLANTS: Registry = Registry("plant")

from . import linear, scara, single_link  # noqa: E402,F401  (registration side effects)
from .base import Plant, PlantProblems  # noqa: E402

__all__ = ["PLANTS", "Plant", "PlantProblems"]
