"""The ``fluidbed`` command line.

::

    fluidbed run SCENE.toml|NAME [--set key=value ...] [--output FILE] [--steps N]
                 [--overwrite] [--verbose] [PETSc options, e.g. -fb_ksp_monitor -fb_ksp_type gmres]
    fluidbed resume FILE [--steps N] [--verbose] [PETSc options]
    fluidbed info FILE
    fluidbed plot FILE [--out DIR] [--snapshots N]
    fluidbed scenes

``run`` builds the scene (shipped name or TOML file, then ``--set`` overrides, validated),
writes the initial configuration as frame 0, then the trajectory and checkpoints while the
simulation runs (progress and ETA on rank 0), a last checkpoint at the end (so ``resume`` starts
there), then the XDMF index and the summary plots if ``output.xdmf`` / ``output.plots``. ``resume``
continues a run from its last checkpoint (bit-identically), by ``--steps`` more steps or up to
``time.t_end``. ``info`` and ``plot`` read any trajectory file (also a running or killed one)
and need no simulation module and no MPI run.

Options that argparse does not know are PETSc options: they go after the other arguments and
reach the PETSc options database before any PETSc object is created (``petsc4py.init`` when
PETSc is not yet initialised; otherwise, since importing this package already initialised it,
they are inserted into the options database, which every ``setFromOptions()`` reads).

Run under MPI as ``mpirun -n 4 fluidbed run thesis_cell``. Exit status (``errors.EXIT_*``): 0
finished, 2 bad input (message on stderr, no traceback), 3 a solve failed, 4 the collision pass
failed, 5 the state became non-finite (each: one message on rank 0, the last good state
checkpointed, the trajectory's ``run_status`` says how it ended; ``--verbose`` adds the
traceback), 75 stopped by SIGTERM/SIGUSR1/SIGINT after the current step, checkpointed (resume to
continue), 1 an unexpected error (a bug: traceback).  A scene with ``particles.init =
"settled"`` is settled first, as its own stage with its own progress lines; the settled bed is
cached (``initial_conditions.settle_cache_dir``), so the next run of the scene starts at once.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import sys
import time
from importlib import resources
from pathlib import Path
from typing import Any, Sequence, TextIO

from .errors import InputError

__all__ = ["main", "Progress", "build_parser"]

PROG = "fluidbed"


# --------------------------------------------------------------------------------------------
# Progress


def _is_terminal(stream: Any) -> bool:
    """A terminal a person watches: Open MPI gives rank 0 a pseudo-terminal even when mpirun's
    output goes to a file, so under mpirun only ``FLUIDBED_PROGRESS=bar`` asks for the bar."""
    import os
    if os.environ.get("FLUIDBED_PROGRESS") in ("bar", "lines"):
        return os.environ["FLUIDBED_PROGRESS"] == "bar"
    if "OMPI_COMM_WORLD_SIZE" in os.environ or "PMI_SIZE" in os.environ:
        return False
    return bool(getattr(stream, "isatty", lambda: False)())


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--:--"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Progress:
    """Progress of a run: a bar with ETA on a terminal, else a log line every ~10%.

    Call it with the State (or anything with a ``step``) after each step; it is usable directly
    as ``Simulation.run(callback=...)`` whatever the callback's arguments (the first one with a
    ``step`` attribute is used). Silent when ``enabled`` is False (ranks other than 0).

    Args:
        total: steps this run will take.
        start_step: step number of the initial state.
        dt: nominal step, a/U0 (to show the time).
    """

    def __init__(self, total: int, start_step: int = 0, dt: float = 0.0, *,
                 enabled: bool = True, stream: TextIO | None = None, width: int = 30):
        self.total = max(int(total), 1)
        self.start_step = int(start_step)
        self.dt = float(dt)
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stdout
        self.tty = _is_terminal(self.stream)
        self.width = width
        self._t0 = time.perf_counter()
        self._last_draw = -1.0
        self._next_decile = 1
        self._done = 0

    def __call__(self, *args: Any, **kwargs: Any) -> None:
        for obj in (*args, *kwargs.values()):
            step = getattr(obj, "step", None)
            if step is not None:
                self.update(int(step))
                return

    def _line(self, done: int) -> tuple[float, str]:
        frac = min(max(done / self.total, 0.0), 1.0)
        elapsed = time.perf_counter() - self._t0
        eta = elapsed * (1 - frac) / frac if frac > 0 else math.inf
        step = self.start_step + done
        t = f"  t = {step * self.dt:.4g}" if self.dt else ""
        return frac, (f"{frac * 100:5.1f}%  step {step}/{self.start_step + self.total}{t}  "
                      f"elapsed {_hms(elapsed)}  ETA {_hms(eta)}")

    def update(self, step: int) -> None:
        """Report that ``step`` (absolute step number) is done."""
        if not self.enabled:
            return
        self._done = done = step - self.start_step
        frac, text = self._line(done)
        if self.tty:
            now = time.perf_counter()
            if now - self._last_draw < 0.2 and done < self.total:
                return  # redrawing more often only costs time
            self._last_draw = now
            filled = int(round(frac * self.width))
            bar = "#" * filled + "." * (self.width - filled)
            self.stream.write(f"\r[{bar}] {text}")
            self.stream.flush()
        elif frac * 10 >= self._next_decile:
            self._next_decile = int(frac * 10) + 1
            self.stream.write(f"[{PROG}] {text}\n")
            self.stream.flush()

    def finish(self) -> None:
        """End the bar's line (terminal) and report the total time."""
        if not self.enabled:
            return
        if self.tty:
            self._last_draw = -1.0
            self.update(self.start_step + self._done)
            self.stream.write("\n")
        elapsed = time.perf_counter() - self._t0
        self.stream.write(f"[{PROG}] {self._done} steps in {_hms(elapsed)}\n")
        self.stream.flush()


