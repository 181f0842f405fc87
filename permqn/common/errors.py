"""User-facing input errors.

Every problem with something the user handed us (a map file, a config, a checkpoint, a command-line
value) is raised as :class:`InputError`. ``train.py`` and ``eval.py`` catch it at the top level and
print exactly one line, ``error: FILE: PROBLEM``, exit with status 2 and leave no half-written output.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Iterator


class InputError(ValueError):
    """Bad user input, reported as one line naming the file and the problem.

    A :class:`ValueError` too, so a constructor's argument check can raise it and code that
    catches ``ValueError`` from the constructor keeps working.

    Args:
        source: the file (or option) the problem is in.
        problem: what is wrong, phrased so the user knows what to fix.
    """

    def __init__(self, source: object, problem: str):
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")

    def __reduce__(self):
        # Picklable with both arguments, so an error raised in a worker process (e.g. the
        # ablation's multiprocessing pool) reaches the parent intact.
        return (type(self), (self.source, self.problem))


@contextmanager
def cli_errors() -> Iterator[None]:
    """Turn :class:`InputError` into a one-line message on stderr and exit code 2."""
    try:
        yield
    except InputError as err:
        msg = " ".join(str(err).split())
        print(f"error: {msg}", file=sys.stderr)
        raise SystemExit(2) from None
