"""Learning laws: one family per module, each imported when a spec first names one of its
laws (``LAWS.ship``)."""

from .base import LAWS, Law

LAWS.ship(__name__, {
    "shifted": ("p_type", "d_type", "numerical_d", "pd_type", "anticipatory", "sampled_data",
                "one_step"),
    "model_based": ("model_based_pdp",),
    "modern": ("q_filtered", "norm_optimal", "gradient", "model_free_gradient",
               "inverse_model"),
    "constrained": ("constrained",),
})

__all__ = ["LAWS", "Law"]