# --------------------------------------------------------------------------------------------
# Parser


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (PETSc options are left over by ``parse_known_args``)."""
    # allow_abbrev=False and no one-letter options: single-dash PETSc options such as
    # -fb_ksp_monitor must never be mistaken for ours.
    p = argparse.ArgumentParser(
        prog=PROG, allow_abbrev=False,
        description="Stokesian dynamics of the ideal fluidized bed (Ichiki 1996), MPI/PETSc.",
        epilog="Unknown single-dash options (after the other arguments) are PETSc options.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = sub.add_parser("run", allow_abbrev=False, help="run a scene",
                         description="Run a scene; PETSc options may follow the arguments.")
    run.add_argument("scene", metavar="SCENE", help="TOML file or shipped scene name "
                     "(see 'fluidbed scenes')")
    run.add_argument("--set", dest="overrides", metavar="KEY=VALUE", nargs="+",
                     action="extend", default=[],
                     help="override scene fields, e.g. --set physics.u_inf=0.2 time.t_end=50")
    run.add_argument("--output", metavar="FILE", help="trajectory file (sets output.file)")
    run.add_argument("--steps", type=int, metavar="N",
                     help="number of steps (default: up to time.t_end)")
    run.add_argument("--overwrite", action="store_true",
                     help="replace an existing output file and its checkpoint")
    run.add_argument("--verbose", action="store_true",
                     help="log every output step on rank 0 (default: only when stdout is not "
                          "a terminal, where the progress bar would be overwritten)")

    res = sub.add_parser("resume", allow_abbrev=False, help="continue a run from its checkpoint",
                         description="Continue a run from its last checkpoint.")
    res.add_argument("file", metavar="FILE", help="trajectory file of the run")
    res.add_argument("--steps", type=int, metavar="N",
                     help="steps to add (default: up to time.t_end)")
    res.add_argument("--verbose", action="store_true", help="as for run")

    info = sub.add_parser("info", allow_abbrev=False, help="describe a trajectory file")
    info.add_argument("file", metavar="FILE")

    plot = sub.add_parser("plot", allow_abbrev=False, help="snapshot and E/H plots of a file")
    plot.add_argument("file", metavar="FILE")
    plot.add_argument("--out", metavar="DIR", help="output folder (default: the file's)")
    plot.add_argument("--snapshots", type=int, default=8, metavar="N",
                      help="number of snapshot strips (default 8)")

    sub.add_parser("scenes", allow_abbrev=False, help="list the shipped scenes")

    ana = sub.add_parser("analyze", allow_abbrev=False,
                         help="chapter-4 observables of a trajectory (T_bub, E_bar, D_p, ...)",
                         description="Steady-state observables of one trajectory with standard "
                                     "errors (fluidbed_mpi.analysis.observables.summarize).")
    ana.add_argument("file", metavar="FILE", help="trajectory file")
    ana.add_argument("--json", action="store_true", help="print the summary as JSON")
    from .campaign.runner import add_sweep_parser  # fluidbed sweep (fluidbed_mpi/campaign/)
    add_sweep_parser(sub)
    return p


def _petsc_args(parser: argparse.ArgumentParser, extras: list[str]) -> list[str]:
    """Check that what argparse left over looks like PETSc options (-name [value] ...)."""
    if not extras:
        return []
    if not extras[0].startswith("-") or extras[0] == "-":
        parser.error(f"unexpected argument {extras[0]!r}")
    for tok in extras:
        if tok.startswith("--"):
            parser.error(f"unrecognized option {tok!r} (PETSc options have one dash)")
    return extras


def _init_petsc(petsc_args: list[str]) -> Any:
    """Initialise PETSc with the command-line options; returns the PETSc module.

    ``petsc4py.init`` only takes effect before PETSc is first imported. Importing this package
    already imports it (the far-field modules), so the options are then put into the options
    database directly: every ``setFromOptions()`` afterwards sees them.
    """
    import petsc4py
    already = "petsc4py.PETSc" in sys.modules
    petsc4py.init([sys.argv[0] or PROG] + list(petsc_args))
    from petsc4py import PETSc
    if already and petsc_args:
        opts = PETSc.Options()
        for name, value in _option_pairs(petsc_args):
            opts.setValue(name, value)
        if any(n.startswith("log_view") for n, _ in _option_pairs(petsc_args)):
            PETSc.Log.begin()  # -log_view needs logging on from the start
    return PETSc


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _option_pairs(args: Sequence[str]) -> list[tuple[str, str | None]]:
    """``[-a, 1, -b]`` -> ``[("a", "1"), ("b", None)]`` (a negative number is a value)."""
    pairs: list[tuple[str, str | None]] = []
    for tok in args:
        if tok.startswith("-") and not _is_number(tok):
            pairs.append((tok.lstrip("-"), None))
        elif pairs and pairs[-1][1] is None:
            pairs[-1] = (pairs[-1][0], tok)
        else:
            raise InputError(f"PETSc option value {tok!r} does not follow an option name")
    return pairs


# --------------------------------------------------------------------------------------------
# Commands


def _setup_logging(rank: int, size: int, verbose: bool) -> None:
    """Rank-aware logging: rank 0 informative, the other ranks warnings only.

    On a terminal the progress bar shows the run, so the per-step INFO lines of the simulation
    are kept for ``--verbose``; in a batch job (stdout not a terminal) they go to the log.
    """
    informative = rank == 0 and (verbose or not _is_terminal(sys.stdout))
    logging.basicConfig(
        level=logging.INFO if informative else logging.WARNING,
        format=f"%(asctime)s [rank {rank}/{size}] %(name)s %(levelname)s: %(message)s")


def _say(rank: int, *msg: Any) -> None:
    if rank == 0:
        print(f"[{PROG}]", *msg, flush=True)


def _with_output_and_steps(scene: Any, output: str | None, end_step: int | None) -> Any:
    """The scene with output.file set and, if needed, t_end extended to reach ``end_step``."""
    if output is not None:
        scene = dataclasses.replace(scene, output=dataclasses.replace(scene.output, file=output))
    if end_step is not None and end_step > scene.time.n_steps:
        scene = dataclasses.replace(
            scene, time=dataclasses.replace(scene.time, t_end=end_step * scene.time.dt))
    return scene


def _solver_info(scene: Any, petsc_args: list[str], comm: Any) -> dict:
    """The scene's solver settings and the PETSc command line (stored in the trajectory with
    the solver's own record, see `_simulate`)."""
    info: dict[str, Any] = {
        "method": scene.solver.method, "options": scene.solver.options,
        "max_iterations": scene.solver.max_iterations, "accuracy": scene.accuracy.to_dict(),
        "petsc_command_line": list(petsc_args), "mpi_size": comm.getSize(),
    }
    # what the solver derives and uses is its own record (`TerminalVelocitySolver.describe`,
    # added as "solver" after the first solve): no restated defaults here
    return info


