"""``fluidbed sweep``: run a campaign here, resumably, or emit it for a cluster.

Each point is its own ``fluidbed run`` subprocess, or ``fluidbed resume`` when its checkpoint
exists, K at a time on R ranks each. A point is *done* when its last attempt exited 0 and its
checkpoint reached ``time.t_end``; done points are never run again. ``--emit slurm|pbs`` writes
job-array scripts for the same layout instead (:mod:`fluidbed_mpi.campaign.emit`).

Exit statuses of ``fluidbed sweep``: 0 every point done; 1 some point failed (the others ran,
see summary.csv); 2 bad input; 75 interrupted (SIGTERM/SIGUSR1: forwarded to the runs, which
checkpoint; re-run the same command to continue).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from .spec import (ATTEMPTS_FILE, CHECKPOINT_FILE, LOG_FILE, RESOLVED_FILE, SCENE_FILE,
                       STATUSES, SUMMARY_FILE, SWEEP_LOG, TRAJECTORY_FILE, Campaign, Point,
                       document_differences, list_campaigns, load_campaign,
                       load_resolved_campaign)
from .directory import (DirectoryLock, append_line, check_writable_dir,
                                 checkpoint_step, last_error_line, point_dir, point_record,
                                 prepare_directory, read_attempts, summary_rows, utc_now,
                                 write_summary)
from ..errors import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, InputError

__all__ = ["Sweep", "add_sweep_parser", "sweep_command", "child_environment",
           "mpi_launcher", "available_cores", "settle_cache_file", "other_fluidbed_runs",
           "oversubscription_warning"]

# Running here


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--:--"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def available_cores() -> int:
    """Cores this process may run on (the affinity mask, e.g. a Slurm allocation)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def other_fluidbed_runs() -> list[int]:
    """Process ids of the fluidbed runs on this machine that are not this process: every
    process whose command line is ``... fluidbed_mpi.cli run|resume ...`` (a sweep's point, one
    per MPI rank) or ``... fluidbed run|resume ...`` (a user's run).  Read from /proc (Linux);
    [] where there is none."""
    me = os.getpid()
    pids = []
    try:
        entries = os.listdir("/proc")
    except OSError:
        return []
    for name in entries:
        if not name.isdigit() or int(name) == me:
            continue
        try:
            with open(f"/proc/{name}/cmdline", "rb") as fh:
                argv = fh.read().split(b"\0")
        except OSError:                 # gone, or not ours to read
            continue
        for a, b in zip(argv, argv[1:]):
            if (a.endswith(b"fluidbed_mpi.cli") or a.endswith(b"/fluidbed")) and \
                    b in (b"run", b"resume"):
                pids.append(int(name))
                break
    return sorted(pids)


def oversubscription_warning(others: list[int], jobs: int, ranks: int, cores: int) -> str | None:
    """The warning `Sweep.run` prints when the fluidbed runs already on the machine (``others``,
    process ids) and this sweep's K x R processes are more than the cores, else None.  Why:
    Open MPI's ranks poll while they wait, so a multi-rank run that shares its cores slows
    down several-fold (measured: a 2-rank bed3d_1e4 run 1.1 s a step alone, 5-9 s with one
    1-rank run beside it on 2 cores; docs/campaigns.md)."""
    if not others or len(others) + jobs * ranks <= cores:
        return None
    shown = ", ".join(str(p) for p in others[:8]) + (", ..." if len(others) > 8 else "")
    return (f"warning: {len(others)} other fluidbed run process(es) on this machine (pid "
            f"{shown}); with this sweep's {jobs} x {ranks} that is more processes than the "
            f"{cores} cores, and MPI runs that share cores slow down several-fold "
            f"(docs/campaigns.md): wait for them, or lower --jobs")


def child_environment() -> dict[str, str]:
    """The environment for the runs.

    ``os.environ`` (Python's copy taken at start-up), not the C-level environment: importing
    this package initialised MPI as a singleton, which added PMIX_*/OMPI_* variables to the
    process's own environment; an ``mpirun`` child that inherits them fails silently (exit 1,
    measured with Open MPI 4.1.4). Variables of an enclosing MPI job are removed for the same
    reason. Threads per process default to 1 (the K x R processes fill the cores already).
    """
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PMIX_", "OMPI_COMM_WORLD", "OMPI_MCA_ess", "OMPI_MCA_orte_",
                                "OMPI_MCA_pmix", "OMPI_FILE_LOCATION", "OMPI_UNIVERSE_SIZE",
                                "OMPI_FIRST_RANKS", "OMPI_APP_CTX", "OMPI_NUM_APP_CTX",
                                "OMPI_ARGV", "OMPI_COMMAND"))}
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


