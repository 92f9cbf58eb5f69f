"""A command plant's run keeps what a machine session keeps, per trial: the input sent, the
raw log with its SHA-256, the alignment and resampling (``machine.jsonl``); a log that
fails ingest is kept under its failed name, beside the error that names it."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pandas as pd
from typer.testing import CliRunner

import ilcbench
from ilcbench import api
from ilcbench.cli import app
from ilcbench.rundir import layout

# the linear example plant in plain Python, on its own clock; it keeps a copy of the input
# it read (received_<trial>.csv, beside the spec) and writes a log without 'y' at trial BAD
RIG = """
import shutil, sys
inp, out, trial, bad = sys.argv[1:5]
shutil.copyfile(inp, f"received_{trial}.csv")
import csv
rows = list(csv.DictReader(open(inp)))
x1 = x2 = 0.0
with open(out, "w") as f:
    f.write("time,u,z\\n" if trial == bad else "time,u,y\\n")
    for r in rows:
        u = float(r["u"])
        f.write(f"{float(r['t']) + 7.0!r},{u!r},{x1!r}\\n")
        x1, x2 = 0.6 * x1 + 0.1 * x2 + 0.2 * u, -0.1 * x1 + 0.6 * x2 + 0.1 * u
if trial == bad:
    sys.stderr.write("rig: wrote the wrong column\\n")
"""


def _spec(tmp_path: Path, bad: int = -1, iterations: int = 3) -> Path:
    (tmp_path / "rig.py").write_text(RIG)
    spec = tmp_path / "rig.yaml"
    spec.write_text(f"""
name: rig
plant:
  kind: command
  inputs: [u]
  outputs: [y]
  run: ["{{python}}", rig.py, "{{input}}", "{{output}}", "{{trial}}", "{bad}"]
  model: {{kind: linear, time: discrete, A: [[0.6, 0.1], [-0.1, 0.6]], B: [[0.2], [0.1]],
           C: [[1.0, 0.0]], outputs: [y], inputs: [u]}}
