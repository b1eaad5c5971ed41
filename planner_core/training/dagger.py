"""Expert relabelling (DAgger) for the learned planners, its settings and its record: roll the
model out on training scenes, label the states it visits with the rule-based expert's 2 s plan
from there, and train on them. The rollouts and labels are planner_core.training.relabel; the
fine-tuning is planner_core.training.train's.

Imitation learning only ever shows the model the expert's own states; in closed loop the model
drifts into states it never saw, and nothing taught it the way back. A round here:

1. rolls the current network out in closed loop (the shared tracker, its pure-pursuit lookahead
   `rollout_lookahead_s`, and the logged agents) on
   `scenes_per_round` training scenes, a share of them from a perturbed start
   (planner_core.simulation.perturb, the out-of-distribution starts' generator, seeded apart
   from the evaluation's);
2. at every step asks the expert (planner_core.models.expert.ExpertPlanner) what it would
   drive from the state the model is in: the expert runs beside the model for the whole run so
   its own state (lane changes under way) follows the model's drive, and every
   `step_stride`-th state becomes a sample whose future, goal and target are the expert's plan
   (planner_core.bev.targets.TargetBuilder.build's `drive`), rendered in the raster the model saw;
3. fine-tunes for `steps_per_round` steps on batches mixing the original samples with the
   relabelled ones of its stage so far (`batch_share` of each batch); with `weighted`, the
   relabelled states are drawn by the run's sampling weights (planner_core.training.sampling:
   its hard cases and turn cap, read off each state and its expert label) as the logged ones
   are, else uniformly.

Rounds come in stages (DaggerStage): a stage fine-tunes as one run of `--init-from W --epochs 0`
on the weights so far would, with a fresh optimiser at the run's learning rate, the relabelled
states of its own rounds only, its own draw and its own pull-away weight. One run of several
stages therefore gives the weights of the chain of runs that does one stage each (a test checks
it), and M3's recipe, which was first made as such a chain, is one command.

The states come from the model, the labels from the expert, never from the log: a test checks
both (tests/test_dagger.py). A state the expert cannot plan from (ExpertError: no lane near)
gives no sample and is counted. Rounds run on a checkpoint that had rounds of its own
(`--init-from WEIGHTS --epochs 0`) continue them as the next stages: the next scenes, and one
record of all the rounds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from planner_core.simulation.tracker import TrackerLimits
from planner_core.world.json_values import JSON_ABSENT

# The lookahead the shared tracker had until it was shortened to 0.6 s (README, "Why M2d failed",
# cause 10): the shipped M3's rollouts drove under it, and a sidecar without the field means it.
FIRST_LOOKAHEAD_S = 1.0


class DaggerError(ValueError):
    """DAgger settings that cannot be run."""


@dataclass(frozen=True)
class DaggerStage:
    """`rounds` fine-tuned together: a fresh optimiser, the relabelled states of these rounds
    only, drawn by the sampling weights (`weighted`) or uniformly, and the logged half of each
    batch drawn with `pull_away_weight` for pull-away samples (None: the run's
    SamplingConfig.pull_away_weight)."""

    rounds: int
    weighted: bool = False
    pull_away_weight: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.rounds, bool) or not isinstance(self.rounds, int) or self.rounds < 1:
            raise DaggerError(f"a dagger stage's rounds must be an integer >= 1, got {self.rounds!r}")
        weight = self.pull_away_weight
        if weight is not None and (isinstance(weight, bool) or not isinstance(weight, (int, float))
                                   or not math.isfinite(weight) or weight <= 0):
            raise DaggerError(f"a dagger stage's pull_away_weight must be a number > 0 or None, got {weight!r}")

    def describe(self) -> str:
        draw = "weighted draws" if self.weighted else "uniform draws"
        weight = "" if self.pull_away_weight is None else f", pull-away weight {self.pull_away_weight:g}"
        return f"{draw}{weight}"


@dataclass(frozen=True)
class DaggerConfig:
    """rounds: 0 trains without relabelling; scenes_per_round: training scenes rolled out per
    round (each round takes the next ones); perturbed_share: the share of them started from a
    perturbed pose; step_stride: every this many closed-loop steps a state is labelled;
    steps_per_round: fine-tuning steps after each round; batch_share: the share of each
    fine-tuning batch drawn from the relabelled states; weighted: draw those by the run's
    sampling weights (a sidecar without the field drew them uniformly); stages: the rounds in
    stages of their own draws (DaggerStage), their rounds adding up to `rounds`, `weighted` then
    False; () is one stage of all the rounds drawn by `weighted`; rollout_lookahead_s: the
    tracker's pure-pursuit lookahead (s of the current speed) in the rollouts, by default the
    shared tracker's own."""

    rounds: int = 0
    scenes_per_round: int = 60
    perturbed_share: float = 0.5
    step_stride: int = 5
    steps_per_round: int = 500
    batch_share: float = 0.5
    weighted: bool = field(default=False, metadata={JSON_ABSENT: False})
    stages: tuple[DaggerStage, ...] = field(default=(), metadata={JSON_ABSENT: ()})
    rollout_lookahead_s: float = field(default=TrackerLimits().lookahead_s, metadata={JSON_ABSENT: FIRST_LOOKAHEAD_S})

    def __post_init__(self) -> None:
        for name, low in (("rounds", 0), ("scenes_per_round", 1), ("step_stride", 1), ("steps_per_round", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise DaggerError(f"dagger {name} must be an integer >= {low}, got {value!r}")
        for name in ("perturbed_share", "batch_share"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise DaggerError(f"dagger {name} must lie in [0, 1], got {value!r}")
        lookahead = self.rollout_lookahead_s
        if isinstance(lookahead, bool) or not isinstance(lookahead, (int, float)) or not math.isfinite(lookahead) \
                or lookahead <= 0:
            raise DaggerError(f"dagger rollout_lookahead_s must be a number of seconds > 0, got {lookahead!r}")
        if self.stages:
            if not all(isinstance(s, DaggerStage) for s in self.stages):
                raise DaggerError(f"dagger stages must be DaggerStages, got {self.stages!r}")
            if sum(s.rounds for s in self.stages) != self.rounds:
                raise DaggerError(f"dagger stages add up to {sum(s.rounds for s in self.stages)} rounds, "
                                  f"not the {self.rounds} of rounds")
            if self.weighted:
                raise DaggerError("dagger weighted is for one stage of all the rounds; with stages, give each "
                                  "DaggerStage its weighted")

    def plan(self) -> tuple[DaggerStage, ...]:
        """The stages the rounds run in; () when there are no rounds."""
        if self.stages:
            return self.stages
        return (DaggerStage(self.rounds, self.weighted),) if self.rounds else ()


NO_DAGGER = DaggerConfig()


@dataclass(frozen=True)
class DaggerRound:
    """What one round did: the scenes rolled out (seeds) and how many from a perturbed start,
    the states labelled, the states the expert could not plan from, the median distance between
    the model's and the expert's goals over the labelled states (how far the model's choice was
    from the expert's where the model drove), the fine-tuning steps, whether its relabelled
    states were drawn by the sampling weights, the round's wall time, its stage (0-based, over
    all the rounds so far) and the pull-away weight its samples were drawn with (None: in a
    sidecar from before stages, or a run without sampling weights)."""

    index: int
    scene_seeds: tuple[int, ...]
    perturbed_starts: int
    states: int
    expert_refusals: int
    goal_disagreement_median_m: float
    steps: int
    wall_time_s: float
    weighted: bool = field(default=False, metadata={JSON_ABSENT: False})
    stage: int | None = field(default=None, metadata={JSON_ABSENT: None})
    pull_away_weight: float | None = field(default=None, metadata={JSON_ABSENT: None})


@dataclass(frozen=True)
class DaggerRecord:
    config: DaggerConfig
    rounds: tuple[DaggerRound, ...] = ()


def _settings(config: DaggerConfig) -> DaggerConfig:
    """What a continuation must share with its start: all but the count of rounds and their
    stages, whose draws each round records for itself (DaggerRound.weighted, pull_away_weight)."""
    return dataclasses.replace(config, rounds=0, weighted=False, stages=())


def stages_of(rounds: tuple[DaggerRound, ...]) -> tuple[DaggerStage, ...]:
    """The stages `rounds` ran in, read off their records: consecutive rounds of one stage index
    (or, in a sidecar from before stages, of one draw)."""
    stages: list[DaggerStage] = []
    last = None
    for r in rounds:
        key = (r.stage, r.weighted, r.pull_away_weight)
        if key == last:
            stages[-1] = dataclasses.replace(stages[-1], rounds=stages[-1].rounds + 1)
        else:
            stages.append(DaggerStage(1, r.weighted, r.pull_away_weight))
        last = key
    return tuple(stages)


def earlier_rounds(start: DaggerRecord | None, config: DaggerConfig, start_name: str) -> tuple[DaggerRound, ...]:
    """The rounds a run that starts from a checkpoint (`start_name`, its record `start`) and runs
    `config`'s rounds continues: the start's own, so that the new rounds take the training scenes
    after them and the new sidecar lists them all; () when this run relabels nothing or the
    start has no rounds. A continuation with other settings would not be the recipe of its
    record: DaggerError. The relabelled states of the earlier rounds are not kept in a checkpoint,
    so a continuation fine-tunes on its own rounds' states (and the logged samples) only."""
    if start is None or not start.rounds or not config.rounds:
        return ()
    if _settings(start.config) != _settings(config):
        theirs = ", ".join(f"{k} {v}" for k, v in vars(_settings(start.config)).items()
                           if k not in ("rounds", "weighted"))
        raise DaggerError(f"{start_name} ran {len(start.rounds)} DAgger rounds with {theirs}; "
                          f"continue them with the same settings or start from weights without rounds")
    return start.rounds


def record_of(config: DaggerConfig, rounds: tuple[DaggerRound, ...]) -> DaggerRecord:
    """The record of `rounds` (a start's, then this run's) run with `config`'s settings: the
    count of rounds done, and the stages and draws they ran in as the rounds recorded them."""
    if not rounds:
        return DaggerRecord(config, ())
    return DaggerRecord(dataclasses.replace(config, rounds=len(rounds), weighted=False, stages=stages_of(rounds)),
                        rounds)
