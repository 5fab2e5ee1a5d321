"""Safe outputs: atomic writes, one writer per output, and overwrite that deletes only our own work.

Atomic writes (a crash never leaves a half-written artefact under its final name)::

    atomic_write_json(run_dir / "summary.json", {...})     # temp file + fsync + rename
    with atomic_directory(out, overwrite=cfg.overwrite) as tmp:
        ...write everything under tmp...                  # renamed onto ``out`` only if the block succeeds

An output directory's life in an entry point, in this order and before any heavy work::

    check_overwrite(out, cfg.overwrite, "evaluate")       # refuse foreign content, files, ``.`` -- early
    with hold_lock(out):                                  # a second writer of ``out`` is refused at once
        check_overwrite(out, cfg.overwrite, "evaluate")   # again, now that no one else can change it
        ...work...
        with atomic_directory(out, overwrite=cfg.overwrite, program="evaluate") as tmp:
            ...write...                                   # tmp gets the ownership marker and its manifest

A directory a program writes in place (a training run) is marked once with :func:`mark_output`, and the
program lists the names it writes there as ``owns`` patterns when it checks.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import fnmatch
import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

_IMPORTED_AT = time.time()
OUTPUT_MARKER = ".momo_rl_output"  # JSON: the program that made the directory and the files it wrote
# left by a killed atomic write of ours (at any depth)
_OUR_TEMPORARIES = (".*.tmp", "*/.*.tmp", ".*.partial/*", "*/.*.partial/*", ".*.old-*", "*/.*.old-*")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class ExistsError(FileExistsError):
    """Refusing to replace an existing artefact without ``overwrite=True``."""


class OutputError(ExistsError):
    """An output path this program must not replace: foreign content, a file, or the working directory."""


class LockError(RuntimeError):
    """Another live process is writing the same output."""


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to a temporary file beside ``path``, fsync it, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600 files; give the artefact the permissions an ordinary open() would.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def read_json_to_merge(path: str | Path) -> dict[str, Any]:
    """The JSON object a script merges its entry into before it rewrites ``path`` ({} when there is none).

    Read before any work, so a file that is not a JSON object is refused at once, and left as it was."""
    path = Path(path)
    if not path.exists():
        return {}
    try:
        merged = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OutputError(f"{path} exists and is not readable JSON ({type(e).__name__}): refusing to "
                          f"replace it (move it away or choose another --out)") from None
    if not isinstance(merged, dict):
        raise OutputError(f"{path} holds a JSON {type(merged).__name__}, not an object: refusing to "
                          f"replace it (move it away or choose another --out)")
    return merged


def merge_json(path: str | Path, keys: Sequence[str], value: Any) -> dict[str, Any]:
    """Set ``obj[keys[0]]...[keys[-1]] = value`` in the JSON object at ``path`` and rewrite it atomically.

    The read and the write happen under :func:`hold_lock` with ``wait=True``, so two scripts that finish at
    once (two learning curves into one file) both keep their entries: the second waits, it is not refused."""
    with hold_lock(path, wait=True):  # held for one read and one write
        merged = read_json_to_merge(path)
        node = merged
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
        atomic_write_json(path, merged)
    return merged


@contextlib.contextmanager
def atomic_directory(path: str | Path, overwrite: bool = False, program: str | None = None,
                     legacy: Sequence[str] = ()) -> Iterator[Path]:
    """Yield a temporary directory that replaces ``path`` only when the block finishes without error.

    An existing ``path`` is refused unless ``overwrite``; even then it is removed only after the new
    content is complete, so an interrupted run keeps the old artefact intact. With ``program``, an
    existing ``path`` must be that program's output (:func:`check_overwrite`; ``legacy``: names that
    mark its outputs from before markers), and the new directory gets its ownership marker listing
    every file written into it.
    """
    path = Path(path)
    if program is not None:
        check_overwrite(path, overwrite, program, legacy=legacy)
    elif path.exists() and not overwrite:
        raise ExistsError(f"{path} already exists; pass overwrite=True (--overwrite) to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    # the writer's PID in the name: remove_stale_partials tells a killed writer's leftovers from a live one's
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}-", suffix=".partial", dir=path.parent))
    try:
        yield tmp
        if program is not None:
            mark_output(tmp, program)
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old, ignore_errors=True)
            else:
                old.unlink()
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ----------------------------------------------------------------------------- ownership and overwrite


def _files_under(directory: Path) -> list[str]:
    """Every file below ``directory`` (relative, '/'-separated, sorted), the marker itself excluded."""
    found = []
    for root, dirs, files in os.walk(directory):
        dirs.sort()
        for name in files:
            rel = (Path(root) / name).relative_to(directory).as_posix()
            if rel != OUTPUT_MARKER:
                found.append(rel)
    return sorted(found)


def mark_output(directory: str | Path, program: str) -> Path:
    """Record that ``program`` made ``directory`` and wrote the files now in it (its overwrite licence)."""
    directory = Path(directory)
    marker = {"program": program, "files": _files_under(directory), "pid": os.getpid(),
              "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    return atomic_write_json(directory / OUTPUT_MARKER, marker)


def read_marker(directory: str | Path) -> dict[str, Any] | None:
    """The ownership marker of ``directory`` (None when it has none or it is unreadable)."""
    try:
        marker = json.loads((Path(directory) / OUTPUT_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) else None


def _refuse_working_directory(path: Path) -> None:
    resolved, cwd = path.resolve(), Path.cwd().resolve()
    if cwd == resolved or cwd.is_relative_to(resolved):
        where = "the working directory" if cwd == resolved else "a parent of the working directory"
        raise OutputError(f"{path} is {where}; refusing to write an output there "
                          f"(name a new sub-directory, e.g. {path / 'out'})")


def check_output_path(path: str | Path) -> None:
    """Refuse as an output directory ``.``, a parent of the working directory, and an existing file."""
    path = Path(path)
    _refuse_working_directory(path)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise OutputError(f"{path} is a file, not an output directory; refusing to replace it "
                          f"(move it away or choose another output path)")


def check_overwrite(path: str | Path, overwrite: bool, program: str, owns: Sequence[str] = (),
                    legacy: Sequence[str] = ()) -> None:
    """Refuse, before any work, an output ``path`` that ``program`` may not (re)place.

    Refused always: ``.`` or a parent of the working directory, and a file where a directory is meant.
    An existing non-empty directory needs ``overwrite``, and even then it must be this program's output:
    it holds the marker of :func:`mark_output` naming ``program`` (or, for outputs older than markers,
    one of the ``legacy`` names), and every file in it is one the marker lists, one matching the
    ``owns`` patterns (``fnmatch``, relative paths), or a temporary of a killed atomic write.
    """
    path = Path(path)
    check_output_path(path)
    if not path.exists() or not any(path.iterdir()):
        return
    if not overwrite:
        raise ExistsError(f"{path} already exists (pass overwrite=true to replace it)")
    marker = read_marker(path)
    if marker is None and any((path / name).exists() for name in legacy):
        marker = {"program": program, "files": []}
    if marker is None or marker.get("program") != program:
        made_by = f"made by {marker.get('program')!r}" if marker else f"no {OUTPUT_MARKER} marker"
        raise OutputError(f"{path} is not a {program} run or output directory ({made_by}); refusing to "
                          f"delete it (move it away or choose another output path)")
    listed = set(marker.get("files") or ())
    patterns = (*owns, *_OUR_TEMPORARIES)
    for rel in _files_under(path):
        if rel not in listed and not any(fnmatch.fnmatchcase(rel, p) for p in patterns):
            raise OutputError(f"{path} holds {rel}, which {program} did not write; refusing to delete it "
                              f"(move that file away or choose another output path)")


def process_start_time() -> float:
    """When this process started (epoch seconds; Linux /proc, else the time this module was imported)."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        boot = next(int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines()
                    if line.startswith("btime"))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    return _IMPORTED_AT


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _is_stale(temporary: Path, prefix: str, started_before: float) -> bool:
    """A temporary whose writer is gone: its PID (in the name) is dead, or, unnamed, it predates us."""
    tag = temporary.name[len(prefix):].split("-", 1)[0].removesuffix(".partial")
    if tag.isdigit():
        return int(tag) != os.getpid() and not _pid_alive(int(tag))
    return temporary.lstat().st_mtime < started_before


