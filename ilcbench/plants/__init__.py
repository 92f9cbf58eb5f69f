"""Plants: one module per family, each imported when a spec first names one of its plants
(``PLANTS.ship``)."""

from .base import PLANTS, Plant

PLANTS.ship(__name__, {
    "single_link": ("single_link", "single_link_discrete"),
    "scara": ("scara",),
    "linear": ("linear",),
    "lti": ("transfer_function", "state_space"),
    "external": ("external", "command", "fmu"),
})

__all__ = ["PLANTS", "Plant"]
