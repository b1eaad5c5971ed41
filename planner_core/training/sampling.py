"""The training sampler's draw weights and the mix of draws they give (issue 17, item 4).

`draw_weights` turns a sample set's arrays into one weight per sample: the larger of its turn
class's weight and its hard-case factor (never their product, so that no sample weighs more than
the largest single factor). Turn classes (planner_core.training.samples.turn_class) are weighted
against going straight, as the method says, but capped: full equalisation (the rule before,
TurnWeighting.EQUALISE) sent 72% of the draws to the few turning samples of intersection
scenes, each drawn 15-25 times an epoch, and starved every other family; no weighting at all
lost intersections in a fine-tune. Interaction, overtake and red-light frames
(planner_core.training.hard_cases) are up-weighted by a factor.

`SampleMix` is what an epoch's draws hold, in expectation: the share of draws per family, per
turn class, of interaction, overtake and red-light frames, and the draws' median ego speed.
`heatviz train` prints it (`format_mix`) and saves it in the checkpoint's sidecar.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from planner_core.sources.synthetic.families import Family
from planner_core.training.hard_cases import pull_away
from planner_core.training.samples import SampleSet, TurnClass


class SamplingError(ValueError):
    """Sampling settings or sample arrays that cannot be weighted."""


class TurnWeighting(enum.Enum):
    NONE = "none"  # every turn class weighs as much as going straight
    CAPPED = "capped"  # a class weighs straight count / class count, at most turn_cap
    EQUALISE = "equalise"  # straight / left / right drawn equally often (the rule before issue 17)


@dataclass(frozen=True)
class SamplingConfig:
    """How the training sampler weights a sample (see draw_weights). turn_cap: under CAPPED, the
    most a turn class's sample weighs against a straight one. interaction_weight /
    overtake_weight / red_light_weight: the weight of an interaction / overtake / red-light
    frame against a plain straight one (a sample with several reasons gets the largest of their
    weights, not the product).

    Defaults: turns capped at 4x, the issue's figure. Hard cases 3x: on the recipe's 500
    training scenes they are one frame in ten (7.1% interaction, mostly nudge frames with the
    parked car ahead; 2.9% overtake, the passes of slowlead scenes), and 3x gives them about a
    quarter of the draws (16.9% and 6.7%), each drawn about 2.3 times an epoch, a capped turn
    sample about 3 times: often enough to matter, too few repeats to be learnt by heart (the
    equalised turns were drawn up to 29 times an epoch). These figures predate the red-light
    flag. Red-light frames (approaching a red or yellow light, or standing at it) are up-weighted
    3x too: M2d runs red lights in closed loop, and they are the frames that teach the braking.
    `python -m benchmarks.training_mix` prints the figures, red-light frames included.

    A sidecar written before the red-light flag has no red_light_weight: it reads as 1.0 (the
    "json_absent" metadata, planner_core.world.json_values.from_json_value), as those checkpoints did
    not up-weight red-light frames; the default 3.0 is for new training runs.

    pull_away_weight: the weight of a pull-away sample (hard_cases.pull_away: a slow ego whose
    label accelerates it); 1 (the default, as every shipped recipe) leaves them as they are."""

    turns: TurnWeighting = TurnWeighting.CAPPED
    turn_cap: float = 4.0
    interaction_weight: float = 3.0
    overtake_weight: float = 3.0
    red_light_weight: float = field(default=3.0, metadata={"json_absent": 1.0})
    pull_away_weight: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.turns, TurnWeighting):
            raise SamplingError(f"turns must be one of {[w.value for w in TurnWeighting]}, got {self.turns!r}")
        for name in ("turn_cap", "interaction_weight", "overtake_weight", "red_light_weight", "pull_away_weight"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or not 1.0 <= value <= 100.0:
                raise SamplingError(f"{name} must be a number in [1, 100], got {value!r}")


HARD_CASE_SAMPLING = SamplingConfig()
EQUALISED_SAMPLING = SamplingConfig(TurnWeighting.EQUALISE, interaction_weight=1.0, overtake_weight=1.0,
                                    red_light_weight=1.0)


# --- weights ----------------------------------------------------------------------------------------


def turn_class_weights(turn: np.ndarray, config: SamplingConfig) -> np.ndarray:
    """(3,) the weight of one sample of each TurnClass, a straight sample weighing 1 (where the
    set has straight samples; without any, every class weighs 1). Classes without samples weigh 1."""
    counts = np.bincount(np.asarray(turn, np.int64), minlength=3).astype(np.float64)
    weights = np.ones(3)
    present = counts > 0
    if config.turns is TurnWeighting.NONE or counts[TurnClass.STRAIGHT] == 0:
        return weights
    weights[present] = counts[TurnClass.STRAIGHT] / counts[present]  # EQUALISE: equal mass per class
    if config.turns is TurnWeighting.CAPPED:
        weights = np.minimum(weights, config.turn_cap)
    return weights


def draw_weights(turn: np.ndarray, interaction: np.ndarray, overtake: np.ndarray, red_light: np.ndarray,
                 config: SamplingConfig, pulling_away: np.ndarray | None = None) -> np.ndarray:
    """(N,) float64 weight of each sample: turn (N,) TurnClass, interaction, overtake, red_light
    and pulling_away (N,) bool (None: no sample is). weight = max(turn_class_weights[turn],
    interaction_weight if interaction, overtake_weight if overtake, red_light_weight if
    red_light, pull_away_weight if pulling_away)."""
    turn = np.asarray(turn, np.int64)
    interaction, overtake = np.asarray(interaction, bool), np.asarray(overtake, bool)
    red_light = np.asarray(red_light, bool)
    if not (turn.ndim == 1 and interaction.shape == overtake.shape == red_light.shape == turn.shape):
        raise SamplingError(f"turn, interaction, overtake and red_light must be (N,) alike, got {turn.shape}, "
                            f"{interaction.shape}, {overtake.shape}, {red_light.shape}")
    if turn.size and not ((turn >= 0) & (turn <= 2)).all():
        raise SamplingError("turn holds values that are not turn classes (0, 1, 2)")
    pulling_away = np.zeros(turn.shape, bool) if pulling_away is None else np.asarray(pulling_away, bool)
    if pulling_away.shape != turn.shape:
        raise SamplingError(f"pulling_away must be (N,) as turn, got {pulling_away.shape}")
    hard = np.maximum.reduce([np.where(interaction, config.interaction_weight, 0.0),
                              np.where(overtake, config.overtake_weight, 0.0),
                              np.where(red_light, config.red_light_weight, 0.0),
                              np.where(pulling_away, config.pull_away_weight, 0.0)])
    return np.maximum(turn_class_weights(turn, config)[turn], hard)


def weights_of(samples: SampleSet, config: SamplingConfig | None) -> np.ndarray:
    """draw_weights of a sample set; None: every sample weighs 1 (each drawn once an epoch)."""
    if config is None:
        return np.ones(len(samples))
    return draw_weights(samples.turn, samples.interaction, samples.overtake, samples.red_light, config,
                        pull_away(samples.speed, samples.waypoints))


# --- the mix ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MixShare:
    """One part of the training samples: how many samples it has and its expected share of draws."""

    name: str
    samples: int
    share: float


@dataclass(frozen=True)
class SampleMix:
    """The expected mix of an epoch's draws over `num_samples` samples: per family (Family
    order), per turn class (TurnClass order), interaction, overtake and red-light frames; the
    median ego speed of the draws and of the samples themselves (m/s). red_light is None in the
    sidecars written before the red-light flag (their mix did not count those frames)."""

    num_samples: int
    families: tuple[MixShare, ...]
    turns: tuple[MixShare, ...]
    interaction: MixShare
    overtake: MixShare
    median_speed_mps: float
    sample_median_speed_mps: float
    red_light: MixShare | None = None
    pull_away: MixShare | None = None


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The smallest value at which the cumulative weight of the sorted values reaches half the total."""
    order = np.argsort(values, kind="stable")
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def sample_mix(family: np.ndarray, turn: np.ndarray, interaction: np.ndarray, overtake: np.ndarray,
               red_light: np.ndarray, speed: np.ndarray, weights: np.ndarray,
               pulling_away: np.ndarray | None = None) -> SampleMix:
    """The mix of draws with probability proportional to `weights` (N,): family (N,) index into
    Family, turn (N,) TurnClass, interaction, overtake and red_light (N,) bool, speed (N,) m/s."""
    family, turn = np.asarray(family, np.int64), np.asarray(turn, np.int64)
    interaction, overtake = np.asarray(interaction, bool), np.asarray(overtake, bool)
    red_light = np.asarray(red_light, bool)
    speed, weights = np.asarray(speed, np.float64), np.asarray(weights, np.float64)
    n = len(weights)
    if n == 0 or not all(a.shape == (n,) for a in (family, turn, interaction, overtake, red_light, speed)):
        raise SamplingError("the mix needs at least one sample and (N,) arrays alike")
    if not (np.isfinite(weights).all() and (weights >= 0).all() and weights.sum() > 0):
        raise SamplingError("weights must be finite, >= 0 and not all 0")
    p = weights / weights.sum()

    def part(name: str, mask: np.ndarray) -> MixShare:
        return MixShare(name, int(mask.sum()), round(float(p[mask].sum()), 6))

    return SampleMix(
        num_samples=n,
        families=tuple(part(f.value, family == i) for i, f in enumerate(Family)),
        turns=tuple(part(name, turn == i) for i, name in enumerate(TurnClass.NAMES)),
        interaction=part("interaction", interaction), overtake=part("overtake", overtake),
        red_light=part("red_light", red_light),
        pull_away=None if pulling_away is None else part("pull_away", np.asarray(pulling_away, bool)),
        median_speed_mps=round(weighted_median(speed, weights), 3),
        sample_median_speed_mps=round(float(np.median(speed)), 3),
    )


