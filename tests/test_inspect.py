"""`heatviz inspect`'s figure: a PNG of the documented size, written whole or not at all."""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import numpy as np
import pytest
from handmade import StopPlanner, straight_scene
from matplotlib.patches import Circle, Polygon

from heatviz.inspect import (
    DEFAULT_TARGET,
    INSPECT_SIZE_PX,
    InspectError,
    InspectView,
    LoopMode,
    draw_inspect,
    inspect_figure,
    inspect_size_px,
    inspect_targets,
    predict_at,
    target_config_for,
    top_row_targets,
)
from planner_core.bev.targets import TARGET_CONFIGS

SCENE = straight_scene(ego_speed=10.0, agents=[(-10.0, 0.0, 0.0, 10.0), (15.0, 3.5, 0.0, 6.0)])


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's signature and IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def test_inspect_writes_a_png_of_the_expected_size(tmp_path):
    out = inspect_figure(SCENE, 40, tmp_path / "frame.png")
    assert out == tmp_path / "frame.png"
    assert out.stat().st_size > 50_000  # ten panels of pixels, not an empty canvas
    assert png_size(out) == INSPECT_SIZE_PX == inspect_size_px(0)
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]  # no temporary file left behind


def test_inspect_shows_every_configuration_in_the_raster_frame():
    raster, targets = inspect_targets(SCENE, 40)
    assert set(targets) == set(TARGET_CONFIGS)
    for tg in targets.values():
        assert tg.shape == raster.shape and tg.t == 40
    assert list(targets["M2d"].followers) == [0] and list(targets["M2d"].negative_agents) == [1]


def test_each_panel_shows_its_own_array():
    raster, targets = inspect_targets(SCENE, 40)
    figure = draw_inspect(SCENE, 40, raster, targets)

    def shown(title_start: str) -> np.ndarray:
        (ax,) = [ax for ax in figure.axes if ax.get_title().startswith(title_start)]
        return np.asarray(ax.images[0].get_array())

    assert top_row_targets(DEFAULT_TARGET) == ["M2a", "M2b", "M2c", "M2d"]
    for name in top_row_targets(DEFAULT_TARGET):
        np.testing.assert_array_equal(shown(f"{name} target  ·"), targets[name].heatmap)
    assert not np.array_equal(targets["M2a"].heatmap, targets["M2d"].heatmap)  # so the check above tells them apart
    main = targets["M2d"]
    np.testing.assert_array_equal(shown("raster composite"), raster.composite())
    np.testing.assert_array_equal(shown("M2d positive kernel"), main.positive)
    np.testing.assert_array_equal(shown("M2d negative kernels"), main.negative)
    np.testing.assert_array_equal(shown("M2d road mask"), main.road_mask)
    np.testing.assert_array_equal(shown("M2d loss weight"), main.loss_weight)


def test_the_positive_panel_rings_the_core_the_adaptive_sigma_kept_clear():
    """A car in the next lane alongside the goal (64, 72) at t + 2 s, its box from y = 2.4 m, so
    its nearest pixel centre is 5 px above the goal: sigma 4, whose 1-sigma disc misses it."""
    scene = straight_scene(ego_speed=10.0, agents=[(0.0, 3.4, 0.0, 10.0)])
    raster, targets = inspect_targets(scene, 0)
    figure = draw_inspect(scene, 0, raster, targets)

    def panel(title_start: str):
        (ax,) = [ax for ax in figure.axes if ax.get_title().startswith(title_start)]
        return ax

    positive = panel("M2d positive kernel")
    title = positive.get_title().replace("\n", " ")
    assert "σ = 4 px: largest of 1, 2, 3, 4, 5 whose 1σ core (ring) holds no agent's box" in title
    (ring,) = [p for p in positive.patches if isinstance(p, Circle)]
    assert ring.center == pytest.approx((72.0, 64.0)) and ring.radius == 4.0  # (col, row)
    assert len([p for p in positive.patches if isinstance(p, Polygon)]) == 1  # the car's box beside it
    assert positive.get_xlim() == (72 - 18.5, 72 + 18.5)  # zoomed on the goal
    negative = panel("M2d negative kernels")
    assert "1 on the box, σ = 1 m outside; 1 in view of 1" in negative.get_title().replace("\n", " ")
    np.testing.assert_array_equal(negative.images[0].get_array(), targets["M2d"].negative)
    assert targets["M2d"].negative[px_of(raster, 20.0, 3.4)] == 1.0  # the car's centre at t + 2 s


