"""The notebooks are committed clean and have a parameters cell with a small mode.

Executing them is the Makefile's job: ``make test`` runs ``pytest --nbmake notebooks`` with
``HYDRANEXT_NOTEBOOK_MODE=small`` after the unit tests (a few minutes on two cores).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
EXPECTED = {
    "dynamics_validation.ipynb",
    "pid_vs_mpc_vs_learned.ipynb",
    "brake_threshold_tuning.ipynb",
    "trajectory_refinement.ipynb",
}
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
MODE_ENV = "HYDRANEXT_NOTEBOOK_MODE"
ABSOLUTE_PATH = re.compile(r"(?<![\w.])/(work|home|Users|tmp|root|mnt)/")


def _read(path: Path) -> nbformat.NotebookNode:
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    return notebook


def _parameters(path: Path) -> str:
    code = [c for c in _read(path).cells if c.cell_type == "code"]
    return code[0].source


def test_the_four_studies_are_there():
    assert EXPECTED <= {p.name for p in NOTEBOOKS}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_without_outputs_or_execution_counts(path):
    for k, cell in enumerate(_read(path).cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{path.name} cell {k} has outputs"
            assert cell.execution_count is None, f"{path.name} cell {k} has an execution count"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_no_machine_specific_paths(path):
    for k, cell in enumerate(_read(path).cells):
        match = ABSOLUTE_PATH.search(cell.source)
        assert match is None, f"{path.name} cell {k} names {match.group(0)!r}"


@pytest.fixture
def run_parameters(monkeypatch, tmp_path):
    """Execute a notebook's first cell as nbmake would (cwd notebooks/) in a given mode."""
    monkeypatch.chdir(NOTEBOOK_DIR)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # small mode's temporary outputs

    def run(path: Path, mode: str | None) -> dict:
        if mode is None:
            monkeypatch.delenv(MODE_ENV, raising=False)
        else:
            monkeypatch.setenv(MODE_ENV, mode)
        namespace: dict = {}
        exec(compile(_parameters(path), f"{path.name}:parameters", "exec"), namespace)
        return namespace

    return run


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_first_cell_sets_the_size_and_small_mode_comes_from_the_environment(path, run_parameters):
    assert MODE_ENV in _parameters(path)
    small = run_parameters(path, "small")
    full = run_parameters(path, None)
    assert (small["MODE"], small["SMALL"]) == ("small", True)
    assert (full["MODE"], full["SMALL"]) == ("full", False)
    with pytest.raises(ValueError, match="must be 'small' or 'full', got 'tiny'"):
        run_parameters(path, "tiny")


def test_small_tuning_run_never_writes_the_shipped_file(run_parameters, tmp_path):
    path = NOTEBOOK_DIR / "brake_threshold_tuning.ipynb"
    small = run_parameters(path, "small")["TUNING_OUT"].resolve()
    assert small.is_relative_to(tmp_path.resolve())  # a temporary directory
    full = run_parameters(path, None)["TUNING_OUT"].resolve()
    assert full.is_relative_to(ROOT) and full != (ROOT / "planner" / "tuning.json").resolve()


def test_make_test_executes_the_notebooks_in_small_mode():
    makefile = (ROOT / "Makefile").read_text()
    recipe = makefile.split("\ntest:", 1)[1].split("\n\n", 1)[0]
    assert re.search(rf"{MODE_ENV}=small .*pytest .*--nbmake .*notebooks", recipe), recipe