def _final_outputs(scene: Any, path: Path, rank: int) -> None:
    """XDMF index and plots (rank 0); a failure here never costs the run."""
    if rank != 0:
        return
    from .io import write_xdmf
    if scene.output.xdmf:
        try:
            _say(rank, f"XDMF index: {write_xdmf(path)}")
        except InputError as exc:
            _say(rank, f"no XDMF index: {exc}")
    if scene.output.plots:
        try:
            from .io.plots import plot_all
            for png in plot_all(path):
                _say(rank, f"plot: {png}")
        except Exception as exc:  # plotting is a convenience; the data are safe on disk
            _say(rank, f"plots failed: {type(exc).__name__}: {exc}")


class RunStopped(Exception):
    """A run ended early, cleanly: ``status`` is the exit status, ``message`` the one line
    rank 0 prints (the trajectory's ``run_status`` says the same)."""

    def __init__(self, status: int, message: str, cause: BaseException | None = None):
        super().__init__(message)
        self.status = status
        self.message = message
        self.cause = cause


class StopRequest:
    """SIGTERM, SIGUSR1 and SIGINT ask a run to stop at the end of its current step.

    The handler only sets a flag; `requested` is collective (an allreduce, once per step), so
    every rank stops after the same step, writes the same checkpoint and exits with
    `EXIT_INTERRUPTED`.  Under ``mpirun`` send SIGUSR1 (Open MPI forwards it to every rank
    and lets them run; its own SIGTERM handling kills the ranks about a second later); a
    scheduler's pre-emption signal (Slurm ``--signal=USR1@120``, PBS ``qsig -s USR1``) is the
    way to stop before a wall-time limit.  The previous handlers come back on `restore`.
    """

    SIGNALS = ("SIGTERM", "SIGUSR1", "SIGINT")

    def __init__(self, comm: Any):
        self.comm = comm.tompi4py() if hasattr(comm, "tompi4py") else comm
        self.signal_name: str | None = None
        self._old: dict[int, Any] = {}
        for name in self.SIGNALS:
            sig = getattr(signal, name, None)
            if sig is not None:
                try:
                    self._old[sig] = signal.signal(sig, self._handle)
                except ValueError:       # not the main thread (e.g. an embedding caller)
                    pass

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal_name is None:
            self.signal_name = signal.Signals(signum).name

    def requested(self) -> bool:
        """True on every rank if any rank has received a stop signal (collective)."""
        from mpi4py import MPI
        local = 1 if self.signal_name is not None else 0
        if self.comm.Get_size() == 1:
            return bool(local)
        return bool(self.comm.allreduce(local, op=MPI.MAX))

    def name(self) -> str:
        names = self.comm.allgather(self.signal_name)
        return next((n for n in names if n), "a signal")

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