def remove_stale_partials(path: str | Path, started_before: float | None = None) -> list[Path]:
    """Delete the temporaries killed :func:`atomic_directory` calls of ``path`` left beside it.

    Only names of that function's pattern are touched (``.<name>.<pid>-*.partial``, ``.<name>.old-<pid>``),
    and only when their writer's PID is no longer alive (a name without a PID: when older than
    ``started_before``, default this process's start). Call it while holding :func:`hold_lock` on
    ``path``. Returns what was removed.
    """
    path = Path(path)
    started_before = process_start_time() if started_before is None else started_before
    removed: list[Path] = []
    if not path.parent.is_dir():
        return removed
    for prefix in (f".{path.name}.", f".{path.name}.old-"):
        pattern = f"{prefix}*.partial" if not prefix.endswith("old-") else f"{prefix}*"
        for stale in path.parent.glob(pattern):
            with contextlib.suppress(FileNotFoundError):
                if not _is_stale(stale, prefix, started_before):
                    continue
                if stale.is_dir() and not stale.is_symlink():
                    shutil.rmtree(stale)
                else:
                    stale.unlink()
                removed.append(stale)
    return removed


def remove_temporaries(directory: str | Path) -> list[Path]:
    """Delete what killed atomic writes left *inside* a run directory: ``.*.tmp`` files (checkpoints,
    JSON) and ``.*.partial`` / ``.*.old-*`` entries (replay buffers), at any depth.

    Call it holding :func:`hold_lock` on ``directory``: only the lock holder writes there, so every such
    temporary belongs to a writer that is gone. Returns what was removed.
    """
    removed: list[Path] = []
    for root, dirs, files in os.walk(directory):
        for name in [*files, *dirs]:
            if fnmatch.fnmatchcase(name, ".*.tmp") or fnmatch.fnmatchcase(name, ".*.partial") \
                    or fnmatch.fnmatchcase(name, ".*.old-*"):
                stale = Path(root) / name
                if stale.is_dir() and not stale.is_symlink():
                    shutil.rmtree(stale, ignore_errors=True)
                    dirs.remove(name)
                else:
                    stale.unlink(missing_ok=True)
                removed.append(stale)
    return removed


