"""Learning laws: one family per module. Importing this package registers them all."""

from . import constrained, model_based, modern, shifted  # noqa: F401  (registration side effects)
from .base import LAWS, Law

__all__ = ["LAWS", "Law"]
