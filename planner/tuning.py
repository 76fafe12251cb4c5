"""Tuned settings of the ``hydranext`` policy, read from a small JSON file.

The file holds the two knobs of the brake decision that ``notebooks/brake_threshold_tuning.ipynb``
sweeps::

    {"tau": 2, "brake_threshold": null, "note": "why these values"}

``tau`` is the number of brake votes (of the four refinement candidates) that makes the ensemble
brake; ``brake_threshold`` is the probability above which the control decoder pi_ctrl votes to
brake, ``null`` meaning the threshold calibrated into the checkpoint at training time. The
shipped file is ``planner/tuning.json`` (the paper's tau = 2 and the checkpoint's threshold);
``$HYDRANEXT_TUNING`` or an explicit path selects another. The named policy ``hydranext``
and its variants read it (:mod:`planner.registry`); settings given in a variant name, such as
``hydranext@tau=3,brake=0.45``, override it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from planner.hydranext import HydraNeXtConfig
from planner.refinement import RefinementConfig
from sim.files import atomic_write_text

TUNING_ENV = "HYDRANEXT_TUNING"
"""Environment variable naming a tuning file to use instead of the shipped one."""

DEFAULT_TUNING_FILE = Path(__file__).with_name("tuning.json")
"""The shipped tuning file (installed as package data)."""

_KEYS = ("tau", "brake_threshold", "note")


@dataclass(frozen=True)
class Tuning:
    """The tuned brake settings of the ``hydranext`` policy.

    Parameters
    ----------
    tau : int
        Brake votes needed for the ensemble to brake, in ``1 .. 4`` (the candidates).
    brake_threshold : float or None
        pi_ctrl's brake probability threshold in (0, 1); None keeps the checkpoint's.
    note : str
        Free text: how the values were chosen.

    Raises
    ------
    ValueError
        Naming the offending value.
    """

    tau: int = 2
    brake_threshold: float | None = None
    note: str = ""

    def __post_init__(self) -> None:
        # the planner's own checks of both values
        HydraNeXtConfig(
            refinement=RefinementConfig(tau=self.tau), brake_threshold=self.brake_threshold
        )
        if self.brake_threshold is not None:
            object.__setattr__(self, "brake_threshold", float(self.brake_threshold))
        if not isinstance(self.note, str):
            raise ValueError(f"note must be a string, got {self.note!r}")

    def to_dict(self) -> dict:
        """Return the JSON content of this tuning."""
        return {"tau": self.tau, "brake_threshold": self.brake_threshold, "note": self.note}


def tuning_path(path: str | os.PathLike | None = None) -> Path:
    """Return ``path``, else ``$HYDRANEXT_TUNING``, else :data:`DEFAULT_TUNING_FILE`."""
    if path is not None:
        return Path(path)
    env = os.environ.get(TUNING_ENV)
    return Path(env) if env else DEFAULT_TUNING_FILE


def load_tuning(path: str | os.PathLike | None = None) -> Tuning:
    """Read and validate a tuning file.

    Parameters
    ----------
    path : path, optional
        The file (see :func:`tuning_path` for the default).

    Returns
    -------
    Tuning

    Raises
    ------
    ValueError
        If the file is missing, is not a JSON object, has an unknown key or a bad value; the
        message names the file and the value.
    """
    file = tuning_path(path)
    try:
        data = json.loads(file.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read tuning file {file}: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise ValueError(f"tuning file {file} is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"tuning file {file} must hold a JSON object, got {data!r}")
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise ValueError(f"tuning file {file}: unknown keys {unknown}; valid keys: {list(_KEYS)}")
    try:
        return Tuning(**data)
    except ValueError as exc:
        raise ValueError(f"tuning file {file}: {exc}") from exc


def write_tuning(tuning: Tuning, path: str | os.PathLike) -> Path:
    """Write ``tuning`` to ``path`` (atomically: a reader never sees half a file).

    Parameters
    ----------
    tuning : Tuning
        The settings.
    path : path
        Destination; parent directories are created.

    Returns
    -------
    pathlib.Path
    """
    if not isinstance(tuning, Tuning):
        raise ValueError(f"tuning must be a Tuning, got {tuning!r}")
    return atomic_write_text(Path(path), json.dumps(tuning.to_dict(), indent=2) + "\n")
