"""The paths a command writes, checked before its work: a folder or a file an output option
names must be one that can be made and written, else the command stops in one line naming the
option and the path, before it runs anything (and so before it has anything to lose)."""

import os
from contextlib import contextmanager
from pathlib import Path

from lkfmu.errors import LkfmuError


class OutputPathError(LkfmuError):
    """An output option names a path that cannot be written."""


def _folder_problem(folder: Path, named: Path) -> str | None:
    """Why `folder` cannot be written in (or made, with its missing parents), or None; the
    folder at fault is named unless it is `named`, the path the option gave."""
    existing = folder
    while not os.path.lexists(existing) and existing != existing.parent:
        existing = existing.parent
    culprit = "" if existing == named else f"{existing} "
    if not existing.is_dir():
        return f"{culprit}is not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{culprit}cannot be written in"
    return None


def output_folder(text: str, option: str) -> Path:
    """The folder `option` names, checked (not made): a folder to write in, or one that can be made."""
    path = Path(text)
    problem = _folder_problem(path, path)
    if problem:
        raise OutputPathError(f"{option} {text}: {problem}")
    return path


def output_file(text: str, option: str) -> Path:
    """The file `option` names, checked (not written): no folder, in a folder that is or can be made."""
    path = Path(text)
    if path.is_dir():
        raise OutputPathError(f"{option} {text}: is a folder (give a file's name)")
    if os.path.lexists(path) and not os.access(path, os.W_OK):
        raise OutputPathError(f"{option} {text}: cannot be written")
    problem = _folder_problem(path.parent, path)
    if problem:
        raise OutputPathError(f"{option} {text}: {problem}")
    return path


@contextmanager
def writing(path: Path, option: str):
    """Around the writing of the file `option` named: its folder made first, an OSError turned
    into an OutputPathError naming both."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield path
    except OSError as error:
        raise OutputPathError(f"{option} {path}: cannot be written ({error.strerror or error})") from error


def check_run_folders(args) -> None:
    """--out and --fmu-dir of a command that records a run, where given, checked before its
    work: folders that can be written, and an --out that holds no run already."""
    from harness.rundir import refuse_used_out

    for name in ("out", "fmu_dir"):
        if getattr(args, name, None):
            output_folder(getattr(args, name), f"--{name.replace('_', '-')}")
    refuse_used_out(getattr(args, "out", None))
