"""Messages and flags as a new user meets them (issue 20, item 12): typos get the closest valid
name, a suite given where a scene id belongs says which command runs suites, `--save` into a
folder, one `heatviz <command>:` prefix on every error, one flag vocabulary (`--models`, with
`--planner` / `--compare` kept as aliases), progress bars that write lines off a terminal, and
the GUI's numbers without float noise."""

from __future__ import annotations

import io
import re
import socket
import time

import pytest

from heatviz import cli
from heatviz.formatting import format_goal, format_number, format_point
from planner_core.runtime.progress import INTERVAL_ENV, NON_TTY_INTERVAL_S, LineWriter, progress_bar

NO_OUTPUT = ["--no-save", "--viewer", "none", "--no-progress"]


def run(argv: list[str], capsys) -> tuple[int, list[str], str]:
    """`heatviz <argv>` in this process: its exit status, its stderr lines and its stdout."""
    try:
        code = cli.main(argv)
    except SystemExit as exit_:  # argparse
        code = exit_.code
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines(), captured.out


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# --- did you mean ------------------------------------------------------------------------------


@pytest.mark.parametrize("typo, meant", [("folow-0003", "follow-0003"), ("follow-12", "follow-0012"),
                                         ("Nudge-0007", "nudge-0007"), ("slowled-0002", "slowlead-0002")])
def test_a_mistyped_scene_id_suggests_the_id_it_most_likely_means(typo, meant, capsys):
    code, err, _ = run(["replay", typo, *NO_OUTPUT], capsys)
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"heatviz replay: error: bad scene id {typo!r}: ")
    assert f"did you mean {meant!r}?" in err[0]
    assert "family one of follow, lanechange, intersection, nudge, slowlead" in err[0]


def test_a_scene_id_far_from_every_family_gets_no_guess(capsys):
    code, err, _ = run(["replay", "bogus-0001", *NO_OUTPUT], capsys)
    assert code == 2 and len(err) == 1 and "did you mean" not in err[0], err
    assert "unknown family 'bogus'" in err[0]