def mpi_launcher(ranks: int, total_processes: int, cores: int) -> list[str]:
    """The command prefix that starts one run on ``ranks`` MPI processes.

    ``FLUIDBED_MPIRUN`` (split on spaces) replaces ``mpirun`` if set. With Open MPI, every run
    gets ``--bind-to none`` (otherwise each of the K concurrent mpiruns binds its ranks to the
    same first cores), ``--oversubscribe`` when K x R exceeds the cores, and
    ``--allow-run-as-root`` when running as root.
    """
    base = os.environ.get("FLUIDBED_MPIRUN", "mpirun").split()
    cmd = base + ["-n", str(ranks)]
    if _is_open_mpi(base[0]):
        cmd += ["--bind-to", "none"]
        if total_processes > cores:
            cmd.append("--oversubscribe")
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.append("--allow-run-as-root")
    return cmd


_OPEN_MPI: dict[str, bool] = {}


def _is_open_mpi(exe: str) -> bool:
    if exe not in _OPEN_MPI:
        try:
            r = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=20,
                               env=child_environment())
            _OPEN_MPI[exe] = "Open MPI" in (r.stdout + r.stderr)
        except (OSError, subprocess.SubprocessError):
            _OPEN_MPI[exe] = False
    return _OPEN_MPI[exe]


def fluidbed_command() -> list[str]:
    """How to start ``fluidbed``: this very interpreter, so that the runs use the same code
    (a venv, or PYTHONPATH pointing at a checkout) as the sweep."""
    return [sys.executable, "-m", "fluidbed_mpi.cli"]


def point_action(d: Path) -> list[str]:
    """``resume run.h5`` when the point has a checkpoint, else ``run scene.toml`` (replacing a
    trajectory that a kill left before its first checkpoint)."""
    if (d / CHECKPOINT_FILE).exists() and (d / TRAJECTORY_FILE).exists():
        return ["resume", TRAJECTORY_FILE]
    return ["run", SCENE_FILE, "--output", TRAJECTORY_FILE, "--overwrite"]


def settle_cache_file(scene: Any) -> Path | None:
    """Where a ``fluidbed run`` of ``scene`` caches its settled bed (`dynamics.settling`), or
    None when the scene does not settle (``particles.init`` not "settled") or caching is off."""
    if scene.particles.init != "settled" or not scene.particles.n_mobile:
        return None
    from ..dynamics.settling import SETTLE_TOL, settle_cache_dir, settle_key
    folder = settle_cache_dir()
    if folder is None:
        return None
    return folder / f"{settle_key(scene, scene.particles.settle_steps, SETTLE_TOL)}.npz"