def px_of(raster, x: float, y: float) -> tuple[int, int]:
    row, col = np.floor(raster.frame.ego_to_pixel(np.array([x, y])) + 0.5).astype(int)
    return int(row), int(col)


def test_a_bad_step_names_the_valid_steps_and_leaves_nothing_written(tmp_path):
    with pytest.raises(InspectError, match=r"^step 170 is outside scene handmade-straight \(181 log steps, each needing a 2 s "
                                           r"future\): valid steps are 0\.\.160$"):
        inspect_figure(SCENE, 170, tmp_path / "frame.png")
    with pytest.raises(InspectError, match=r"valid steps are 10\.\.160 \(the closed loop starts at step 10; "
                                           r"--open-loop takes 0\.\.160\)$"):
        inspect_figure(SCENE, 5, tmp_path / "frame.png", planners=[StopPlanner()], mode=LoopMode.CLOSED)
    assert list(tmp_path.iterdir()) == []
    assert inspect_figure(SCENE, 5, tmp_path / "frame.png", planners=[StopPlanner()], mode=LoopMode.OPEN).is_file()


def test_bad_paths_raise_clear_errors(tmp_path):
    with pytest.raises(InspectError, match=r"ending in \.png"):
        inspect_figure(SCENE, 40, tmp_path / "frame.jpg")
    with pytest.raises(InspectError, match="does not exist"):
        inspect_figure(SCENE, 40, tmp_path / "missing" / "frame.png")
    assert list(tmp_path.iterdir()) == []


def test_a_failure_while_writing_keeps_the_old_file_and_no_partial_one(tmp_path, monkeypatch):
    out = tmp_path / "frame.png"
    out.write_bytes(b"the previous figure")

    def broken_savefig(self, path, **kwargs):
        Path(path).write_bytes(b"half a png")
        raise RuntimeError("disk full")

    monkeypatch.setattr("matplotlib.figure.Figure.savefig", broken_savefig)
    with pytest.raises(RuntimeError, match="disk full"):
        inspect_figure(SCENE, 40, out)
    assert out.read_bytes() == b"the previous figure"
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]


@pytest.fixture(scope="module")
def shipped():
    from planner_core.models.registry import build_planner

    return {name: build_planner(name) for name in ("M2d", "M1", "M0")}


def panel(figure, title_start: str):
    (ax,) = [ax for ax in figure.axes if ax.get_title().startswith(title_start)]
    return ax


def test_the_title_names_the_step_and_its_time_on_the_scenes_clock():
    raster, targets = inspect_targets(SCENE, 59)
    figure = draw_inspect(SCENE, 59, raster, targets)
    assert figure._suptitle.get_text().splitlines()[0] == "handmade-straight · step 59 · 5.9 s · ground truth on the log"
    assert InspectView(LoopMode.CLOSED, 10).describe() == "closed loop from step 10"
    assert InspectView(LoopMode.OPEN).describe() == "open loop on the log"


def test_every_colour_mapped_panel_is_viridis_with_a_colour_bar_spanning_its_range():
    raster, targets = inspect_targets(SCENE, 40)
    figure = draw_inspect(SCENE, 40, raster, targets)
    mapped = [ax.images[-1] for ax in figure.axes if ax.images and ax.images[-1].get_array().ndim == 2]
    assert len(mapped) == 9  # four targets, positive, negative, road mask, loss weight, the overlay
    for image in mapped:
        assert image.colorbar is not None
        low, high = image.get_clim()
        ticks = image.colorbar.get_ticks()
        assert ticks[0] == pytest.approx(low) and ticks[-1] == pytest.approx(high)
    names = [image.get_cmap().name for image in mapped]
    assert names.count("viridis") == 8 and "magma" not in names
    assert panel(figure, "M2d target over").images[-1].get_cmap().name == "heatviz_diverging"  # signed: blue-white-red


