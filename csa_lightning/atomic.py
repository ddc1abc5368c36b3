"""Atomic writes: the one home of "write to a temporary path, swap it in on success".

Readers never see a partial file or folder, and a kill at any moment leaves either the old
artefact or the new one in place. Every writer in the package (results, datasets, checkpoints of
RL experts, plots) goes through these helpers.

`failpoint` marks the instants where a kill is most likely to leave a half-written artefact (a temp
file complete but not renamed, a folder renamed aside but its successor not yet in); it is inert
unless the environment variable CSA_FAILPOINT names it, and then the process SIGKILLs itself there,
as a crash at that instant would. tests/test_faults.py kills every stage at these points.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import tempfile
from glob import escape as glob_escape
from pathlib import Path
from typing import Any, Iterator


FAILPOINT_ENV = "CSA_FAILPOINT"


def failpoint(point: str, path: str | os.PathLike = "") -> None:
    """Kill this process here if CSA_FAILPOINT is `point` or `point@text` with `text` in `path`
    (fault injection for the tests; a no-op otherwise)."""
    spec = os.environ.get(FAILPOINT_ENV)
    if not spec:
        return
    name, _, where = spec.partition("@")
    if name == point and where in os.fspath(path):
        os.kill(os.getpid(), getattr(signal, "SIGKILL", signal.SIGTERM))


def _temp_prefix(path: str) -> str:
    return f".{os.path.basename(path)}."


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # another user's process (or not a pid): leave its file alone
    return True


def remove_stale_temps(path: str | os.PathLike) -> None:
    """Delete the temp files of `path` left by writers that were killed before their rename.

    A temp file is named ``.<name>.<pid>-<random>.tmp``; one whose process no longer runs can never
    be renamed in, so it is only disk (a killed checkpoint write leaves the whole checkpoint). Files
    of live processes (a concurrent writer of the same path) are kept."""
    path = os.fspath(path)
    prefix = _temp_prefix(path)
    folder = Path(os.path.dirname(os.path.abspath(path)))
    for tmp in folder.glob(f"{glob_escape(prefix)}*.tmp"):
        pid = tmp.name[len(prefix):].partition("-")[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write to a temp file in the same folder, fsync, then rename over `path` (and first remove the
    temp files that killed writers left there, `remove_stale_temps`)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    remove_stale_temps(path)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f"{_temp_prefix(path)}{os.getpid()}-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the result ordinary permissions
        failpoint("write.before_rename", path)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """JSON with allow_nan=False: a non-finite number is an error, never a silent NaN in a report."""
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def atomic_torch_save(path: str | os.PathLike, obj: Any) -> None:
    """`torch.save` through a temp file (checkpoints survive a kill mid-write)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def atomic_save_figure(path: str | os.PathLike, fig: Any) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh temp folder beside `target`; on success it replaces `target`.

    The old `target` survives until the new one is complete: it is first renamed aside, the new
    folder renamed in, and only then the old one deleted. On failure the temp folder is removed
    and `target` is untouched.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    recover_directory(target)
    tmp = Path(tempfile.mkdtemp(prefix=f"{target.name}.tmp-", dir=target.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    failpoint("dir.before_swap", target)
    swap_directory(tmp, target)


def swap_directory(finished: str | os.PathLike, target: str | os.PathLike) -> None:
    """Move the complete folder `finished` onto `target` (same file system); the old `target` is
    renamed aside first and deleted only once the new one is in place (`recover_directory` undoes
    a kill between the two renames)."""
    finished, target = Path(finished), Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f"{target.name}.old-", dir=target.parent))
        os.replace(target, old / target.name)
        failpoint("swap.old_aside", target)
    os.replace(finished, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def ensure_writable(folder: str | os.PathLike, what: str = "output folder") -> Path:
    """Create `folder` and prove it writable now, before hours of work end in a failed write."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-check-"):
            pass
    except OSError as err:
        raise PermissionError(f"the {what} {str(folder)!r} is not writable ({err.strerror or err}): choose another path") from None
    return folder


def recover_directory(target: str | os.PathLike) -> None:
    """Undo a swap that a kill interrupted: if `target` is missing but its renamed-aside old copy
    exists, put the old copy back. Leftover temp folders are removed (they were never complete)."""
    target = Path(target)
    if not target.parent.is_dir():
        return
    for old in sorted(target.parent.glob(f"{target.name}.old-*")):
        if not target.exists() and (old / target.name).exists():
            os.replace(old / target.name, target)
        shutil.rmtree(old, ignore_errors=True)
    for tmp in target.parent.glob(f"{target.name}.tmp-*"):
        shutil.rmtree(tmp, ignore_errors=True)


__all__ = [
    "atomic_directory",
    "recover_directory",
    "atomic_save_figure",
    "atomic_torch_save",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "ensure_writable",
    "failpoint",
    "remove_stale_temps",
    "swap_directory",
]
