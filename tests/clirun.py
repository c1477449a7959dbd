"""``elsync ARGS`` run in the test's own process, for the tests of bad input.

A subprocess of the CLI costs a new Python and numba's import, 0.5-1 s a call, and the bad-input tests
make dozens. ``cli.main`` in this process returns the same exit code (argparse's exits become codes here,
as ``sys.exit`` makes them for a process) and prints the same lines. The process entry itself (``python -m
elsync_rt.cli`` exiting with ``main``'s code) keeps its own tests (test_cli, test_config).
"""
from __future__ import annotations

import contextlib
import io
import subprocess

from elsync_rt.cli import main


def run_cli(*args) -> subprocess.CompletedProcess:
    """``main(args)`` with stdout and stderr captured: a ``CompletedProcess`` as ``subprocess.run`` of
    ``elsync ARGS`` with ``capture_output=True, text=True`` gives."""
    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return subprocess.CompletedProcess(["elsync", *argv], code, out.getvalue(), err.getvalue())
