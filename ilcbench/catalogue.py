"""Every registry a spec's ``kind:`` can name, by spec section (imported lazily)."""

from __future__ import annotations


def kinded_sections() -> dict:
    from .feedback import FEEDBACK
    from .laws import LAWS
    from .plants import PLANTS
    from .references import REFERENCES

    return {"plant": PLANTS, "reference": REFERENCES, "law": LAWS, "feedback": FEEDBACK}
