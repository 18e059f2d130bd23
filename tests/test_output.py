"""Tests of the trajectory/checkpoint files (fluidbed_mpi.io), the plots and the CLI.

The simulation is faked here (``FakeSimulation``: random but deterministic dynamics that follow
the ``Simulation`` interface: a step depends only on the state and the step number), so these
tests check the file machinery alone: round trips, bit-identical checkpoints, a writer killed
with SIGKILL, resume after truncation, the XDMF index, ``fluidbed info/plot/run/resume``, and
that bad input fails with a message naming what is wrong.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from fluidbed_mpi import InputError
from fluidbed_mpi import cli
from fluidbed_mpi.config import Scene, scene_from_dict
from fluidbed_mpi.io import (
    CHECKPOINT_FORMAT,
    FORMAT,
    SERIES,
    TrajectoryWriter,
    checkpoint_path,
    open_trajectory,
    read_checkpoint,
    write_xdmf,
)
from fluidbed_mpi.io.h5repair import writer_state

TESTS_DIR = Path(__file__).resolve().parent


# --------------------------------------------------------------------------------------------
# A fake simulation following the Simulation interface


@dataclasses.dataclass
class FakeState:
    step: int
    t: float
    positions: np.ndarray
    U: np.ndarray
    V: np.ndarray
    fixed: np.ndarray
    substeps: int = 0  # an extra field, to check that "anything else" is checkpointed too


@dataclasses.dataclass
class FakeStats:
    step: int
    t: float
    E: float
    H: float
    iterations: int
    residual: float
    solves: int
    wall_time: float
    collisions: int
    min_gap: float


def small_scene(**output) -> Scene:
    """6 mobile + 2 fixed spheres in a (10, 2, 20) box."""
    return scene_from_dict({
        "box": {"size": [10.0, 2.0, 20.0]},
        "particles": {"n_mobile": 6, "init": "random", "region_z": [2.0, 18.0]},
        "fixed_layer": {"count": [2, 1]},
        "time": {"dt": 0.1, "t_end": 100.0},
        "output": {"file": "fake.h5", "every": 1, "checkpoint_every": 5, **output},
    })


def initial_state(scene: Scene, interleaved: bool = False) -> FakeState:
    n, m = scene.n_total, scene.particles.n_mobile
    rng = np.random.default_rng(7)
    fixed = np.zeros(n, dtype=bool)
    if interleaved:
        fixed[[1, n - 3]] = True  # mobile indices not contiguous
    else:
        fixed[m:] = True
    pos = rng.uniform(0, 1, (n, 3)) * np.asarray(scene.box.size)
    return FakeState(0, 0.0, pos, np.zeros((m, 3)), np.zeros((m, 3)), fixed)


def advance(s: FakeState, scene: Scene) -> tuple[FakeState, FakeStats]:
    """One deterministic pseudo-step: depends only on (s, s.step)."""
    rng = np.random.default_rng([12345, s.step])
    m = scene.particles.n_mobile
    V = rng.standard_normal((m, 3)) * 0.1
    U = 0.5 * (s.U + V)
    pos = s.positions.copy()
    pos[~s.fixed] += scene.time.dt * U
    new = FakeState(s.step + 1, s.t + scene.time.dt, pos, U, V, s.fixed.copy(), s.substeps + 2)
    stats = FakeStats(new.step, new.t, float(np.mean(np.sum(U**2, axis=1))),
                      float(np.mean(pos[~s.fixed, 2])), int(rng.integers(1, 50)),
                      float(rng.uniform(1e-9, 1e-6)), 2, float(rng.uniform(0, 1e-3)),
                      int(rng.integers(0, 3)), float(rng.uniform(0, 0.5)))
    return new, stats


class FakeSimulation:
    """``Simulation(scene, comm, writer, state).run(n_steps, callback)`` with fake dynamics."""

    def __init__(self, scene, comm=None, writer=None, state=None):
        self.scene, self.writer = scene, writer
        # (the CLI hands over the scene's initial positions, V not yet solved: start from the
        # fake dynamics' own initial state then)
        self.state = (state if state is not None and getattr(state, "V", None) is not None
                      else initial_state(scene))

    def close(self):
        pass

    def solver_record(self):
        return {"method": "fake"}

    def run(self, n_steps=None, callback=None):
        sc, w = self.scene, self.writer
        if n_steps is None:
            n_steps = sc.time.n_steps - self.state.step
        if w is not None and self.state.step % sc.output.every == 0:
            w.write_step(self.state, None)  # initial frame; a duplicate on resume is skipped
        for _ in range(n_steps):
            self.state, stats = advance(self.state, sc)
            if w is not None:
                if self.state.step % sc.output.every == 0:
                    w.write_step(self.state, stats)
                if self.state.step % sc.output.checkpoint_every == 0:
                    w.write_checkpoint(self.state)
            if callback is not None:
                callback(self.state, stats)
        return self.state


def reference_states(scene: Scene, n: int) -> list[FakeState]:
    states = [initial_state(scene)]
    for _ in range(n):
        states.append(advance(states[-1], scene)[0])
    return states


def assert_same_state(a, b) -> None:
    for name in ("positions", "U", "V", "fixed"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert a.step == b.step and a.t == b.t


def write_run(path: Path, scene: Scene, n_steps: int, **kw) -> FakeState:
    with TrajectoryWriter(path, scene, None, solver_info={"ksp": "gmres", "xi": np.float64(0.5)},
                          **kw) as w:
        return FakeSimulation(scene, None, w).run(n_steps)


# --------------------------------------------------------------------------------------------
# Round trip, metadata


def test_round_trip_frames_and_metadata(tmp_path):
    scene = small_scene(every=2)
    path = tmp_path / "run.h5"
    write_run(path, scene, 10)
    ref = reference_states(scene, 10)
    with open_trajectory(path) as tr:
        assert tr.n_frames == 6  # steps 0, 2, ..., 10
        assert tr.scene == scene
        assert tr.solver_info == {"ksp": "gmres", "xi": 0.5}
        assert tr.closed_cleanly
        np.testing.assert_array_equal(tr.step, [0, 2, 4, 6, 8, 10])
        for i, k in enumerate(range(0, 11, 2)):
            fr = tr.frame(i)
            assert fr["positions"].tobytes() == ref[k].positions.tobytes()
            assert fr["U"].tobytes() == ref[k].U.tobytes()
            assert fr["V"].tobytes() == ref[k].V.tobytes()
            assert fr["t"] == ref[k].t
        np.testing.assert_array_equal(tr.fixed, ref[0].fixed)
        np.testing.assert_array_equal(tr.mobile_index, np.arange(6))
        s = tr.series()
        # Frame 0 had no stats: E and H come from the state, the solver numbers are "missing".
        assert s["iterations"][0] == -1 and np.isnan(s["residual"][0])
        assert s["E"][0] == 0.0 and s["H"][0] == pytest.approx(np.mean(ref[0].positions[:6, 2]))
        assert np.all(s["iterations"][1:] >= 1) and np.all(s["solves"][1:] == 2)
        a = tr.attrs
        assert a["format"] == FORMAT and a["code_version"] == "0.1.0"
        assert a["units_length"].startswith("a") and a["units_force"] == "6 pi mu a U0"
        assert a["units_time"] == "a/U0" and a["units_velocity"].startswith("U0")
        from fluidbed_mpi.config import scene_from_toml_string
        assert scene_from_toml_string(a["scene_toml"]) == scene
        assert scene_from_dict(json.loads(a["scene_json"])) == scene
        f = tr.file
        for name in ("positions", "U", "V", "fixed", *SERIES):
            assert "units" in f[name].attrs and "description" in f[name].attrs, name
            if name != "fixed":
                assert f[name].maxshape[0] is None and f[name].chunks is not None, name
        assert f["positions"].attrs["units"] == "a" and f["U"].attrs["units"] == "U0"
        assert f["time"].attrs["units"] == "a/U0"
        assert "force in 6 pi mu a U0" in f["positions"].attrs["unit_system"]
        assert f["positions"].dims[0][0].name == "/time"
    # A finished file opens with plain h5py (no SWMR flags left).
    with h5py.File(path, "r") as f:
        assert f["positions"].shape == (6, 8, 3)


def test_writer_rejects_bad_input(tmp_path):
    scene = small_scene()
    path = tmp_path / "run.h5"
    s0 = initial_state(scene)
    with TrajectoryWriter(path, scene, None) as w:
        with pytest.raises(InputError, match=r"State\.positions has shape \(7, 3\)"):
            w.write_step(dataclasses.replace(s0, positions=s0.positions[:7]), None)
        w.write_step(dataclasses.replace(s0, step=5), None)
        with pytest.raises(InputError, match="step 3 is before the last written frame"):
            w.write_step(dataclasses.replace(s0, step=3), None)
        bad = dataclasses.replace(s0, U=np.full_like(s0.U, np.nan))
        with pytest.raises(InputError, match="non-finite.*previous one is kept"):
            w.write_checkpoint(bad)
        assert not checkpoint_path(path).exists()
    with pytest.raises(InputError, match="already exists.*overwrite"):
        TrajectoryWriter(path, scene, None)
    with pytest.raises(InputError, match="does not exist"):
        TrajectoryWriter(tmp_path / "nodir" / "x.h5", scene, None)
    # overwrite=True replaces the file and drops the old run's checkpoint
    write_run(path, scene, 5, overwrite=True)
    assert checkpoint_path(path).exists()
    write_run(path, scene, 2, overwrite=True)
    assert not checkpoint_path(path).exists()


# --------------------------------------------------------------------------------------------
# Checkpoints


def test_checkpoint_bit_identical(tmp_path):
    scene = small_scene()
    path = tmp_path / "run.h5"
    s = reference_states(scene, 3)[-1]
    # Awkward values: subnormals, -0.0, huge, a t that is not a short decimal, a large step.
    s.positions[0] = [5e-324, -0.0, 1.7976931348623157e308]
    s = dataclasses.replace(s, t=0.1 + 0.2, step=2**40 + 3, substeps=17)
    with TrajectoryWriter(path, scene, None) as w:
        w.write_checkpoint(s)
        assert w.last_checkpoint_step == s.step
    for where in (path, checkpoint_path(path)):  # the trajectory or the checkpoint itself
        sc, back = read_checkpoint(where, state_cls=FakeState)
        assert sc == scene and isinstance(back, FakeState)
        assert_same_state(back, s)
        assert back.substeps == 17 and back.t == 0.30000000000000004
    # Default class: the one recorded in the file (this module's FakeState).
    assert read_checkpoint(path)[1].step == s.step
    with h5py.File(checkpoint_path(path), "r") as f:
        assert f.attrs["format"] == CHECKPOINT_FORMAT and "checkpoint" in f
        assert f["checkpoint"].attrs["state_class"].endswith(":FakeState")


def test_checkpoint_of_the_flat_layout_loads(tmp_path):
    """Checkpoints written before the subpackages name the State class by its old module
    (``fluidbed_mpi.simulation:State``); they load as fluidbed_mpi.dynamics.simulation.State."""
    from fluidbed_mpi.dynamics.simulation import State
    scene = small_scene()
    path = tmp_path / "run.h5"
    s = reference_states(scene, 2)[-1]
    state = State(s.step, s.t, s.positions, s.U, s.V, s.fixed)
    with TrajectoryWriter(path, scene, None) as w:
        w.write_checkpoint(state)
    with h5py.File(checkpoint_path(path), "r") as f:
        assert f["checkpoint"].attrs["state_class"] == "fluidbed_mpi.dynamics.simulation:State"
    for old in ("fluidbed_mpi.simulation:State", None):     # the old name; no name (default)
        with h5py.File(checkpoint_path(path), "r+") as f:
            if old is None:
                del f["checkpoint"].attrs["state_class"]
            else:
                f["checkpoint"].attrs["state_class"] = old
        sc, back = read_checkpoint(path)
        assert sc == scene and type(back) is State
        assert back.step == s.step and np.array_equal(back.positions, s.positions)
    with h5py.File(checkpoint_path(path), "r+") as f:
        f["checkpoint"].attrs["state_class"] = "fluidbed_mpi.no_such_module:State"
    with pytest.raises(InputError, match="cannot import the State class"):
        read_checkpoint(path)


def test_checkpoint_replaced_atomically(tmp_path):
    """A kill mid-checkpoint leaves only a stray temp file; the old checkpoint stays valid."""
    scene = small_scene()
    path = tmp_path / "run.h5"
    states = reference_states(scene, 4)
    with TrajectoryWriter(path, scene, None) as w:
        w.write_checkpoint(states[2])
        ck = checkpoint_path(path)
        # What a kill during the next write leaves behind: a partial temp file.
        stray = ck.with_name(ck.name + ".tmp.99999")
        stray.write_bytes(b"\x89HDF\r\n\x1a\n partial")
        assert read_checkpoint(path, FakeState)[1].step == 2
        w.write_checkpoint(states[4])
    assert read_checkpoint(path, FakeState)[1].step == 4
    with TrajectoryWriter(path, scene, None, resume=True):
        pass
    assert not stray.exists()  # stale temp files are cleaned up by the next writer


def _tamper(ck: Path, fn) -> None:
    with h5py.File(ck, "r+") as f:
        fn(f)


@pytest.mark.parametrize("case, message", [
    ("delete U", r"field 'U' is missing"),
    ("unlist U", r"field 'U' is missing \(required"),
    ("short positions", r"field 'positions' is inconsistent: expected shape \(8, 3\)"),
    ("wrong fixed count", r"field 'fixed' is inconsistent: 3 spheres marked fixed"),
    ("flip a bit", r"field 'V' is corrupt"),
    ("unknown field", r"field 'bogus' is not a field of"),
    ("no scene", r"attribute 'scene_json'"),
    ("incomplete", r"incomplete"),
])
def test_bad_checkpoint_fails_loudly(tmp_path, case, message):
    import hashlib
    scene = small_scene()
    path = tmp_path / "run.h5"
    write_run(path, scene, 5)
    ck = checkpoint_path(path)

    def put(f, name, arr):
        del f["checkpoint"][name]
        ds = f["checkpoint"].create_dataset(name, data=arr)
        ds.attrs["kind"] = "array"
        ds.attrs["sha256"] = hashlib.sha256(np.ascontiguousarray(arr).tobytes()).hexdigest()

    def unlist(f, name):
        names = json.loads(f["checkpoint"].attrs["fields"])
        f["checkpoint"].attrs["fields"] = json.dumps([n for n in names if n != name])

    def flip(f):
        v = f["checkpoint/V"][...]
        v[0, 0] = np.nextafter(v[0, 0], 1.0)
        f["checkpoint/V"][...] = v

    def add_bogus(f):
        ds = f["checkpoint"].create_dataset("bogus", data=np.int64(1))
        ds.attrs["kind"] = "int"
        f["checkpoint"].attrs["fields"] = json.dumps(
            json.loads(f["checkpoint"].attrs["fields"]) + ["bogus"])

    def fix3(f):
        fx = f["checkpoint/fixed"][...]
        fx[0] = True
        put(f, "fixed", fx)

    actions = {
        "delete U": lambda f: f["checkpoint"].__delitem__("U"),
        "unlist U": lambda f: unlist(f, "U"),
        "short positions": lambda f: put(f, "positions", f["checkpoint/positions"][:7]),
        "wrong fixed count": fix3,
        "flip a bit": flip,
        "unknown field": add_bogus,
        "no scene": lambda f: f.attrs.__delitem__("scene_json"),
        "incomplete": lambda f: f.attrs.__setitem__("complete", False),
    }
    _tamper(ck, actions[case])
    with pytest.raises(InputError, match=message) as err:
        read_checkpoint(path, state_cls=FakeState)
    assert str(ck) in str(err.value)  # names the file too


def test_missing_files_fail_clearly(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_checkpoint(tmp_path / "nope.ckpt.h5")
    with pytest.raises(InputError, match="no such file"):
        open_trajectory(tmp_path / "nope.h5")
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    with pytest.raises(InputError, match="not an HDF5 file"):
        open_trajectory(junk)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = 1
    with pytest.raises(InputError, match="not a fluidbed_mpi trajectory"):
        open_trajectory(other)
    scene = small_scene()
    path = tmp_path / "run.h5"
    write_run(path, scene, 3)  # before the first checkpoint (every 5)
    with pytest.raises(InputError, match="has no checkpoint"):
        read_checkpoint(path)
    with pytest.raises(InputError, match="no checkpoint"):
        TrajectoryWriter(path, scene, None, resume=True)
    write_run(path, scene, 5, overwrite=True)
    with pytest.raises(InputError, match="is a checkpoint file, not a trajectory"):
        open_trajectory(checkpoint_path(path))


# --------------------------------------------------------------------------------------------
# SIGKILL and resume

_KILLED_WRITER = """
import sys
sys.path.insert(0, {tests!r})
from test_output import FakeSimulation, small_scene
from fluidbed_mpi.io import TrajectoryWriter
scene = small_scene(every=1, checkpoint_every=7)
w = TrajectoryWriter({path!r}, scene, None)
print("open", flush=True)
FakeSimulation(scene, None, w).run(100000, callback=lambda s, *a: print(s.step, flush=True))
"""


def _info_status(path: Path, capsys) -> str:
    """The ``status:`` line `fluidbed info` prints for a file."""
    capsys.readouterr()
    assert cli.main(["info", str(path)]) == 0
    return next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("status:"))


def test_sigkill_leaves_readable_file_and_resume_continues(tmp_path, capsys):
    path = tmp_path / "killed.h5"
    scene = small_scene(every=1, checkpoint_every=7)
    env = dict(os.environ, OMPI_MCA_rmaps_base_oversubscribe="1")
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER.format(tests=str(TESTS_DIR),
                                                                         path=str(path))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    last, seen_live = -1, None
    deadline = time.monotonic() + 40
    try:
        for line in proc.stdout:
            if line.strip() == "open":
                continue
            last = int(line)
            if last == 15 and seen_live is None:
                # A reader can follow the running job (SWMR).
                with open_trajectory(path) as tr:
                    seen_live = tr.n_frames
                    assert not tr.closed_cleanly and tr.writer_state == "alive"
                live_status = _info_status(path, capsys)
            if last >= 40 or time.monotonic() > deadline:
                break
        # Kill while it keeps writing: the kill lands anywhere, possibly inside a write.
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    assert last >= 40 and seen_live is not None and seen_live >= 16
    assert f"still being written by process {proc.pid} on " in live_status, live_status

    ref = reference_states(scene, last + 50)
    with pytest.raises(OSError):  # plain h5py refuses: the writer's flags are still set ...
        h5py.File(path, "r")
    with open_trajectory(path) as tr:  # ... but the file is valid and every flushed step is in
        assert not tr.closed_cleanly
        n = tr.n_frames
        assert n >= last + 1
        steps = tr.step
        np.testing.assert_array_equal(steps, np.arange(n))
        pos = tr.read("positions")
        for k in range(n):
            assert pos[k].tobytes() == ref[k].positions.tobytes(), k
        ck = tr.checkpoint_info()
        assert tr.writer_state == "killed"
        # a writer on another host (a cluster node) cannot be checked from here
        assert writer_state(path, dict(tr.attrs, writer_host="elsewhere")) == "unknown"
    assert ck is not None and ck["step"] % 7 == 0 and ck["step"] >= last - 7
    # `fluidbed info` says the writer was killed, up to which step and time (dt = 0.1, one frame
    # per step) the frames are complete, and where resume continues; never "closed cleanly"
    status = _info_status(path, capsys)
    assert f"writer killed (process {proc.pid} on " in status, status
    assert (f"file recovered: frames complete up to step {n - 1}, t = {(n - 1) * 0.1:.6g} a/U0; "
            f"`fluidbed resume` continues from the checkpoint at step {ck['step']}, "
            f"t = {ck['step'] * 0.1:.6g} a/U0") in status, status
    assert "closed cleanly" not in status
    sc, state = read_checkpoint(path, FakeState)
    assert_same_state(state, ref[state.step])

    # Resume: flags cleared, frames after the checkpoint dropped, continuation appended.
    with TrajectoryWriter(path, sc, None, resume=True) as w:
        assert w.resumed_from == state.step and w.n_frames == state.step + 1
        FakeSimulation(sc, None, w, state=state).run(20)
    end = state.step + 20
    with h5py.File(path, "r") as f:  # closed cleanly again: plain h5py opens it
        assert f["step"].shape == (end + 1,)
    assert _info_status(path, capsys) == "status:      closed cleanly (no end status recorded)"
    with open_trajectory(path) as tr:
        np.testing.assert_array_equal(tr.step, np.arange(end + 1))
        pos, U = tr.read("positions"), tr.read("U")
        for k in range(end + 1):  # identical to an uninterrupted run
            assert pos[k].tobytes() == ref[k].positions.tobytes(), k
            assert U[k].tobytes() == ref[k].U.tobytes(), k
        resumes = json.loads(tr.attrs["resumes_json"])
        assert resumes[0]["checkpoint_step"] == state.step
        assert resumes[0]["frames_dropped"] == n - state.step - 1
        # the resume recorded that it followed a kill, and where the killed run's frames ended
        assert resumes[0]["after_kill"] is True
        assert resumes[0]["last_frame_step"] == n - 1
    capsys.readouterr()
    assert cli.main(["info", str(path)]) == 0
    resumed = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("resumed:")]
    assert resumed and (f"at step {state.step} after a kill (its writer never closed the file; "
                        f"frames were complete up to step {n - 1})") in resumed[0], resumed


def test_resume_truncates_and_checks_scene(tmp_path):
    scene = small_scene(every=2, checkpoint_every=6)
    path = tmp_path / "run.h5"
    write_run(path, scene, 16)  # frames 0..16 step 2, checkpoints at 6, 12 -> last 12
    sc, state = read_checkpoint(path, FakeState)
    assert state.step == 12
    changed = dataclasses.replace(sc, physics=dataclasses.replace(sc.physics, u_inf=0.25))
    with pytest.raises(InputError, match=r"differs from the checkpoint's in physics\.u_inf"):
        TrajectoryWriter(path, changed, None, resume=True)
    longer = dataclasses.replace(sc, time=dataclasses.replace(sc.time, t_end=200.0))
    with TrajectoryWriter(path, longer, None, resume=True) as w:
        assert w.n_frames == 7 and w.last_step == 12  # frames 14, 16 dropped
        FakeSimulation(longer, None, w, state=state).run(8)
    ref = reference_states(scene, 20)
    with open_trajectory(path) as tr:
        np.testing.assert_array_equal(tr.step, np.arange(0, 21, 2))
        assert tr.scene.time.t_end == 200.0
        for i, k in enumerate(range(0, 21, 2)):
            assert tr.read("V", i).tobytes() == ref[k].V.tobytes()
        # the first writer closed its file: the resume says so, not "after a kill"
        r = json.loads(tr.attrs["resumes_json"])[0]
        assert r["after_kill"] is False and not r["previous_status"].startswith("running")
        assert r["last_frame_step"] == 16
    # A checkpoint from another run is refused.
    other = tmp_path / "other.h5"
    write_run(other, scene, 6)
    os.replace(checkpoint_path(other), checkpoint_path(path))
    with pytest.raises(InputError, match="belongs to another run"):
        TrajectoryWriter(path, scene, None, resume=True)


# --------------------------------------------------------------------------------------------
# XDMF


def _check_xdmf(xdmf: Path, h5: Path, n_frames: int) -> ET.Element:
    text = xdmf.read_text()
    assert text.startswith('<?xml version="1.0" ?>')
    root = ET.fromstring(text)
    assert root.tag == "Xdmf"
    with h5py.File(h5, "r") as f:
        for item in root.iter("DataItem"):
            if item.get("Format") != "HDF":
                continue
            fname, _, dset = item.text.strip().partition(":")
            assert (xdmf.parent / fname).resolve() == h5.resolve()
            assert dset in f, dset
            assert tuple(map(int, item.get("Dimensions").split())) == f[dset].shape
        for slab in root.iter("DataItem"):
            if slab.get("ItemType") != "HyperSlab":
                continue
            sel, src = list(slab)
            start, stride, count = np.array(sel.text.split(), dtype=int).reshape(3, 3)
            shape = np.array(src.get("Dimensions").split(), dtype=int)
            assert np.all(start + (count - 1) * stride < shape)
            assert slab.get("Dimensions") == " ".join(map(str, count))
        times = f["time"][:n_frames]
    temporal = [g for g in root.iter("Grid") if g.get("CollectionType") == "Temporal"]
    assert len(temporal) == 1
    frames = [g for g in temporal[0] if g.tag == "Grid"]
    assert len(frames) == n_frames
    np.testing.assert_array_equal([float(g.find("Time").get("Value")) for g in frames], times)
    for topo in root.iter("Topology"):
        assert topo.get("TopologyType") == "Polyvertex"
    return root


def test_xdmf_well_formed(tmp_path):
    scene = small_scene(every=3)
    path = tmp_path / "run.h5"
    write_run(path, scene, 9)
    xdmf = write_xdmf(path)
    assert xdmf == tmp_path / "run.xdmf"
    root = _check_xdmf(xdmf, path, 4)
    frame0 = [g for g in root.iter("Grid") if g.get("Name") == "frame 0"][0]
    assert {a.get("Name") for a in frame0.iter("Attribute")} == {"U", "V"}
    assert frame0.find("Topology").get("NumberOfElements") == "6"
    fixed = [g for g in root.iter("Grid") if g.get("Name") == "fixed spheres"][0]
    assert fixed.find("Topology").get("NumberOfElements") == "2"


def test_xdmf_non_contiguous_mobile(tmp_path):
    scene = small_scene(every=2)
    path = tmp_path / "inter.h5"
    with TrajectoryWriter(path, scene, None) as w:
        FakeSimulation(scene, None, w, state=initial_state(scene, interleaved=True)).run(4)
    (tmp_path / "sub").mkdir()
    out = write_xdmf(path, tmp_path / "sub" / "x.xdmf")  # the HDF5 path is made relative
    root = _check_xdmf(out, path, 3)
    frame0 = [g for g in root.iter("Grid") if g.get("Name") == "frame 0"][0]
    assert frame0.get("CollectionType") == "Spatial"
    # mobile blocks [0,1), [2,5), [6,8): rows of U start at 0, 1, 4
    u_starts = [int(a.find("DataItem/DataItem").text.split()[1])
                for a in frame0.iter("Attribute") if a.get("Name") == "U"]
    assert u_starts == [0, 1, 4]


# --------------------------------------------------------------------------------------------
# Plots and CLI


def _is_png(p: Path) -> bool:
    return p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 2000


def test_cli_info_plot_scenes(tmp_path, capsys):
    scene = small_scene(every=2)
    path = tmp_path / "run.h5"
    write_run(path, scene, 10)
    assert cli.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "frames:      6, steps 0 .. 10 (every 2), t = 0 .. 1 a/U0" in out
    assert "checkpoint:  step 10, t = 1 a/U0" in out
    assert "Krylov iterations/step" in out and '"ksp": "gmres"' in out
    assert "closed cleanly" in out and "[box]" in out
    assert cli.main(["plot", str(path), "--out", str(tmp_path / "png"), "--snapshots", "4"]) == 0
    printed = capsys.readouterr().out.split()
    assert [Path(p).name for p in printed] == ["run_snapshots.png", "run_series.png"]
    assert all(_is_png(Path(p)) for p in printed)
    assert cli.main(["scenes"]) == 0
    out = capsys.readouterr().out
    assert "thesis_cell" in out and "N = 266" in out


def test_cli_bad_input(tmp_path, capsys):
    assert cli.main(["info", str(tmp_path / "missing.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["plot", str(tmp_path / "missing.h5")]) == 2
    assert cli.main(["resume", str(tmp_path / "missing.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["run", "no_such_scene"]) == 2
    assert "no such file, and no shipped scene" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["info", str(tmp_path / "x.h5"), "-fb_ksp_monitor"])  # PETSc opts only for run
    with pytest.raises(SystemExit):
        cli.main(["run", "thesis_cell", "--bogus"])


@pytest.fixture
def fake_simulation_module(monkeypatch):
    """Install FakeSimulation as fluidbed_mpi.dynamics.simulation for the CLI."""
    import types
    mod = types.ModuleType("fluidbed_mpi.dynamics.simulation")
    mod.Simulation, mod.State, mod.StepStats = FakeSimulation, FakeState, FakeStats
    monkeypatch.setitem(sys.modules, "fluidbed_mpi.dynamics.simulation", mod)
    return mod


def test_cli_run_and_resume(tmp_path, capsys, fake_simulation_module):
    from petsc4py import PETSc
    scene_file = tmp_path / "small.toml"
    scene_file.write_text(small_scene().to_toml())
    out = tmp_path / "cli.h5"
    argv = ["run", str(scene_file), "--set", "output.every=3", "output.checkpoint_every=4",
            "--output", str(out), "--steps", "10", "-fb_test_flag", "-fb_test_value", "7"]
    try:
        assert cli.main(argv) == 0
        opts = PETSc.Options()
        assert opts.hasName("fb_test_flag") and opts.getInt("fb_test_value") == 7
    finally:
        PETSc.Options().delValue("-fb_test_flag")
        PETSc.Options().delValue("-fb_test_value")
    text = capsys.readouterr().out
    assert "[fluidbed] 100.0%" in text and "10 steps in" in text  # not a tty: log lines
    assert (tmp_path / "cli.xdmf").is_file()
    assert _is_png(tmp_path / "cli_snapshots.png") and _is_png(tmp_path / "cli_series.png")
    with open_trajectory(out) as tr:
        np.testing.assert_array_equal(tr.step, [0, 3, 6, 9])
        assert tr.scene.output.every == 3 and tr.solver_info["petsc_command_line"] == [
            "-fb_test_flag", "-fb_test_value", "7"]
    # The run's end is checkpointed even off the checkpoint_every grid.
    assert read_checkpoint(out)[1].step == 10
    assert cli.main(["run", str(scene_file), "--output", str(out), "--steps", "2"]) == 2
    assert "already exists" in capsys.readouterr().err

    assert cli.main(["resume", str(out), "--steps", "8"]) == 0
    sc = small_scene(every=3, checkpoint_every=4)
    ref = reference_states(sc, 18)
    with open_trajectory(out) as tr:
        np.testing.assert_array_equal(tr.step, [0, 3, 6, 9, 12, 15, 18])
        assert tr.read("positions", -1).tobytes() == ref[18].positions.tobytes()
    assert read_checkpoint(out)[1].step == 18


def test_progress_bar_and_log_lines():
    log = io.StringIO()
    p = cli.Progress(100, start_step=0, dt=0.1, stream=log)
    for k in range(1, 101):
        p.update(k)
    p.finish()
    lines = log.getvalue().splitlines()
    assert len(lines) == 11 and "ETA" in lines[0] and lines[-2].startswith("[fluidbed] 100.0%")

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    bar = cli.Progress(50, start_step=10, stream=tty)
    bar(FakeState(30, 3.0, None, None, None, None), None)  # callback form (state, stats)
    bar.finish()
    assert tty.getvalue().startswith("\r[") and "step 30/60" in tty.getvalue()


# --------------------------------------------------------------------------------------------
# MPI: rank 0 writes what the ranks hold (replicated or distributed rows)


@pytest.mark.mpi
def test_parallel_writer_gathers_rows(tmp_path):
    comm = MPI.COMM_WORLD
    rank, size = comm.Get_rank(), comm.Get_size()
    path = Path(comm.bcast(str(tmp_path / "par.h5") if rank == 0 else None, root=0))
    scene = small_scene()
    states = reference_states(scene, 3)

    def block(a):
        lo, hi = rank * len(a) // size, (rank + 1) * len(a) // size
        return a[lo:hi]

    with TrajectoryWriter(path, scene, comm) as w:
        w.write_step(states[0], None)  # replicated arrays
        s = states[1]
        w.write_step(FakeState(s.step, s.t, block(s.positions), block(s.U), block(s.V),
                               block(s.fixed)), None)  # distributed arrays
        w.write_checkpoint(FakeState(states[2].step, states[2].t, block(states[2].positions),
                                     block(states[2].U), block(states[2].V),
                                     block(states[2].fixed), states[2].substeps))
        assert w.n_frames == 2 and w.last_checkpoint_step == 2
    comm.Barrier()
    with open_trajectory(path) as tr:
        pos = tr.read("positions")
    ok = pos[0].tobytes() == states[0].positions.tobytes() and \
        pos[1].tobytes() == states[1].positions.tobytes()
    back = read_checkpoint(path, FakeState)[1]
    ok = ok and back.positions.tobytes() == states[2].positions.tobytes() and back.substeps == 4
    assert comm.allreduce(ok, op=MPI.LAND)
    comm.Barrier()


def test_cli_plot_of_a_3d_run_adds_the_volume_fraction_slices(tmp_path, capsys):
    scene = scene_from_dict({
        "box": {"size": [12.0, 12.0, 24.0]},
        "particles": {"n_mobile": 40, "init": "random", "region_z": [2.0, 20.0]},
        "fixed_layer": {"arrangement": "lattice", "count": [4, 4]},
        "physics": {"motion": "3d"},
        "time": {"dt": 0.1, "t_end": 100.0},
        "output": {"file": "fake.h5", "every": 2, "checkpoint_every": 5},
    })
    path = tmp_path / "run3d.h5"
    write_run(path, scene, 6)
    assert cli.main(["plot", str(path), "--out", str(tmp_path / "png"), "--snapshots", "3"]) == 0
    printed = capsys.readouterr().out.split()
    assert [Path(p).name for p in printed] == ["run3d_snapshots.png", "run3d_series.png",
                                               "run3d_slices.png"]
    assert all(_is_png(Path(p)) for p in printed)
