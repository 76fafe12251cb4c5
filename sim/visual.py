"""Bird's-eye pictures and episode videos: lanes, vehicles, trajectories, proposals, refinement.

Every drawing function takes a matplotlib ``Axes`` and returns the artists it added, so that
notebooks compose pictures and tests count what was drawn. Arrays are in the world frame unless
a ``pose = [x, y, yaw]`` is given, in which case they are drawn in that vehicle's frame (x
forward, y to its right, :func:`dynamics.frames.world_to_ego`). :func:`setup_axes` turns the
y axis downwards, as highway-env renders the road, so that a picture in either frame is a
rotation of the road and never its mirror image.

A refinement step of :class:`planner.hydranext.HydraNeXtPolicy` is kept as a :class:`Snapshot`
(the observation, ``policy.last``, the step's ``PolicyOutput.info`` and the vehicles around) by
:class:`SnapshotRecorder` while :func:`sim.runner.run_episode` drives, and drawn by
:func:`draw_refinement`: the scene, the N diffusion proposals rolled out, the predicted
trajectory T, the matched proposals i and j, and the final control.

:func:`write_video` writes rgb frames (``env.render()``, or :func:`figure_to_rgb` of a figure)
to a GIF or MP4.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import FancyArrow, Polygon

from dynamics.frames import world_to_ego
from sim.files import atomic_write
from sim.runner import run_episode

COLORS: dict[str, str] = {
    "lane": "0.55",
    "centre": "0.82",
    "agent": "#4c72b0",
    "ego": "#dd8452",
    "proposal": "#8c8c8c",
    "trajectory": "#c44e52",
    "i": "#55a868",
    "j": "#8172b3",
    "ctrl": "#937860",
    "brake": "#c44e52",
}
"""Colours of the drawn elements."""

_STRIPED, _NO_LINE = 1, 0  # highway_env.road.lane.LineType values


# ---------------------------------------------------------------------- axes and frames
def setup_axes(ax: Axes | None = None, figsize: tuple[float, float] = (9.0, 4.0)) -> Axes:
    """Return ``ax`` (or the axes of a new figure) with equal scales and y pointing down.

    Parameters
    ----------
    ax : Axes, optional
        Axes to prepare; a new ``matplotlib.figure.Figure`` (no pyplot state) otherwise.
    figsize : (float, float)
        Size of a new figure [inch].

    Returns
    -------
    Axes
    """
    if ax is None:
        ax = Figure(figsize=figsize, layout="constrained").add_subplot()
    ax.set_aspect("equal", adjustable="datalim")
    if not ax.yaxis_inverted():
        ax.invert_yaxis()
    return ax


def _to_frame(points: np.ndarray, pose: np.ndarray | None) -> np.ndarray:
    points = np.asarray(points, dtype=float)
    return points if pose is None else world_to_ego(points, np.asarray(pose, dtype=float))


def _yaw_to_frame(yaw: np.ndarray, pose: np.ndarray | None) -> np.ndarray:
    yaw = np.asarray(yaw, dtype=float)
    return yaw if pose is None else yaw - float(pose[2])


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Return the corners of oriented boxes.

    Parameters
    ----------
    boxes : ndarray, shape (..., 5)
        ``[x, y, yaw, length, width]`` (centre, heading [rad], size [m]).

    Returns
    -------
    ndarray, shape (..., 4, 2)
        Front-left, front-right, rear-right, rear-left corners (left = -y side).
    """
    boxes = np.asarray(boxes, dtype=float)
    if boxes.shape[-1:] != (5,):
        raise ValueError(f"boxes must have shape (..., 5), got {boxes.shape}")
    x, y, yaw, length, width = np.moveaxis(boxes, -1, 0)
    local = np.array([[0.5, -0.5], [0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5]])
    dx = local[:, 0] * length[..., None]
    dy = local[:, 1] * width[..., None]
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    return np.stack([x[..., None] + c * dx - s * dy, y[..., None] + s * dx + c * dy], axis=-1)


