"""Procedural scene ids (`<family>-<NNNN>`), seed ranges and the named evaluation suites.

Seeds 0000-0999 are reserved for evaluation suites; training draws from 1000-9999 only, so no
suite scene is ever trained on.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from planner_core.runtime.command_line import close_match, did_you_mean
from planner_core.sources.scene_ids import SceneIdError  # one error type for every kind of scene id
from planner_core.sources.synthetic.families import Family
from planner_core.world.scene import Category

EVAL_SEEDS = range(0, 1000)
TRAIN_SEEDS = range(1000, 10000)
_ID_PATTERN = re.compile(r"^([a-z]+)-(\d{4})$")
_LOOSE_ID_PATTERN = re.compile(r"^([A-Za-z]+)[-_ ]?(\d{1,4})$")  # what a typo of an id looks like


class UnknownSuiteError(SceneIdError, KeyError):
    """A suite name that is not one of SUITES (also a KeyError: suites are looked up by name)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class SuiteIdError(SceneIdError):
    """A suite name where one scene id belongs (`heatviz replay paper-50`); `suite` is the name."""

    def __init__(self, suite: str) -> None:
        self.suite = suite
        super().__init__(f"{suite!r} is a suite, not a scene id: give one of its scenes, e.g. {suite_ids(suite)[0]} "
                         f"(`heatviz list --suite {suite}` lists them), or run the suite with "
                         f"`heatviz eval --suite {suite}`")


def _valid_hint() -> str:
    families = ", ".join(f.value for f in Family)
    return (f"expected <family>-<NNNN> with family one of {families} (e.g. {example_ids()[0]}); "
            f"run `heatviz list` to see them")


def suggested_scene_id(text: str) -> str | None:
    """The built-in scene id a mistyped one most likely means (`folow-3` -> `follow-0003`), or None."""
    match = _LOOSE_ID_PATTERN.match(text.strip()) if isinstance(text, str) else None
    family = close_match(match.group(1), [f.value for f in Family]) if match else None
    if family is None:
        return None
    suggestion = f"{family}-{int(match.group(2)):04d}"
    return suggestion if suggestion != text else None


def _suggestion(text: str) -> str:
    suggestion = suggested_scene_id(text)
    return f"did you mean {suggestion!r}? " if suggestion else ""


def unknown_suite_message(name: str) -> str:
    """One line for a suite name that is not one of SUITES: the valid ones, and the closest of
    them, or what a scene id given as a suite is for."""
    message = f"unknown suite {name!r}; valid suites: {', '.join(SUITES)}"
    if not isinstance(name, str):
        return message
    match = _ID_PATTERN.match(name.strip())
    if match and match.group(1) in {f.value for f in Family}:
        return (f"{message}; {name!r} is a scene id: `heatviz replay {name}` replays it, "
                f"`heatviz eval --scenes {name}` evaluates it")
    hint = did_you_mean(name, SUITES)
    return f"{message}; {hint}" if hint else message


@dataclass(frozen=True)
class SyntheticSceneId:
    family: Family
    seed: int

    def __post_init__(self) -> None:
        if not 0 <= self.seed <= 9999:
            raise SceneIdError(f"scene seed {self.seed} is outside 0000-9999; {_valid_hint()}")

    def __str__(self) -> str:
        return f"{self.family.value}-{self.seed:04d}"

    @property
    def is_training(self) -> bool:
        return is_training_seed(self.seed)


def parse_scene_id(text: str) -> SyntheticSceneId:
    """`nudge-0007` -> SyntheticSceneId(Family.NUDGE, 7); anything else raises SceneIdError."""
    if isinstance(text, str) and text.strip() in SUITES:
        raise SuiteIdError(text.strip())
    match = _ID_PATTERN.match(text.strip()) if isinstance(text, str) else None
    if match is None:
        raise SceneIdError(f"bad scene id {text!r}: {_suggestion(text)}{_valid_hint()}")
    name, digits = match.groups()
    try:
        family = Family(name)
    except ValueError:
        raise SceneIdError(f"bad scene id {text!r}: unknown family {name!r}; {_suggestion(text)}"
                           f"{_valid_hint()}") from None
    return SyntheticSceneId(family, int(digits))


def is_training_seed(seed: int) -> bool:
    return seed in TRAIN_SEEDS


def scene_id(family: Family, seed: int) -> str:
    return str(SyntheticSceneId(family, seed))


def _family_ids(family: Family, count: int, first_seed: int = 0) -> tuple[str, ...]:
    if first_seed + count > len(EVAL_SEEDS):
        raise SceneIdError(f"{count} {family.value} scenes from seed {first_seed} overrun the evaluation seeds")
    return tuple(scene_id(family, EVAL_SEEDS[first_seed + k]) for k in range(count))


# The paper's closed-loop pass/fail suite: LF 8, LC 13, INT 11, FLEX 18 (9 nudge + 9 slow leader).
_PAPER_50 = {Family.FOLLOW: 8, Family.LANECHANGE: 13, Family.INTERSECTION: 11, Family.NUDGE: 9, Family.SLOWLEAD: 9}
_COLLISION_PER_FAMILY = 200

SUITES: tuple[str, ...] = ("paper-50", "collision-1000")


def suite_ids(name: str) -> tuple[str, ...]:
    """The scene ids of a named suite, in a fixed order."""
    if name == "paper-50":
        return tuple(i for family, n in _PAPER_50.items() for i in _family_ids(family, n))
    if name == "collision-1000":
        return tuple(i for family in Family for i in _family_ids(family, _COLLISION_PER_FAMILY))
    raise UnknownSuiteError(f"{unknown_suite_message(name)}; run `heatviz list` to see them")


_EXAMPLE_SEEDS = (7, 12, 1234)


def example_ids(family: Family | None = None) -> tuple[str, ...]:
    """Example ids for `heatviz list`: a few of one family, or one per family."""
    if family is None:
        return tuple(scene_id(f, _EXAMPLE_SEEDS[0]) for f in Family)
    return tuple(scene_id(family, seed) for seed in _EXAMPLE_SEEDS)


def family_category(family: Family) -> Category:
    return family.category