@pytest.mark.parametrize("argv, expected", [
    (["replay", "follow-0001", "--models", "M2x", *NO_OUTPUT],
     ("heatviz replay: error: unknown planner 'M2x'; valid planners: log, expert, M0, M1, M2a, M2b, M2c, M2d, "
      "M3, M2d-prev; did you mean 'M2d'?")),
    (["replay", "follow-0001", "--planner", "exprt", *NO_OUTPUT],
     ("heatviz replay: error: unknown planner 'exprt'; valid planners: log, expert, M0, M1, M2a, M2b, M2c, M2d, "
      "M3, M2d-prev; did you mean 'expert'?")),
    (["eval", "--models", "m2c", "--scenes", "follow-0000"],
     ("heatviz eval: error: unknown model 'm2c'; valid models: log, expert, M0, M1, M2a, M2b, M2c, M2d, M3, "
      "M2d-prev; did you mean 'M2c'?")),
    (["train", "M2"],
     ("heatviz train: error: argument model_id: invalid choice: 'M2' (choose from 'M0', 'M1', 'M2a', 'M2b', 'M2c', "
      "'M2d', 'M3'); did you mean 'M2d'? (see heatviz train --help)")),
])
def test_a_mistyped_model_id_suggests_the_closest_planner(argv, expected, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err, _ = run(argv, capsys)
    assert (code, err) == (2, [expected])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, expected", [
    (["replay", "follow-0001", "--channels", "composit"],
     ("heatviz replay: error: argument --channels: invalid choice: 'composit' (choose from 'composite', 'all', "
      "'none'); did you mean 'composite'? (see heatviz replay --help)")),
    (["list", "--suite", "paper50"],
     "heatviz list: error: unknown suite 'paper50'; valid suites: paper-50, collision-1000; did you mean 'paper-50'?"),
    (["eval", "--models", "log", "--suite", "colision-1000"],
     ("heatviz eval: error: unknown suite 'colision-1000'; valid suites: paper-50, collision-1000; "
      "did you mean 'collision-1000'?")),
])
def test_a_mistyped_command_choice_or_suite_suggests_the_valid_one(argv, expected, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err, _ = run(argv, capsys)
    assert (code, err) == (2, [expected])


def test_a_mistyped_subcommand_suggests_the_closest_command(capsys):
    code, err, _ = run(["replya", "follow-0001"], capsys)
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("heatviz: error: argument COMMAND: invalid choice: 'replya' (choose from 'list', "
                             "'replay', 'view', 'train', 'eval', 'inspect', 'explore'")
    assert err[0].endswith("); did you mean 'replay'? (see heatviz --help)")


def test_a_choice_far_from_every_valid_one_lists_them_without_a_guess(capsys):
    code, err, _ = run(["replay", "follow-0001", "--agents", "xyzzy", *NO_OUTPUT], capsys)
    assert code == 2 and err == [("heatviz replay: error: argument --agents: invalid choice: 'xyzzy' "
                                  "(choose from 'log', 'reactive') (see heatviz replay --help)")]


# --- a suite where a scene id belongs, and the other way round ----------------------------------


@pytest.mark.parametrize("command, extra", [("replay", NO_OUTPUT), ("inspect", ["--frame", "3", "--out", "f.png"]),
                                            ("explore", ["--port", "{port}"])])
def test_a_suite_given_for_a_scene_says_the_command_takes_a_scene_id_and_eval_runs_suites(command, extra, capsys,
                                                                                          tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err, _ = run([command, "paper-50", *(a.format(port=free_port()) for a in extra)], capsys)
    assert code == 2
    assert err == [(f"heatviz {command}: error: {command} takes one scene id (e.g. follow-0000), not the suite "
                    "'paper-50'; `heatviz eval --suite paper-50` runs a suite (`heatviz list --suite paper-50` lists "
                    "its scene ids)")]
    assert list(tmp_path.iterdir()) == []


def test_a_planner_id_given_for_the_scene_says_the_scene_comes_first(capsys):
    code, err, _ = run(["replay", "M2d", *NO_OUTPUT], capsys)
    assert (code, err) == (2, [("heatviz replay: error: replay takes a scene id first, then the planners: 'M2d' is a "
                                "planner id; e.g. heatviz replay follow-0000 --models M2d")])


@pytest.mark.parametrize("argv, expected", [
    (["eval", "paper-50"], ("heatviz eval: error: eval takes flags, not 'paper-50': pass it as --suite paper-50 "
                            "(e.g. heatviz eval --models M2d --suite paper-50; see heatviz eval --help)")),
    (["eval", "M2d"], ("heatviz eval: error: eval takes flags, not 'M2d': pass it as --models M2d "
                       "(e.g. heatviz eval --models M2d --suite paper-50; see heatviz eval --help)")),
    (["eval", "--models", "log", "--scenes", "paper-50"],
     ("heatviz eval: error: 'paper-50' is a suite, not a scene id: run it with --suite paper-50 (--scenes takes "
      "scene ids, e.g. follow-0000)")),
    (["eval", "--models", "log", "--suite", "nudge-0003"],
     ("heatviz eval: error: unknown suite 'nudge-0003'; valid suites: paper-50, collision-1000; 'nudge-0003' is a "
      "scene id: `heatviz replay nudge-0003` replays it, `heatviz eval --scenes nudge-0003` evaluates it")),
    (["list", "--suite", "follow-0001"],
     ("heatviz list: error: unknown suite 'follow-0001'; valid suites: paper-50, collision-1000; 'follow-0001' is a "
      "scene id: `heatviz replay follow-0001` replays it, `heatviz eval --scenes follow-0001` evaluates it")),
])
def test_eval_and_list_say_which_flag_takes_a_suite_and_which_a_scene(argv, expected, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err, _ = run(argv, capsys)
    assert (code, err) == (2, [expected])
    assert list(tmp_path.iterdir()) == []


# --- --save into a folder ---------------------------------------------------------------------


def test_save_into_an_existing_folder_names_the_file_as_the_default_does(tmp_path):
    now = 1_750_000_000.0
    expected = tmp_path / f"follow-0001-M2d-{time.strftime('%Y%m%d-%H%M%S', time.localtime(now))}.rrd"
    assert cli.save_path_of(str(tmp_path), "follow-0001", ["M2d"], now) == expected
    assert cli.save_path_of(f"{tmp_path}/", "follow-0001", ["M2d"], now) == expected
    assert cli.save_path_of(str(tmp_path / "mine.rrd"), "follow-0001", ["M2d"], now) == tmp_path / "mine.rrd"


def test_save_into_a_folder_that_is_missing_or_a_file_is_one_clear_error(tmp_path):
    with pytest.raises(cli.CliError, match=r"cannot save into '.*/missing/': folder '.*/missing' does not exist; "
                                           r"create it or give a file name ending in \.rrd"):
        cli.save_path_of(f"{tmp_path}/missing/", "follow-0001", ["log"], 0.0)
    (tmp_path / "notes").write_text("")
    with pytest.raises(cli.CliError, match=r"'.*/notes' is a file, not a folder"):
        cli.save_path_of(f"{tmp_path}/notes/", "follow-0001", ["log"], 0.0)
    with pytest.raises(cli.CliError, match=r"--save path must end in \.rrd, got '.*/notes' \(or give a folder"):
        cli.save_path_of(f"{tmp_path}/notes", "follow-0001", ["log"], 0.0)


def test_a_tiny_replay_saved_into_a_folder_writes_one_recording_inside_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "out"
    folder.mkdir()
    code, err, out = run(["replay", "follow-0001", "--models", "log", "--steps", "3", "--channels", "none",
                          "--save", f"{folder}/", "--viewer", "none", "--no-progress"], capsys)
    assert code == 0, err
    (written,) = folder.iterdir()
    assert re.fullmatch(r"follow-0001-log-\d{8}-\d{6}\.rrd", written.name) and written.stat().st_size > 0
    assert "saved" in out and f" to {written}\n" in out
    assert not (tmp_path / "recordings").exists()  # not the default folder


# --- one prefix -------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [
    ["list", "--suite", "nope"],
    ["replay", "bogus-0001", *NO_OUTPUT],
    ["replay", "follow-0001", "--steps", "0", *NO_OUTPUT],  # argparse's own error
    ["replay", "follow-0001", "--save", "out.txt", "--viewer", "none", "--no-progress"],
    ["inspect", "bogus-0001", "--frame", "1", "--out", "f.png"],
    ["explore", "bogus-0001", "--port", "{port}"],
    ["view", "missing.rrd", "--viewer", "none"],
    ["eval", "--models", "M9"],
    ["train", "M2d", "--width", "0"],
], ids=lambda argv: " ".join(argv[:2]))
def test_every_command_starts_its_error_with_heatviz_and_its_own_name(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err, _ = run([a.format(port=free_port()) for a in argv], capsys)
    assert code in (1, 2) and len(err) == 1, err
    assert err[0].startswith(f"heatviz {argv[0]}: error: "), err


# --- one flag vocabulary ----------------------------------------------------------------------


@pytest.mark.parametrize("command", ["replay", "explore"])
def test_planner_and_compare_are_aliases_of_models(command):
    parser = cli.build_parser()

    def models(*flags: str) -> list[str]:
        return parser.parse_args([command, "follow-0001", *flags]).models

    assert models() == ["M2d"]
    assert models("--planner", "log") == models("--models", "log") == ["log"]
    assert models("--compare", "M0", "M2d") == models("--models", "M0", "M2d") == ["M0", "M2d"]


def test_models_and_its_alias_together_are_refused(capsys):
    code, err, _ = run(["replay", "follow-0001", "--models", "M2d", "--planner", "log", *NO_OUTPUT], capsys)
    assert (code, err) == (2, [("heatviz replay: error: argument --planner: not allowed with argument --models "
                                "(see heatviz replay --help)")])


def test_replay_help_names_models_and_its_aliases(capsys):
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["replay", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--models PLANNER [PLANNER ...]" in text and "(aliases: --planner ID, --compare ID ...)" in text
    assert "--planner PLANNER" not in text and "--compare PLANNER" not in text  # aliases, not options of their own


def test_a_planner_named_twice_names_the_models_flag(capsys):
    code, err, _ = run(["replay", "follow-0001", "--compare", "log", "log", *NO_OUTPUT], capsys)
    assert (code, err) == (2, ["heatviz replay: error: --models names a planner twice: log log"])


# --- progress off a terminal ------------------------------------------------------------------


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_progress_is_newline_terminated_lines_without_carriage_returns(monkeypatch):
    monkeypatch.setenv(INTERVAL_ENV, "0")  # every update a line
    log = io.StringIO()
    for _ in progress_bar(range(4), total=4, desc="eval", unit="scene", stream=log, leave=False):
        pass
    text = log.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert [re.search(r"\| (\d)/4 ", line).group(1) for line in lines[:5]] == ["0", "1", "2", "3", "4"]
    assert all(line.startswith("eval: ") and line == line.rstrip() for line in lines)
    assert lines[-1].startswith("eval: 100%|##########| 4/4 ")  # kept at the end, though leave=False


def test_off_a_terminal_progress_draws_a_line_every_few_seconds_not_every_update(monkeypatch):
    monkeypatch.delenv(INTERVAL_ENV, raising=False)
    assert NON_TTY_INTERVAL_S >= 5.0
    log = io.StringIO()
    bar = progress_bar(total=10_000, desc="training M2d", unit="step", stream=log)
    for _ in range(10_000):
        bar.update()
    bar.close()
    lines = log.getvalue().splitlines()
    assert len(lines) <= 3 and "0/10000" in lines[0] and "10000/10000" in lines[-1], lines


def test_on_a_terminal_progress_is_tqdm_as_before(monkeypatch):
    monkeypatch.setenv(INTERVAL_ENV, "0")
    screen = Terminal()
    for _ in progress_bar(range(3), total=3, desc="replay", stream=screen, mininterval=0):
        pass
    assert screen.getvalue().count("\r") >= 3  # redrawn in place


def test_no_progress_draws_nothing(monkeypatch):
    log = io.StringIO()
    for _ in progress_bar(range(3), total=3, stream=log, disable=True):
        pass
    assert log.getvalue() == ""


def test_the_line_writer_turns_each_redraw_into_one_line_and_drops_blank_and_repeated_ones():
    log = io.StringIO()
    writer = LineWriter(log)
    writer.write("\reval:  50%|#    | 1/2   ")
    writer.write("\reval:  50%|#    | 1/2")
    writer.write("\r      \r")
    writer.write("\reval: 100%|##| 2/2\n")
    assert log.getvalue() == "eval:  50%|#    | 1/2\neval: 100%|##| 2/2\n"


# --- numbers in the GUI -----------------------------------------------------------------------


@pytest.mark.parametrize("value, decimals, sign, expected", [
    (6.81e-16, 2, False, "0.00"),  # a zero route distance, as float noise
    (-6.81e-16, 2, False, "0.00"),
    (-0.004, 2, False, "0.00"),  # never -0.00
    (-0.006, 2, False, "-0.01"),
    (12.3456, 2, False, "12.35"),
    (0.98765, 3, False, "0.988"),
    (3, 2, False, "3"),  # a count stays whole
    (None, 2, False, "n/a"),
    (float("nan"), 2, False, "n/a"),
    (float("inf"), 2, False, "inf"),
    (1.5, 1, True, "+1.5"),
    (-1.5, 1, True, "-1.5"),
    (-0.01, 1, True, "0.0"),
    (4.6, 0, True, "+5"),
])
def test_format_number_rounds_to_fixed_places_without_float_noise(value, decimals, sign, expected):
    assert format_number(value, decimals, sign=sign) == expected


def test_a_goal_is_written_in_metres_of_the_ego_frame_beside_its_pixel():
    assert format_point((12.04, -1e-15)) == "(12.0, 0.0)"
    assert format_goal((12.04, -1e-15), (40.4, 63.6)) == "(12.0, 0.0) m ahead/left, pixel (40, 64)"
    assert format_goal((9.0, -2.0)) == "(9.0, -2.0) m ahead/left"