# ---------------------------------------------------------------------- scene elements
def draw_boxes(
    ax: Axes, boxes: np.ndarray, pose: np.ndarray | None = None, **style: Any
) -> list[Polygon]:
    """Draw oriented boxes ``(M, 5)`` ``[x, y, yaw, length, width]``; return one patch each."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 5)
    if pose is not None and len(boxes):
        boxes = boxes.copy()
        boxes[:, :2] = _to_frame(boxes[:, :2], pose)
        boxes[:, 2] = _yaw_to_frame(boxes[:, 2], pose)
    kwargs = {"facecolor": COLORS["agent"], "edgecolor": "black", "lw": 0.6, "zorder": 3}
    kwargs.update(style)
    patches = []
    for corners in box_corners(boxes):
        patches.append(ax.add_patch(Polygon(corners, closed=True, **kwargs)))
    return patches


def road_boxes(road: Any, exclude: Any = None) -> np.ndarray:
    """Return ``[x, y, yaw, length, width]`` (world) of a road's vehicles and objects.

    Parameters
    ----------
    road : highway_env.road.road.Road
        The road (``env.unwrapped.road``).
    exclude : object, optional
        A vehicle to leave out (the ego).

    Returns
    -------
    ndarray, shape (M, 5)
    """
    items = [v for v in [*road.vehicles, *road.objects] if v is not exclude]
    return np.array(
        [[*v.position, v.heading, v.LENGTH, v.WIDTH] for v in items], dtype=float
    ).reshape(-1, 5)


def lane_polylines(network: Any, spacing: float = 2.0) -> list[dict[str, Any]]:
    """Sample every lane of a road network: centreline and both borders, world frame.

    Parameters
    ----------
    network : highway_env.road.road.RoadNetwork
        The network (``road.network``).
    spacing : float
        Sample spacing along each lane [m].

    Returns
    -------
    list of dict
        Per lane: ``centre``, ``left``, ``right`` (each ``(P, 2)``) and ``line_types``
        (highway-env's ``LineType`` of the left and right borders).
    """
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be finite and positive, got {spacing!r}")
    return [
        _sample_lane(lane, spacing)
        for tos in network.graph.values()
        for lanes in tos.values()
        for lane in lanes
    ]


def _sample_lane(lane: Any, spacing: float) -> dict[str, Any]:
    s = np.linspace(0.0, lane.length, max(2, int(math.ceil(lane.length / spacing)) + 1))
    half = 0.5 * np.array([lane.width_at(si) for si in s])
    return {
        "centre": np.array([lane.position(si, 0.0) for si in s]),
        "left": np.array([lane.position(si, -h) for si, h in zip(s, half, strict=True)]),
        "right": np.array([lane.position(si, h) for si, h in zip(s, half, strict=True)]),
        "line_types": tuple(getattr(lane, "line_types", (2, 2))),
    }


def draw_road_lanes(
    ax: Axes, network: Any, pose: np.ndarray | None = None, spacing: float = 2.0
) -> list[Line2D]:
    """Draw the lanes of a highway-env road network (borders as highway-env marks them).

    Continuous borders are solid, striped ones dashed, unmarked ones left out; centrelines are
    dotted. Returns the border lines and the centrelines.
    """
    lines = []
    for lane in lane_polylines(network, spacing):
        centre = _to_frame(lane["centre"], pose)
        lines += ax.plot(centre[:, 0], centre[:, 1], ":", color=COLORS["centre"], lw=0.8, zorder=1)
        for side, kind in zip(("left", "right"), lane["line_types"], strict=True):
            if kind == _NO_LINE:
                continue
            border = _to_frame(lane[side], pose)
            style = "--" if kind == _STRIPED else "-"
            lines += ax.plot(border[:, 0], border[:, 1], style, color=COLORS["lane"], lw=1.0)
    return lines


def draw_observation_lanes(ax: Axes, observation: Any) -> list[Line2D]:
    """Draw the lane polylines of an :class:`~sim.observation.Observation` (ego frame).

    One line per lane with at least one valid point (``lane_mask``); masked points are skipped.
    """
    lines = []
    masks = np.asarray(observation.lane_mask)
    for points, mask in zip(np.asarray(observation.lanes), masks, strict=True):
        if mask.any():
            xy = points[mask, :2]
            lines += ax.plot(xy[:, 0], xy[:, 1], "-", color=COLORS["lane"], lw=1.0, zorder=1)
    return lines


def observation_boxes(observation: Any) -> np.ndarray:
    """Return ``[x, y, yaw, length, width]`` (ego frame) of an observation's valid agents."""
    agents = np.asarray(observation.agents, dtype=float)[np.asarray(observation.agent_mask)]
    yaw = np.arctan2(agents[:, 3], agents[:, 2])
    return np.column_stack([agents[:, 0], agents[:, 1], yaw, agents[:, 6], agents[:, 7]])


def draw_ego(ax: Axes, state: np.ndarray | None = None, pose: np.ndarray | None = None) -> Polygon:
    """Draw the ego (highway-env's 5 m x 2 m vehicle) at world ``state`` (the origin if None)."""
    box = np.array([0.0, 0.0, 0.0, 5.0, 2.0])
    if state is not None:
        box[:3] = np.asarray(state, dtype=float)[:3]
    return draw_boxes(ax, box, pose, facecolor=COLORS["ego"], zorder=6)[0]


def draw_trajectory(
    ax: Axes,
    xy: np.ndarray,
    pose: np.ndarray | None = None,
    start: np.ndarray | None = None,
    **style: Any,
) -> Line2D:
    """Draw a trajectory ``(K, 2)`` (optionally from a ``start`` point); return its line."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if start is not None:
        xy = np.vstack([np.asarray(start, dtype=float)[:2], xy])
    xy = _to_frame(xy, pose)
    kwargs = {"color": COLORS["trajectory"], "lw": 2.0, "zorder": 5}
    kwargs.update(style)
    return ax.plot(xy[:, 0], xy[:, 1], **kwargs)[0]


def draw_proposals(
    ax: Axes, rollouts: np.ndarray, pose: np.ndarray | None = None, **style: Any
) -> list[Line2D]:
    """Draw rolled-out proposals ``(N, L+1, >=2)``: one line of positions each."""
    rollouts = np.asarray(rollouts, dtype=float)
    if rollouts.ndim != 3 or rollouts.shape[-1] < 2:
        raise ValueError(f"rollouts must have shape (N, L+1, >=2), got {rollouts.shape}")
    kwargs = {"color": COLORS["proposal"], "lw": 1.0, "alpha": 0.8, "zorder": 4}
    kwargs.update(style)
    return [draw_trajectory(ax, r[:, :2], pose, **kwargs) for r in rollouts]


def control_text(control: Any, votes: dict[str, int] | None = None, tau: int | None = None) -> str:
    """Describe a control tuple (and the brake vote) in one or two lines."""
    brake, throttle, steer = (float(v) for v in np.asarray(control.as_array()))
    text = f"control: brake {int(brake)}, throttle {throttle:.2f}, steer {steer:+.2f}"
    if votes is not None:
        voters = [name for name, v in votes.items() if v] or ["none"]
        text += f"\nbrake votes {sum(votes.values())} (tau {tau}): {', '.join(voters)}"
    return text


def draw_control(ax: Axes, control: Any, length: float = 12.0) -> FancyArrow:
    """Draw the control as an arrow from the ego's front (ego frame).

    The arrow turns by ``steer x 45 deg`` (a picture of the command, not the wheel angle) and
    its length is ``length x max(throttle, 0.15)``; a braking control is a short red bar.
    """
    brake, throttle, steer = (float(v) for v in np.asarray(control.as_array()))
    angle = steer * math.pi / 4
    size = 2.0 if brake > 0.5 else length * max(throttle, 0.15)
    color = COLORS["brake"] if brake > 0.5 else COLORS["ego"]
    arrow = FancyArrow(
        2.5, 0.0, size * math.cos(angle), size * math.sin(angle), width=0.5, color=color, zorder=7
    )
    return ax.add_patch(arrow)


# ---------------------------------------------------------------------- refinement steps
@dataclass
class Snapshot:
    """One planning step of a policy, kept for a picture.

    Attributes
    ----------
    step : int
        Policy step in the episode.
    time : float
        Simulation time [s].
    observation : sim.observation.Observation
        What the policy saw (its arrays in the ego frame; ``ego_state`` world frame).
    info : dict
        ``PolicyOutput.info`` (for Hydra-NeXt: ``i``, ``j``, ``brake_votes``, ``tau``, ...).
    control : Control
        The control the policy returned.
    record : planner.hydranext.StepRecord or None
        ``policy.last`` when the policy keeps one (T, pi_ctrl's tuples, the proposals and the
        :class:`~planner.refinement.RefinementResult`).
    boxes : ndarray, shape (M, 5)
        World ``[x, y, yaw, length, width]`` of the other vehicles and objects (empty without
        the environment).
    network : object or None
        The road network, for drawing all lanes.
    """

    step: int
    time: float
    observation: Any
    info: dict
    control: Any
    record: Any = None
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    network: Any = None

    @property
    def pose(self) -> np.ndarray:
        """Return the ego's world pose ``[x, y, yaw]``."""
        return np.asarray(self.observation.ego_state, dtype=float)[:3]


class SnapshotRecorder:
    """Wrap a policy and keep a :class:`Snapshot` of the steps ``keep`` selects.

    Parameters
    ----------
    policy : sim.policy.Policy
        The driver; its ``name``, ``reset``, ``act`` and ``summary`` are passed through.
    keep : callable, optional
        ``keep(step, output) -> bool``; every step by default.

    Attributes
    ----------
    snapshots : list of Snapshot
        The kept steps of the current episode (cleared by ``reset``).
    """

    def __init__(self, policy: Any, keep: Callable[[int, Any], bool] | None = None) -> None:
        self.policy = policy
        self.name = getattr(policy, "name", type(policy).__name__)
        self.keep = keep
        self.snapshots: list[Snapshot] = []
        self._step = 0

    def reset(self, context: Any) -> None:
        """Reset the wrapped policy and forget the snapshots."""
        self.snapshots, self._step = [], 0
        self.policy.reset(context)

    def summary(self) -> dict:
        """Return the wrapped policy's end-of-episode summary (none if it has no ``summary``)."""
        summary = getattr(self.policy, "summary", None)
        return summary() if callable(summary) else {}

    def act(self, observation: Any, context: Any) -> Any:
        """Ask the wrapped policy, and keep the step if selected."""
        out = self.policy.act(observation, context)
        if self.keep is None or self.keep(self._step, out):
            env = getattr(context, "env", None)
            road = getattr(env, "road", None)
            self.snapshots.append(
                Snapshot(
                    step=self._step,
                    time=float(observation.time),
                    observation=observation,
                    info=dict(out.info),
                    control=out.control,
                    record=getattr(self.policy, "last", None),
                    boxes=road_boxes(road, env.vehicle) if road is not None else np.zeros((0, 5)),
                    network=road.network if road is not None else None,
                )
            )
        self._step += 1
        return out


def record_episode(
    policy: Any, scenario_id: str, seed: int, keep: Callable[[int, Any], bool] | None = None
) -> tuple[Any, list[Snapshot]]:
    """Drive one episode with :func:`sim.runner.run_episode` and keep its snapshots.

    Returns
    -------
    result : sim.runner.EpisodeResult
    snapshots : list of Snapshot
    """
    recorder = SnapshotRecorder(policy, keep)
    result = run_episode(recorder, scenario_id, seed)
    return result, recorder.snapshots


def proposal_spread(snapshot: Snapshot) -> float:
    """Return how far the rolled-out proposals' end points lie apart [m].

    The RMS distance of the end points to their mean (0 without proposals): large where the N
    diffusion samples disagree.
    """
    result = getattr(snapshot.record, "refinement", None)
    if result is None or result.proposal_rollouts is None:
        return 0.0
    ends = result.proposal_rollouts[:, -1, :2]
    return float(np.sqrt(((ends - ends.mean(axis=0)) ** 2).sum(axis=1).mean()))


@dataclass
class RefinementPlot:
    """The artists :func:`draw_refinement` added (for tests and further styling)."""

    ax: Axes
    lanes: list[Line2D]
    agents: list[Polygon]
    ego: Polygon
    proposals: list[Line2D]
    matched_i: Line2D | None
    matched_j: Line2D | None
    trajectory: Line2D | None
    ctrl_rollout: Line2D | None
    control: FancyArrow | None
    text: Any
    inset: Axes | None = None


def draw_refinement(
    snapshot: Snapshot,
    ax: Axes | None = None,
    view: tuple[float, float, float, float] = (-20.0, 70.0, -18.0, 18.0),
    title: str | None = None,
    legend: bool = True,
    inset: bool = True,
) -> RefinementPlot:
    """Draw one Hydra-NeXt refinement step in the ego frame (the paper's Figure 4).

    The scene (lanes of the road network, or the observation's polylines without one; the
    other vehicles as boxes), the ego at the origin, the N rolled-out diffusion proposals
    (grey), the predicted trajectory T (red, from the origin), pi_ctrl's rollout (dashed),
    the proposal ``i`` nearest T and ``j`` nearest pi_ctrl's rollout (thick), and the final
    control as an arrow with its tuple and brake votes as text.

    Parameters
    ----------
    snapshot : Snapshot
        The step; ``snapshot.record`` is the policy's :class:`~planner.hydranext.StepRecord`.
    ax : Axes, optional
        Where to draw (a new figure otherwise; :func:`setup_axes`).
    view : (float, float, float, float)
        ``(x_min, x_max, y_min, y_max)`` of the ego-frame window [m].
    title : str, optional
    legend : bool
        Add a legend.
    inset : bool
        Add a zoom on the proposals' end points (1 s), with T and pi_ctrl's rollout at the same
        time: the proposals of one step often lie within a metre of each other.

    Returns
    -------
    RefinementPlot
    """
    ax = setup_axes(ax)
    ax.set_adjustable("box")  # the view is fixed: keep it, size the box
    pose = snapshot.pose
    if snapshot.network is not None:
        lanes = draw_road_lanes(ax, snapshot.network, pose)
    else:
        lanes = draw_observation_lanes(ax, snapshot.observation)
    if snapshot.network is not None:
        agents = draw_boxes(ax, snapshot.boxes, pose)
    else:
        agents = draw_boxes(ax, observation_boxes(snapshot.observation))
    ego = draw_ego(ax)
    record = snapshot.record
    result = getattr(record, "refinement", None)
    proposals: list[Line2D] = []
    matched_i = matched_j = trajectory = ctrl_line = None
    if result is not None and result.proposal_rollouts is not None:
        rollouts = result.proposal_rollouts
        proposals = draw_proposals(ax, rollouts, label=f"{len(rollouts)} proposals (rolled out)")
        for k in range(1, len(proposals)):
            proposals[k].set_label("_nolegend_")
        if result.i is not None:
            matched_i = draw_trajectory(
                ax,
                rollouts[result.i, :, :2],
                color=COLORS["i"],
                lw=3.0,
                zorder=5.5,
                label=f"i = {result.i}: nearest T",
            )
        if result.j is not None:
            matched_j = draw_trajectory(
                ax,
                rollouts[result.j, :, :2],
                color=COLORS["j"],
                lw=3.0,
                ls="--",
                zorder=5.6,
                label=f"j = {result.j}: nearest pi_ctrl",
            )
    if result is not None and result.ctrl_rollout is not None:
        ctrl_line = draw_trajectory(
            ax,
            result.ctrl_rollout[:, :2],
            color=COLORS["ctrl"],
            lw=1.5,
            ls=":",
            label="pi_ctrl rollout",
        )
    if record is not None and getattr(record, "trajectory", None) is not None:
        trajectory = draw_trajectory(
            ax, record.trajectory, start=np.zeros(2), marker="o", ms=4, label="T (pi_traj)"
        )
    arrow = draw_control(ax, snapshot.control) if snapshot.control is not None else None
    if snapshot.control is not None:
        votes = result.brake_votes if result is not None else None
        tau = result.config.tau if result is not None else None
        words = control_text(snapshot.control, votes, tau)
    else:
        words = "no control"
    if "fallback" in snapshot.info:
        words += f"\nfallback: {snapshot.info['fallback']}"
    text = ax.text(
        0.01,
        0.02,
        words,
        transform=ax.transAxes,
        fontsize=8,
        va="bottom",
        zorder=8,
        bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.85},
    )
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[3], view[2])  # y down
    ax.set_xlabel("x forward [m] (ego frame)")
    ax.set_ylabel("y right [m]")
    ax.set_title(title if title is not None else f"t = {snapshot.time:.1f} s")
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    zoom = _draw_inset(ax, snapshot) if inset and proposals else None
    return RefinementPlot(
        ax,
        lanes,
        agents,
        ego,
        proposals,
        matched_i,
        matched_j,
        trajectory,
        ctrl_line,
        arrow,
        text,
        zoom,
    )