def _process_alive(pid: int, needle: str) -> bool:
    """Whether ``pid`` is alive and its command line mentions ``needle`` (Linux /proc)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        cwd = os.readlink(f"/proc/{pid}/cwd")
    except OSError:
        return False
    return needle in cmdline or cwd.endswith(needle)


@dataclass
class _Running:
    point: Point
    proc: subprocess.Popen
    started: float
    log: Any
    mpi: bool
    start_fraction: float = 0.0


class Sweep:
    """Runs the unfinished points of a campaign in DIR, ``jobs`` at a time, ``ranks`` each.

    The sweep holds DIR's lock while it runs; each point is a ``fluidbed run`` or ``fluidbed
    resume`` child process of the same interpreter. SIGTERM and SIGUSR1 are forwarded to the
    runs (as SIGUSR1 to an ``mpirun``, which relays it to its ranks; Open MPI's mpirun turns a
    SIGTERM into SIGKILL after a short grace time, SIGUSR1 it passes on), no new run starts,
    and after every run has checkpointed and exited the sweep exits 75. SIGINT (Ctrl-C) reaches
    the runs directly from the terminal (same process group); the sweep then only waits.
    """

    def __init__(self, campaign: Campaign, out: Path, *, jobs: int | None = None,
                 ranks: int = 1, stream: TextIO | None = None, poll_s: float = 0.2):
        if ranks < 1:
            raise InputError(f"--ranks {ranks}: must be >= 1 (MPI ranks per run)")
        if jobs is not None and jobs < 1:
            raise InputError(f"--jobs {jobs}: must be >= 1 (runs at a time)")
        self.campaign, self.out, self.ranks = campaign, out, ranks
        self.cores = available_cores()
        self.jobs = jobs if jobs is not None else max(1, self.cores // ranks)
        self.stream = stream if stream is not None else sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.poll_s = poll_s
        self.running: dict[str, _Running] = {}
        self.stop_signal: int | None = None
        self.durations: list[float] = []
        self._t0 = time.monotonic()
        self._last_status = 0.0
        self._sweep_log: TextIO | None = None
        self._settle_files: dict[str, Path | None] = {}
        self._held: set[str] = set()

    # -- messages ---------------------------------------------------------------------------

    def say(self, text: str) -> None:
        line = f"[sweep] {text}"
        if self.tty:
            self.stream.write("\r\033[K")
        self.stream.write(line + "\n")
        self.stream.flush()
        if self._sweep_log is not None:
            self._sweep_log.write(f"{utc_now()} {text}\n")
            self._sweep_log.flush()

    def _counts(self, rows: list[dict]) -> dict[str, int]:
        return {s: sum(1 for r in rows if r["status"] == s) for s in STATUSES}

    def eta(self, todo_points: int) -> float:
        """Seconds until every point is done: remaining work / throughput.

        Work is counted in points; a running point counts for the fraction its run has left
        (from the last progress line ``NN.N%  step k/n`` in its log), a pending one for 1. The
        time per point is the mean over points finished in this sweep, else estimated from
        the running ones (elapsed / fraction done).
        """
        fracs = {pid: self._fraction(r) for pid, r in self.running.items()}
        if self.durations:
            per_point = sum(self.durations) / len(self.durations)
        else:
            # (a resumed run started at the fraction its checkpoint had reached)
            rates = [(time.monotonic() - r.started) / (fracs[pid] - r.start_fraction)
                     for pid, r in self.running.items() if fracs[pid] - r.start_fraction > 0.02]
            if not rates:
                return math.inf
            per_point = sum(rates) / len(rates)
        remaining = todo_points - len(self.running) + sum(1 - f for f in fracs.values())
        return remaining * per_point / self.jobs

    def _fraction(self, r: _Running) -> float:
        path = point_dir(self.out, r.point) / LOG_FILE
        try:
            with open(path, "rb") as f:
                f.seek(max(0, path.stat().st_size - 4096))
                tail = f.read().decode("utf-8", errors="replace")
        except OSError:
            return 0.0
        # a log line "[fluidbed]  50.0%  step k/n ..." or, under mpirun (which gives rank 0 a
        # pseudo-terminal), the progress bar "[####....]  50.0%  step k/n ..."
        found = re.findall(r"[0-9.]+%\s+step (\d+)/\d+", tail)
        if not found:
            return r.start_fraction
        # the run's step is absolute (a resumed run counts from its checkpoint's step)
        return min(1.0, int(found[-1]) / max(1, r.point.scene.time.n_steps))

    def status_line(self, rows: list[dict]) -> str:
        c = self._counts(rows)
        todo = c["running"] + c["pending"]
        return (f"{c['done']}/{len(rows)} done, {c['running']} running, {c['pending']} pending, "
                f"{c['failed']} failed; elapsed {_hms(time.monotonic() - self._t0)}, ETA "
                f"{_hms(self.eta(todo)) if todo else _hms(0)}")

    # -- signals ----------------------------------------------------------------------------

    def _on_signal(self, signum: int, frame: Any) -> None:
        first = self.stop_signal is None
        self.stop_signal = signum
        name = signal.Signals(signum).name
        if signum == signal.SIGINT:
            if first:
                self.say(f"{name}: no new runs; the runs got it from the terminal and "
                         "checkpoint")
            return
        for r in self.running.values():
            try:
                r.proc.send_signal(signal.SIGUSR1 if r.mpi else signum)
            except ProcessLookupError:
                pass
        if first:
            self.say(f"{name}: forwarded to {len(self.running)} run(s); waiting for their "
                     "checkpoints, no new runs")

    # -- one point --------------------------------------------------------------------------

    def settle_file(self, p: Point) -> Path | None:
        """`settle_cache_file` of the point's scene (computed once per point)."""
        if p.id not in self._settle_files:
            self._settle_files[p.id] = settle_cache_file(p.scene)
        return self._settle_files[p.id]

    def next_startable(self, queue: list[Point]) -> int | None:
        """Index in ``queue`` of the first point that may start now, or None.

        Points whose scenes settle the same bed (the same `settle_cache_file`: e.g. a u_inf line
        from one settled scene) settle it once: while a running point is settling a bed that is
        not in the cache yet, the points that need the same bed wait (they read it from the
        cache when it is there) and the next point that does not need it starts instead.  A
        point that resumes from its checkpoint does not settle and never waits.
        """
        busy = {self.settle_file(r.point) for r in self.running.values()} - {None}
        for i, p in enumerate(queue):
            f = self.settle_file(p)
            if (f is None or f not in busy or f.exists()
                    or point_action(point_dir(self.out, p))[0] == "resume"):
                return i
            if p.id not in self._held:
                self._held.add(p.id)
                holder = next(r.point.id for r in self.running.values()
                              if self.settle_file(r.point) == f)
                self.say(f"hold {p.id}: {holder} is settling the same bed (cached as {f})")
        return None

    def _start(self, p: Point) -> None:
        d = point_dir(self.out, p)
        action = point_action(d)
        mpi = self.ranks > 1
        cmd = (mpi_launcher(self.ranks, self.jobs * self.ranks, self.cores) if mpi else [])
        cmd += fluidbed_command() + action
        log = open(d / LOG_FILE, "ab")
        n_attempt = sum(1 for a in read_attempts(d) if a["event"] == "start") + 1
        log.write(f"\n=== attempt {n_attempt}: {' '.join(action)} "
                  f"({self.ranks} rank(s)) at {utc_now()} on {socket.gethostname()}\n".encode())
        log.flush()
        proc = subprocess.Popen(cmd, cwd=d, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, env=child_environment())
        append_line(d / ATTEMPTS_FILE, {"event": "start", "action": action[0], "at": utc_now(),
                                        "host": socket.gethostname(), "pid": proc.pid,
                                        "ranks": self.ranks})
        step0 = checkpoint_step(d) if action[0] == "resume" else None
        self.running[p.id] = _Running(p, proc, time.monotonic(), log, mpi,
                                      (step0 or 0) / max(1, p.scene.time.n_steps))
        self.say(f"start {p.id}: {action[0]} ({self.ranks} rank(s))")
        if self.stop_signal not in (None, signal.SIGINT):
            # the signal came while this run was being started: it must checkpoint too
            proc.send_signal(signal.SIGUSR1 if mpi else self.stop_signal)

    def _finish(self, r: _Running, rc: int) -> dict:
        d = point_dir(self.out, r.point)
        wall = time.monotonic() - r.started
        r.log.close()
        interrupted = self.stop_signal is not None and rc != EXIT_OK
        rec: dict[str, Any] = {"event": "end", "exit_status": rc, "wall_time_s": round(wall, 3),
                               "at": utc_now()}
        if interrupted:
            rec["interrupted"] = True
        if rc not in (EXIT_OK, EXIT_INTERRUPTED) and not interrupted:
            rec["error"] = last_error_line(d)
        append_line(d / ATTEMPTS_FILE, rec)
        row = point_record(self.out, r.point)
        if row["status"] == "done":
            self.durations.append(wall)
        detail = f": {row['error']}" if row["error"] else ""
        self.say(f"{row['status']} {r.point.id} (exit status {rc}, {_hms(wall)}){detail}")
        return row

    # -- the loop ---------------------------------------------------------------------------

    def run(self) -> int:
        """Run every point that is not done; returns the sweep's exit status."""
        lock = DirectoryLock(self.out)
        if not lock.acquire():
            raise InputError(f"--out {str(self.out)!r} is in use by another fluidbed sweep "
                             f"(pid/host {lock.holder()}); wait for it or stop it")
        handlers = {}
        try:
            if self.ranks > 1:
                launcher = mpi_launcher(self.ranks, self.jobs * self.ranks, self.cores)[0]
                if shutil.which(launcher) is None:
                    raise InputError(f"--ranks {self.ranks}: the MPI launcher {launcher!r} is not "
                                     "on PATH (install Open MPI, or set FLUIDBED_MPIRUN)")
            self._sweep_log = open(self.out / SWEEP_LOG, "a", encoding="utf-8")
            todo = self._todo()
            n = len(self.campaign.points)
            self.say(f"campaign {self.campaign.name!r}: {n} point(s), {n - len(todo)} done, "
                     f"{len(todo)} to run, {self.jobs} at a time on {self.ranks} rank(s) each "
                     f"({self.cores} cores) -> {self.out}")
            warning = oversubscription_warning(other_fluidbed_runs(), min(self.jobs, len(todo)),
                                               self.ranks, self.cores) if todo else None
            if warning:
                self.say(warning)
            for s in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT):
                handlers[s] = signal.signal(s, self._on_signal)
            rows = write_summary(self.campaign, self.out)
            queue = list(todo)
            while queue or self.running:
                while queue and len(self.running) < self.jobs and self.stop_signal is None:
                    i = self.next_startable(queue)
                    if i is None:           # every pending point waits for a settling bed
                        break
                    self._start(queue.pop(i))
                    rows = write_summary(self.campaign, self.out, self.running)
                changed = False
                for pid, r in list(self.running.items()):
                    rc = r.proc.poll()
                    if rc is not None:
                        del self.running[pid]
                        self._finish(r, rc)
                        changed = True
                if changed:
                    rows = write_summary(self.campaign, self.out, self.running)
                    self.say(self.status_line(rows))
                if self.stop_signal is not None and not self.running:
                    break
                self._progress(rows)
                time.sleep(self.poll_s)
            rows = write_summary(self.campaign, self.out)
            c = self._counts(rows)
            self.say(f"finished: {c['done']}/{n} done, {c['failed']} failed, {c['pending']} "
                     f"pending; {_hms(time.monotonic() - self._t0)}; summary: "
                     f"{self.out / SUMMARY_FILE}")
            if self.stop_signal is not None:
                self.say("interrupted: re-run the same command to continue")
                return EXIT_INTERRUPTED
            return EXIT_FAILURE if c["failed"] else EXIT_OK
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
            for r in self.running.values():  # only on an exception in the loop itself
                if r.proc.poll() is None:
                    r.proc.send_signal(signal.SIGUSR1 if r.mpi else signal.SIGTERM)
                    r.proc.wait()
                r.log.close()
            if self._sweep_log is not None:
                self._sweep_log.close()
                self._sweep_log = None
            lock.release()

    def _todo(self) -> list[Point]:
        todo = []
        for p in self.campaign.points:
            d = point_dir(self.out, p)
            attempts = read_attempts(d)
            if attempts and attempts[-1]["event"] == "start":
                pid = attempts[-1].get("pid")
                if (attempts[-1].get("host") == socket.gethostname() and isinstance(pid, int)
                        and _process_alive(pid, str(d))):
                    raise InputError(f"point {p.id} is still being run by process {pid} (left "
                                     "by a sweep that was killed alone): wait for it to end or "
                                     "stop it, then re-run")
            if point_record(self.out, p)["status"] != "done":
                todo.append(p)
        return todo

    def _progress(self, rows: list[dict]) -> None:
        now = time.monotonic()
        every = 1.0 if self.tty else 60.0
        if now - self._last_status < every:
            return
        self._last_status = now
        rows = [dict(r, status="running" if r["point"] in self.running else r["status"])
                for r in rows]
        if self.tty:
            self.stream.write("\r\033[K[sweep] " + self.status_line(rows))
            self.stream.flush()
        else:
            self.say(self.status_line(rows))


