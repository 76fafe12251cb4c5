"""Bird's-eye drawing, refinement pictures and episode videos (matplotlib's Agg backend)."""

from __future__ import annotations

import functools

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import sim.runner  # noqa: E402
import sim.scenarios  # noqa: E402
from dynamics import Control  # noqa: E402
from planner.hydranext import StepRecord  # noqa: E402
from planner.refinement import refine  # noqa: E402
from planner.registry import make_policy  # noqa: E402
from sim.observation import ObservationBuilder  # noqa: E402
from sim.runner import run_episode  # noqa: E402
from sim.scenarios import make_env  # noqa: E402
from sim.visual import (  # noqa: E402
    Snapshot,
    SnapshotRecorder,
    box_corners,
    draw_boxes,
    draw_observation_lanes,
    draw_refinement,
    draw_road_lanes,
    figure_to_rgb,
    observation_boxes,
    proposal_spread,
    road_boxes,
    setup_axes,
    write_video,
)

SCENARIO = "hydranext/brake-lead-v0"
SEED = 100_000


@pytest.fixture(scope="module")
def scene():
    """The road, the ego and its observation right after a reset."""
    env = make_env(SCENARIO)
    env.reset(seed=SEED)
    core = env.unwrapped
    observation = ObservationBuilder().build(core.road, core.ego, core.route)
    yield core, observation
    env.close()


def _polygon_centroid(xy: np.ndarray) -> np.ndarray:
    return xy[:4].mean(axis=0)


def test_box_corners_match_an_independent_rotation():
    box = np.array([1.0, 2.0, np.pi / 2, 4.0, 2.0])
    corners = box_corners(box)
    # heading +y: the front is at y = 2 + 2, the left side (-y of the box frame) at x = 1 + 1
    np.testing.assert_allclose(corners, [[2, 4], [0, 4], [0, 0], [2, 0]], atol=1e-12)
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.normal(size=(6, 3)), rng.uniform(1, 5, size=(6, 2))])
    many = box_corners(boxes)
    x, y = many[..., 0], many[..., 1]
    area = 0.5 * np.abs(np.sum(x * np.roll(y, -1, 1) - np.roll(x, -1, 1) * y, axis=1))
    np.testing.assert_allclose(area, boxes[:, 3] * boxes[:, 4])
    np.testing.assert_allclose(many.mean(axis=1), boxes[:, :2])
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 5\), got \(3,\)"):
        box_corners(np.zeros(3))


def test_one_patch_per_vehicle_at_its_position(scene):
    core, _ = scene
    ax = setup_axes()
    boxes = road_boxes(core.road, exclude=core.ego)
    patches = draw_boxes(ax, boxes)
    others = [v for v in [*core.road.vehicles, *core.road.objects] if v is not core.ego]
    assert len(patches) == len(others) == len(ax.patches) > 0
    for patch, vehicle in zip(patches, others, strict=True):
        np.testing.assert_allclose(_polygon_centroid(patch.get_xy()), vehicle.position)
    assert ax.yaxis_inverted()  # y points down, as highway-env renders


