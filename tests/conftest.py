"""Shared fixtures: where the real driver logs are, and small synthetic logs made here."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from filelock import FileLock

from mixedplatoon.data.logs import COLUMNS, DriverLog

ROOT = Path(__file__).resolve().parents[1]
G1_SHA256 = "630db2e3f957435eee62c32b7dab35e97feb4faa3eb5f36b26904814da8fae96"


def _g1_candidates():
    if os.environ.get("MIXEDPLATOON_G1_MAT"):
        yield Path(os.environ["MIXEDPLATOON_G1_MAT"])
    yield ROOT.parent / "shared" / "data" / "G1.mat"


@pytest.fixture(scope="session")
def g1_mat() -> Path:
    """Path to the authors' G1.mat: $MIXEDPLATOON_G1_MAT or ../shared/data/G1.mat.

    Skipped when absent, except under CI (env CI set), where absence is a failure.
    """
    for path in _g1_candidates():
        if path.is_file():
            return path
    message = "G1.mat not found (set MIXEDPLATOON_G1_MAT or place ../shared/data/G1.mat)"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


def synthetic_log(log_id: str, v_av2: np.ndarray, v_hv: np.ndarray, dt_s: float = 0.1) -> DriverLog:
    """A schema-complete log with the given AV 2 and HV velocities (other columns derived)."""
    n = len(v_av2)
    t = dt_s * np.arange(n)
    columns = {name: np.zeros(n) for name in COLUMNS}
    columns.update(t_s=t, v_av1=np.asarray(v_av2, float), v_av2=np.asarray(v_av2, float),
                   v_hv=np.asarray(v_hv, float))
    for vehicle, offset in (("av1", 60.0), ("av2", 40.0), ("hv", 0.0)):
        columns[f"a_{vehicle}"] = np.gradient(columns[f"v_{vehicle}"], t)
        columns[f"p_{vehicle}"] = offset + np.concatenate(
            [[0.0], np.cumsum(columns[f"v_{vehicle}"][:-1] * dt_s)])
    return DriverLog(log_id, columns)


# --- a copy of the project with every output placed: the DAG tests' starting point ---------

def snakemake_in(workdir: Path, *args: str) -> str:
    """``snakemake --cores 1 <args>`` in ``workdir``; its output, or an AssertionError with it."""
    result = subprocess.run(["snakemake", "--cores", "1", *args], cwd=workdir,
                            capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise AssertionError(
            f"snakemake {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout + result.stderr


def build_completed_copy(work: Path) -> Path:
    """Copy the project's files to ``work`` and place every output of the DAG as a
    placeholder that Snakemake records as up to date (``--touch``)."""
    listing = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()
    for name in listing:
        if (ROOT / name).is_file():
            (work / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, work / name)
    for line in snakemake_in(work, "--summary").splitlines()[1:]:
        path = work / line.split("\t")[0]
        if line.strip() and not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.touch()
    snakemake_in(work, "--touch")
    return work


@pytest.fixture(scope="session")
def completed_copy(tmp_path_factory, worker_id) -> Path:
    """The completed copy, built once per test run: under pytest-xdist the first worker builds
    it (under a file lock) and the others reuse it; tests copy it before they edit."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    if worker_id == "master":
        return build_completed_copy(tmp_path_factory.mktemp("project"))
    shared = tmp_path_factory.getbasetemp().parent
    work, done = shared / "completed_project", shared / "completed_project.done"
    with FileLock(str(shared / "completed_project.lock")):
        if not done.exists():
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir()
            build_completed_copy(work)
            done.touch()
    return work


@pytest.fixture
def project(completed_copy, tmp_path) -> Path:
    """A fresh copy of the completed project per test, so edits do not leak between tests."""
    work = tmp_path / "project"
    shutil.copytree(completed_copy, work, symlinks=True)
    return work
