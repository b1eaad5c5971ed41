"""What the command lines (`heatviz`, `heatviz train`, `heatviz eval`) share: a usage error is
one line on stderr, exit status 2, naming the problem and where the valid choices are listed."""

from __future__ import annotations

import argparse
from typing import NoReturn

EXIT_DATA = 1  # a file or checkpoint that cannot be used
EXIT_USAGE = 2  # an argument that cannot be used


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse's parser, whose errors are one line (argparse prints the usage block first)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")
