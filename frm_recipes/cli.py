"""The recipes' argument parser: bad input is one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import NoReturn

from frm_recipes.grid import LAUNCHERS
from frm_recipes.runs import CRITIC, POLICY, RECORD, missing_files


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are ``error: <message>`` and exit status 2.

    argparse prints its usage block before the message; here ``--help`` shows the usage and
    an error is the one line that names the bad argument.
    """

    def error(self, message: str) -> NoReturn:
        """Print ``error: <message>`` to stderr and exit with status 2."""
        print(f"error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def _jobs(text: str) -> int:
    try:
        jobs = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an int >= 1, got {text!r}") from None
    if jobs < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {jobs}")
    return jobs


def add_grid_arguments(parser: argparse.ArgumentParser, jobs: int, what: str = "cells") -> None:
    """``--jobs`` (>= 1), ``--launcher`` and ``--hydra`` of a grid on `frm_recipes.grid`."""
    parser.add_argument(
        "--jobs", type=_jobs, default=jobs, help=f"{what} at once (1 torch thread each if > 1)"
    )
    parser.add_argument("--launcher", default="joblib", choices=LAUNCHERS)
    parser.add_argument(
        "--hydra",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a Hydra override of the launcher (hydra.launcher.partition=cpu); repeat for more",
    )


def check_run_folders(
    parser: argparse.ArgumentParser,
    run_dirs: Iterable[Path],
    names: tuple[str, ...] = (RECORD, POLICY, CRITIC),
) -> None:
    """Exit through ``parser.error`` naming the first file of ``names`` a run folder lacks."""
    for run in run_dirs:
        for name in missing_files(run, names):
            parser.error(f"{run} has no {name}")