# --------------------------------------------------------------------------------------------
# Command line (the `sweep` subcommand of `fluidbed`)


def add_sweep_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``fluidbed sweep`` to the CLI's subparsers."""
    sw = sub.add_parser(
        "sweep", allow_abbrev=False, help="run a campaign (parameter sweep), or emit it for "
        "Slurm/PBS", description="Run every point of a campaign as its own fluidbed run "
        "(resumable: re-run the same command after a kill), or write job-array scripts.")
    sw.add_argument("campaign", metavar="CAMPAIGN", nargs="?",
                    help="campaign TOML file or shipped campaign name (see --list); with "
                         "--collect: optional (DIR's campaign.toml is used)")
    sw.add_argument("--out", metavar="DIR", help="sweep directory (created)")
    sw.add_argument("--jobs", type=int, metavar="K",
                    help="runs at a time (default: cores // ranks)")
    sw.add_argument("--ranks", type=int, default=1, metavar="R",
                    help="MPI ranks per run (default 1; mpirun when > 1)")
    sw.add_argument("--emit", choices=("slurm", "pbs"),
                    help="instead of running: write a job-array script (one task per point), "
                         "a dependent aggregation job and submit.sh, and print the command")
    sw.add_argument("--walltime", default="24:00:00", metavar="HH:MM:SS",
                    help="with --emit: wall-time limit of each array task (default 24:00:00)")
    sw.add_argument("--force", action="store_true",
                    help="accept a changed campaign under an existing DIR (changed points are "
                         "moved to DIR/superseded/ and run afresh)")
    sw.add_argument("--collect", action="store_true",
                    help="only rebuild DIR/summary.csv from the point folders and print it")
    sw.add_argument("--list", action="store_true", help="list the shipped campaigns")
    return sw


