"""Expert relabelling (DAgger, issue 18): the states come from the model's own closed loop, the
labels from the expert's plan there, never from the log; a training run records its rounds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planner_core.bev.raster import EGO_PAST_PREFIX, Rasterizer, channel_names
from planner_core.bev.targets import TARGET_CONFIGS
from planner_core.models.expert import ExpertPlanner
from planner_core.sources import load_scene
from planner_core.training.checkpoint import load_checkpoint, read_info, sha256_of
from planner_core.training.dagger import DaggerConfig, DaggerError, DaggerStage, stages_of
from planner_core.training.relabel import RelabellingPlanner, drive_of, relabel_scene, round_scenes
from planner_core.training.samples import AugmentConfig, SampleSpec, scene_refs
from planner_core.training.train import TrainConfigError, train
from planner_core.world.scene import EgoState
from tests.handmade import StopPlanner
from tests.test_train import tiny_config

SPEC = SampleSpec(target=TARGET_CONFIGS["M3"])


@pytest.fixture(scope="module")
def stopped_run():
    """A planner that stands still where it starts, on a training scene the log drives through at
    about 10 m/s, relabelled by the expert every 10 steps."""
    ref = scene_refs(1000, 1)[0]  # follow-1000
    return ref, load_scene(ref.id), relabel_scene(StopPlanner(), ref, SPEC, 10, None)


def test_the_states_are_the_models_and_the_labels_the_experts(stopped_run):
    ref, scene, (arrays, refusals, gaps, perturbed) = stopped_run
    assert refusals == 0 and not perturbed
    t = arrays["t"].astype(int)
    assert t[0] == 10 and (np.diff(t) == 10).all() and (arrays["scene"] == ref.seed).all()
    # the model's state: braking from the log's speed at step 10, standing from step 40 on, while
    # the log drives on
    standing = t >= 40
    assert arrays["speed"][0] > 5.0 and np.allclose(arrays["speed"][standing], 0.0, atol=0.05)
    assert (scene.ego.speed[t[standing]] > 5.0).all()
    # the label: the expert setting off from a standstill, 2 s from there; the log's goal is 15 m on or more
    ahead_m = arrays["waypoints"][standing, -1, 0]
    assert (ahead_m < 10.0).all() and (ahead_m > 0.5).all()
    logged_ahead = np.hypot(scene.ego.x[t + 20] - scene.ego.x[t], scene.ego.y[t + 20] - scene.ego.y[t])
    assert (logged_ahead[standing] > 15.0).all()
    assert len(gaps) == len(t) and np.median(gaps) > 0.5  # the stopping plan is not the expert's


def test_the_target_sits_on_the_experts_goal(stopped_run):
    _, _, (arrays, *_) = stopped_run
    for heatmap, goal in zip(arrays["heatmap"], arrays["goal_px"]):
        peak = np.unravel_index(np.argmax(heatmap), heatmap.shape)
        assert np.abs(np.array(peak) - goal).max() <= 1.0
        assert heatmap[peak] == pytest.approx(1.0)


def test_the_expert_label_is_its_plan_from_the_models_state():
    scene = load_scene("follow-1000")
    labeller = RelabellingPlanner(StopPlanner(), ExpertPlanner(), stride=1)
    from planner_core import simulation as sim
    from planner_core.bev.raster import Rasterizer

    list(sim.run(scene, labeller, Rasterizer(scene), sim.SimConfig(num_steps=3, with_metrics=False)))
    visit = labeller.visits[-1]
    expert = ExpertPlanner()  # a fresh expert, asked once from the same observation
    expert.reset(scene)
    again = expert.plan(visit.observation)
    np.testing.assert_allclose(visit.expert.waypoints, again.waypoints, atol=1e-9)
    drive = drive_of(visit.observation, visit.expert)
    assert drive.shape == (21, 3)
    np.testing.assert_allclose(drive[0], visit.observation.ego.pose)
    assert np.hypot(*(drive[1, :2] - drive[0, :2])) < 2.0  # one step of 0.1 s


def test_rounds_take_the_next_scenes_and_settings_are_checked():
    refs = scene_refs(1000, 5)
    config = DaggerConfig(rounds=3, scenes_per_round=2)
    assert [tuple(r.seed for r in round_scenes(refs, config, i)) for i in range(3)] == \
        [(1000, 1001), (1002, 1003), (1004, 1000)]
    with pytest.raises(DaggerError, match="dagger rounds must be an integer >= 0"):
        DaggerConfig(rounds=-1)
    with pytest.raises(DaggerError, match="dagger batch_share must lie in"):
        DaggerConfig(batch_share=1.5)


def test_a_training_run_records_its_rounds_its_target_and_can_start_from_weights(tmp_path):
    dagger = DaggerConfig(rounds=1, scenes_per_round=1, step_stride=40, steps_per_round=2)
    without_swept = dataclasses.replace(TARGET_CONFIGS["M3"], swept_negatives=False)  # an ablation row's target
    path = train("M3", tiny_config(tmp_path, out=str(tmp_path / "M3.safetensors"), dagger=dagger,
                                   target=without_swept))
    info = read_info(path)
    assert info.training.target == without_swept
    record = info.training.dagger
    assert record.config == dataclasses.replace(dagger, stages=(DaggerStage(1, pull_away_weight=1.0),))
    assert len(record.rounds) == 1
    done = record.rounds[0]
    assert done.scene_seeds == (1000,) and done.states > 0 and done.steps == 2
    assert info.training.steps == 2 + 2 and info.training.init_from is None
    with pytest.raises(TrainConfigError, match="epochs 0 trains nothing from scratch"):
        tiny_config(tmp_path, epochs=0)
    again = train("M3", tiny_config(tmp_path, out=str(tmp_path / "M3-again.safetensors"), epochs=0,
                                    init_from=str(path), dagger=dagger))
    info = read_info(again)
    assert info.training.init_from == sha256_of(path) and info.training.steps == 2
    load_checkpoint(again, "M3")
    # the start's round is continued: the next scene, and one record of both rounds
    both = info.training.dagger
    assert both.config == dataclasses.replace(dagger, rounds=2, stages=(DaggerStage(1, pull_away_weight=1.0),) * 2)
    assert [(r.index, r.scene_seeds, r.stage) for r in both.rounds] == [(0, (1000,), 0), (1, (1001,), 1)]
    assert both.rounds[0] == record.rounds[0] and both.rounds[1].states > 0 and both.rounds[1].steps == 2
    other = dataclasses.replace(dagger, steps_per_round=3)
    with pytest.raises(DaggerError, match=r"ran 1 DAgger rounds with scenes_per_round 1, .*steps_per_round 2, "
                                          r".*continue them with the same settings"):
        train("M3", tiny_config(tmp_path, out=str(tmp_path / "M3-other.safetensors"), epochs=0,
                                init_from=str(path), dagger=other))
    assert not (tmp_path / "M3-other.safetensors").exists()
    # the draw of the relabelled states may change: each round records its own
    weighted = train("M3", tiny_config(tmp_path, out=str(tmp_path / "M3-weighted.safetensors"), epochs=0,
                                       init_from=str(path), dagger=dataclasses.replace(dagger, weighted=True)))
    rounds = read_info(weighted).training.dagger.rounds
    assert [(r.index, r.weighted) for r in rounds] == [(0, False), (1, True)]
    plain = read_info(train("M2d", tiny_config(tmp_path)))  # the paper's models imitate the log only
    assert plain.training.dagger is None and plain.training.target is None


def test_the_command_line_sets_rounds_and_target_options(capsys):
    from planner_core.training.train import DEFAULT_DAGGER, build_parser, config_from_args, main

    parser = build_parser()
    assert config_from_args(parser.parse_args(["M3"])).dagger_of("M3") == DEFAULT_DAGGER["M3"]
    assert config_from_args(parser.parse_args(["M2d"])).dagger_of("M2d").rounds == 0
    given = config_from_args(parser.parse_args(["M2d", "--dagger-rounds", "3", "--dagger-scenes", "10",
                                                "--init-from", "w.safetensors", "--epochs", "0"]))
    assert (given.dagger.rounds, given.dagger.scenes_per_round, given.init_from, given.epochs) == \
        (3, 10, "w.safetensors", 0)
    assert not given.dagger.weighted
    # M3's recipe: six rounds in three stages; the round flags make one stage of them
    assert [(s.rounds, s.weighted, s.pull_away_weight) for s in DEFAULT_DAGGER["M3"].plan()] == \
        [(2, False, None), (2, True, 3.0), (2, True, 3.0)]
    assert config_from_args(parser.parse_args(["M3", "--dagger-weighted"])).dagger_of("M3").plan() == \
        (DaggerStage(6, weighted=True),)
    assert config_from_args(parser.parse_args(["M3", "--dagger-rounds", "2"])).dagger_of("M3").plan() == \
        (DaggerStage(2),)
    steps = config_from_args(parser.parse_args(["M3", "--dagger-steps", "7"])).dagger_of("M3")
    assert steps.steps_per_round == 7 and steps.stages == DEFAULT_DAGGER["M3"].stages
    # the rollouts' tracker: M3's recipe keeps the first lookahead its shipped weights were made under
    assert DEFAULT_DAGGER["M3"].rollout_lookahead_s == 1.0 and DaggerConfig().rollout_lookahead_s == 0.6
    shorter = config_from_args(parser.parse_args(["M3", "--dagger-lookahead-s", "0.6"])).dagger_of("M3")
    assert shorter == dataclasses.replace(DEFAULT_DAGGER["M3"], rollout_lookahead_s=0.6)
    ablation = config_from_args(parser.parse_args(["M3", "--no-stop-at-red"])).target
    assert ablation == dataclasses.replace(TARGET_CONFIGS["M3"], stop_at_red=False)
    assert config_from_args(parser.parse_args(["M3", "--stop-at-red"])).target is None  # M3's own target
    for argv, message in ((["M1", "--stop-at-red"], "M1 has no heatmap target"),
                          (["M2a", "--swept-negatives"], "need the road_and_agents composition"),
                          (["M3", "--epochs", "0"], "epochs 0 trains nothing from scratch"),
                          (["M3", "--dagger-lookahead-s", "0"],
                           "dagger rollout_lookahead_s must be a number of seconds > 0, got 0.0")):
        assert main(argv + ["--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("heatviz train: error: ") and message in err[0], err


def test_a_sidecar_from_before_weighted_draws_reads_as_uniform_draws(tmp_path):
    import json
    import shutil

    from planner_core.models.registry import shipped_weights

    weights = shipped_weights("M3")
    sidecar = json.loads(weights.with_suffix(".json").read_text())
    dagger = sidecar["training"]["dagger"]
    del dagger["config"]["weighted"]  # as every sidecar written before the field
    dagger["config"].pop("rollout_lookahead_s", None)
    for done in dagger["rounds"]:
        del done["weighted"]
    shutil.copy(weights, tmp_path / "M3.safetensors")
    (tmp_path / "M3.json").write_text(json.dumps(sidecar))
    record = read_info(tmp_path / "M3.safetensors").training.dagger
    assert not record.config.weighted and record.rounds and not any(r.weighted for r in record.rounds)
    assert record.config.rollout_lookahead_s == 1.0  # the tracker's lookahead before it was shortened


def test_the_rollouts_drive_under_the_lookahead_the_round_names(monkeypatch):
    import planner_core.training.relabel as relabel

    seen = []

    def recording(model, ref, spec, stride, perturb_seed, scene=None, tracker=None):
        seen.append(tracker)
        return {}, 0, [], False

    monkeypatch.setattr(relabel, "relabel_scene", recording)
    refs = scene_refs(1000, 2)
    for lookahead in (1.0, 0.6):
        relabel.relabelled_samples(StopPlanner(), refs, SPEC, DaggerConfig(rounds=1, rollout_lookahead_s=lookahead), 0)
    assert [t.lookahead_s for t in seen] == [1.0, 1.0, 0.6, 0.6]
    with pytest.raises(DaggerError, match="rollout_lookahead_s must be a number of seconds > 0"):
        DaggerConfig(rollout_lookahead_s=float("nan"))


class SlantPlanner:
    """Plans a straight line 0.1 rad to the left of the ego's heading at its speed: pure pursuit
    turns along it by 2 sin(0.1) / lookahead, so the lookahead shows in where the ego goes."""

    name = "slant"

    def reset(self, scene) -> None:
        pass

    def plan(self, obs):
        from planner_core.models.base import PlanOutput

        s = max(obs.ego.speed, 1.0) * 0.1 * np.arange(1, 21)
        return PlanOutput(np.stack([s * np.cos(0.1), s * np.sin(0.1), np.full(20, 0.1)], -1))


def test_a_rollout_drives_under_the_trackers_lookahead_it_is_given():
    from planner_core.simulation.tracker import TrackerLimits

    ref = scene_refs(1000, 1)[0]
    runs = {s: relabel_scene(SlantPlanner(), ref, SPEC, 5, None, tracker=TrackerLimits(lookahead_s=s))[0]
            for s in (1.0, 0.6)}
    first, later = slice(0, 1), slice(1, 3)
    assert np.array_equal(runs[1.0]["raster"][first], runs[0.6]["raster"][first])  # the same start
    assert not np.array_equal(runs[1.0]["raster"][later], runs[0.6]["raster"][later])


def test_relabelled_states_drop_the_egos_past_as_the_logged_samples_do(stopped_run):
    ref, scene, (kept, _, _, _) = stopped_run
    dropped = relabel_scene(StopPlanner(), ref, dataclasses.replace(
        SPEC, augment=AugmentConfig(history_dropout_prob=1.0)), 10, None)[0]
    names = channel_names(SPEC.raster)
    past = [i for i, name in enumerate(names) if name.startswith(EGO_PAST_PREFIX)]
    others = [i for i in range(len(names)) if i not in past]
    assert len(past) == SPEC.raster.history_steps and (kept["raster"][:, past] > 0).any()
    assert not dropped["raster"][:, past].any()
    np.testing.assert_array_equal(dropped["raster"][:, others], kept["raster"][:, others])
    for name in ("waypoints", "goal_px", "speed", "heatmap"):
        np.testing.assert_array_equal(dropped[name], kept[name])
    # blanking those channels is what drawing the ego with no valid past gives
    ego = EgoState.from_log(scene.ego, 30, SPEC.raster.history_steps)
    rasterizer = Rasterizer(scene, SPEC.raster)
    blanked = rasterizer.rasterize(30, ego).data.copy()
    blanked[past] = 0
    no_past = dataclasses.replace(ego, history_valid=np.zeros_like(ego.history_valid))
    np.testing.assert_array_equal(rasterizer.rasterize(30, no_past).data, blanked)
