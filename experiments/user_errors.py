"""User errors of the command-line entry points: one line on stderr, exit status 2, no traceback.

Every entry point (train, evaluate, visualize, build_dataset, score) runs its `main` through `cli_main`, which
turns the exceptions that mean "bad input" (a config value, an episode file, a checkpoint, a path) into
`error: <message>` and status 2. Any other exception is a bug and keeps its traceback. The checks raising
them run before anything is built or compiled (see `check_output_dir`).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Callable

from envs_mjx.dataset import DatasetError
from envs_mjx.episodes_io import EpisodeFormatError
from p3nav_jax.checkpoint import CheckpointError

from .configs import ConfigError

__all__ = ["UserError", "USER_ERRORS", "one_line", "cli_main", "check_output_dir", "check_input_path"]


class UserError(ValueError):
    """An input that names something that is not there or not usable (a path, an episode id, a policy)."""


USER_ERRORS = (UserError, ConfigError, CheckpointError, EpisodeFormatError, DatasetError, FileNotFoundError,
               FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError)


def one_line(err: BaseException) -> str:
    """The message of `err` on one line (multi-line messages, e.g. a config diff, joined with '; ')."""
    parts = [p.strip() for p in str(err).splitlines() if p.strip()]
    out = ""
    for p in parts:       # "differ:\n  a\n  b" -> "differ: a; b"
        out += p if not out else (" " if out.endswith(":") else "; ") + p
    return out or type(err).__name__


def cli_main(main: Callable, argv=None) -> int:
    """main(argv) -> its int status (None: 0); a user error prints `error: ...` on one line and gives 2."""
    try:
        out = main(argv)
    except USER_ERRORS as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    return out if isinstance(out, int) else 0


def check_output_dir(path, what: str = "--out") -> Path:
    """Fail now, not after the work, when `path` cannot become a writable folder: it is a file, a component
    above it is a file, or the nearest existing folder above it is not writable. -> Path(path)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{what} {path}: exists and is not a folder")
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise UserError(f"{what} {path}: {probe} is a file, not a folder")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise UserError(f"{what} {path}: {probe} is not writable")
    return path


def check_input_path(path, what: str, kind: str = "any") -> Path:
    """`path` must exist (kind 'file' or 'dir': and be one) -> Path(path)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{what} {path}: does not exist")
    if kind == "file" and not path.is_file():
        raise UserError(f"{what} {path}: expected a file, got a folder")
    if kind == "dir" and not path.is_dir():
        raise UserError(f"{what} {path}: expected a folder, got a file")
    return path