def _print_rows(campaign: Campaign, rows: list[dict], stream: TextIO) -> None:
    cols = list(campaign.columns) + ["seed", "status", "wall_time_s", "step", "n_steps"]
    widths = {c: max(len(c), *(len(str(r.get(c, ""))) for r in rows)) for c in cols}
    stream.write("  ".join(c.ljust(widths[c]) for c in cols) + "\n")
    for r in rows:
        stream.write("  ".join(str(r.get(c, "")).ljust(widths[c]) for c in cols) + "\n")


def sweep_command(args: argparse.Namespace) -> int:
    """``fluidbed sweep``: validate everything, then run, emit or collect."""
    if args.list:
        for name in list_campaigns():
            c = load_campaign(name)
            print(f"{name:<24} {len(c.points):>4} points  {c.spec.get('description', '')}")
        return EXIT_OK
    if not args.out:
        raise InputError("--out DIR is required (the sweep directory)")
    out = Path(args.out).absolute()
    if args.collect:
        return _collect(args, out)
    if not args.campaign:
        raise InputError("CAMPAIGN is required (a campaign TOML file or a shipped name)")
    if args.ranks is not None and args.ranks < 1:
        raise InputError(f"--ranks {args.ranks}: must be >= 1 (MPI ranks per run)")
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs {args.jobs}: must be >= 1 (runs at a time)")
    campaign = load_campaign(args.campaign)
    if args.emit:
        from .emit import check_walltime, emit
        check_walltime(args.walltime)
        _prepare_locked(campaign, out, args.force)
        submit = emit(campaign, out, args.emit, ranks=args.ranks, walltime=args.walltime)
        print(f"[sweep] wrote {args.emit} scripts for {len(campaign.points)} point(s) under "
              f"{submit.parent}; submit with:\n{'bash ' + str(submit)}")
        return EXIT_OK
    _prepare_locked(campaign, out, args.force)
    return Sweep(campaign, out, jobs=args.jobs, ranks=args.ranks).run()


