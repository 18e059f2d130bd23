"""The XDMF index opened by a real reader: VTK's ``vtkXdmfReader`` (what ParaView and VisIt
build on), not only parsed as XML (tests/test_output.py checks its structure).

A short fake trajectory (test_output's ``FakeSimulation``: the file machinery alone) is written,
indexed with ``write_xdmf``, and read back through VTK: the time steps, the sphere counts, and
the positions and velocities of several frames must equal the HDF5 datasets bit for bit (the
XDMF points into the float64 datasets by hyperslabs and VTK keeps them as doubles: no
conversion, so no tolerance). Then one frame is rendered to a PNG as a person would look at it.

VTK with the XDMF module comes from PyPI's ``vtk`` wheel, which scripts/setup_env.sh installs
into .venv (Debian 12's python3-vtk9 is built without it); without it the tests skip.
"""

from __future__ import annotations

import ctypes.util
import importlib
import os

import h5py
import numpy as np
import pytest

from fluidbed_mpi.io import TrajectoryWriter, write_xdmf
from test_output import FakeSimulation, initial_state, small_scene, write_run

vtk_core = pytest.importorskip(
    "vtkmodules.vtkCommonCore",
    reason="vtkmodules (VTK's Python package) cannot be imported: scripts/setup_env.sh installs "
           "PyPI's vtk into .venv")
try:
    from vtkmodules.vtkIOXdmf2 import vtkXdmfReader
except ImportError:  # e.g. Debian's python3-vtk9 9.1: built without the Xdmf modules
    pytest.skip(f"VTK {vtk_core.vtkVersion.GetVTKVersion()} has no XDMF reader "
                "(vtkmodules.vtkIOXdmf2): scripts/setup_env.sh installs PyPI's vtk, which has it",
                allow_module_level=True)
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkCommonDataModel import vtkMultiBlockDataSet
from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline


def open_xdmf(path) -> tuple[vtkXdmfReader, np.ndarray]:
    """A VTK XDMF reader on ``path`` and the time steps it offers (a/U0)."""
    reader = vtkXdmfReader()
    reader.SetFileName(str(path))
    reader.UpdateInformation()
    info = reader.GetOutputInformation(0)
    key = vtkStreamingDemandDrivenPipeline.TIME_STEPS()
    assert info.Has(key), "the reader found no time steps in the temporal collection"
    return reader, np.asarray(info.Get(key))


def read_time(reader: vtkXdmfReader, t: float) -> dict[str, dict[str, np.ndarray]]:
    """The frame at time ``t``: {"mobile spheres" | "fixed spheres": {"points", "U", "V",
    "cells"}}, each block's arrays concatenated over its sub-blocks (a non-contiguous set of
    mobile spheres is a spatial collection of grids, in sphere order)."""
    reader.UpdateTimeStep(t)
    out = reader.GetOutputDataObject(0)
    assert isinstance(out, vtkMultiBlockDataSet)
    frame = {}
    for i in range(out.GetNumberOfBlocks()):
        name = out.GetMetaData(i).Get(vtkMultiBlockDataSet.NAME())
        block = out.GetBlock(i)
        leaves = ([block.GetBlock(j) for j in range(block.GetNumberOfBlocks())]
                  if isinstance(block, vtkMultiBlockDataSet) else [block])
        parts: dict[str, list[np.ndarray]] = {"points": [], "U": [], "V": [], "cells": []}
        for leaf in leaves:
            parts["points"].append(vtk_to_numpy(leaf.GetPoints().GetData()))
            parts["cells"].append(np.array([leaf.GetNumberOfCells()]))
            for v in ("U", "V"):
                arr = leaf.GetPointData().GetArray(v)
                if arr is not None:
                    parts[v].append(vtk_to_numpy(arr))
        frame[name] = {k: np.concatenate(p) for k, p in parts.items() if p}
    return frame


