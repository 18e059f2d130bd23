"""The sweep directory of a campaign: preparing it, its lock, each point's state, summary.csv.

A point's state is read from its files only, so that a local sweep, a cluster array task
(:mod:`fluidbed_mpi.campaign.emit`) and ``fluidbed sweep --collect`` agree: its
``attempts.jsonl`` (one JSON line per attempt start and end, written by whoever ran it), its
checkpoint (the step reached) and its log (the error of a failed attempt). Files that are
rewritten (campaign.toml, scene.toml, summary.csv, analysis.json) are written atomically:
temp file, fsync, ``os.replace``, fsync of the folder, so a kill leaves the old or the new one.
Layout: :mod:`fluidbed_mpi.campaign.spec`.
"""

from __future__ import annotations

import csv
import datetime
import fcntl
import io
import json
import os
import re
import socket
import tomllib
from pathlib import Path
from typing import Any, Iterable, Mapping, TextIO

from .spec import (ANALYSIS_FILE, ATTEMPTS_FILE, CHECKPOINT_FILE, LOCK_FILE, LOG_FILE,
                       POINTS_DIR, RESOLVED_FILE, SCENE_FILE, SUMMARY_FILE, SUPERSEDED_DIR,
                       TRAJECTORY_FILE, Campaign, Point, document_differences, toml_literal)
from ..errors import EXIT_INTERRUPTED, EXIT_OK, InputError

__all__ = ["write_atomic", "append_line", "utc_now", "DirectoryLock", "check_writable_dir",
           "prepare_directory", "point_dir", "read_attempts", "checkpoint_step",
           "last_error_line", "point_analysis", "point_record", "summary_rows",
           "write_summary"]

# --------------------------------------------------------------------------------------------
# Files written atomically


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that a reader (or a kill) sees the old or the new file.

    temp file in the same directory, fsync, ``os.replace``, fsync of the directory.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def append_line(path: Path, record: Mapping[str, Any]) -> None:
    """Append one JSON line and fsync (a torn last line after a kill is skipped on reading)."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# --------------------------------------------------------------------------------------------
# The output directory


def point_dir(out: Path, p: Point) -> Path:
    return out / POINTS_DIR / p.id


class DirectoryLock:
    """An exclusive ``flock`` on ``DIR/.sweep.lock``: one sweep per DIR at a time.

    The kernel drops the lock when the holder dies (also by SIGKILL), so a killed sweep never
    leaves a stale lock. Children do not inherit it (``subprocess`` closes other fds).
    """

    def __init__(self, out: Path):
        self.path = out / LOCK_FILE
        self.fd: int | None = None

    def acquire(self, blocking: bool = False) -> bool:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return False
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
        self.fd = fd
        return True

    def holder(self) -> str:
        try:
            return self.path.read_text().strip() or "unknown"
        except OSError:
            return "unknown"

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def check_writable_dir(out: Path) -> None:
    """Create DIR (and its parents) or fail with an InputError naming --out."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {str(out)!r}: cannot create the directory ({exc.strerror}); "
                         "give a writable directory") from None
    if not out.is_dir():
        raise InputError(f"--out {str(out)!r}: exists and is not a directory")
    probe = out / f".write-test-{os.getpid()}"
    try:
        with open(probe, "w") as f:
            f.write("x")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"--out {str(out)!r}: not writable ({exc.strerror}); give a writable "
                         "directory") from None


