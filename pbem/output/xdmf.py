"""run.xdmf: the snapshots of run.h5 as an XDMF time series that ParaView plays (cells, bonds).

Builds the XML only; runfile writes it beside the run file (RunFile, write_xdmf).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
import numpy as np


def xdmf_text(steps: list[str]) -> str:
    """Return the whole XDMF document: a temporal collection of the given time steps."""
    return ('<?xml version="1.0" ?>\n<Xdmf Version="3.0">\n  <Domain>\n'
            '    <Grid Name="run" GridType="Collection" CollectionType="Temporal">\n'
            + "".join(steps) + "    </Grid>\n  </Domain>\n</Xdmf>\n")


def step_xml(g, h5name: str, k: int) -> str:
    """Return the XDMF text of snapshot group g, indented to sit in the temporal collection."""
    step = _snapshot_grid(g, h5name, k)
    ET.indent(step, level=3)
    return "      " + ET.tostring(step, encoding="unicode").rstrip() + "\n"


def _snapshot_grid(g, h5name: str, k: int) -> ET.Element:
    """One time step: a spatial collection of a cells grid (n > 0) and a bonds grid (m > 0).

    Empty grids are left out (readers fail on zero-sized HDF5 DataItems); a step with no
    cells at all is an empty spatial collection that still carries its time.
    """
    step = ET.Element("Grid", Name=f"snapshot_{k:06d}", GridType="Collection",
                      CollectionType="Spatial")
    ET.SubElement(step, "Time", Value=repr(float(g.attrs["t"])))
    n, m = g["id"].shape[0], g["bonds"].shape[0]
    base = g.name

    def item(parent, ds) -> None:
        nt, prec = _xdmf_number(ds.dtype)
        di = ET.SubElement(parent, "DataItem", Dimensions=" ".join(map(str, ds.shape)),
                           NumberType=nt, Precision=prec, Format="HDF")
        di.text = f"{h5name}:{base}/{ds.name.rsplit('/', 1)[1]}"

    def attribute(grid, name, center) -> None:
        ds = g[name]
        if _xdmf_number(ds.dtype) is None:
            return
        if ds.shape[0] != (n if center == "Node" else m):
            return
        ncomp = int(np.prod(ds.shape[1:], dtype=np.int64))
        kind = {1: "Scalar", 3: "Vector", 6: "Tensor6", 9: "Tensor"}.get(ncomp, "Matrix")
        a = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center=center)
        item(a, ds)

    ec = json.loads(g.attrs.get("extra_cells", "[]"))
    eb = json.loads(g.attrs.get("extra_bonds", "[]"))
    if n:
        cells = ET.SubElement(step, "Grid", Name="cells", GridType="Uniform")
        top = ET.SubElement(cells, "Topology", TopologyType="Polyvertex",
                            NumberOfElements=str(n), NodesPerElement="1")
        item(top, g["vertex_index"])
        geo = ET.SubElement(cells, "Geometry", GeometryType="XYZ")
        item(geo, g["position"])
        for name in ["id", "state", *ec]:
            attribute(cells, name, "Node")
    if m:
        bonds = ET.SubElement(step, "Grid", Name="bonds", GridType="Uniform")
        top = ET.SubElement(bonds, "Topology", TopologyType="Polyline",
                            NumberOfElements=str(m), NodesPerElement="2")
        item(top, g["bond_index"])
        geo = ET.SubElement(bonds, "Geometry", GeometryType="XYZ")
        item(geo, g["position"])
        for name in ["id", "state", *ec]:
            attribute(bonds, name, "Node")
        for name in eb:
            attribute(bonds, name, "Cell")
    return step


def _xdmf_number(dt: np.dtype) -> tuple[str, str] | None:
    """Return (NumberType, Precision) for a dtype XDMF readers take, else None."""
    dt = np.dtype(dt)
    if dt.kind == "f" and dt.itemsize in (4, 8):
        return "Float", str(dt.itemsize)
    if dt.kind == "i" and dt.itemsize in (1, 2, 4, 8):
        return "Int", str(dt.itemsize)
    if dt.kind == "u" and dt.itemsize in (1, 2, 4):
        return "UInt", str(dt.itemsize)
    return None


# -- helpers ------------------------------------------------------------------------------------