reference: {{kind: expression, position: ["sin(pi*t)**2"]}}
grid: {{T: 1.0, h: 0.05}}
law: {{kind: one_step, gains: {{L: 3.0}}}}
iterations: {iterations}
""")
    return spec


def _records(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in
            (run_dir / layout.MACHINE).read_text().splitlines()]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_run_keeps_each_trials_input_log_and_alignment(tmp_path):
    spec = _spec(tmp_path)
    r = CliRunner().invoke(app, ["run", str(spec), "--out", str(tmp_path / "r"),
                                 "--no-plots", "-q"])
    assert r.exit_code == 0, r.output
    run = tmp_path / "r"
    records = _records(run)
    assert [e["trial"] for e in records] == [0, 1, 2, 3]
    for e in records:
        k = e["trial"]
        assert e["status"] == "ok" and e["error"] == ""
        kept = run / e["input"]
        assert e["input"] == f"inputs/input_{k:03d}.csv"
        assert kept.read_bytes() == (tmp_path / f"received_{k}.csv").read_bytes()
        assert e["input_sha256"] == _sha(kept)
        log = run / e["log"]
        assert e["log"] == f"logs/trial_{k:03d}-{e['log_sha256'][:12]}.csv"
        assert _sha(log) == e["log_sha256"]
        a = e["alignment"]
        assert {"t0", "alignment", "resampling", "log_rate_hz", "log_samples"} <= set(a)
        assert abs(a["t0"] - 7.0) < 1e-6           # the rig's own clock starts at 7 s
        assert a["alignment"] and "linear interpolation" in a["resampling"]
        assert a["log_samples"] == 21 and abs(a["log_rate_hz"] - 20.0) < 1e-9
    # the learning used what was kept: trials.h5 holds the inputs the files hold
    res = ilcbench.load_result(run)
    assert res.status == "completed"
    trials = res.trials
    for e in records:
        sent = pd.read_csv(run / e["input"])["u"].to_numpy()
        assert (sent == trials["u"][trials.iterations.index(e["trial"]), :, 0]).all()
    # the report of such a run works
    r = CliRunner().invoke(app, ["report", str(run)])
    assert r.exit_code == 0, r.output


def test_a_log_that_fails_ingest_is_kept_beside_the_error_that_names_it(tmp_path):
    spec = _spec(tmp_path, bad=2)
    r = CliRunner().invoke(app, ["run", str(spec), "--out", str(tmp_path / "r"),
                                 "--no-plots", "-q"])
    assert r.exit_code == 1, r.output
    run = tmp_path / "r"
    failed = run / "logs" / "failed_trial_002.csv"
    assert failed.read_text().startswith("time,u,z\n")      # the log as the program wrote it
    meta = json.loads((run / layout.META).read_text())
    assert meta["status"] == "failed"
    assert "logs/failed_trial_002.csv: no column 'y'" in meta["message"]
    assert "rig: wrote the wrong column" in meta["message"]
    records = _records(run)
    assert [(e["trial"], e["status"]) for e in records] == [(0, "ok"), (1, "ok"),
                                                            (2, "failed")]
    bad = records[2]
    assert bad["log"] == "logs/failed_trial_002.csv" and bad["log_sha256"] == _sha(failed)
    assert "no column 'y'" in bad["error"] and "logs/failed_trial_002.csv" in bad["error"]
    assert bad["stderr"] == "rig: wrote the wrong column" and bad["alignment"] is None
    assert (run / bad["input"]).read_bytes() == (tmp_path / "received_2.csv").read_bytes()
    # every completed trial is kept, its files with it
    res = ilcbench.load_result(run)
    assert list(res.metrics["iteration"]) == [0, 1]
    for e in records[:2]:
        assert (run / e["log"]).is_file() and (run / e["input"]).is_file()


def test_a_failing_program_keeps_its_log_and_the_input_it_was_sent(tmp_path):
    spec = _spec(tmp_path, iterations=1)
    (tmp_path / "rig.py").write_text(
        "import shutil, sys\n"
        "open(sys.argv[2], 'w').write('time,u,y\\n0.0,0.0,0.0\\n')\n"
        "sys.stderr.write('rig: the drive faulted\\n')\n"
        "sys.exit(3)\n")
    res = api.run(spec, out=tmp_path / "r", plots=False)
    assert res.status == "failed"
    assert "exited with status 3 (its log is kept as logs/failed_trial_000.csv)" in \
        res.message and "rig: the drive faulted" in res.message
    (entry,) = _records(tmp_path / "r")
    assert entry["status"] == "failed" and entry["log"] == "logs/failed_trial_000.csv"
    assert (tmp_path / "r" / entry["input"]).is_file()
    assert "exited with status 3" in entry["error"]


def test_in_memory_nothing_is_written(tmp_path):
    spec = _spec(tmp_path, iterations=1)
    before = set(tmp_path.iterdir())
    res = ilcbench.simulate(spec)
    assert res.status == "completed"
    assert set(tmp_path.iterdir()) - before == {tmp_path / "received_0.csv",
                                                tmp_path / "received_1.csv"}
    assert not hasattr(res.experiment, "program_records")


def test_each_combination_of_a_sweep_keeps_its_own_records(tmp_path):
    spec = _spec(tmp_path, iterations=1)
    r = CliRunner().invoke(app, ["sweep", str(spec), "law.gains.L=1,3", "--out",
                                 str(tmp_path / "s"), "--no-plots", "--workers", "1"])
    assert r.exit_code == 0, r.output
    runs = sorted(p for p in (tmp_path / "s" / layout.RUNS).iterdir() if p.is_dir())
    assert len(runs) == 2
    inputs = []
    for run in runs:
        records = _records(run)
        assert [e["trial"] for e in records] == [0, 1]
        for e in records:
            assert _sha(run / e["log"]) == e["log_sha256"]
            assert _sha(run / e["input"]) == e["input_sha256"]
        inputs.append((run / records[1]["input"]).read_bytes())
    assert inputs[0] != inputs[1]          # L = 1 and L = 3 sent different inputs


def test_a_probing_laws_extra_experiments_keep_their_own_files(tmp_path):
    spec = _spec(tmp_path, iterations=1)
    res = api.run(spec, ["law={kind: model_free_gradient, beta: 1.0}"], out=tmp_path / "r",
                  plots=False)
    assert res.status == "completed", res.message
    records = _records(tmp_path / "r")
    assert [(e["trial"], e.get("probe")) for e in records] == [(0, None), (0, 1), (1, None)]
    assert [e["input"] for e in records] == ["inputs/input_000.csv",
                                             "inputs/input_000-probe1.csv",
                                             "inputs/input_001.csv"]
    assert records[1]["log"].startswith("logs/trial_000-probe1-")
    assert (tmp_path / "r" / records[1]["input"]).read_bytes() == \
        (tmp_path / "received_0-1.csv").read_bytes()
