"""Collections of runs as objects (as python-control's ``TimeResponseList``): what
:func:`ilcbench.api.sweep` and :func:`ilcbench.api.tune` return, and what
:func:`load_sweep` / :func:`load_tune` read back from a directory: the same object either way.

    >>> sw = ilcbench.api.sweep("configs/delchev_pdp_matched.yaml", {"law.gains.lv": [1, 2, 4]})
    >>> sw.table                  # pandas DataFrame, one row per combination
    >>> sw[0].metrics             # each member is a Result, read from its run directory lazily
    >>> sw.best, sw.plot()        # the completed run of least e_final; the curve family

A member is read from disk on first use only: a sweep of thousands of runs costs nothing
until a run is looked at.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..errors import EnvironmentFailure
from ..rundir import layout
from ..rundir.reader import read_metrics


def read_yaml(path: Path, need: str | None = None) -> dict:
    import yaml

    try:
        info = yaml.safe_load(path.read_text(encoding="utf-8"))
        if not isinstance(info, dict) or (need and not isinstance(info.get(need), dict | list)):
            raise ValueError(f"no {need}" if need else "not a mapping")
    except FileNotFoundError:
        raise EnvironmentFailure(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError, ValueError) as exc:
        raise EnvironmentFailure(f"{path}: damaged ({exc})") from None
    return info


def read_table(path: Path):
    import pandas as pd

    try:
        return pd.read_csv(path)
    except FileNotFoundError:
        return pd.DataFrame()
    except (OSError, ValueError) as exc:
        raise EnvironmentFailure(f"{path}: damaged ({exc})") from None


class RunCollection(Sequence):
    """Runs of one campaign: indexable (each a lazy :class:`~ilcbench.result.Result`),
    with the campaign's table."""

    kind = "runs"
    metric = "e_final"

    def __init__(self, path: Path, table, status: str = "completed"):
        self.path = Path(path)
        self._table = table           # a DataFrame, or the CSV file it is read from
        self.status = status          # completed, interrupted or terminated
        self.warnings: list[str] = []
        self._rows: list[dict] | None = None
        self._members: dict[int, object] = {}

    @property
    def table(self):
        """pandas DataFrame, one row per run (read on first use: a campaign run from the
        command line, which prints its rows, never imports pandas, a quarter of a second)."""
        if isinstance(self._table, Path):
            self._table = read_table(self._table)
        return self._table

    def __len__(self) -> int:
        return len(self._rows) if self._rows is not None else len(self.table)

    @property
    def rows(self) -> list[dict]:
        """The table as one dict per run (exactly as written, for a campaign run here)."""
        if self._rows is None:
            self._rows = self.table.to_dict("records")
        return self._rows

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.kind} has {n} member(s)")
        i %= n
        if i not in self._members:
            from ..result import Result

            self._members[i] = Result.from_dir(self.path / str(self.table["run"].iloc[i]))
        return self._members[i]

    @property
    def failed(self) -> int:
        if self._rows is not None:
            return sum(row.get("status") == "failed" for row in self._rows)
        return int((self.table["status"] == "failed").sum()) if len(self.table) else 0

    @property
    def best(self):
        """The completed run of least ``e_final`` (None if none completed)."""
        if not len(self.table):
            return None
        ok = self.table[(self.table["status"] == "completed") & self.table[self.metric].notna()]
        if not len(ok):
            return None
        return self[int(ok[self.metric].astype(float).idxmin())]

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0

    def _brief(self) -> str:
        return f"{len(self)} runs, {self.failed} failed, {self.status}"

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.path}: {self._brief()}>"

    def _repr_html_(self) -> str:
        import html

        head = html.escape(f"{type(self).__name__} {self.path}: {self._brief()}")
        return f"<p><b>{head}</b></p>" + self.table.head(20).to_html(index=False)


class SweepResult(RunCollection):
    """A sweep: its grid (``info``: the contents of ``sweep.yaml``), one row per combination
    in ``table`` (results.csv), and each run's e_l^max curve in ``metrics``."""

    kind = "sweep"

    def __init__(self, path: Path, info: dict, table, status: str = "completed"):
        super().__init__(path, table, status)
        self.info = info
        self._metrics = None

    @property
    def keys(self) -> list[str]:
        """The swept keys (the seed excluded)."""
        return [k for k in self.info["grid"] if k != "seed"]

    @property
    def results(self):
        """The table (the name the figures and the report use)."""
        return self.table

    @property
    def metrics(self) -> dict:
        """``run -> metrics columns`` of every run on disk (read on first use)."""
        if self._metrics is None:
            self._metrics = {}
            for run in self.table.get("run", []):
                path = self.path / str(run) / layout.METRICS
                if path.exists():
                    self._metrics[run] = read_metrics(path)
        return self._metrics

    def plot(self, kind: str = "curves"):
        """The sweep's figure: ``curves`` (e_l^max of every combination) or ``heatmap``
        (two swept keys, e_final); a matplotlib Figure."""
        from ..figures import plots

        if kind == "heatmap":
            if len(self.keys) != 2:
                raise ValueError("a heat map needs two swept keys")
            return plots.sweep_heatmap(self.table, self.keys, "e_final", None)
        if kind != "curves":
            raise ValueError(f"kind {kind!r}: choose curves or heatmap")
        return plots.sweep_curves(self, self.keys, None)


class TuneResult(RunCollection):
    """A tuning study: its command (``setup``), one row per candidate design in ``table``
    (trials.csv), ``best`` (the best candidate's run), ``best_spec`` (best.yaml's path), and
    for the stepwise method its decisions in ``path_table``."""

    kind = "study"

    def __init__(self, path: Path, setup, table, status: str = "completed",
                 best_numbers: list[int] | None = None):
        super().__init__(path, table, status)
        self.setup = setup
        self.best_numbers = list(best_numbers or [])
        self.path_table = read_table(self.path / layout.PATH) \
            if (self.path / layout.PATH).exists() else None
        # set by a study run in this process (None when read back from disk)
        self.evaluations = self.reference = self.steps = self.best_evaluations = None
        self.design: dict | None = None        # stepwise: the final design
        self.figures: list = []
        self.plot_error: str | None = None

    @property
    def best(self):
        """The best feasible candidate's run (several objectives: the first of the Pareto
        front), None if no design was feasible."""
        if not self.best_numbers or not len(self.table):
            return None
        rows = self.table.index[self.table["trial"] == self.best_numbers[0]]
        return self[int(rows[0])] if len(rows) else None

    @property
    def pareto(self) -> list:
        """The runs of the Pareto front (several objectives), best first."""
        rows = [self.table.index[self.table["trial"] == n] for n in self.best_numbers]
        return [self[int(r[0])] for r in rows if len(r)]

    @property
    def best_spec(self) -> Path | None:
        path = self.path / layout.BEST_SPEC
        return path if path.exists() else None

    @property
    def exit_code(self) -> int:
        return 0 if self.best_numbers else 1

    def _brief(self) -> str:
        best = f"best: candidate {self.best_numbers[0]}" if self.best_numbers else \
            "no feasible design"
        return f"{len(self)} candidates, {best}, {self.status}"

    def plot(self):
        """Each candidate's objective against its number (a matplotlib Figure)."""
        from ..figures import plots

        return plots.tune_history(self)


def load_sweep(sweep_dir: str | Path) -> SweepResult:
    """A sweep directory read back as a :class:`SweepResult`."""
    sweep_dir = Path(sweep_dir)
    info = read_yaml(sweep_dir / layout.SWEEP, need="grid")
    return SweepResult(sweep_dir, info, read_table(sweep_dir / layout.RESULTS))
