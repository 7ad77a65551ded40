"""Run directories: one directory per train or evaluate run, claimed exclusively, never lying.

Layout: ``<runs_root>/<config name>/<YYYYmmdd-HHMMSS>-<kind>/`` (``...-HHMMSS-2-<kind>`` for
a second run within the same second; or an explicit ``--out``, recorded in the config's
:data:`RUN_INDEX` so that the latest run can still be found) holding

* ``run.json`` -- kind, status (``running`` | ``complete`` | ``interrupted`` | ``failed``),
  config name and hash, command line, working directory, git revision, pid, host, the
  :func:`~flatgp_torch.platform_record.platform_record` of the machine, start/end times, a
  heartbeat (rewritten every :data:`HEARTBEAT_INTERVAL_S` while the run lives) and the wall
  time of every stage;
* ``config.yaml`` -- the resolved config: ``train.py <run>/config.yaml`` repeats the run;
* ``.lock`` -- ``flock``-ed exclusively for the whole life of the run (the kernel drops the
  lock when the process dies, however it dies);
* the run's outputs (:data:`DATASET_FILE`, :data:`POSTERIOR_FILE`, ...), each written
  atomically (:mod:`flatgp_torch.atomic`), and :data:`ERROR_FILE` if the run failed.

Claiming is exclusive: a fresh directory by ``os.mkdir`` (which fails if it exists), any
directory by taking its lock without waiting and then checking, under the lock, that it is
empty. Of any number of concurrent claims of one directory exactly one succeeds. A directory
that already holds files is refused unless ``overwrite`` is set, and even then only if it is
a run directory (it has a ``run.json``), no live run holds it and it holds no input of the run
being started: an overwrite never deletes anything else.

A ``running`` run whose process is gone (same host, pid not alive) is reported as ``dead``
by :func:`run_state`, wherever runs are listed or picked.
"""

from __future__ import annotations

import collections
import contextlib
import datetime as _dt
import fcntl
import json
import os
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Literal

from flatgp_torch.atomic import atomic_write_text
from flatgp_torch.platform_record import platform_record

__all__ = [
    "DATASET_FILE",
    "ERROR_FILE",
    "HEARTBEAT_INTERVAL_S",
    "LOCK_FILE",
    "POSTERIOR_FILE",
    "RUN_INDEX",
    "RUN_MANIFEST",
    "SUMMARY_FILE",
    "RunDirectory",
    "RunDirectoryError",
    "RunKind",
    "config_runs_dir",
    "git_revision",
    "latest_run",
    "read_manifest",
    "run_state",
]

RUN_MANIFEST = "run.json"
#: The lock held for the life of a run.
LOCK_FILE = ".lock"
#: Traceback of a failed run.
ERROR_FILE = "error.txt"
#: Training run outputs read by the evaluation.
DATASET_FILE = "dataset.npz"
POSTERIOR_FILE = "posterior.safetensors"
SUMMARY_FILE = "summary.json"
#: Under ``<runs_root>/<config name>/``: every run directory of the config outside it (``--out``).
RUN_INDEX = "runs.json"
#: Seconds between heartbeats in ``run.json``.
HEARTBEAT_INTERVAL_S = 10.0

RunKind = Literal["train", "evaluate"]
RunStatus = Literal["running", "complete", "interrupted", "failed"]


class RunDirectoryError(ValueError):
    """A run directory cannot be created or found (one-line message naming the path)."""


