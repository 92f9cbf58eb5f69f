"""ilcbench: Iterative Learning Control experiments from YAML specs.

    >>> import ilcbench
    >>> res = ilcbench.simulate("configs/delchev_pdp_matched.yaml", overrides=["iterations=5"])
    >>> res.summary["e_final"], res.metrics.tail(1)

``simulate`` runs in memory and writes nothing; ``ilcbench run`` (or :func:`ilcbench.api.run`)
also streams every iteration to a run directory. Heavy libraries load on first use.
"""

from .version import __version__


def __getattr__(name):  # lazy: `import ilcbench` stays instant
    if name in ("simulate", "load_result"):
        from . import api

        return getattr(api, name)
    if name == "Session":                 # a learning session on a machine
        from .machine import Session

        return Session
    raise AttributeError(f"module 'ilcbench' has no attribute {name!r}")


__all__ = ["__version__", "simulate", "load_result", "Session"]