def test_models_add_a_row_each_with_what_the_planner_has(shipped):
    t = 40
    predictions = predict_at(SCENE, t, [shipped["M2d"], shipped["M1"], shipped["M0"], StopPlanner()], LoopMode.OPEN)
    assert [(p.planner, p.kind and p.kind.value) for p in predictions] == [
        ("M2d", "heatmap"), ("M1", "cost_map"), ("M0", "regression"), ("stop", None)]
    raster, targets = inspect_targets(SCENE, t)
    figure = draw_inspect(SCENE, t, raster, targets, predictions, InspectView(LoopMode.OPEN))
    assert figure._suptitle.get_text().startswith("handmade-straight · step 40 · 4.0 s · open loop on the log\n")
    m2d, m1 = predictions[0], predictions[1]
    region = panel(figure, "M2d heatmap on its goal region").images[0].get_array()
    np.testing.assert_array_equal(region.mask, ~m2d.region)
    np.testing.assert_array_equal(region.data[m2d.region], m2d.plan.heatmap[m2d.region])
    assert 0 < m2d.region.sum() < m2d.region.size  # the searched box on the road, not the whole image
    np.testing.assert_array_equal(panel(figure, "M2d heatmap, full image").images[0].get_array(), m2d.plan.heatmap)
    np.testing.assert_array_equal(panel(figure, "M2d target in M2d's frame").images[0].get_array(), m2d.target.heatmap)
    cost = panel(figure, "M1 cost map").images[0]
    np.testing.assert_array_equal(cost.get_array(), m1.plan.extras["cost_map"])
    assert cost.get_clim() == pytest.approx((m1.plan.extras["cost_map"].min(), m1.plan.extras["cost_map"].max()))
    for name in ("M2d", "M1", "M0", "stop"):
        plan_panel = panel(figure, f"{name} plan · open loop")
        np.testing.assert_array_equal(plan_panel.images[0].get_array(), raster.composite())  # open loop: the log's raster
    rows = np.asarray(figure.axes[:25]).reshape(5, 5)  # the colour bars come after the 25 panels
    visible = [[ax.axison for ax in row] for row in rows[2:]]
    assert visible == [[True] * 5, [True, True, False, False, False], [True] + [False] * 4]


def test_closed_loop_drives_each_planner_to_the_step_and_open_loop_starts_from_the_log():
    t = 60
    (closed,) = predict_at(SCENE, t, [StopPlanner()], LoopMode.CLOSED)
    (opened,) = predict_at(SCENE, t, [StopPlanner()], LoopMode.OPEN)
    assert (opened.ego.x, opened.ego.y, opened.ego.speed) == (SCENE.ego.x[t], SCENE.ego.y[t], SCENE.ego.speed[t])
    assert closed.ego.speed == pytest.approx(0.0, abs=1e-6)  # it braked to a stop within 50 steps
    assert SCENE.ego.x[t] - closed.ego.x > 20.0  # the log drove on at 10 m/s
    assert not np.array_equal(closed.raster.composite(), opened.raster.composite())


