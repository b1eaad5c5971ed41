"""The results folder: its config, one file per finished job (what `--resume` reuses), results.csv,
the per-scene verdicts, report.md and its figures."""

from __future__ import annotations

import csv
import dataclasses
import enum
import json
import os
import shlex
from collections.abc import Sequence
from pathlib import Path

from planner_core import simulation as sim
from planner_core.evaluation.backends import Items
from planner_core.evaluation.figures import write_figures
from planner_core.evaluation.jobs import Backend, EvalConfig, Job, Row
from planner_core.evaluation.report import FAILED_SCENES_HEADING, failure_section, report, scene_file_stem
from planner_core.models.goal_selection import ARGMAX, GoalSelection
from planner_core.models.registry import HEATMAP_IDS


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def write_config(out_dir: Path, config: EvalConfig) -> None:
    def plain(v):
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, enum.Enum):
            return v.value
        return dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v

    _write_json(out_dir / "config.json", {f.name: plain(getattr(config, f.name)) for f in dataclasses.fields(config)})


def write_results(out_dir: Path, config: EvalConfig, items: list[tuple[Row, dict | None]], wall_s: float,
                  own_selections: dict[str, GoalSelection] | None = None) -> Path:
    """own_selections: the heatmap models' own goal rules (checkpoint_goal_selections), which the
    report names where the run gave none."""
    out_dir.mkdir(parents=True, exist_ok=True)
    items = sorted(items, key=lambda it: (it[0].model, it[0].variant, it[0].scene_id))
    write_config(out_dir, config)
    for row, detail in items:
        if detail is not None:
            _write_json(out_dir / "scenes" / row.model / row.variant / f"{scene_file_stem(row.scene_id)}.json", detail)
    fields = [f.name for f in dataclasses.fields(Row)]
    with open(out_dir / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for row, _ in items:
            writer.writerow(dataclasses.asdict(row))
    rows = [row for row, _ in items]
    write_figures(out_dir, config.models, rows)
    (out_dir / "report.md").write_text(report(config, rows, wall_s, own_selections))
    return out_dir


def refresh_failure_table(out_dir: Path) -> None:
    """Rewrite report.md's failure table from the run's results, so that it points at the
    recordings written since the report was (the rest of the report is kept as it is)."""
    out_dir = Path(out_dir)
    config, rows = load_config(out_dir), read_rows(out_dir)
    text = (out_dir / "report.md").read_text()
    head = text.split(f"\n{FAILED_SCENES_HEADING}\n")[0].rstrip("\n")
    tmp = out_dir / "report.md.partial"
    tmp.write_text("\n".join([head, *failure_section(config, rows)]) + "\n")
    os.replace(tmp, out_dir / "report.md")


class ResultsError(ValueError):
    """A folder that holds no evaluation results (or unreadable ones)."""


def load_config(out_dir: Path) -> EvalConfig:
    """The EvalConfig a run folder's config.json holds (out_dir as the folder is now named)."""
    path = Path(out_dir) / "config.json"
    try:
        data = json.loads(path.read_text())
        return EvalConfig(
            models=tuple(data["models"]), out_dir=Path(out_dir), suites=tuple(data["suites"]),
            scene_ids=tuple(data["scene_ids"]) if data["scene_ids"] is not None else None, workers=data["workers"],
            ood=data["ood"], ood_seed=data["ood_seed"], agents=sim.AgentsMode(data["agents"]),
            num_steps=data["num_steps"], backend=Backend(data["backend"]), progress=data["progress"],
            agent_threshold=data["agent_threshold"], ego_model=sim.EgoModel(data["ego_model"]),
            goal_selection=None if data["goal_selection"] is None else GoalSelection(**data["goal_selection"]))
    except FileNotFoundError:
        raise ResultsError(f"{str(out_dir)!r} holds no evaluation (no config.json); run heatviz eval --out "
                           f"{shlex.quote(str(out_dir))} first") from None
    except KeyError as exc:
        raise ResultsError(f"cannot read {str(path)!r}: it has no {exc.args[0]!r} setting (not written by "
                           "heatviz eval?)") from None
    except (OSError, ValueError, TypeError) as exc:
        raise ResultsError(f"cannot read {str(path)!r}: {exc}") from None


def read_rows(out_dir: Path) -> list[Row]:
    """results.csv of a run folder as Rows (typed as the dataclass says)."""
    path = Path(out_dir) / "results.csv"
    parse = {"str": str, "int": int, "float": float, "bool": lambda text: text == "True"}
    types = {f.name: parse[str(f.type)] for f in dataclasses.fields(Row)}
    try:
        with open(path, newline="") as f:
            return [Row(**{k: types[k](v) for k, v in line.items()}) for line in csv.DictReader(f)]
    except FileNotFoundError:
        raise ResultsError(f"{str(out_dir)!r} holds no evaluation results (no results.csv); run heatviz eval --out "
                           f"{shlex.quote(str(out_dir))} (or finish it with --resume) first") from None
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise ResultsError(f"cannot read {str(path)!r}: {exc}") from None


JOBS_DIR = "jobs"


def job_settings(job: Job, model: str, checkpoints: dict[str, str],
                 own_selections: dict[str, GoalSelection] | None = None) -> dict:
    """What one model's results on a job's scene depend on, as JSON: the job with that model
    alone, the digest of its checkpoint when it is learned, and for a heatmap model the goal rule
    it drove with (the job's, or where the job names none its checkpoint's own from
    `own_selections`, the argmax if absent). Not the suites the scene is in (a collision-1000
    run's results serve a later run over paper-50 and collision-1000)."""
    settings = {f.name: getattr(job, f.name) for f in dataclasses.fields(Job) if f.name not in ("models", "suites")}
    settings["agents"] = job.agents.value
    settings["ego_model"] = job.ego_model.value  # always: results from before the tracker are not reused
    settings["tracker"] = dataclasses.asdict(job.tracker)  # nor results under other tracker limits
    if model in HEATMAP_IDS:
        selection = job.goal_selection or (own_selections or {}).get(model, ARGMAX)
        settings["goal_selection"] = dataclasses.asdict(selection)
    else:
        del settings["goal_selection"]
    if not job.scene_id.startswith("lyft:"):  # only Lyft logs carry the label probabilities it filters
        del settings["agent_threshold"]
    settings["model"] = model
    if model in checkpoints:
        settings["checkpoint"] = checkpoints[model]
    return settings


def _job_path(out_dir: Path, scene_id: str, model: str) -> Path:
    return out_dir / JOBS_DIR / model / f"{scene_file_stem(scene_id)}.json"


def write_job(out_dir: Path, scene_id: str, model: str, settings: dict, items: Items) -> None:
    """One model's finished scene: its job file, then its per-scene result files."""
    _write_json(_job_path(out_dir, scene_id, model), {"settings": settings, "items": [
        {"row": dataclasses.asdict(row), "detail": detail} for row, detail in items]})
    for row, detail in items:
        if detail is not None:
            _write_json(out_dir / "scenes" / row.model / row.variant / f"{scene_file_stem(row.scene_id)}.json", detail)


def read_job(out_dir: Path, job: Job, model: str, settings: dict) -> Items | None:
    """The items of `model` on `job`'s scene from a job file written under `settings` (any suites
    it recorded aside), with the job's suites; or None (no file, other settings, or a file that is
    not one: that model runs on that scene again)."""
    path = _job_path(out_dir, job.scene_id, model)
    try:
        data = json.loads(path.read_text())
        if {k: v for k, v in data["settings"].items() if k != "suites"} != settings:
            return None
        fields = {f.name for f in dataclasses.fields(Row)}
        suites = "+".join(job.suites)
        items = [(dataclasses.replace(Row(**item["row"]), suites=suites), item["detail"]) for item in data["items"]
                 if set(item["row"]) == fields and item["row"]["model"] == model]
        return items if items and len(items) == len(data["items"]) else None
    except (OSError, ValueError, TypeError, KeyError):
        return None


def checkpoint_digests(models: Sequence[str]) -> dict[str, str]:
    from planner_core.models.registry import LEARNED_IDS, shipped_weights
    from planner_core.training.checkpoint import read_info

    return {m: read_info(shipped_weights(m)).weights_sha256 for m in models if m in LEARNED_IDS}


def checkpoint_goal_selections(models: Sequence[str]) -> dict[str, GoalSelection]:
    """Each shipped heatmap model's own goal rule, from its sidecar."""
    from planner_core.models.registry import shipped_weights
    from planner_core.training.checkpoint import read_info

    return {m: read_info(shipped_weights(m)).goal_selection for m in models if m in HEATMAP_IDS}
