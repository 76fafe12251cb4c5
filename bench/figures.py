"""The README's pictures: a refinement step in a merge and at a left turn, and the architecture.

Run ``hydranext figures --out docs/figures`` (or ``python -m bench.figures --out docs/figures``).
The refinement picture is drawn as ``notebooks/trajectory_refinement.ipynb`` draws it: the
shipped checkpoint drives one evaluation episode per scenario (:func:`sim.visual.record_episode`)
and the step whose diffusion proposals disagree most (:func:`sim.visual.proposal_spread`) is
drawn with :func:`sim.visual.draw_refinement`. Same checkpoint and seed, same picture.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from matplotlib.figure import Figure  # no pyplot: no global backend switch
from matplotlib.patches import FancyBboxPatch

from planner.registry import make_policy
from sim.files import atomic_write
from sim.visual import draw_refinement, proposal_spread, record_episode

REFINEMENT_SCENARIOS = {
    "merge": "hydranext/merge-onramp-v0",
    "give way": "hydranext/giveway-left-turn-v0",
}
DEFAULT_SEED = 100_000
PNG = {"dpi": 80, "metadata": {"Software": None}}  # small files, no version stamp


def refinement_figure(seed: int = DEFAULT_SEED) -> Figure:
    """Draw one refinement step per scenario of :data:`REFINEMENT_SCENARIOS`, stacked."""
    torch.set_num_threads(1)
    figure = Figure(figsize=(10.0, 4.2 * len(REFINEMENT_SCENARIOS)), layout="constrained")
    for k, (label, scenario) in enumerate(REFINEMENT_SCENARIOS.items()):
        result, snapshots = record_episode(make_policy("hydranext"), scenario, seed)
        chosen = max(snapshots, key=proposal_spread)
        title = (
            f"{label}: {scenario} (seed {seed}), t = {chosen.time:.1f} s; "
            f"episode {result.metrics.termination}"
        )
        draw_refinement(
            chosen, figure.add_subplot(len(REFINEMENT_SCENARIOS), 1, k + 1), title=title
        )
    return figure


# (x, y) centres on a 0..10 x 0..5.4 canvas; text; colour
_BOXES: dict[str, tuple[float, float, str, str]] = {
    "sim": (1.2, 4.4, "highway-env scenario\nsim/scenarios", "#dbe9f6"),
    "metrics": (3.6, 4.4, "driving score, comfort\nsim/metrics", "#eeeeee"),
    "obs": (1.2, 2.6, "scene tokens (ego frame)\nsim/observation", "#dbe9f6"),
    "enc": (3.6, 2.6, "scene encoder\nlearned/encoder", "#fde2c8"),
    "traj": (6.1, 4.4, "pi_traj: T, 6 waypoints, 2 Hz\n+ PID(T) (controllers/pid)", "#fde2c8"),
    "ctrl": (6.1, 2.6, "pi_ctrl: C1..C4, 2 Hz\nbrake prob. > threshold", "#fde2c8"),
    "dp": (6.1, 0.8, "pi_dp: N proposals, 10 Hz\nDDIM-10", "#fde2c8"),
    "tuning": (8.7, 4.4, "planner/tuning.json\ntau, brake threshold", "#eeeeee"),
    "ref": (
        8.7,
        2.6,
        "refinement (planner/)\nbicycle rollout, match i, j,\nbrake votes >= tau",
        "#d9f0d3",
    ),
    "act": (8.7, 0.8, "control tuple -> actuation\nmap (dynamics/) -> env.step", "#d9f0d3"),
}
_ARROWS = [
    ("sim", "obs"),
    ("sim", "metrics"),
    ("obs", "enc"),
    ("enc", "traj"),
    ("enc", "ctrl"),
    ("enc", "dp"),
    ("traj", "ref"),
    ("ctrl", "ref"),
    ("dp", "ref"),
    ("tuning", "ref"),
    ("ref", "act"),
]
_HALF = (1.1, 0.55)  # box half width and height


def _edge(centre: tuple[float, float], towards: tuple[float, float]) -> tuple[float, float]:
    """Return where the segment from ``centre`` to ``towards`` leaves the box at ``centre``."""
    dx, dy = towards[0] - centre[0], towards[1] - centre[1]
    t = min(_HALF[0] / abs(dx) if dx else float("inf"), _HALF[1] / abs(dy) if dy else float("inf"))
    return centre[0] + t * dx, centre[1] + t * dy


def architecture_figure() -> Figure:
    """Draw the data flow of one planning step as boxes and arrows."""
    figure = Figure(figsize=(11.0, 5.4), layout="constrained")
    ax = figure.add_subplot()
    ax.set(xlim=(-0.1, 10.0), ylim=(-0.2, 5.2))
    ax.axis("off")
    for x, y, text, color in _BOXES.values():
        ax.add_patch(
            FancyBboxPatch(
                (x - _HALF[0], y - _HALF[1]),
                2 * _HALF[0],
                2 * _HALF[1],
                boxstyle="round,pad=0.0,rounding_size=0.12",
                facecolor=color,
                edgecolor="0.3",
            )
        )
        ax.text(x, y, text, ha="center", va="center", fontsize=8.5)
    arrow = {"arrowstyle": "-|>", "color": "0.25", "shrinkA": 2, "shrinkB": 2}
    for start, end in _ARROWS:
        a, b = _BOXES[start][:2], _BOXES[end][:2]
        ax.annotate("", xy=_edge(b, a), xytext=_edge(a, b), arrowprops=arrow)
    # the closed loop: env.step -> the next state of the scenario
    act, sim = _BOXES["act"], _BOXES["sim"]
    bottom = act[1] - _HALF[1]
    ax.plot([act[0], act[0], 0.0, 0.0], [bottom, -0.1, -0.1, sim[1]], color="0.55", ls="--")
    ax.annotate("", xy=(sim[0] - _HALF[0], sim[1]), xytext=(0.0, sim[1]), arrowprops=arrow)
    ax.text(4.9, -0.05, "next state, 10 Hz", ha="center", va="bottom", fontsize=8, color="0.4")
    ax.set_title("Hydra-NeXt in highway-env: one planning step", fontsize=11)
    return figure


def main(out: str | Path = "docs/figures", seed: int = DEFAULT_SEED) -> list[Path]:
    """Write ``refinement.png`` and ``architecture.png`` into ``out``; return their paths."""
    out = Path(out)
    paths = []
    for name, figure in (
        ("architecture.png", architecture_figure()),
        ("refinement.png", refinement_figure(seed)),
    ):
        path = atomic_write(out / name, lambda tmp, f=figure: f.savefig(tmp, **PNG))
        print(f"{path} ({path.stat().st_size // 1024} KiB)")
        paths.append(path)
    return paths


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/figures")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = parser.parse_args()
    main(args.out, args.seed)