def _draw_inset(ax: Axes, snapshot: Snapshot) -> Axes:
    """Zoom on the proposals' end points; mark T and pi_ctrl's rollout at the same time."""
    result, record = snapshot.record.refinement, snapshot.record
    rollouts = result.proposal_rollouts
    ends = rollouts[:, -1, :2]
    end_time = (rollouts.shape[1] - 1) * 0.1
    zoom = ax.inset_axes((0.62, 0.04, 0.36, 0.42))
    for n, rollout in enumerate(rollouts):
        color = (
            COLORS["i"] if n == result.i else COLORS["j"] if n == result.j else COLORS["proposal"]
        )
        zoom.plot(
            rollout[:, 0],
            rollout[:, 1],
            color=color,
            lw=2.0 if color != COLORS["proposal"] else 1.0,
        )
    zoom.scatter(ends[:, 0], ends[:, 1], s=12, color="black", zorder=3)
    marks = []
    if record.trajectory is not None:
        knots = np.arange(len(record.trajectory) + 1) * 0.5
        path = np.vstack([np.zeros(2), record.trajectory])
        at = [np.interp(end_time, knots, path[:, k]) for k in (0, 1)]
        marks.append(at)
        zoom.plot(path[:, 0], path[:, 1], color=COLORS["trajectory"], lw=2.0)
        zoom.scatter(*at, marker="X", s=60, color=COLORS["trajectory"], zorder=4)
    if result.ctrl_rollout is not None and len(result.ctrl_rollout) > rollouts.shape[1] - 1:
        at = result.ctrl_rollout[rollouts.shape[1] - 1, :2]
        marks.append(at)
        zoom.plot(*result.ctrl_rollout[:, :2].T, color=COLORS["ctrl"], ls=":", lw=1.5)
        zoom.scatter(*at, marker="P", s=60, color=COLORS["ctrl"], zorder=4)
    points = np.vstack([ends, *marks]) if marks else ends
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    half = 0.5 * float(np.max(points.max(axis=0) - points.min(axis=0))) + 0.3
    zoom.set_xlim(centre[0] - 2 * half, centre[0] + 2 * half)
    zoom.set_ylim(centre[1] + half, centre[1] - half)  # y down
    zoom.set_aspect("equal", adjustable="box")
    zoom.tick_params(labelsize=6)
    zoom.set_title(f"at {end_time:.1f} s: X = T, + = pi_ctrl", fontsize=7)
    ax.indicate_inset_zoom(zoom, edgecolor="0.3")
    return zoom


