"""Issue 6: reports from stored results, checked in a real headless browser."""

from __future__ import annotations

import shutil
import subprocess
import tempfile

import pytest
from conftest import cli, config

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-logging=stderr", "--v=0", "--virtual-time-budget=5000"]


def open_in_browser(path):
    with tempfile.TemporaryDirectory() as profile:
        proc = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "--dump-dom",
                               path.resolve().as_uri()], capture_output=True, text=True,
                              timeout=120)
    return proc.stdout, proc.stderr


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    base = tmp_path_factory.mktemp("rep")
    runs = []
    for name, extra in (("delchev_pdp_matched", []), ("delchev_pdp", ["--no-plots"])):
        out = base / name
        assert cli("run", config(name), "iterations=4", "--out", out, "-q", *extra).returncode == 0
        runs.append(out)
    sweep = base / "sweep"
    proc = cli("sweep", config("wang_discrete"), "law.gains.L=[[1,2]],[[2,2]]",
               "iterations=3,6", "--out", sweep, "--workers", "1")
    assert proc.returncode == 0, proc.stderr
    return base, runs, sweep


@pytest.mark.parametrize("which", ["run", "sweep", "two runs"])
def test_report_files(results, which):
    base, runs, sweep = results
    dirs = {"run": [runs[0]], "sweep": [sweep], "two runs": runs}[which]
    out = base / f"report-{which.replace(' ', '_')}"
    proc = cli("report", *dirs, "--out", out)
    assert proc.returncode == 0, proc.stderr
    html = (out / "report.html").read_text()
    md = (out / "report.md").read_text()
    assert "data:image/png;base64," in html and "<img" in html
    pngs = sorted(out.rglob("*.png"))
    assert pngs and all(p.stat().st_size > 5000 for p in pngs)
    for png in pngs:
        assert str(png.relative_to(out)) in md
    if which == "run":
        assert "convergence condition Delchev 2012 (5)/(11): value 0.9332 satisfied" in html
        assert "metrics per iteration" in html and "tracking error over the trial" in html
    if which == "sweep":
        assert "best monotone combinations by final error" in html
        assert "heatmap_e_final.png" in md
    if which == "two runs":
        assert "side by side" in html and "overlay.png" in md


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run "
                                             "installs it)")
@pytest.mark.parametrize("which", ["run", "sweep", "two runs"])
def test_report_opens_in_a_browser_with_every_image(results, which):
    base, runs, sweep = results
    dirs = {"run": [runs[0]], "sweep": [sweep], "two runs": runs}[which]
    out = base / f"browser-{which.replace(' ', '_')}"
    assert cli("report", *dirs, "--out", out).returncode == 0
    dom, log = open_in_browser(out / "report.html")
    n = (out / "report.html").read_text().count("<img")
    assert f'data-images-loaded="{n}/{n}"' in dom, dom[-500:]
    console = [line for line in log.splitlines() if "CONSOLE" in line]
    assert not [line for line in console if "error" in line.lower() or "Uncaught" in line]


def test_report_of_a_non_result_directory_exits_2(tmp_path):
    proc = cli("report", tmp_path)
    assert proc.returncode == 2 and "not a run directory" in proc.stderr