def _settle_progress(rank: int) -> Any:
    """Progress of the settling stage on rank 0: a line per step on a terminal, else one
    every 10 steps (and the first)."""
    if rank != 0:
        return None
    tty = _is_terminal(sys.stdout)
    t0 = time.perf_counter()

    def show(d: dict) -> None:
        line = (f"[{PROG}] settling: step {d['step']}/{d['max_steps']} (t = {d['t']:g} a/U0), "
                f"drift speed {d['mean_speed']:.3g} U0 (stops below {d['tol']:g}; this step "
                f"{d.get('step_speed', float('nan')):.3g}), "
                f"H = {d['height']:.2f} a, {_hms(time.perf_counter() - t0)}")
        if tty:
            print("\r" + line.ljust(110), end="", flush=True)
        elif d["step"] == 1 or d["step"] % 10 == 0:
            print(line, flush=True)
    return show


def _initial_state(scene: Any, comm: Any, rank: int) -> tuple[Any, dict]:
    """The scene's initial state (settled first when the scene asks for it), and its record."""
    import numpy as np

    from .dynamics.initial_conditions import initial_positions
    from .dynamics.simulation import State
    record: dict = {}
    if scene.particles.init == "settled":
        how = ("free draining, V = F" if scene.particles.settle_hydrodynamics == "stokes_drag"
               else "the model's hydrodynamics")
        _say(rank, f"settling the bed first (u_inf = 0, St = 0, {how}; cached per scene)")
    x, fixed = initial_positions(scene, comm, progress=_settle_progress(rank),
                                 settle_record=record)
    if record and rank == 0:
        if _is_terminal(sys.stdout):
            print(flush=True)
        _say(rank, f"settled: {record['status']} after {record['steps']} steps"
                   + (f" (read from the cache {record['cache_file']})" if record["from_cache"]
                      else (f", {record['wall_time']:.1f} s" + (
                          f"; cached in {record['cache_file']}" if record["cache_file"] else ""))))
    nm = int((~fixed).sum())
    info = {"initial_condition": scene.particles.init}
    if record:
        info["settle"] = record
    return State(0, 0.0, x, np.zeros((nm, 3)), None, fixed), info