def test_the_command_shows_the_models_and_says_what_is_wrong_in_one_line(tmp_path, capsys):
    from heatviz.cli import build_parser, main

    parse = build_parser().parse_args
    assert parse(["inspect", "follow-0001", "--frame", "59", "--out", "f.png"]).step == 59  # the older flag
    assert parse(["inspect", "follow-0001", "--step", "59", "--planner", "M2d", "--out", "f.png"]).models == ["M2d"]
    out = tmp_path / "f.png"
    assert main(["inspect", "follow-0001", "--step", "20", "--models", "M0", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == (f"wrote {out}: follow-0001 step 20 with M0 "
                                               "(closed loop from step 10)")
    assert png_size(out) == inspect_size_px(1)
    assert main(["inspect", "follow-0001", "--step", "20", "--models", "M2x", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["heatviz inspect: error: unknown planner 'M2x'; valid planners: log, expert, M0, M1, M2a, M2b, "
                   "M2c, M2d, M3, M2d-prev; did you mean 'M2d'?"]
    assert main(["inspect", "follow-0001", "--step", "161", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["heatviz inspect: error: step 161 is outside scene follow-0001 (181 log steps, each needing a 2 s "
                   "future): valid steps are 0..160"]


def test_the_cost_map_row_draws_every_candidate_and_the_chosen_one_with_its_cost():
    from heatviz.inspect import Prediction
    from planner_core.models.base import NUM_WAYPOINTS, PlanOutput
    from planner_core.models.zoo import ModelKind
    from planner_core.world.scene import EgoState

    scene = SCENE
    raster, targets = inspect_targets(scene, 40)
    rows = np.linspace(60.0, 68.0, 3)[:, None] * np.ones(NUM_WAYPOINTS)  # three straight candidates (K, 20)
    cols = np.broadcast_to(np.linspace(33.0, 60.0, NUM_WAYPOINTS), (3, NUM_WAYPOINTS))
    plan = PlanOutput(waypoints=np.zeros((NUM_WAYPOINTS, 3)), extras={
        "cost_map": np.arange(128 * 128, dtype=np.float32).reshape(128, 128) / 1000.0,
        "candidates_px": np.stack([rows, cols], -1), "candidate_costs": np.array([3.0, 1.25, 2.0]),
        "chosen_candidate": np.array(1)})
    prediction = Prediction("M1", ModelKind.COST_MAP, plan, raster, EgoState.from_log(scene.ego, 40, 10), None, None)
    figure = draw_inspect(scene, 40, raster, targets, [prediction], InspectView(LoopMode.OPEN))
    (ax,) = [ax for ax in figure.axes if ax.get_title().startswith("M1 cost map")]
    assert ax.get_title().startswith("M1 cost map (low = preferred), 0.00–16.38\n")
    lines = [(line.get_color(), line.get_linewidth()) for line in ax.lines]
    assert lines[:3] == [("white", 0.5)] * 3 and lines[3] == ("#ffc800", 2.0)  # every candidate, then the chosen
    np.testing.assert_array_equal(ax.lines[3].get_ydata(), rows[1])
    assert [t.get_text() for t in ax.texts] == ["cost 1.25"]


# --- --target: which configuration the figure takes apart ----------------------------------------


@pytest.fixture(scope="module")
def red_light():
    """(scene, t): a procedural intersection at a step whose M3 target is 0 beyond a red light's
    stop line the log stops at."""
    from planner_core.sources.synthetic.world import make_scene_from_id
    from planner_core.training.hard_cases import is_red_light

    for s in range(21):
        scene = make_scene_from_id(f"intersection-{s:04d}")
        for t in range(10, min(121, scene.num_steps - 20), 2):
            if is_red_light(scene, t) and inspect_targets(scene, t)[1]["M3"].red_zone.any():
                return scene, t
    pytest.fail("no procedural intersection has a red-light step with an M3 red zone")


def titles(figure) -> list[str]:
    return [ax.get_title().replace("\n", " ") for ax in figure.axes if ax.get_title()]


def test_the_first_row_shows_the_chosen_target_and_the_three_before_it():
    assert top_row_targets("M3") == ["M2b", "M2c", "M2d", "M3"]
    assert top_row_targets("M2b") == ["M2a", "M2b"]
    raster, targets = inspect_targets(SCENE, 40)
    figure = draw_inspect(SCENE, 40, raster, targets, target="M2b")
    rows = np.asarray(figure.axes[:10]).reshape(2, 5)
    assert [ax.axison for ax in rows[0]] == [True, True, True, False, False]  # two targets, then empty
    assert panel(figure, "M2b loss weight (L2)").images[0].get_array().min() == 1.0
    with pytest.raises(InspectError, match=r"no target configuration 'M4'; valid: M2a, M2b, M2c, M2d, M3$"):
        draw_inspect(SCENE, 40, raster, targets, target="M4")


def test_m3_at_a_red_light_names_and_hatches_the_zone_beyond_the_stop_line(red_light, tmp_path):
    scene, t = red_light
    raster, targets = inspect_targets(scene, t)
    m3 = targets["M3"]
    figure = draw_inspect(scene, t, raster, targets, target="M3")
    shown = titles(figure)
    zone = f"0 beyond the red light's stop line ({int(m3.red_zone.sum())} px)"
    assert [title.split(" target  ·")[0] for title in shown if "target  ·" in title] == ["M2b", "M2c", "M2d", "M3"]
    assert [title for title in shown if zone in title] == [  # the M3 panel and the overlay; M2d has no zone
        panel(figure, "M3 target  ·").get_title().replace("\n", " "),
        panel(figure, "M3 target over").get_title().replace("\n", " ")]
    for start in ("M3 positive kernel", "M3 negative kernels", "M3 road mask", "M3 loss weight"):
        assert any(title.startswith(start) for title in shown), start
    assert ("M3 negative kernels (sum): agents' boxes at t + 2 s and, in the loss region, along the way to each goal"
            in panel(figure, "M3 negative kernels").get_title().replace("\n", " "))
    np.testing.assert_array_equal(panel(figure, "M3 negative kernels").images[0].get_array(), m3.negative)
    for start in ("M3 target  ·", "M3 target over"):
        ax = panel(figure, start)
        assert len(ax.collections) >= 2  # the zone's hatching and outline (the goal ring is a third)
        assert ax.get_xlim() == (-0.5, m3.shape[1] - 0.5)  # the view stays the image
    assert len(panel(figure, "M2d target  ·").collections) == 1  # only the goal ring
    out = inspect_figure(scene, t, tmp_path / "m3.png", target="M3")
    assert png_size(out) == inspect_size_px(0)


def test_the_default_target_is_still_m2d(red_light):
    scene, t = red_light
    raster, targets = inspect_targets(scene, t)
    shown = titles(draw_inspect(scene, t, raster, targets))
    assert not any("M3" in title or "red light" in title for title in shown)
    assert sum(title.startswith("M2d ") for title in shown) == 6  # its first-row panel and the five parts


def test_a_planner_is_compared_with_its_own_target_else_the_chosen_one(shipped, red_light):
    assert target_config_for("M2d", "M3").name == "M2d" and target_config_for("M3", "M2d").name == "M3"
    assert target_config_for("M2d-prev", "M3").name == "M3" and target_config_for("M1", "M2a").name == "M2a"
    scene, t = red_light
    (m2d,) = predict_at(scene, t, [shipped["M2d"]], LoopMode.OPEN, target="M3")
    assert m2d.target.config.name == "M2d"
    raster, targets = inspect_targets(scene, t)
    other = dataclasses.replace(m2d, planner="M2d-prev", target=targets["M3"])  # as an unnamed planner's would be
    figure = draw_inspect(scene, t, raster, targets, [m2d, other], InspectView(LoopMode.OPEN), target="M3")
    np.testing.assert_array_equal(panel(figure, "M2d target in M2d's frame").images[0].get_array(),
                                  m2d.target.heatmap)
    assert panel(figure, "M2d heatmap − M2d target")
    compared = panel(figure, "M3 target in M2d-prev's frame")
    assert "0 beyond the red light's stop line" in compared.get_title()
    assert panel(figure, "M2d-prev heatmap − M3 target on the goal region")
    assert figure._suptitle.get_text().splitlines()[1].startswith(
        f"logged ego {scene.ego.speed[t]:.1f} m/s · goal {targets['M3'].goal_ego_m[0]:.1f} m ahead")


def test_the_command_takes_a_target_and_rejects_an_unknown_one_in_one_line(red_light, tmp_path, capsys):
    from heatviz.cli import build_parser, main

    scene, t = red_light
    assert build_parser().parse_args(["inspect", scene.id, "--step", str(t), "--out", "f.png"]).target == "M2d"
    out = tmp_path / "m3.png"
    assert main(["inspect", scene.id, "--step", str(t), "--target", "M3", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {out}: {scene.id} step {t}"
    assert png_size(out) == inspect_size_px(0)
    with pytest.raises(SystemExit) as exit_info:
        main(["inspect", scene.id, "--step", str(t), "--target", "M4", "--out", str(out)])
    assert exit_info.value.code == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err.startswith("heatviz inspect: error: argument --target: invalid choice: 'M4'") and "M3" in err
