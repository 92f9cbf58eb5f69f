"""Learning laws: one family per module. Importing this package registers them all."""

from ..registry import Registry

LAWS: Registry = Registry("learning law")

from . import model_based, shifted  # noqa: E402,F401  (registration side effects)
from .base import Law, Measured  # noqa: E402

__all__ = ["LAWS", "Law", "Measured"]