def sample_families(samples: SampleSet) -> np.ndarray:
    """(N,) each sample's family as an index into Family, from the scene seeds of its refs."""
    order = {f: i for i, f in enumerate(Family)}
    by_seed = {ref.seed: order[ref.family] for ref in samples.refs}
    seeds, inverse = np.unique(np.asarray(samples.scene), return_inverse=True)
    return np.array([by_seed[int(s)] for s in seeds], np.int64)[inverse]


def mix_of(samples: SampleSet, weights: np.ndarray) -> SampleMix:
    return sample_mix(sample_families(samples), samples.turn, samples.interaction, samples.overtake,
                      samples.red_light, samples.speed, weights, pull_away(samples.speed, samples.waypoints))


def format_mix(mix: SampleMix, title: str = "training mix") -> str:
    """A short table: each part's samples, its share of the samples and of the draws."""
    lines = [f"{title} ({mix.num_samples} samples; share of samples -> expected share of draws)"]
    hard = tuple(p for p in (mix.interaction, mix.overtake, mix.red_light, mix.pull_away) if p is not None)
    groups = (("family", mix.families), ("turn", mix.turns), ("hard case", hard))
    for group, parts in groups:
        for part in parts:
            lines.append(f"  {group:<9} {part.name:<12} {part.samples:>7}  {part.samples / mix.num_samples:6.1%}"
                         f" -> {part.share:6.1%}")
    lines.append(f"  median ego speed {mix.sample_median_speed_mps:.1f} m/s -> {mix.median_speed_mps:.1f} m/s")
    return "\n".join(lines)
