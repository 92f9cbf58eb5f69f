"""Collections of runs read back."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..errors import EnvironmentFailure
from ..rundir.reader import read_metrics


@dataclass
class SweepData:
    """A sweep directory read back: its plan, results table and each run's metrics."""

    path: Path
    info: dict
    results: object                 # pandas DataFrame of results.csv
    metrics: dict                   # "runs/NNN-..." -> metrics columns


def load_sweep(sweep_dir: str | Path) -> SweepData:
    import pandas as pd
    import yaml

    sweep_dir = Path(sweep_dir)
    try:
        info = yaml.safe_load((sweep_dir / "sweep.yaml").read_text(encoding="utf-8"))
        if not isinstance(info, dict) or not isinstance(info.get("grid"), dict):
            raise ValueError("no grid")
    except (OSError, UnicodeDecodeError, yaml.YAMLError, ValueError) as exc:
        raise EnvironmentFailure(f"{sweep_dir}/sweep.yaml: damaged ({exc})") from None
    try:
        results = pd.read_csv(sweep_dir / "results.csv")
    except (OSError, ValueError) as exc:
        raise EnvironmentFailure(f"{sweep_dir}/results.csv: damaged ({exc})") from None
    metrics = {}
    for run in results.get("run", []):
        path = sweep_dir / str(run) / "metrics.csv"
        if path.exists():
            metrics[run] = read_metrics(path)
    return SweepData(sweep_dir, info, results, metrics)
