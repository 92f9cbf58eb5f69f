"""Hostile input as a class (issue 22): any Python object through the API, every law on every
plant at gains that overflow, a tuning journal torn anywhere in its last record, and every
storage level's files after kill -9. Long: marker slow."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys

import pytest
from conftest import ROOT, cli, config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ilcbench
from ilcbench import api
from ilcbench.errors import IlcbenchError
from ilcbench.laws import LAWS
from ilcbench.plants import PLANTS

pytestmark = pytest.mark.slow

LEAVES = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True),
                   st.text(max_size=8), st.binary(max_size=4))
VALUES = st.recursive(LEAVES, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                      st.dictionaries(st.text(max_size=6),
                                                                      inner, max_size=4)),
                      max_leaves=12)
SECTIONS = st.fixed_dictionaries({}, optional={
    "name": VALUES, "plant": VALUES, "reference": VALUES, "grid": VALUES, "law": VALUES,
    "iterations": VALUES, "noise": VALUES, "stop": VALUES, "safety": VALUES})


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(spec=st.one_of(VALUES, SECTIONS), overrides=st.one_of(VALUES, st.lists(
    st.text(max_size=20), max_size=3)))
def test_any_python_object_is_a_result_or_ilcbenchs_own_error(spec, overrides):
    try:
        ilcbench.simulate(spec, overrides)
    except IlcbenchError:
        pass


def _overflowing(example: dict) -> dict:
    """The law's example with every number scaled to overflow."""
    def scale(v):
        if isinstance(v, bool):
            return v
        if isinstance(v, int | float):
            return v * 1e300 if v else 1e300
        if isinstance(v, list):
            return [scale(x) for x in v]
        if isinstance(v, dict):
            return {k: scale(x) for k, x in v.items()}
        return v
    out = dict(example)
    for key in ("gains", "beta", "alpha"):
        if key in out:
            out[key] = scale(out[key])
    return out


def _strict(text: str):
    def refuse(constant):
        raise ValueError(f"non-finite {constant}")

    return json.loads(text, parse_constant=refuse)


SIMULATED = [p for p in PLANTS if PLANTS.get(p).example and p not in ("command",)]


@pytest.mark.parametrize("plant", SIMULATED)
def test_no_file_holds_a_non_finite_number_at_overflowing_gains(tmp_path, plant):
    for n, law in enumerate(LAWS):
        spec = {"name": f"{law}-{plant}", "iterations": 3, **PLANTS.get(plant).example,
                "law": {"kind": law, **_overflowing(LAWS.get(law).example)},
                "stop": {"divergence": None}}
        try:
            res = api.run(spec, out=tmp_path / f"r{n}", plots=False)
        except IlcbenchError:
            continue
        assert res.status in ("completed", "diverged", "failed"), (law, res.message)
        for name in ("summary.json", "meta.json"):
            _strict((res.path / name).read_text())
        metrics = (res.path / "metrics.csv").read_text().lower()
        assert "inf" not in metrics and "nan" not in metrics, (law, plant)
        for value in res.summary.values():
            assert not (isinstance(value, float) and not math.isfinite(value)), (law, plant)


def test_a_journal_torn_anywhere_in_its_last_record_resumes(tmp_path):
    from ilcbench.campaign import executors

    out = tmp_path / "t"
    api.tune(config("linear_discrete"), ["law.gains.L=0.5:4"], fixed=["iterations=2"],
             trials=3, out=out, executor=executors.Inline())
    whole = (out / "study.log").read_bytes()
    last = whole.rstrip(b"\n").rfind(b"\n") + 1
    cuts = sorted({last + 1, last + 2, (last + len(whole)) // 2, len(whole) - 2,
                   len(whole) - 1})
    for cut in cuts:
        (out / "study.log").write_bytes(whole[:cut])
        study = api.tune(resume=out, executor=executors.Inline())
        assert len(study) == 3, cut
        assert b"\x00" not in (out / "study.log").read_bytes()
        json_lines = (out / "study.log").read_bytes().splitlines()
        assert all(json.loads(line) for line in json_lines)


@pytest.mark.parametrize("storage", ["all", "every", "first_last", "none", "gzip"])
def test_every_storage_level_reads_back_after_kill_9(tmp_path, storage):
    from test_faults import iterations_done, wait_for

    out = tmp_path / "r"
    extra = ["storage.compression=gzip"] if storage == "gzip" else \
        [f"storage.trajectories={storage}", "storage.every=2"]
    proc = subprocess.Popen([sys.executable, "-m", "ilcbench", "run",
                             str(config("wang_discrete")), "iterations=100000", *extra,
                             "--out", str(out), "--no-plots", "-q"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        wait_for(lambda: iterations_done(out) >= 3, what="three iterations")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
    res = api.load_result(out)
    assert res.status == "killed" and len(res.max_errors) >= 3
    assert res.trials is not None
    r = cli("report", out, "--out", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