def _prepare_locked(campaign: Campaign, out: Path, force: bool) -> None:
    check_writable_dir(out)
    lock = DirectoryLock(out)
    if not lock.acquire():
        raise InputError(f"--out {str(out)!r} is in use by another fluidbed sweep (pid/host "
                         f"{lock.holder()}); wait for it or stop it")
    try:
        diffs = prepare_directory(campaign, out, force=force, log=sys.stdout)
        if diffs:
            print(f"[sweep] --force: campaign changed ({len(diffs)} difference(s), first: "
                  f"{diffs[0]})")
    finally:
        lock.release()


def _collect(args: argparse.Namespace, out: Path) -> int:
    resolved = out / RESOLVED_FILE
    if not resolved.is_file():
        raise InputError(f"--out {str(out)!r}: no {RESOLVED_FILE} there (not a sweep directory)")
    stored = load_resolved_campaign(resolved)
    if args.campaign:
        given = load_campaign(args.campaign)
        diffs = document_differences(tomllib.loads(stored.resolved_toml()),
                                     tomllib.loads(given.resolved_toml()))
        if diffs:
            raise InputError(f"CAMPAIGN {args.campaign!r} differs from {resolved}: "
                             + "; ".join(diffs[:5]))
    lock = DirectoryLock(out)
    if lock.acquire():
        try:
            rows = write_summary(stored, out)
        finally:
            lock.release()
        print(f"[sweep] {out / SUMMARY_FILE}:")
    else:
        _, rows = summary_rows(stored, out)
        print(f"[sweep] a sweep is running on {out} (pid/host {lock.holder()}); its summary.csv "
              "is live. Current state:")
    _print_rows(stored, rows, sys.stdout)
    failed = sum(1 for r in rows if r["status"] == "failed")
    return EXIT_FAILURE if failed else EXIT_OK