# ----------------------------------------------------------------------------- one writer per output


def lock_path(path: str | Path) -> Path:
    """The lock file of an output: beside it (``.<name>.lock``), so it survives the output's replacement."""
    resolved = Path(path).resolve()
    return resolved.with_name(f".{resolved.name}.lock")


def _holder(lock_file: Path) -> str:
    with contextlib.suppress(OSError, ValueError):
        pid = int(lock_file.read_text().split()[0])
        return f"PID {pid}"
    return "another process"


@contextlib.contextmanager
def hold_lock(path: str | Path, wait: bool = False) -> Iterator[Path]:
    """Hold an exclusive OS lock (``fcntl.flock``) on the output ``path`` for the block.

    The lock is the kernel's: a process that dies, even by ``kill -9``, releases it. A second writer is
    refused at once with :class:`LockError` naming the holder's PID, or with ``wait=True`` (for a short
    read-modify-write) waits for it. Re-entrant within one process is *not* supported (a second
    ``hold_lock`` of the same path from the same process is refused too, or waits forever).
    """
    lock_file = lock_path(path)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            raise LockError(f"{path} is being written by {_holder(lock_file)} (wait for it to finish, or "
                            f"stop it; two writers of one output would corrupt it)") from None
        # A holder that was releasing may have unlinked the file we opened: lock the one on disk instead.
        try:
            same = os.fstat(fd).st_ino == os.stat(lock_file).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield lock_file
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock_file)
        os.close(fd)  # closing releases the flock