def _simulate(PETSc: Any, scene: Any, path: Path, petsc_args: list[str], n_steps: int | None,
              start_step: int, *, state: Any = None, resume: bool = False,
              overwrite: bool = False, verbose: bool = False) -> int:
    """Settle (if asked) + writer + Simulation + final checkpoint, XDMF and plots.

    PETSc is initialised already.  An expected failure (SolverError, CollisionError, a
    non-finite state) or a stop signal checkpoints the last good state, records how the run
    ended in the trajectory's ``run_status`` and raises `RunStopped` with the exit status.
    """
    from .dynamics.collisions import CollisionError
    from .errors import (EXIT_COLLISION, EXIT_INTERRUPTED, EXIT_NONFINITE, EXIT_SOLVER,
                         NonFiniteStateError, SolverError)
    from .io import TrajectoryWriter
    from .dynamics.simulation import Simulation

    comm = PETSc.COMM_WORLD
    rank = comm.getRank()
    _setup_logging(rank, comm.getSize(), verbose)
    stop = StopRequest(comm)
    try:
        run_info: dict = {}
        if state is None:
            state, run_info = _initial_state(scene, comm, rank)
        total = n_steps if n_steps is not None else scene.time.n_steps - start_step
        _say(rank, f"{'resuming' if resume else 'running'} {scene.n_total} spheres "
                   f"({scene.particles.n_mobile} mobile), {total} steps of dt = "
                   f"{scene.time.dt:g} a/U0 from step {start_step} on {comm.getSize()} rank(s) "
                   f"-> {path}")
        progress = Progress(total, start_step, scene.time.dt, enabled=rank == 0)
        # the Simulation (and its first solve) before the file, so that the file records what
        # the solver actually uses (its own `describe`); a failure of that first solve is
        # reported through the file like any other
        sim = None
        first_failure = None
        try:
            sim = Simulation(scene, comm, None, state=state)
        except (SolverError, CollisionError, NonFiniteStateError) as exc:
            first_failure = exc
        solver_info = _solver_info(scene, petsc_args, comm)
        if sim is not None:
            solver_info["solver"] = sim.solver_record()
        with TrajectoryWriter(path, scene, comm, solver_info=solver_info,
                              resume=resume, overwrite=overwrite,
                              run_info=None if resume else run_info) as writer:
            try:
                if first_failure is not None:
                    raise first_failure
                sim.writer = writer
                if not resume and sim.state.step % scene.output.every == 0:
                    # The initial configuration as frame 0 (the simulation writes after each step).
                    writer.write_step(sim.state, None)

                def after_step(st: Any, stats: Any) -> bool:
                    progress(st)
                    return stop.requested()
                final = sim.run(n_steps=n_steps, callback=after_step)
            except (SolverError, CollisionError, NonFiniteStateError) as exc:
                good = sim.state if sim is not None else None
                code = (EXIT_SOLVER if isinstance(exc, SolverError) else
                        EXIT_COLLISION if isinstance(exc, CollisionError) else EXIT_NONFINITE)
                where = "in the initial solve" if good is None or sim is None else (
                    f"in step {int(good.step) + 1} (t = {float(good.t):g} a/U0)")
                saved = ""
                if good is not None and good.V is not None:
                    if writer.last_checkpoint_step != int(good.step):
                        writer.write_checkpoint(good)
                    saved = (f"; the last good state (step {int(good.step)}) is checkpointed: "
                             f"`{PROG} resume {path}` continues from it")
                msg = f"run failed {where}: {type(exc).__name__}: {exc}{saved}"
                writer.set_status("failed: " + msg)
                raise RunStopped(code, msg, exc) from exc
            finally:
                if sim is not None:
                    sim.close()                # frees the FFT plans kept for the run
            if writer.last_checkpoint_step != int(final.step):
                writer.write_checkpoint(final)  # so that resume starts from the very end
            stopped = final.step < start_step + total and stop.requested()
            if stopped:
                msg = (f"stopped by {stop.name()} after step {int(final.step)} (t = "
                       f"{float(final.t):g} a/U0), checkpointed: `{PROG} resume {path}` "
                       "continues")
                writer.set_status("stopped: " + msg)
            else:
                writer.set_status(f"finished: step {int(final.step)}, t = {float(final.t):g} "
                                  "a/U0")
        progress.finish()
        if stopped:
            raise RunStopped(EXIT_INTERRUPTED, msg)
        _final_outputs(scene, path, rank)
        return 0
    finally:
        stop.restore()


