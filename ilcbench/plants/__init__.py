"""Plants: one module per family. Importing this package registers them all."""

from . import external, linear, lti, scara, single_link  # noqa: F401  (registration side effects)
from .base import PLANTS, Plant

__all__ = ["PLANTS", "Plant"]