def prepare_directory(campaign: Campaign, out: Path, *, force: bool = False,
                      log: TextIO | None = None) -> list[str]:
    """Create or check DIR for ``campaign``: campaign.toml, a folder and scene.toml per point.

    An existing DIR/campaign.toml must resolve to the same document; otherwise InputError
    naming the differences, unless ``force``: then a point folder whose scene is still in the
    campaign under another id is renamed to it; points whose resolved scene changed, and
    points no longer in the campaign, are moved to ``DIR/superseded/<id>.<UTC time>/``
    (nothing is deleted) and start afresh. Returns the differences found (empty if none).
    """
    check_writable_dir(out)
    resolved = out / RESOLVED_FILE
    new_doc = tomllib.loads(campaign.resolved_toml())  # normalised as it will be read back
    diffs: list[str] = []
    if resolved.exists():
        try:
            old_doc = tomllib.loads(resolved.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, OSError) as exc:
            raise InputError(f"{resolved}: unreadable ({exc}); not a fluidbed sweep directory? "
                             "Choose another --out") from None
        diffs = document_differences(old_doc, new_doc)
        if diffs and not force:
            shown = "\n  ".join(diffs[:8]) + (f"\n  ... and {len(diffs) - 8} more"
                                              if len(diffs) > 8 else "")
            raise InputError(f"--out {str(out)!r} holds a different campaign "
                             f"({RESOLVED_FILE} there -> this one):\n  {shown}\n"
                             "Use another --out, restore the campaign file, or pass --force "
                             "(changed points are moved to superseded/ and run afresh)")
    elif (out / POINTS_DIR).exists():
        raise InputError(f"--out {str(out)!r} has a points/ folder but no {RESOLVED_FILE}: not "
                         "a sweep directory this command wrote; choose another --out")
    points_dir = out / POINTS_DIR
    points_dir.mkdir(exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    ids = {p.id for p in campaign.points}
    if force and diffs:
        # A point whose id changed but whose scene did not (e.g. a grid key that took one
        # value now takes several, so it names the points) keeps its folder under the new id.
        leftover = {d.name: _stored_scene(d) for d in sorted(points_dir.iterdir())
                    if d.is_dir() and d.name not in ids}
        for p in campaign.points:
            if point_dir(out, p).exists():
                continue
            match = next((name for name, sc in leftover.items()
                          if sc is not None and sc == p.scene.to_dict()), None)
            if match is not None:
                os.replace(points_dir / match, point_dir(out, p))
                del leftover[match]
                if log is not None:
                    log.write(f"[sweep] {match}: same scene as the new point {p.id}; renamed\n")
        for name in leftover:
            _supersede(out, points_dir / name, stamp, log, "no longer in the campaign")
    for p in campaign.points:
        d = point_dir(out, p)
        scene_file = d / SCENE_FILE
        if scene_file.exists():
            same = _stored_scene(d) == p.scene.to_dict()
            if not same:
                if not force:
                    raise InputError(f"{scene_file}: differs from the point's resolved scene "
                                     "(edited by hand?); pass --force to move the point to "
                                     "superseded/ and run it afresh")
                _supersede(out, d, stamp, log, "its resolved scene changed")
        if not scene_file.exists():
            d.mkdir(parents=True, exist_ok=True)
            header = (f"# Point {p.id} of campaign {campaign.name!r}, resolved by fluidbed "
                      "sweep:\n# base " + p.scene_ref + " with " + " ".join(p.overrides) + "\n")
            write_atomic(scene_file, header + p.scene.to_toml())
    write_atomic(resolved, campaign.resolved_toml())
    return diffs


def _stored_scene(d: Path) -> dict[str, Any] | None:
    """The resolved scene a point folder was made for (its scene.toml), or None."""
    from ..config import scene_from_toml_string
    try:
        return scene_from_toml_string((d / SCENE_FILE).read_text(encoding="utf-8"),
                                      str(d / SCENE_FILE)).to_dict()
    except (OSError, InputError):
        return None


def _supersede(out: Path, d: Path, stamp: str, log: TextIO | None, why: str) -> None:
    target = out / SUPERSEDED_DIR / f"{d.name}.{stamp}"
    target.parent.mkdir(exist_ok=True)
    os.replace(d, target)
    if log is not None:
        log.write(f"[sweep] {d.name}: {why}; moved to {target}\n")


# --------------------------------------------------------------------------------------------
# Point status, from the files (the same for local sweeps and cluster array tasks)


def read_attempts(d: Path) -> list[dict[str, Any]]:
    """The attempt records of a point (``start`` and ``end`` events), torn lines skipped."""
    path = d / ATTEMPTS_FILE
    if not path.exists():
        return []
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
        if isinstance(rec, dict) and rec.get("event") in ("start", "end"):
            out.append(rec)
    return out


_CKPT_CACHE: dict[Path, tuple[tuple[int, int], int]] = {}


def checkpoint_step(d: Path) -> int | None:
    """Step of the point's checkpoint, or None (no checkpoint, or unreadable)."""
    ck = d / CHECKPOINT_FILE
    try:
        st = ck.stat()
    except FileNotFoundError:
        return None
    key = (st.st_mtime_ns, st.st_size)
    cached = _CKPT_CACHE.get(ck)
    if cached is not None and cached[0] == key:
        return cached[1]
    from ..io import read_checkpoint
    try:
        _, values = read_checkpoint(ck, state_cls=dict)
    except (InputError, OSError):
        return None
    step = int(values["step"])
    _CKPT_CACHE[ck] = (key, step)
    return step


def last_error_line(d: Path) -> str:
    """The error of the point's last attempt, from its log: the last 'error' line (the CLI's
    ``fluidbed: error: ...``, a Python exception line), else the last line."""
    path = d / LOG_FILE
    try:
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - 65536))
            text = f.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    section = text.rsplit("\n=== attempt", 1)[-1]
    lines = [ln.strip() for ln in section.splitlines() if ln.strip()]
    for ln in reversed(lines):
        if re.search(r"error|exception|traceback|abort", ln, re.IGNORECASE) and \
                not ln.startswith("==="):
            return ln[:300]
    return lines[-1][:300] if lines else ""


def _summarize_function() -> Any:
    """``fluidbed_mpi.analysis.observables.summarize`` if that module exists, else None."""
    import importlib
    try:
        # by module name (sys.modules first), so a test can stand in for the analysis
        analysis = importlib.import_module(__name__.partition(".")[0] + ".analysis.observables")
    except ImportError:
        return None
    return getattr(analysis, "summarize", None)


