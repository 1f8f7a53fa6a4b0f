"""The recipes' argument parser: bad input is one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are ``error: <message>`` and exit status 2.

    argparse prints its usage block before the message; here ``--help`` shows the usage and
    an error is the one line that names the bad argument.
    """

    def error(self, message: str) -> NoReturn:
        """Print ``error: <message>`` to stderr and exit with status 2."""
        print(f"error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)
