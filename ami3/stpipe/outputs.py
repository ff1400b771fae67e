"""Where outputs may go: no output over an input, no two outputs on one file.

Paths are compared as the files they name: an existing file by its device and inode (so
a symlink or a hard link is the file it points to), a file still to be written by its
real path (symlinked folders followed). A planned name holding ``*`` (a plot whose index
is known only when the step runs) is compared with the inputs as a glob.
"""

from __future__ import annotations

import fnmatch
import os
from collections.abc import Iterable
from pathlib import Path

from ami3.errors import ConfigError


def file_key(path: str | os.PathLike) -> tuple:
    """What identifies the file ``path`` names: (device, inode) when it exists, else
    its real path."""
    try:
        st = os.stat(path)
        return ("inode", st.st_dev, st.st_ino)
    except OSError:
        return ("path", os.path.realpath(path))


def output_clashes(outputs: Iterable[tuple[str | os.PathLike, str]],
                   inputs: Iterable[str | os.PathLike]) -> list[str]:
    """One line per output that would land on an input or on an earlier output.

    outputs : (path, who writes it, e.g. "steps.crop of a_calints.fits") pairs
    """
    inputs = [Path(p) for p in inputs]
    by_key = {file_key(p): p for p in inputs}
    real_inputs = [(os.path.realpath(p), p) for p in inputs]
    seen: dict[tuple, str] = {}
    problems = []
    for path, who in outputs:
        path = Path(path)
        if "*" in path.name:
            pattern = os.path.join(os.path.realpath(path.parent), path.name)
            hits = [p for real, p in real_inputs if fnmatch.fnmatchcase(real, pattern)]
            problems += [f"{p}: {who} could write over this input" for p in hits]
            continue
        key = file_key(path)
        if key in by_key:
            problems.append(f"{path}: {who} would write over the input {by_key[key]}")
        elif key in seen:
            problems.append(f"{path}: {seen[key]} and {who} would both write this file")
        else:
            seen[key] = who
    return problems


def refuse_clashes(problems: list[str]) -> None:
    """ConfigError (one line: the first clash and how many more) when there are any."""
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise ConfigError(f"{problems[0]}{more}; choose another output_dir or suffix")
