"""Python entry points: what the CLI calls, and what a notebook or script should call.

    >>> from ilcbench import api
    >>> result = api.run("configs/wang_anticipatory.yaml", ["law.gains.L=[[1, 2]]"])
    >>> result.summary["e_final"]
"""

from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from . import __version__
from .errors import SpecError
from .spec import Spec, load


def prepare(path: str | Path, overrides: list[str] | None = None):
    """Load, validate and build a spec: (Spec, Source, Experiment). SpecError on problems."""
    from .experiment import build

    spec, source = load(path, overrides)
    return spec, source, build(spec, source)


def validate(path: str | Path, overrides: list[str] | None = None) -> Spec:
    return prepare(path, overrides)[0]


def check(path: str | Path, overrides: list[str] | None = None, plot_dir: Path | None = None,
          **kwargs) -> dict:
    """The law's convergence condition on this plant (see :mod:`ilcbench.analysis`)."""
    from .analysis import check as analyse

    spec, _, exp = prepare(path, overrides)
    result = analyse(exp, **kwargs)
    if plot_dir is not None and "curve" in result:
        from .plots import condition_curve

        result["plot"] = str(condition_curve(result, Path(plot_dir), spec.name))
    return result


def run(path: str | Path, overrides: list[str] | None = None, out: str | Path | None = None,
        argv: list[str] | None = None, progress=None, results_root: str | Path = "results",
        plots: bool = True):
    """Run one experiment and write its run directory; return a :class:`loop.Result`."""
    from . import storage
    from .analysis import check as analyse
    from .loop import run_loop

    spec, source, exp = prepare(path, overrides)
    spec_yaml = spec.to_yaml()
    run_dir = storage.make_run_dir(out, spec.name, spec_yaml, results_root)
    storage.write_atomic(run_dir / "spec.yaml", _spec_header(path, overrides) + spec_yaml)
    try:
        condition = analyse(exp).get("value")
    except Exception:  # an analysis failure must never cost the run
        condition = None
    meta = run_metadata(argv, spec, path)
    return run_loop(exp, run_dir, meta, progress=progress, condition=condition, plots=plots)


def _spec_header(path, overrides) -> str:
    lines = [f"# Resolved spec written by ilcbench {__version__} from {path}"]
    if overrides:
        lines.append(f"# with overrides: {' '.join(overrides)}")
    lines.append("# `ilcbench run <this file>` reproduces the run bit for bit.\n")
    return "\n".join(lines) + "\n"


def run_metadata(argv, spec: Spec, path) -> dict:
    versions = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "numba", "llvmlite", "h5py", "pydantic", "pandas",
                "matplotlib", "pyyaml", "typer"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return {"ilcbench_version": __version__, "versions": versions, "git": _git_info(),
            "argv": list(argv if argv is not None else sys.argv), "spec_file": str(path),
            "seed": spec.seed, "platform": platform.platform(), "schema_version": 1}


def _git_info() -> dict:
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"],
                                capture_output=True, text=True, timeout=5)
        if commit.returncode != 0:
            return {"commit": None, "dirty": None}
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=5)
        return {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def catalogue() -> dict:
    """Everything a spec can name: plants (with parameter sets), references, feedback, laws."""
    from .catalogue import kinded_sections

    out = {}
    for section, registry in kinded_sections().items():
        entries = {}
        for name, cls in registry.items():
            entry = {"title": getattr(cls, "title", ""), "source": getattr(cls, "source", "")}
            if section == "plant":
                entry["parameter_sets"] = sorted(getattr(cls, "PARAMETER_SETS", {}))
                entry["parameters"] = dict(getattr(cls, "PARAMETERS", {}))
            if section == "law":
                entry["equation"] = getattr(cls, "equation", "")
            entries[name] = entry
        out[section] = entries
    return out


__all__ = ["run", "check", "validate", "prepare", "catalogue", "SpecError"]
