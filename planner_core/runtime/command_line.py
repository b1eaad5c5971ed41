"""What the command lines (`heatviz`, `heatviz train`, `heatviz eval`) share: a usage error is
one line on stderr, exit status 2, naming the problem and where the valid choices are listed."""

from __future__ import annotations

import argparse
import difflib
from collections.abc import Iterable
from typing import NoReturn

EXIT_DATA = 1  # a file or checkpoint that cannot be used
EXIT_USAGE = 2  # an argument that cannot be used


def close_match(word: str, choices: Iterable[str]) -> str | None:
    """The one of `choices` closest to `word` (a typo's likely meaning; case ignored), or None
    when none is close (difflib's ratio below 0.6)."""
    by_lower: dict[str, str] = {}
    for choice in choices:
        by_lower.setdefault(str(choice).lower(), str(choice))
    found = difflib.get_close_matches(str(word).lower(), list(by_lower), n=1)
    return by_lower[found[0]] if found else None


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """"did you mean 'X'?" for the choice closest to `word`, or "" when none is close."""
    match = close_match(word, choices)
    return f"did you mean {match!r}?" if match is not None and match != word else ""


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse's parser, whose errors are one line (argparse prints the usage block first) and
    whose invalid choices (a subcommand, a --channels mode...) add the closest valid one."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")

    def _check_value(self, action: argparse.Action, value) -> None:
        try:
            super()._check_value(action, value)
        except argparse.ArgumentError as exc:
            choices = action.choices if isinstance(value, str) and action.choices else ()
            hint = did_you_mean(value, choices)
            if not hint:
                raise
            raise argparse.ArgumentError(action, f"{exc.message}; {hint}") from None


def agent_threshold_arg(text: str) -> float:
    """`--agent-threshold`: a number in [-1, 1] (argparse type; see sources.check_agent_threshold)."""
    from planner_core.sources.scene_ids import AGENT_THRESHOLD_RANGE

    low, high = AGENT_THRESHOLD_RANGE
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is None or not low <= value <= high:  # NaN fails the comparison too
        raise argparse.ArgumentTypeError(f"expected a label probability threshold in [{low:g}, {high:g}] "
                                         f"(-1 keeps every agent), got {text!r}")
    return value


AGENT_THRESHOLD_HELP = ("Lyft logs: keep an agent where its label probabilities over the known classes sum above this, "
                        "as L5Kit's filter_agents_threshold (default 0.5; -1 keeps every agent)")


def add_driving_flags(parser: argparse.ArgumentParser) -> None:
    """--ego-model and the heatmap models' goal selection (--goal-blur, --goal-reachable,
    --goal-hysteresis, --goal-subpixel), shared by the commands that drive planners in closed loop."""
    parser.add_argument("--ego-model", choices=["tracker", "tracker-heading", "waypoint", "ideal"], default="tracker",
                        help="how a learned planner's plan moves the ego: the shared tracker (default; pure pursuit "
                             "and a speed profile within limits), the tracker with its speed from the plan's progress "
                             "along its headings rather than its arc length (an option: sideways drift of a stop plan "
                             "is then no speed), landing on the first waypoint where a kinematic bicycle can (before "
                             "the tracker), or landing on it whatever it is")
    parser.add_argument("--goal-blur", type=float, default=None, metavar="PX",
                        help="heatmap models: blur the heatmap by a Gaussian of this sigma before the argmax; 0 is the "
                             "paper's plain argmax. Without any --goal-* flag each checkpoint picks its goal by its own "
                             "rule, named in its sidecar: the argmax for M2a-M2d, a 1-px blur and the sub-pixel peak for M3")
    parser.add_argument("--goal-reachable", action="store_true", default=None,
                        help="heatmap models: only goals the ego can reach in 2 s from its speed")
    parser.add_argument("--goal-hysteresis", type=float, default=None, metavar="F",
                        help="heatmap models: keep last step's goal while its score is within this fraction of the "
                             "best (default 0)")
    parser.add_argument("--goal-subpixel", action="store_true", default=None,
                        help="heatmap models: refine the chosen pixel to the heatmap's sub-pixel peak")


GOAL_FLAGS = ("goal_blur", "goal_reachable", "goal_hysteresis", "goal_subpixel")


def goal_selection_of(args: argparse.Namespace):
    """The GoalSelection of the parsed --goal-* flags, or None where none was given (each
    checkpoint's own rule); raises GoalSelectionError (a ValueError)."""
    from planner_core.models.goal_selection import GoalSelection

    if all(getattr(args, name, None) is None for name in GOAL_FLAGS):
        return None
    return GoalSelection(blur_sigma_px=args.goal_blur or 0.0, reachable=bool(args.goal_reachable),
                         hysteresis=args.goal_hysteresis or 0.0, subpixel=bool(args.goal_subpixel))