def _cmd_run(args: argparse.Namespace, petsc_args: list[str]) -> int:
    from .config import apply_overrides, load_scene
    if args.steps is not None and args.steps < 1:
        raise InputError(f"--steps {args.steps}: must be >= 1")
    scene = apply_overrides(load_scene(args.scene), args.overrides)
    scene = _with_output_and_steps(scene, args.output, args.steps)
    PETSc = _init_petsc(petsc_args)  # before anything that creates PETSc objects
    return _simulate(PETSc, scene, Path(scene.output.file), petsc_args, args.steps, 0,
                     overwrite=args.overwrite, verbose=args.verbose)


def _cmd_resume(args: argparse.Namespace, petsc_args: list[str]) -> int:
    PETSc = _init_petsc(petsc_args)  # before the simulation module is imported
    from .io import read_checkpoint
    if args.steps is not None and args.steps < 1:
        raise InputError(f"--steps {args.steps}: must be >= 1")
    path = Path(args.file)
    if not path.exists():
        raise InputError(f"resume {str(path)!r}: no such file")
    scene, state = read_checkpoint(path)
    start = int(state.step)
    end = start + args.steps if args.steps is not None else None
    scene = _with_output_and_steps(scene, str(path), end)
    if end is None and start >= scene.time.n_steps:
        print(f"[{PROG}] {path}: the checkpoint is at step {start}, already at time.t_end = "
              f"{scene.time.t_end:g}; use --steps N to continue further")
        return 0
    return _simulate(PETSc, scene, path, petsc_args, args.steps if args.steps is not None
                     else scene.time.n_steps - start, start, state=state, resume=True,
                     verbose=args.verbose)


def _fmt_range(a: Any, fmt: str = "{:.6g}") -> str:
    import numpy as np
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return "not reported"
    return (f"mean {fmt.format(a.mean())}, min {fmt.format(a.min())}, "
            f"max {fmt.format(a.max())}")


def _status_text(run_status: str, writer: str, attrs: Any, series: dict[str, Any],
                 ck: dict[str, Any] | None) -> str:
    """The ``status:`` line of `fluidbed info`: the recorded ``run_status`` of a file closed
    cleanly; for one whose HDF5 write flags are still set, whether its writer runs or was
    killed (``Trajectory.writer_state``), up to which step and time the frames are complete,
    and where `fluidbed resume` would continue."""
    if writer == "closed":
        return run_status or "closed cleanly"
    if len(series["step"]):
        frames = (f"frames complete up to step {int(series['step'][-1])}, "
                  f"t = {float(series['time'][-1]):.6g} a/U0")
    else:
        frames = "no complete frame"
    who = f"process {attrs.get('writer_pid', '?')} on {attrs.get('writer_host', '?')}"
    if writer == "alive":
        return f"still being written by {who}: {frames} so far"
    if ck is not None and not ck["other_run"]:
        then = (f"`fluidbed resume` continues from the checkpoint at step {ck['step']}, "
                f"t = {ck['t']:.6g} a/U0")
    else:
        then = "no usable checkpoint: `fluidbed resume` cannot continue it"
    # A status other than "running" with the flags set: killed while closing (it is kept).
    last = "" if run_status.startswith("running") else f"; last recorded status: {run_status}"
    if writer == "killed":
        return (f"writer killed ({who} is gone; HDF5 write flags still set); file recovered: "
                f"{frames}; {then}{last}")
    return (f"still being written, or its writer was killed ({who}, another host: cannot tell "
            f"from here; HDF5 write flags set): {frames}; if killed, {then}{last}")


