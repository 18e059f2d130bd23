"""XDMF index of a trajectory, so that ParaView, VisIt or VTK open the HDF5 file directly.

``run.xdmf`` (beside ``run.h5``, written at the end of `fluidbed run`) is a small XML file that
points into the HDF5 datasets by hyperslabs: no data are copied. Layout: a temporal collection
``mobile spheres`` with one Polyvertex grid per frame (positions as geometry, U and V as node
vectors) and a static grid ``fixed spheres`` (the positions of the first frame: fixed spheres
do not move). Only the complete frames are indexed.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import InputError
from .schema import FRAME_ARRAYS
from .trajectory import open_trajectory

__all__ = ["write_xdmf"]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous [start, stop) runs of True in a bool mask."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _hyperslab(h5ref: str, full: tuple[int, ...], frame: int, row0: int, rows: int) -> ET.Element:
    """XDMF HyperSlab of rows [row0, row0 + rows) of frame ``frame`` of a (T, R, 3) dataset."""
    item = ET.Element("DataItem", ItemType="HyperSlab", Type="HyperSlab",
                      Dimensions=f"1 {rows} 3")
    sel = ET.SubElement(item, "DataItem", Dimensions="3 3", Format="XML", NumberType="Int")
    sel.text = f"{frame} {row0} 0  1 1 1  1 {rows} 3"
    src = ET.SubElement(item, "DataItem", Dimensions=" ".join(map(str, full)), Format="HDF",
                        NumberType="Float", Precision="8")
    src.text = h5ref
    return item


def _uniform_grid(name: str, rows: int) -> ET.Element:
    grid = ET.Element("Grid", Name=name, GridType="Uniform")
    ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(rows),
                  NodesPerElement="1")
    return grid


def write_xdmf(h5path: str | os.PathLike[str],
               xdmf_path: str | os.PathLike[str] | None = None) -> Path:
    """Write an XDMF index of a trajectory so ParaView/VisIt can open it; returns its path.

    Default path: the trajectory's with suffix ``.xdmf``, beside it (the HDF5 file is referenced
    relative to it). Layout: a temporal collection ``mobile spheres`` with one Polyvertex grid
    per frame (positions as geometry, U and V as node vectors), and a static grid
    ``fixed spheres`` (positions of the first frame; fixed spheres do not move). If the mobile
    spheres are not one contiguous block of indices, each frame is a spatial collection of one
    grid per contiguous block. Only the complete frames are indexed.
    """
    h5path = Path(h5path)
    out = Path(xdmf_path) if xdmf_path is not None else h5path.with_suffix(".xdmf")
    with open_trajectory(h5path) as tr:
        n_frames = tr.n_frames
        if n_frames == 0:
            raise InputError(f"trajectory {str(h5path)!r} has no frames to index")
        fixed = tr.fixed
        times = tr.time
        shapes = {name: tuple(tr.file[name].shape) for name in FRAME_ARRAYS}
    ref = os.path.relpath(h5path.resolve(), out.resolve().parent).replace(os.sep, "/")
    mobile_runs = _runs(~fixed)
    fixed_runs = _runs(fixed)
    mobile_offset = np.concatenate([[0], np.cumsum(~fixed)]).astype(int)

    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")

    def grid_for(name: str, frame: int, lo: int, hi: int, with_velocity: bool) -> ET.Element:
        g = _uniform_grid(name, hi - lo)
        geom = ET.SubElement(g, "Geometry", GeometryType="XYZ")
        geom.append(_hyperslab(f"{ref}:/positions", shapes["positions"], frame, lo, hi - lo))
        if with_velocity:
            m0 = int(mobile_offset[lo])
            for vname in ("U", "V"):
                att = ET.SubElement(g, "Attribute", Name=vname, AttributeType="Vector",
                                    Center="Node")
                att.append(_hyperslab(f"{ref}:/{vname}", shapes[vname], frame, m0, hi - lo))
        return g

    if fixed_runs:
        if len(fixed_runs) == 1:
            lo, hi = fixed_runs[0]
            domain.append(grid_for("fixed spheres", 0, lo, hi, False))
        else:
            coll = ET.SubElement(domain, "Grid", Name="fixed spheres", GridType="Collection",
                                 CollectionType="Spatial")
            for k, (lo, hi) in enumerate(fixed_runs):
                coll.append(grid_for(f"fixed block {k}", 0, lo, hi, False))
    if mobile_runs:
        temporal = ET.SubElement(domain, "Grid", Name="mobile spheres", GridType="Collection",
                                 CollectionType="Temporal")
        for i in range(n_frames):
            time_el = ET.Element("Time", Value=repr(float(times[i])))
            if len(mobile_runs) == 1:
                lo, hi = mobile_runs[0]
                g = grid_for(f"frame {i}", i, lo, hi, True)
                g.insert(0, time_el)
            else:
                g = ET.Element("Grid", Name=f"frame {i}", GridType="Collection",
                               CollectionType="Spatial")
                g.append(time_el)
                for k, (lo, hi) in enumerate(mobile_runs):
                    g.append(grid_for(f"frame {i} block {k}", i, lo, hi, True))
            temporal.append(g)
    ET.indent(root, space=" ")
    text = ('<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
            + ET.tostring(root, encoding="unicode") + "\n")
    tmp = out.with_name(out.name + f".tmp.{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    return out