# ---------------------------------------------------------------------- videos
def figure_to_rgb(figure: Figure) -> np.ndarray:
    """Render a figure to an ``(H, W, 3)`` uint8 array (a video frame)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = figure.canvas if isinstance(figure.canvas, FigureCanvasAgg) else None
    if canvas is None:
        canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """Write rgb frames to a GIF (or an MP4 if ``path`` ends in ``.mp4`` and ffmpeg is there).

    The file is written under a temporary name and renamed, so a reader never sees half of it.

    Parameters
    ----------
    frames : sequence of ndarray, each (H, W, 3)
        The frames (``env.render()`` with ``render_mode="rgb_array"``), all the same shape.
    path : path
        Destination; its suffix picks the format.
    fps : int
        Frames per second.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        On no frames, frames that are not ``(H, W, 3)`` or differ in shape, or ``fps < 1``.
    """
    import imageio.v3 as iio

    if len(frames) == 0:
        raise ValueError(f"no frames to write to {path}")
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise ValueError(f"fps must be a positive integer, got {fps!r}")
    arrays = [np.asarray(f) for f in frames]
    shapes = {a.shape for a in arrays}
    if len(shapes) != 1 or len(arrays[0].shape) != 3 or arrays[0].shape[-1] != 3:
        raise ValueError(f"frames must all have one shape (H, W, 3), got shapes {sorted(shapes)}")
    stack = np.stack([a.astype(np.uint8) for a in arrays])
    path = Path(path)
    if path.suffix == ".gif":
        return atomic_write(path, lambda tmp: iio.imwrite(tmp, stack, duration=1000 / fps, loop=0))
    return atomic_write(path, lambda tmp: iio.imwrite(tmp, stack, fps=fps))