def _cmd_info(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from .io import open_trajectory
    with open_trajectory(args.file) as tr:
        a, s, n = tr.attrs, tr.scene, tr.n_frames
        series = tr.series()
        try:
            ck = tr.checkpoint_info()
            ck_text = ("none" if ck is None else
                       f"step {ck['step']}, t = {ck['t']:.6g} a/U0, written {ck['written_at']} "
                       f"({ck['path']})" + ("  [belongs to ANOTHER run]" if ck["other_run"]
                                            else ""))
        except InputError as exc:
            ck, ck_text = None, f"unreadable: {exc}"
        status = _status_text(tr.run_status, tr.writer_state, a, series, ck)
        out = [
            f"file:        {tr.path}",
            f"format:      {a.get('format')} v{a.get('format_version')}, code "
            f"{tr.code_version}, run {tr.run_id}, created {a.get('created', '?')}",
            f"status:      {status}",
            f"spheres:     N = {s.n_total} ({s.particles.n_mobile} mobile, {s.n_fixed} fixed), "
            f"box {' x '.join(f'{x:g}' for x in s.box.size)} a",
            f"units:       length {a.get('units_length')}, velocity {a.get('units_velocity')}, "
            f"time {a.get('units_time')}, force {a.get('units_force')}",
        ]
        if n:
            steps, t = series["step"], series["time"]
            out.append(f"frames:      {n}, steps {int(steps[0])} .. {int(steps[-1])} (every "
                       f"{s.output.every}), t = {t[0]:.6g} .. {t[-1]:.6g} a/U0")
        else:
            out.append("frames:      0")
        out.append(f"checkpoint:  {ck_text}")
        run_info = json.loads(a.get("run_info_json", "{}") or "{}")
        if run_info.get("settle"):
            st = run_info["settle"]
            out.append(f"settling:    {st['status']} after {st['steps']} steps "
                       f"({st.get('hydrodynamics', 'model')} hydrodynamics), mean height "
                       f"{st['height']:.3f} a" + (" (read from the cache)" if st.get("from_cache")
                                                   else f", {st['wall_time']:.1f} s"))
        resumes = json.loads(a.get("resumes_json", "[]"))
        if resumes:
            def how(r: dict) -> str:
                # files written before the record said how the previous writer ended
                if "after_kill" not in r:
                    return ""
                if r["after_kill"]:
                    return (f"after a kill (its writer never closed the file; frames were "
                            f"complete up to step {r['last_frame_step']}), ")
                return f"after '{r['previous_status']}', "
            out.append("resumed:     " + "; ".join(
                f"at step {r['checkpoint_step']} {how(r)}({r['at']}, {r['frames_dropped']} "
                "frames dropped)" for r in resumes))
        rec = dict(tr.solver_info)
        used = rec.pop("solver", None)
        if isinstance(used, dict) and "ksp_type" in used:
            p = used.get("parameters") or {}
            out.append(
                f"solver:      {used['ksp_type']} + {used.get('pc')}, rtol {used['ksp_rtol']:.3g} "
                f"of ||b||, tol {used['tol']:g}, {used['preconditioner']}"
                + (f", lubrication to {used['lub_cutoff']:g} a (K to {used['pc_lub_cutoff']:g} a)"
                   if used.get("lubrication") else "")
                + (f"; far field {used.get('reciprocal')} xi {p['xi']:.4g}, real cut-off "
                   f"{p['real_cutoff']:.4g} a, grid {'x'.join(str(g) for g in p['grid'])}"
                   if p else "")
                + f" (prefix {used['prefix']}, {used['ranks']} rank(s), as the run set it up)")
        elif used is not None:
            rec["solver"] = used
        out.append(f"solver info: {json.dumps(rec, sort_keys=True)}")
        if n:
            it = series["iterations"]
            out.append(f"statistics over the {n} written frames (one step each):")
            out.append("  Krylov iterations/step:  "
                       + _fmt_range(np.where(it >= 0, it, np.nan), "{:.1f}"))
            out.append(f"  final residual:          {_fmt_range(series['residual'], '{:.3g}')}")
            sv = series["solves"]
            out.append("  solves/step:             "
                       + _fmt_range(np.where(sv >= 0, sv, np.nan), "{:.2f}"))
            out.append(f"  wall time/step (s):      {_fmt_range(series['wall_time'], '{:.3g}')}")
            co = series["collisions"]
            out.append("  collisions/step:         "
                       + _fmt_range(np.where(co >= 0, co, np.nan), "{:.2f}"))
            out.append(f"  min gap (a):             {_fmt_range(series['min_gap'], '{:.3g}')}")
            out.append(f"  E (U0^2):                {_fmt_range(series['E'], '{:.4g}')}")
            out.append(f"  H (a):                   {_fmt_range(series['H'], '{:.4g}')}")
        out.append("scene:")
        out.extend(("  " + line).rstrip() for line in s.to_toml().rstrip().splitlines())
    print("\n".join(out))
    return 0


def _cmd_analyze(args: argparse.Namespace) -> int:
    import json

    from .analysis.observables import format_summary, summarize
    summary = summarize(args.file)
    print(json.dumps(summary, indent=1) if args.json else format_summary(summary))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from .io.plots import plot_all
    for png in plot_all(args.file, args.out, n=args.snapshots):
        print(png)
    return 0


def _cmd_scenes(args: argparse.Namespace) -> int:
    from .config import list_scenes, load_scene
    folder = resources.files(__name__.rpartition(".")[0] + ".scenes")
    for name in list_scenes():
        s = load_scene(name)
        text = folder.joinpath(f"{name}.toml").read_text(encoding="utf-8")
        first = next((ln.lstrip("# ").strip() for ln in text.splitlines()
                      if ln.startswith("#")), "")
        box = "x".join(f"{x:g}" for x in s.box.size)
        print(f"{name:<18} N = {s.n_total:<5} ({s.particles.n_mobile} mobile + {s.n_fixed} "
              f"fixed)  box {box:<12} u_inf = {s.physics.u_inf:<4g} St = {s.physics.stokes:<5g}"
              f" {s.physics.motion:<7}  {first}")
    return 0


def _world_rank() -> int:
    """This process's rank in MPI_COMM_WORLD (0 without MPI initialised)."""
    try:
        from mpi4py import MPI
        return MPI.COMM_WORLD.Get_rank() if MPI.Is_initialized() else 0
    except ImportError:
        return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .campaign.runner import sweep_command
    return sweep_command(args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fluidbed`` console script; returns the exit status."""
    parser = build_parser()
    args, extras = parser.parse_known_args(list(sys.argv[1:] if argv is None else argv))
    try:
        if args.command in ("run", "resume"):
            petsc_args = _petsc_args(parser, extras)
            _option_pairs(petsc_args)  # reject a dangling value before anything runs
            return (_cmd_run if args.command == "run" else _cmd_resume)(args, petsc_args)
        if extras:
            parser.error(f"unrecognized arguments: {' '.join(extras)}")
        if argv is None and hasattr(signal, "SIGPIPE"):
            # Read-only commands behave like Unix tools under `| head` (PETSc, initialised on
            # import, would otherwise catch SIGPIPE and call MPI_Abort).
            signal.signal(signal.SIGPIPE, signal.SIG_DFL)
        return {"info": _cmd_info, "plot": _cmd_plot, "scenes": _cmd_scenes,
                "analyze": _cmd_analyze, "sweep": _cmd_sweep}[args.command](args)
    except InputError as exc:  # includes ConfigError: a message, not a traceback
        if _world_rank() == 0:     # every rank raises it together: say it once
            print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except RunStopped as exc:   # an expected end: one message, the traceback with --verbose
        if _world_rank() == 0:
            print(f"{PROG}: {exc.message}", file=sys.stderr, flush=True)
            if getattr(args, "verbose", False) and exc.cause is not None:
                import traceback
                traceback.print_exception(exc.cause, file=sys.stderr)
        return exc.status


if __name__ == "__main__":
    sys.exit(main())