def check_against_hdf5(xdmf, h5path, frames) -> dict[str, dict[str, np.ndarray]]:
    """Every listed frame read by VTK equals the HDF5 file; returns the last one read."""
    with h5py.File(h5path, "r") as f:
        pos, U, V = f["positions"][...], f["U"][...], f["V"][...]
        time, fixed = f["time"][...], f["fixed"][...]
    reader, times = open_xdmf(xdmf)
    # the times are written as repr(float) and parsed back as doubles: exact
    np.testing.assert_array_equal(times, time)
    for k in frames:
        frame = read_time(reader, times[k])
        assert set(frame) == {"mobile spheres", "fixed spheres"}
        mob, fix = frame["mobile spheres"], frame["fixed spheres"]
        # particle counts: every sphere once, one Polyvertex cell per sphere
        assert mob["points"].shape == (np.count_nonzero(~fixed), 3)
        assert fix["points"].shape == (np.count_nonzero(fixed), 3)
        assert mob["cells"].sum() + fix["cells"].sum() == pos.shape[1]
        assert mob["points"].dtype == np.float64
        # bit for bit: float64 in the file, float64 in VTK
        np.testing.assert_array_equal(mob["points"], pos[k][~fixed])
        np.testing.assert_array_equal(mob["U"], U[k])
        np.testing.assert_array_equal(mob["V"], V[k])
        np.testing.assert_array_equal(fix["points"], pos[0][fixed])  # fixed: first frame
        if k:  # the spheres moved, so a reader stuck on frame 0 would fail the checks above
            assert np.all(pos[k][~fixed] != pos[0][~fixed])
    return frame


