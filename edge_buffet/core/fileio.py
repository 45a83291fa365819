"""Writing files so that a failure never leaves a half-written output behind.

Temporary files are made beside their target and named ``.NAME.XXXXXXXX.edge-buffet-tmp``
(plus the target's own suffix where a writer needs it, e.g. ``.mp4``), so that one a killed
process left behind is recognisable: :func:`temps_of` finds them. They are created with the
usual permissions (``0666 & ~umask``, like :func:`open`), not ``mkstemp``'s 0600.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from edge_buffet.core.errors import InputError

#: what every temporary file of ours has after its target's name and a random part
TEMP_TAG = ".edge-buffet-tmp"
_TEMP_TAIL = re.compile(r"[0-9a-f]{8}" + re.escape(TEMP_TAG) + r"(\.[A-Za-z0-9]{1,8})?")


def refuse_special(path: str | Path) -> None:
    """A one-line :class:`InputError` if ``path`` is an existing device, pipe or socket
    (``/dev/null``, ``/dev/stdout``): every writer renames a finished temporary file onto
    its target, which would replace it."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):  # not there (yet), or not a path the OS takes
        return
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        raise InputError(
            f"output {path} is a device, pipe or socket, not a file: an output is renamed "
            "into place, which would replace it"
        )


def check_writable(path: str | Path) -> Path:
    """Fail early, with a one-line error, if ``path`` cannot be written (before any work)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise InputError(f"output {path} is a folder, not a file")
    refuse_special(path)
    if parent.exists() and not parent.is_dir():
        raise InputError(f"cannot write {path}: {parent} is a file, not a folder")
    if not parent.is_dir():
        raise InputError(f"output directory does not exist: {parent} (for {path.name})")
    if not os.access(parent, os.W_OK):
        raise InputError(f"output directory is not writable: {parent}")
    return path


def create_temp_beside(path: str | Path, suffix: str = "") -> tuple[Path, int]:
    """A new, empty temporary file beside ``path`` (see the module docstring for its name),
    opened for writing: returns its path and file descriptor (the caller closes it)."""
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}{TEMP_TAG}{suffix}"
        try:
            return tmp, os.open(tmp, flags, 0o666)  # the umask applies, as for open()
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {path}")


def temps_of(path: str | Path) -> list[Path]:
    """The temporary files of ours for ``path`` lying beside it (left by a killed writer)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    prefix = f".{path.name}."
    try:
        names = os.listdir(parent)
    except OSError:
        return []
    return sorted(
        parent / n for n in names if n.startswith(prefix) and _TEMP_TAIL.fullmatch(n[len(prefix) :])
    )


@contextlib.contextmanager
def replacing(path: str | Path, suffix: str = "") -> Iterator[Path]:
    """A new temporary path beside ``path`` for a library that writes files itself (ONNX,
    torch): renamed onto ``path`` when the block ends, removed if it raises, so ``path``
    is either the old file or the whole new one, never a half-written or unchecked one."""
    path = check_writable(path)
    tmp, fd = create_temp_beside(path, suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """Write to a temporary file beside ``path`` and rename it into place on success.

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    path = check_writable(path)
    tmp, fd = create_temp_beside(path)
    try:
        encoding = None if "b" in mode else "utf-8"
        with os.fdopen(fd, mode, encoding=encoding) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# ------------------------------------------------------------------------------ reading


def read_text(path: str | Path, encoding: str = "utf-8") -> str:
    """A UTF-8 text file's contents (``utf-8-sig``: a byte-order mark is dropped); a file
    that is not text, missing or unreadable is a one-line :class:`InputError` naming it."""
    path = Path(path)
    try:
        return path.read_text(encoding=encoding)
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (not UTF-8)") from None
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None


def load_yaml(path: str | Path) -> Any:
    """A YAML file parsed with ``yaml.safe_load`` (no Python tags), every failure a one-line
    :class:`InputError` naming the file (and the line where the parser says)."""
    import yaml

    path = Path(path)
    text = read_text(path)
    # yaml.safe_load with libyaml's parser where PyYAML has it: the same safe constructors
    # (no Python tags), but a 10 MB line parses in 0.1 s instead of minutes, and nesting is
    # limited (a one-line error, not a RecursionError)
    safe = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        loader = safe(text)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f":{mark.line + 1}" if mark is not None else ""
        raise InputError(
            f"{path}{at}: not valid YAML: {getattr(exc, 'problem', None) or exc}"
        ) from None
    except RecursionError:
        raise InputError(f"{path}: not valid YAML: nested too deeply") from None
    except (ValueError, OverflowError) as exc:  # int() of a number of 10,000 digits
        raise InputError(f"{path}: not valid YAML: {str(exc).split(';')[0]}") from None


def load_torch_state(path: str | Path, what: str) -> dict[str, Any]:
    """A torch checkpoint's saved dict, read with ``weights_only`` (no pickled objects);
    ``what`` names it in the one-line :class:`InputError` of a missing, unreadable or
    foreign file ("agent checkpoint", "detector checkpoint")."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        text = str(exc).strip()
        first = text.splitlines()[0] if text else type(exc).__name__
        raise InputError(f"{path}: not a loadable {what} ({first})") from None
    if not isinstance(state, dict):
        raise InputError(f"{path}: not an edge-buffet {what}")
    return state