def git_revision(directory: str | os.PathLike[str]) -> dict[str, Any] | None:
    """``{"commit": sha, "dirty": bool}`` of the git work tree holding ``directory``, or None."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(directory), *args],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="microseconds")


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The ``run.json`` of run directory ``path`` as a dict, or None if absent or unreadable."""
    try:
        manifest = json.loads((Path(path) / RUN_MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return manifest if isinstance(manifest, dict) else None


def run_state(manifest: Mapping[str, Any]) -> str:
    """The manifest's status, or ``dead`` for a ``running`` run of this host whose pid is gone."""
    status = str(manifest.get("status"))
    pid = manifest.get("pid")
    if (
        status == "running"
        and manifest.get("host") == socket.gethostname()
        and isinstance(pid, int)
        and not _pid_alive(pid)
    ):
        return "dead"
    return status


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return pid > 0
    return True


def config_runs_dir(runs_root: str | os.PathLike[str], config_name: str) -> Path:
    """``<runs_root>/<config_name>``; the name must be one plain path component inside the root."""
    root = Path(runs_root)
    candidate = root / config_name
    if (
        not config_name
        or Path(config_name).name != config_name
        or config_name in (".", "..")
        or candidate.resolve().parent != root.resolve()
    ):
        raise RunDirectoryError(
            f"output.name {config_name!r} must be a plain directory name inside runs_root"
            f" {str(root)!r} (no '/', no '..')"
        )
    return candidate


def _index_entries(parent: Path) -> list[Path]:
    try:
        entries = json.loads((parent / RUN_INDEX).read_text(encoding="utf-8")).get("runs", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [Path(entry) for entry in entries if isinstance(entry, str)]


def _record_in_index(parent: Path, path: Path) -> None:
    """Add ``path`` (a run outside ``parent``) to ``parent``'s run index, under its lock."""
    parent.mkdir(parents=True, exist_ok=True)
    with open(parent / f".{RUN_INDEX}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        entries = [str(entry) for entry in _index_entries(parent)]
        resolved = str(path.resolve())
        if resolved not in entries:
            atomic_write_text(
                parent / RUN_INDEX, json.dumps({"runs": [*entries, resolved]}, indent=2) + "\n"
            )


def latest_run(
    runs_root: str | os.PathLike[str],
    config_name: str,
    *,
    kind: RunKind,
    requires: str,
    skipped: list[str] | None = None,
) -> Path:
    """The most recent complete run of ``kind`` of ``config_name`` that holds file ``requires``.

    Looks in ``<runs_root>/<config_name>/`` and at the runs recorded in its :data:`RUN_INDEX`
    (directories given with ``--out``). Every newer run of ``kind`` that cannot be used
    (running, dead, failed, interrupted, or without ``requires``) is described in one line
    appended to ``skipped``. Raises :class:`RunDirectoryError` if there is none.
    """
    parent = config_runs_dir(runs_root, config_name)
    directories = [*(parent.iterdir() if parent.is_dir() else ()), *_index_entries(parent)]
    usable, unusable = [], []
    for directory in dict.fromkeys(directories):
        manifest = read_manifest(directory)
        if manifest is None or manifest.get("kind") != kind:
            continue
        key = (str(manifest.get("started", "")), directory.name, directory)
        state = run_state(manifest)
        if state == "complete" and (directory / requires).is_file():
            usable.append(key)
        else:
            reason = state if state != "complete" else f"no {requires}"
            unusable.append((*key, reason))
    if not usable:
        reasons = collections.Counter(entry[3] for entry in unusable)
        found = ", ".join(f"{count} {reason}" for reason, count in sorted(reasons.items()))
        raise RunDirectoryError(
            f"no complete {kind} run of config {config_name!r} under {str(parent)!r}"
            f" or in its {RUN_INDEX} ({found or 'none found'}; run train.py first,"
            f" or pass --posterior)"
        )
    best = max(usable)
    if skipped is not None:
        skipped.extend(
            f"skipped {kind} run {str(entry[2])!r}: {entry[3]}"
            for entry in sorted(unusable)
            if entry[:2] > best[:2]
        )
    return best[2]


@dataclass
class RunDirectory:
    """A claimed run directory; create it with :meth:`create`, close it with :meth:`finish`."""

    path: Path
    manifest: dict[str, Any]
    timings: dict[str, float] = field(default_factory=dict)
    _lock: IO[str] | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _write_lock: threading.Lock = field(default_factory=threading.Lock)
    _heartbeat: threading.Thread | None = None

    @classmethod
    def create(
        cls,
        *,
        kind: RunKind,
        config_name: str,
        runs_root: str | os.PathLike[str],
        out: str | os.PathLike[str] | None = None,
        overwrite: bool = False,
        command: Sequence[str] = (),
        config_yaml: str = "",
        extra: Mapping[str, Any] | None = None,
        inputs: Iterable[str | os.PathLike[str]] = (),
        heartbeat_interval_s: float = HEARTBEAT_INTERVAL_S,
    ) -> RunDirectory:
        """Claim ``out`` (or a fresh timestamped directory) and write ``run.json`` + config.

        ``extra`` is merged into the manifest (e.g. the config hash, the posterior used);
        ``inputs`` are the files the run reads (an overwrite of a directory holding one is
        refused). The lock is held and the heartbeat kept until :meth:`finish`.
        """
        parent = config_runs_dir(runs_root, config_name)
        if out is None:
            path, lock = cls._claim_fresh(parent, kind)
        else:
            path = Path(out)
            lock = cls._claim(path, overwrite=overwrite, inputs=inputs)
            if path.resolve().parent != parent.resolve():  # after the claim: a refused run
                _record_in_index(parent, path)  # writes nothing
        manifest = {
            "schema": 1,
            "kind": kind,
            "status": "running",
            "config_name": config_name,
            "command": list(command),
            "cwd": os.getcwd(),
            "git": git_revision(Path(__file__).resolve().parent),
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "platform": platform_record(),
            "started": _now(),
            "heartbeat": _now(),
            **(extra or {}),
        }
        run = cls(path=path, manifest=manifest, _lock=lock)
        run._write_manifest()
        if config_yaml:
            run.write_text("config.yaml", config_yaml)
        run._heartbeat = threading.Thread(
            target=run._beat, args=(heartbeat_interval_s,), name="run-heartbeat", daemon=True
        )
        run._heartbeat.start()
        return run

    @staticmethod
    def _claim_fresh(parent: Path, kind: str) -> tuple[Path, IO[str]]:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise RunDirectoryError(
                f"cannot create runs directory {str(parent)!r}: {error.strerror}"
            ) from None
        candidate, counter = parent / f"{stamp}-{kind}", 2
        while True:  # several runs within one second: the first free name, claimed by mkdir
            try:
                candidate.mkdir()
                return candidate, _take_lock(candidate)
            except FileExistsError:
                candidate = parent / f"{stamp}-{counter}-{kind}"
                counter += 1

    @staticmethod
    def _claim(path: Path, *, overwrite: bool, inputs: Iterable[str | os.PathLike[str]]) -> IO[str]:
        if path.exists() and not path.is_dir():
            raise RunDirectoryError(f"output path {str(path)!r} exists and is not a directory")
        if path.is_dir() and not (path / LOCK_FILE).exists() and _entries(path):
            # Not a run of ours (yet): refuse what can be refused before writing a lock into it.
            _check_overwrite(path, overwrite=overwrite, inputs=inputs)
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise RunDirectoryError(
                f"cannot create output directory {str(path)!r}: {error.strerror}"
            ) from None
        lock = _take_lock(path)
        try:
            held = _entries(path)
            if held:  # checked again: the directory may have changed before the lock was ours
                _check_overwrite(path, overwrite=overwrite, inputs=inputs)
                for entry in held:
                    if entry.is_dir() and not entry.is_symlink():
                        shutil.rmtree(entry)
                    else:
                        entry.unlink()
        except BaseException:
            lock.close()
            raise
        return lock

    def _beat(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            try:
                with self._write_lock:
                    if self._stop.is_set():
                        return
                    self.manifest["heartbeat"] = _now()
                    self._write_manifest()
            except OSError:
                return

    def file(self, name: str) -> Path:
        """Path of ``name`` inside the run directory (subdirectories are created)."""
        target = self.path / name
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def write_text(self, name: str, text: str) -> Path:
        """Write ``name`` atomically."""
        return atomic_write_text(self.file(name), text)

    def write_json(self, name: str, data: Any) -> Path:
        """Write ``data`` as indented JSON atomically (NaN/inf are refused: not JSON)."""
        return self.write_text(name, json.dumps(data, indent=2, allow_nan=False) + "\n")

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the enclosed block; the wall time lands in ``run.json`` under ``timings_s``."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - start

    def finish(self, status: RunStatus = "complete", **extra: Any) -> None:
        """Record the final status, end time and stage timings; stop the heartbeat, unlock."""
        self._stop.set()
        with self._write_lock:
            self.manifest.update(extra)
            self.manifest["status"] = status
            self.manifest["finished"] = _now()
            self.manifest["timings_s"] = {k: round(v, 4) for k, v in self.timings.items()}
            self._write_manifest()
        if self._heartbeat is not None:
            self._heartbeat.join()
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def _write_manifest(self) -> None:
        self.write_json(RUN_MANIFEST, self.manifest)


def _entries(path: Path) -> list[Path]:
    """What ``path`` holds besides its lock file."""
    return [entry for entry in path.iterdir() if entry.name != LOCK_FILE]


def _take_lock(path: Path) -> IO[str]:
    """Lock ``path``'s :data:`LOCK_FILE` exclusively without waiting (refused if a run holds it)."""
    lock = open(path / LOCK_FILE, "a")  # held until RunDirectory.finish
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        manifest = read_manifest(path) or {}
        holder = f" (pid {manifest.get('pid')} on {manifest.get('host')})" if manifest else ""
        raise RunDirectoryError(
            f"output directory {str(path)!r} is held by another live run{holder}"
        ) from None
    return lock


def _check_overwrite(
    path: Path, *, overwrite: bool, inputs: Iterable[str | os.PathLike[str]]
) -> None:
    """Refuse to empty ``path`` unless asked to, it is a run and it holds no input of the run."""
    if not overwrite:
        manifest = read_manifest(path)
        holder = (
            f" (a {manifest.get('status')} {manifest.get('kind')} run, pid {manifest.get('pid')}"
            f" on {manifest.get('host')})"
            if manifest
            else " (another run?)"
        )
        raise RunDirectoryError(
            f"output directory {str(path)!r} already holds files{holder};"
            " pass --overwrite to replace it"
        )
    if read_manifest(path) is None:
        raise RunDirectoryError(
            f"refusing to overwrite {str(path)!r}: it holds files but no {RUN_MANIFEST}"
        )
    root = path.resolve()
    for item in inputs:
        if Path(item).resolve().is_relative_to(root):
            raise RunDirectoryError(
                f"refusing to overwrite {str(path)!r}: it holds {str(item)!r}, an input of this run"
            )