def test_vtk_reads_the_xdmf_index(tmp_path, monkeypatch):
    scene = small_scene(every=2)              # 6 mobile + 2 fixed spheres, box 10 x 2 x 20
    h5 = tmp_path / "run.h5"
    write_run(h5, scene, 10)                  # frames at steps 0, 2, ..., 10: 6 frames
    xdmf = write_xdmf(h5)
    frame = check_against_hdf5(xdmf, h5, [0, 3, 5])  # steps to frames 3 and 5 after frame 0
    png = tmp_path / "frame5.png"
    if not os.environ.get("DISPLAY"):
        # headless: ask for the EGL window directly (else VTK first tries X and warns)
        monkeypatch.setenv("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    how = render_png(frame, scene.box.size, png)
    print(f"rendered {png} with {how}")
    check_png(png, how)
    _render_agg(frame, scene.box.size, tmp_path / "frame5_agg.png")  # the fallback works too
    check_png(tmp_path / "frame5_agg.png", "agg")


def test_vtk_reads_non_contiguous_mobile_spheres(tmp_path):
    # mobile spheres interleaved with fixed ones: each frame is a spatial collection of grids
    scene = small_scene(every=2)
    h5 = tmp_path / "inter.h5"
    with TrajectoryWriter(h5, scene, None) as w:
        FakeSimulation(scene, None, w, state=initial_state(scene, interleaved=True)).run(4)
    check_against_hdf5(write_xdmf(h5), h5, [0, 1, 2])


# --------------------------------------------------------------------------------------------
# A picture of the frame as VTK read it


MOBILE_RGB = (0.12, 0.47, 0.71)   # the colours of fluidbed_mpi.io.plots
FIXED_RGB = (0.84, 0.15, 0.16)
SIZE = (400, 600)                 # width, height in pixels (the box is 10 x 20 in x-z)


def _offscreen_gl_available() -> bool:
    """Offscreen OpenGL for VTK: an X display, or EGL (Mesa renders without a GPU)."""
    return bool(os.environ.get("DISPLAY")) or ctypes.util.find_library("EGL") is not None \
        or ctypes.util.find_library("OSMesa") is not None


def render_png(frame, box, png) -> str:
    """Spheres of radius a = 1 at the points VTK read, seen along y; returns "vtk" if VTK
    rendered it offscreen, "agg" if it fell back to matplotlib (no usable OpenGL)."""
    if _offscreen_gl_available() and _render_vtk(frame, box, png):
        return "vtk"
    _render_agg(frame, box, png)
    return "agg"


def _render_vtk(frame, box, png) -> bool:
    importlib.import_module("vtkmodules.vtkRenderingOpenGL2")  # registers the OpenGL windows
    from vtkmodules.util.numpy_support import numpy_to_vtk
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkPolyData
    from vtkmodules.vtkFiltersCore import vtkGlyph3D
    from vtkmodules.vtkFiltersSources import vtkOutlineSource, vtkSphereSource
    from vtkmodules.vtkIOImage import vtkPNGWriter
    from vtkmodules.vtkRenderingCore import (vtkActor, vtkPolyDataMapper, vtkRenderer,
                                             vtkRenderWindow, vtkWindowToImageFilter)

    renderer = vtkRenderer()
    renderer.SetBackground(1.0, 1.0, 1.0)
    for name, rgb in (("mobile spheres", MOBILE_RGB), ("fixed spheres", FIXED_RGB)):
        pts = vtkPoints()
        pts.SetData(numpy_to_vtk(np.ascontiguousarray(frame[name]["points"]), deep=True))
        cloud = vtkPolyData()
        cloud.SetPoints(pts)
        sphere = vtkSphereSource()
        sphere.SetRadius(1.0)
        sphere.SetThetaResolution(24)
        sphere.SetPhiResolution(24)
        glyphs = vtkGlyph3D()
        glyphs.SetInputData(cloud)
        glyphs.SetSourceConnection(sphere.GetOutputPort())
        glyphs.ScalingOff()
        mapper = vtkPolyDataMapper()
        mapper.SetInputConnection(glyphs.GetOutputPort())
        actor = vtkActor()
        actor.SetMapper(mapper)
        actor.GetProperty().SetColor(*rgb)
        renderer.AddActor(actor)
    outline = vtkOutlineSource()                     # the periodic cell, [0, L] per axis
    outline.SetBounds(0.0, box[0], 0.0, box[1], 0.0, box[2])
    mapper = vtkPolyDataMapper()
    mapper.SetInputConnection(outline.GetOutputPort())
    actor = vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetColor(0.5, 0.5, 0.5)
    renderer.AddActor(actor)
    centre = np.asarray(box, float) / 2
    cam = renderer.GetActiveCamera()
    cam.SetFocalPoint(*centre)
    cam.SetPosition(centre[0], centre[1] - 100.0, centre[2])   # look along +y at the x-z plane
    cam.SetViewUp(0.0, 0.0, 1.0)
    cam.ParallelProjectionOn()                    # to scale, as the thesis's snapshot strips
    renderer.ResetCamera()
    window = vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(*SIZE)
    window.AddRenderer(renderer)
    try:
        window.Render()
        grab = vtkWindowToImageFilter()
        grab.SetInput(window)
        grab.Update()
        image = grab.GetOutput()
        pixels = vtk_to_numpy(image.GetPointData().GetScalars())
        if pixels.size == 0 or np.all(pixels == pixels[0]):
            return False  # no usable OpenGL context: nothing was drawn
        writer = vtkPNGWriter()
        writer.SetFileName(str(png))
        writer.SetInputConnection(grab.GetOutputPort())
        writer.Write()
    finally:
        window.Finalize()
    return True


def _render_agg(frame, box, png) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import EllipseCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    fig = Figure(figsize=(SIZE[0] / 100, SIZE[1] / 100), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    for name, rgb in (("mobile spheres", MOBILE_RGB), ("fixed spheres", FIXED_RGB)):
        xz = frame[name]["points"][:, [0, 2]]
        ax.add_collection(EllipseCollection(2.0, 2.0, 0.0, units="xy", offsets=xz,
                                            offset_transform=ax.transData, facecolors=[rgb]))
    ax.add_patch(Rectangle((0, 0), box[0], box[2], fill=False, edgecolor="0.5"))
    ax.set_xlim(-1, box[0] + 1)
    ax.set_ylim(-1, box[2] + 1)
    ax.set_aspect("equal")
    ax.set_axis_off()
    fig.savefig(png, facecolor="white")


def check_png(png, how: str) -> None:
    """A real picture: a PNG of the requested size with white background, blue (mobile) and
    red (fixed) sphere pixels."""
    from matplotlib.image import imread

    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", how
    rgb = imread(png)[..., :3]                                 # floats in [0, 1]
    assert rgb.shape == (SIZE[1], SIZE[0], 3), (how, rgb.shape)
    white = np.all(rgb > 0.95, axis=-1)
    blue = (rgb[..., 2] - rgb[..., 0]) > 0.2                    # shaded MOBILE_RGB stays blue
    red = (rgb[..., 0] - rgb[..., 2]) > 0.2
    # 8 discs of radius 1 cover a few per cent of the view of a 10 x 20 box, the rest is white
    assert 0.5 < white.mean() < 0.995, (how, white.mean())
    assert blue.sum() > 100 and red.sum() > 20, (how, blue.sum(), red.sum())
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 10, how   # not flat: shading, edges
