"""Output files: summary.json, fields.h5 with an XDMF beside it (ParaView opens it)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from pbem.errors import InputError
from pbem.bem.mesh import SurfaceMesh


def prepare_out(out: str | Path) -> Path:
    """Return the output folder, created if needed; refuse a path that is a file."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise InputError("--out", f"{p} exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError("--out", f"cannot create {p}: {e.strerror}") from None
    return p


def temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def write_text(path: Path, text: str) -> None:
    """Write a text file atomically (a reader never sees a half-written file)."""
    tmp = temp_name(path)
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON atomically."""
    write_text(path, json.dumps(data, indent=2, default=_jsonable) + "\n")


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def display_mesh(mesh: SurfaceMesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (points (P,3), triangles (E,3), node_of_point (P,)) with periodic seams unmerged.

    The solver merges a node with its periodic image; for display each triangle needs its
    own unwrapped vertices, so points are the distinct unwrapped vertex positions.
    """
    v = mesh.verts.reshape(-1, 3)
    node = mesh.tris.reshape(-1)
    # a point is identified by (node, lattice shift); round the shift to kill float noise
    shift = np.round(v - mesh.nodes[node], 6)
    key = np.concatenate([node[:, None].astype(float), shift], axis=1)
    uniq, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return v[first], inv.reshape(-1, 3).astype(np.int64), node[first]


def write_fields(out: Path, mesh: SurfaceMesh, traction: np.ndarray,
                 extra: dict[str, np.ndarray] | None = None) -> None:
    """Write DIR/fields.h5 (mesh, nodal traction (N,3)) and DIR/fields.xdmf for ParaView."""
    import h5py

    pts, tri, node = display_mesh(mesh)
    h5 = out / "fields.h5"
    tmp = temp_name(h5)
    with h5py.File(tmp, "w") as f:
        f.attrs["description"] = ("pbem wall solution: traction of the fluid on the wall "
                                  "(sigma.n, n into the fluid), units mu*U/a")
        g = f.create_group("wall")
        g["points"] = pts
        g["triangles"] = tri
        g["traction"] = traction[node]
        g["body"] = mesh.body
        g["normal"] = mesh.normals
        s = f.create_group("solver_mesh")
        s["nodes"] = mesh.nodes
        s["tris"] = mesh.tris
        s["traction"] = traction
        for k, v in (extra or {}).items():
            s[k] = v
    os.replace(tmp, h5)
    P, E = len(pts), len(tri)
    xdmf = f"""<?xml version="1.0" ?>
<Xdmf Version="3.0">
  <Domain>
    <Grid Name="wall" GridType="Uniform">
      <Topology TopologyType="Triangle" NumberOfElements="{E}">
        <DataItem Dimensions="{E} 3" NumberType="Int" Precision="8" Format="HDF">fields.h5:/wall/triangles</DataItem>
      </Topology>
      <Geometry GeometryType="XYZ">
        <DataItem Dimensions="{P} 3" NumberType="Float" Precision="8" Format="HDF">fields.h5:/wall/points</DataItem>
      </Geometry>
      <Attribute Name="traction" AttributeType="Vector" Center="Node">
        <DataItem Dimensions="{P} 3" NumberType="Float" Precision="8" Format="HDF">fields.h5:/wall/traction</DataItem>
      </Attribute>
      <Attribute Name="normal" AttributeType="Vector" Center="Cell">
        <DataItem Dimensions="{E} 3" NumberType="Float" Precision="8" Format="HDF">fields.h5:/wall/normal</DataItem>
      </Attribute>
      <Attribute Name="body" AttributeType="Scalar" Center="Cell">
        <DataItem Dimensions="{E}" NumberType="Int" Precision="8" Format="HDF">fields.h5:/wall/body</DataItem>
      </Attribute>
    </Grid>
  </Domain>
</Xdmf>
"""
    write_text(out / "fields.xdmf", xdmf)


def write_slice(out: Path, x: np.ndarray, y: np.ndarray, z0: float, u: np.ndarray) -> None:
    """Write the velocity u (ny, nx, 3) on the plane z = z0 to DIR/slice.h5 and slice.xdmf."""
    import h5py

    h5 = out / "slice.h5"
    tmp = temp_name(h5)
    with h5py.File(tmp, "w") as f:
        f.attrs["description"] = f"pbem fluid velocity on the plane z = {z0} (units U)"
        f.attrs["z"] = z0
        f["x"] = x
        f["y"] = y
        f["velocity"] = u
        # ParaView's XDMF 2DCoRectMesh wants a (1, ny, nx) block for a plane in 3D
        f["velocity_3d"] = u[None]
    os.replace(tmp, h5)
    nx, ny = len(x), len(y)
    dx = x[1] - x[0] if nx > 1 else 1.0
    dy = y[1] - y[0] if ny > 1 else 1.0
    xdmf = f"""<?xml version="1.0" ?>
<Xdmf Version="3.0">
  <Domain>
    <Grid Name="slice" GridType="Uniform">
      <Topology TopologyType="3DCoRectMesh" Dimensions="1 {ny} {nx}"/>
      <Geometry GeometryType="ORIGIN_DXDYDZ">
        <DataItem Dimensions="3" NumberType="Float" Format="XML">{z0} {y[0]} {x[0]}</DataItem>
        <DataItem Dimensions="3" NumberType="Float" Format="XML">1.0 {dy} {dx}</DataItem>
      </Geometry>
      <Attribute Name="velocity" AttributeType="Vector" Center="Node">
        <DataItem Dimensions="1 {ny} {nx} 3" NumberType="Float" Precision="8" Format="HDF">slice.h5:/velocity_3d</DataItem>
      </Attribute>
    </Grid>
  </Domain>
</Xdmf>
"""
    write_text(out / "slice.xdmf", xdmf)


