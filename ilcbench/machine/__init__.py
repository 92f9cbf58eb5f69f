"""ILC on a machine: trial sessions (:mod:`.session`), logged data onto the grid
(:mod:`.ingest`), safety gates (:mod:`.gates`), rehearsals against a simulated machine
(:mod:`.rehearse`) and analysis from measured trials (:mod:`.measured`)."""

from .session import Session

__all__ = ["Session"]