def point_analysis(d: Path) -> dict[str, Any]:
    """Scalar analysis numbers of a done point, cached in ``analysis.json`` beside its run.

    Calls ``fluidbed_mpi.analysis.observables.summarize(trajectory_path)`` when it exists and
    keeps the items that are numbers (or strings); an analysis failure is recorded as
    ``{"analysis_error": ...}`` and never fails the sweep.
    """
    fn = _summarize_function()
    if fn is None:
        return {}
    cache = d / ANALYSIS_FILE
    ck = d / CHECKPOINT_FILE
    try:
        if cache.exists() and cache.stat().st_mtime_ns >= ck.stat().st_mtime_ns:
            return json.loads(cache.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        pass
    try:
        result = fn(str(d / TRAJECTORY_FILE))
        values = {str(k): (float(v) if not isinstance(v, (bool, int, str)) else v)
                  for k, v in dict(result).items()
                  if isinstance(v, (int, float, str)) or _is_numpy_scalar(v)}
    except Exception as exc:  # analysis is a convenience; the run's data are safe on disk
        values = {"analysis_error": f"{type(exc).__name__}: {exc}"[:300]}
    write_atomic(cache, json.dumps(values, sort_keys=True, indent=1) + "\n")
    return values


def _is_numpy_scalar(v: Any) -> bool:
    return type(v).__module__ == "numpy" and getattr(v, "ndim", 1) == 0


def point_record(out: Path, p: Point, running: bool = False) -> dict[str, Any]:
    """The summary row of a point from its files: status, wall time, exit status, error.

    done: the last attempt ended with exit status 0 and the checkpoint reached time.t_end.
    failed: the last attempt ended with another status (not 75, "interrupted").
    pending: never run, interrupted (75, or killed: a start without an end), or running in a
    sweep that is no longer alive. running: only when the caller says so.
    """
    d = point_dir(out, p)
    attempts = read_attempts(d)
    ends = [a for a in attempts if a["event"] == "end"]
    wall = sum(float(a.get("wall_time_s", 0.0)) for a in ends)
    step = checkpoint_step(d)
    n_steps = p.scene.time.n_steps
    rec: dict[str, Any] = {"point": p.id, "seed": p.seed, "status": "pending",
                           "wall_time_s": round(wall, 3), "exit_status": "", "error": "",
                           "step": "" if step is None else step, "n_steps": n_steps,
                           "attempts": len(ends)}
    last = attempts[-1] if attempts else None
    if running:
        rec["status"] = "running"
    elif last is None:
        pass
    elif last["event"] == "start":
        rec["error"] = (f"attempt started {last.get('at', '?')} did not finish (killed?); "
                        "continues from the checkpoint" if step is not None else
                        f"attempt started {last.get('at', '?')} did not finish (killed?)")
    else:
        rc = last.get("exit_status")
        rec["exit_status"] = rc
        if rc == EXIT_OK and step is not None and step >= n_steps:
            rec["status"] = "done"
        elif rc == EXIT_OK:
            rec["status"] = "failed"
            rec["error"] = (f"exited 0 but its checkpoint is at step {step} of {n_steps}"
                            if step is not None else "exited 0 but wrote no checkpoint")
        elif rc == EXIT_INTERRUPTED or last.get("interrupted"):
            rec["error"] = (f"interrupted (exit status {rc}) at step {step}; continues from the "
                            "checkpoint" if step is not None else
                            f"interrupted (exit status {rc}) before its first checkpoint")
        else:
            rec["status"] = "failed"
            rec["error"] = last.get("error") or last_error_line(d)
    if rec["status"] == "done":
        rec.update({k: v for k, v in point_analysis(d).items() if k not in rec})
    return rec


def _csv_cell(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return toml_literal(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    return v


def summary_rows(campaign: Campaign, out: Path,
                 running: Iterable[str] = ()) -> tuple[list[str], list[dict[str, Any]]]:
    """(header, rows) of summary.csv."""
    running = set(running)
    rows = []
    extra: list[str] = []
    fixed = ["seed", "status", "wall_time_s", "exit_status", "error", "point", "step", "n_steps",
             "attempts"]
    for p in campaign.points:
        rec = point_record(out, p, p.id in running)
        row = {k: _csv_cell(p.column(k)) for k in campaign.columns}
        row.update({k: _csv_cell(v) for k, v in rec.items()})
        for k in rec:
            if k not in fixed and k not in extra and k not in campaign.columns:
                extra.append(k)
        rows.append(row)
    header = list(campaign.columns) + fixed + extra
    return header, rows


def write_summary(campaign: Campaign, out: Path, running: Iterable[str] = ()) -> list[dict]:
    """Rewrite DIR/summary.csv atomically; returns its rows."""
    header, rows = summary_rows(campaign, out, running)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    write_atomic(out / SUMMARY_FILE, buf.getvalue())
    return rows


# --------------------------------------------------------------------------------------------
