"""Name -> class registries with "did you mean" suggestions and ``module:Class`` plugins.

The spec's ``kind:`` picks a class from a registry, as SciPy's ``solve_ivp`` picks a solver
from ``METHODS``. A kind of the form ``package.module:Class`` imports a user plugin (this runs
that module's code, exactly as ``python -c "import package.module"`` would).

A registry knows ilcbench's own kinds by name before their modules are imported
(:meth:`Registry.ship`): a run imports the plant and law modules its spec names, not all of
them (their pydantic models and kernels cost 50-80 ms of a run's start, measured).
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


def suggest(name: str, choices) -> str:
    """Return ``" (did you mean 'x'?)"`` for the closest choice, or an empty string; case
    does not count (``Y`` is suggested for ``y``)."""
    folded = {str(c).lower(): str(c) for c in reversed(list(choices))}    # the first wins
    close = difflib.get_close_matches(str(name).lower(), list(folded), n=1, cutoff=0.6)
    return f" (did you mean '{folded[close[0]]}'?)" if close else ""


class Registry(Generic[T]):
    def __init__(self, what: str, base: type | None = None):
        self.what = what
        self.base = base        # a plugin must subclass it (set once the base class exists)
        self._items: dict[str, type[T]] = {}
        self._shipped: dict[str, str] = {}     # kind -> the module that registers it

    def ship(self, package: str, modules: dict[str, tuple[str, ...]]) -> None:
        """The kinds that each module of ``package`` registers, imported on first use."""
        for module, names in modules.items():
            for name in names:
                self._shipped[name] = f"{package}.{module}"

    def _import(self, names) -> None:
        for module in sorted({self._shipped[n] for n in names if n not in self._items}):
            importlib.import_module(module)

    def register(self, name: str, example: dict | None = None):
        """Register a class as ``name``. ``example``: the spec sections of a short experiment
        that uses it (a plant: plant, reference, grid, ...; a law: its own fields), from
        which the tests build the matrix of every registered law on every plant."""
        def deco(cls: type[T]) -> type[T]:
            if name in self._items:
                raise ValueError(f"{self.what} {name!r} registered twice")
            cls.kind = name
            cls.example = example
            self._items[name] = cls
            return cls

        return deco

    def __contains__(self, name: str) -> bool:
        return name in self._items or name in self._shipped

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(set(self._items) | set(self._shipped)))

    def items(self):
        self._import(self._shipped)
        return sorted(self._items.items())

    def get(self, name: str) -> type[T]:
        """The class registered as ``name``, or a plugin ``module:Class``; KeyError with a hint."""
        if name in self._shipped:
            self._import([name])
        if name in self._items:
            return self._items[name]
        if ":" in name:
            return self._load_plugin(name)
        raise KeyError(f"unknown {self.what} '{name}'{suggest(name, list(self))}; "
                       f"choose one of: {', '.join(self)}")

    def _load_plugin(self, ref: str) -> type[T]:
        module_name, _, attr = ref.partition(":")
        try:
            module = importlib.import_module(module_name)
        except BaseException as exc:  # any import failure (even SystemExit) is the plugin's
            if isinstance(exc, KeyboardInterrupt):
                raise
            raise KeyError(f"cannot import plugin module '{module_name}': "
                           f"{type(exc).__name__}: {exc}") from None
        try:
            cls = getattr(module, attr)
        except AttributeError:
            raise KeyError(f"plugin module '{module_name}' has no '{attr}'"
                           f"{suggest(attr, dir(module))}") from None
        if self.base is not None and not (isinstance(cls, type) and issubclass(cls, self.base)):
            raise KeyError(f"'{ref}' is not a {self.what} class: a plugin subclasses "
                           f"{self.base.__module__}.{self.base.__qualname__}")
        cls.kind = ref
        return cls