def test_ego_frame_drawing_is_a_rotation(scene):
    core, _ = scene
    ego = core.ego
    pose = np.array([*ego.position, ego.heading])
    ax = setup_axes()
    (patch,) = draw_boxes(ax, road_boxes(core.road)[:1], pose)
    first = [*core.road.vehicles, *core.road.objects][0]
    d = first.position - pose[:2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    expected = [c * d[0] + s * d[1], -s * d[0] + c * d[1]]
    np.testing.assert_allclose(_polygon_centroid(patch.get_xy()), expected, atol=1e-9)


def test_road_lanes_draw_every_marked_border(scene):
    core, _ = scene
    network = core.road.network
    lanes = [lane for tos in network.graph.values() for ls in tos.values() for lane in ls]
    marked = sum(1 for lane in lanes for kind in lane.line_types if kind != 0)
    lines = draw_road_lanes(setup_axes(), network)
    assert len(lines) == len(lanes) + marked  # a centreline per lane plus the marked borders
    centre = lines[0].get_xydata()
    np.testing.assert_allclose(centre[0], lanes[0].position(0.0, 0.0))
    np.testing.assert_allclose(centre[-1], lanes[0].position(lanes[0].length, 0.0))


def test_observation_tokens_are_drawn(scene):
    _, observation = scene
    ax = setup_axes()
    lines = draw_observation_lanes(ax, observation)
    assert len(lines) == int(observation.lane_mask.any(axis=1).sum())
    first = int(np.flatnonzero(observation.lane_mask.any(axis=1))[0])
    mask = observation.lane_mask[first]
    np.testing.assert_allclose(lines[0].get_xydata(), observation.lanes[first, mask, :2])
    patches = draw_boxes(ax, observation_boxes(observation))
    assert len(patches) == int(observation.agent_mask.sum())


def _synthetic_record(speed: float = 20.0):
    rng = np.random.default_rng(3)
    n = 6
    proposals = np.zeros((n, 10, 3))
    proposals[..., 1] = rng.uniform(0.0, 0.8, size=(n, 1))
    proposals[..., 2] = rng.uniform(-0.3, 0.3, size=(n, 1))
    proposals[0, :, :2] = [1.0, 0.0]  # one braking proposal
    trajectory = np.column_stack([speed * 0.5 * np.arange(1, 7), np.zeros(6)])
    ctrl = np.array([[0.0, 0.3, 0.0]] * 4)
    pid = Control(0, 0.4, 0.05)
    result = refine(trajectory, ctrl, proposals, pid, speed)
    record = StepRecord(result.control, result, trajectory, ctrl, proposals, pid)
    return record, result


def test_refinement_picture_shows_the_rolled_out_proposals_and_matches(scene):
    core, observation = scene
    record, result = _synthetic_record(float(observation.ego_state[3]))
    snapshot = Snapshot(
        step=0,
        time=0.0,
        observation=observation,
        info=result.to_info(),
        control=result.control,
        record=record,
        boxes=road_boxes(core.road, exclude=core.ego),
        network=core.road.network,
    )
    plot = draw_refinement(snapshot)
    rollouts = result.proposal_rollouts
    assert len(plot.proposals) == len(rollouts)
    for line, rollout in zip(plot.proposals, rollouts, strict=True):
        np.testing.assert_allclose(line.get_xydata(), rollout[:, :2])
    np.testing.assert_allclose(plot.matched_i.get_xydata(), rollouts[result.i, :, :2])
    np.testing.assert_allclose(plot.matched_j.get_xydata(), rollouts[result.j, :, :2])
    np.testing.assert_allclose(plot.ctrl_rollout.get_xydata(), result.ctrl_rollout[:, :2])
    np.testing.assert_allclose(
        plot.trajectory.get_xydata(), np.vstack([np.zeros(2), record.trajectory])
    )
    assert len(plot.agents) == len(snapshot.boxes)
    b, t, s = result.control.as_array()
    assert f"brake {int(b)}, throttle {t:.2f}, steer {s:+.2f}" in plot.text.get_text()
    assert f"(tau {result.config.tau})" in plot.text.get_text()
    assert plot.ax.get_ylim()[0] > plot.ax.get_ylim()[1]  # y down
    labels = [t.get_text() for t in plot.ax.get_legend().get_texts()]
    assert f"i = {result.i}: nearest T" in labels and "T (pi_traj)" in labels
    # the zoom shows every proposal's end point
    (x0, x1), (y1, y0) = plot.inset.get_xlim(), plot.inset.get_ylim()
    ends = rollouts[:, -1, :2]
    assert (ends[:, 0] > x0).all() and (ends[:, 0] < x1).all()
    assert (ends[:, 1] > y0).all() and (ends[:, 1] < y1).all()


def test_proposal_spread_is_the_rms_distance_of_the_end_points(scene):
    _, observation = scene
    record, result = _synthetic_record()
    snapshot = Snapshot(0, 0.0, observation, {}, result.control, record)
    ends = result.proposal_rollouts[:, -1, :2]
    centre = ends.mean(axis=0)
    expected = np.sqrt(np.mean([np.sum((e - centre) ** 2) for e in ends]))
    assert proposal_spread(snapshot) == pytest.approx(expected, rel=1e-12)
    assert proposal_spread(Snapshot(0, 0.0, observation, {}, result.control)) == 0.0


def test_refinement_picture_without_refinement_names_the_fallback(scene):
    _, observation = scene
    snapshot = Snapshot(0, 0.0, observation, {"fallback": "safe brake"}, Control(1, 0.0, 0.0))
    plot = draw_refinement(snapshot)
    assert plot.proposals == [] and plot.trajectory is None and plot.inset is None
    assert "fallback: safe brake" in plot.text.get_text()
    assert len(plot.agents) == int(observation.agent_mask.sum())  # from the tokens


def test_recording_policy_keeps_the_selected_steps(monkeypatch):
    monkeypatch.setattr(
        sim.runner, "make_env", functools.partial(sim.scenarios.make_env, time_limit_s=1.0)
    )
    recorder = SnapshotRecorder(make_policy("lane-pid"), keep=lambda step, out: step % 4 == 0)
    result = run_episode(recorder, SCENARIO, SEED)
    assert result.trace.policy == "lane-pid"
    steps = len(result.trace.controls)
    assert [s.step for s in recorder.snapshots] == list(range(0, steps, 4))
    first = recorder.snapshots[0]
    np.testing.assert_allclose(first.control.as_array(), result.trace.controls[0])
    np.testing.assert_allclose(first.pose, result.trace.states[0, :3])
    assert first.network is not None and first.boxes.shape[1] == 5
    assert first.record is None  # lane-pid keeps no StepRecord


def _frames(count: int) -> list[np.ndarray]:
    frames = []
    for k in range(count):
        figure = Figure(figsize=(2.0, 1.5), dpi=50)
        figure.add_subplot().plot([0, 1], [0, k])
        frames.append(figure_to_rgb(figure))
    return frames


def test_gif_reads_back_with_its_frames(tmp_path):
    iio = pytest.importorskip("imageio.v3")
    frames = _frames(3)
    assert frames[0].shape == (75, 100, 3) and frames[0].dtype == np.uint8
    path = write_video(frames, tmp_path / "videos" / "episode.gif", fps=5)
    back = iio.imread(path, index=None)
    assert back.shape[:3] == (3, 75, 100)
    assert np.abs(back[..., :3].astype(int) - np.stack(frames)).mean() < 8  # palette rounding
    assert sorted(p.name for p in path.parent.iterdir()) == ["episode.gif"]


@pytest.mark.parametrize(
    "frames, match",
    [
        ([], "no frames to write to .*empty.gif"),
        ([np.zeros((4, 4, 3)), np.zeros((4, 5, 3))], r"one shape \(H, W, 3\)"),
        ([np.zeros((4, 4))], r"one shape \(H, W, 3\), got shapes \[\(4, 4\)\]"),
    ],
)
def test_bad_frames_are_named(tmp_path, frames, match):
    with pytest.raises(ValueError, match=match):
        write_video(frames, tmp_path / "empty.gif")
    assert not list(tmp_path.iterdir())


def test_bad_fps_is_named(tmp_path):
    with pytest.raises(ValueError, match="fps must be a positive integer, got 0"):
        write_video(_frames(1), tmp_path / "a.gif", fps=0)


def test_figures_command_writes_both_pictures(tmp_path, monkeypatch):
    iio = pytest.importorskip("imageio.v3")
    import bench.figures
    from hydranext.cli import main

    def tiny_refinement(seed):
        figure = Figure(figsize=(2.0, 1.0), dpi=50)
        figure.add_subplot().set_title(f"seed {seed}")
        return figure

    monkeypatch.setattr(bench.figures, "refinement_figure", tiny_refinement)
    assert main(["figures", "--out", str(tmp_path), "--seed", "7"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["architecture.png", "refinement.png"]
    assert iio.imread(tmp_path / "refinement.png").shape[:2] == (80, 160)  # 2 x 1 in at 80 dpi
    figure = bench.figures.architecture_figure()
    texts = [t.get_text() for t in figure.axes[0].texts]
    assert all(box[2] in texts for box in bench.figures._BOXES.values())
