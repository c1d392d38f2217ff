"""Wall surfaces from body descriptions: gmsh pillars and spheres, imported meshes, a mesh cache.

This is the only module that talks to gmsh. Every generated body is reduced to plain arrays
(unmerged points, triangles, periodic partner of each point) right after meshing, and the
same arrays are what the cache stores, so a cache hit and a fresh mesh go through one
code path (`_from_raw`) and give bit-identical SurfaceMesh arrays.

Lengths are in the scene's units (cell radii a).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import gmsh
import meshio
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components
from scipy.spatial import cKDTree

from pbem.errors import InputError
from pbem.bem.mesh import SurfaceMesh

log = logging.getLogger(__name__)

# Bump whenever a change here alters the meshes produced for the same inputs (invalidates cache).
GEOMETRY_VERSION = 1

# gmsh 2D algorithm: 6 = Frontal-Delaunay. On the paper pillar it gave min angle ~42 deg and
# mean quality 0.986, against ~30 deg / 0.96 for MeshAdapt (1) and ~35 deg / 0.93 for
# Delaunay (5); see tests/test_geometry.py::test_paper_size_triangle_count_and_quality.
MESH_ALGORITHM = 6

# Corner grading (mesh.corner_size): when mesh.corner_distance is not given, the size grows
# from corner_size at a square pillar's vertical edge to mesh.size over this many mesh.size.
CORNER_DISTANCE_FACTOR = 4.0

_GMSH_LOCK = threading.Lock()  # gmsh keeps global state: one session at a time


# --------------------------------------------------------------------------- raw meshes


@dataclass
class _RawMesh:
    """Unmerged generated mesh: points (P, 3), triangles (E, 3) oriented outward, partner (P,).

    partner[p] = q >= 0 when point p is the top-rim copy (z = Lz) of bottom-rim point q;
    -1 otherwise. lz is the period used for the shift (0 for closed bodies).
    """

    points: np.ndarray
    tris: np.ndarray
    partner: np.ndarray
    lz: float


def _from_raw(raw: _RawMesh, name: str) -> SurfaceMesh:
    """Merge every top-rim point into its bottom partner and return the one-body SurfaceMesh."""
    n = len(raw.points)
    slave = raw.partner >= 0
    keep = ~slave
    new = np.full(n, -1, dtype=np.int64)
    new[keep] = np.arange(int(keep.sum()))
    new[slave] = new[raw.partner[slave]]
    nodes = raw.points[keep].copy()
    tris = new[raw.tris].astype(np.int64)
    # Unwrapped vertices are rebuilt from the merged nodes, so the top rim sits exactly one
    # period above its node (no round-off difference between gmsh's copy and the node).
    shift = np.where(slave[raw.tris], raw.lz, 0.0)
    verts = nodes[tris].copy()
    verts[:, :, 2] += shift
    return SurfaceMesh(nodes=nodes, tris=tris, verts=verts,
                       body=np.zeros(len(tris), dtype=np.int64),
                       body_names=[name], body_closed=[True])


# --------------------------------------------------------------------------- gmsh session


@contextlib.contextmanager
def _gmsh_model(name: str):
    """Yield with a fresh, silent gmsh model; finalize (or drop the model) on every exit path."""
    with _GMSH_LOCK:
        owner = not gmsh.isInitialized()
        if owner:
            # No config files (user's ~/.gmshrc must not change meshes), no SIGINT handler.
            gmsh.initialize(readConfigFiles=False, interruptible=False)
        try:
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.model.add(name)
            yield
        finally:
            if owner:
                gmsh.finalize()
            else:
                with contextlib.suppress(Exception):
                    gmsh.model.remove()


def _set_size(size: float, min_size: float | None = None) -> None:
    """Ask gmsh for target edge lengths in [min_size, size] (default uniform `size`)."""
    gmsh.option.setNumber("Mesh.MeshSizeMin", size if min_size is None else min_size)
    gmsh.option.setNumber("Mesh.MeshSizeMax", size)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.Algorithm", MESH_ALGORITHM)


def grading_distance(size: float, corner_size: float | None,
                    distance: float | None = None) -> float | None:
    """Return the grading distance (units of a) used for `corner_size`, or None if ungraded."""
    if corner_size is None:
        return None
    return float(distance) if distance is not None else CORNER_DISTANCE_FACTOR * float(size)


def _grade_towards(curves: list[int], size: float, corner_size: float, distance: float,
                   length: float) -> None:
    """Make the mesh size grow linearly from corner_size on `curves` to size at `distance`."""
    field = gmsh.model.mesh.field
    dist = field.add("Distance")
    field.setNumbers(dist, "CurvesList", curves)
    # The distance is taken to points sampled along each curve; a spacing of a quarter of
    # corner_size keeps the sampling error (<= spacing / 2 at the edge) well below the size.
    field.setNumber(dist, "Sampling", int(math.ceil(4.0 * length / corner_size)) + 1)
    thr = field.add("Threshold")
    field.setNumber(thr, "InField", dist)
    field.setNumber(thr, "SizeMin", corner_size)
    field.setNumber(thr, "SizeMax", size)
    field.setNumber(thr, "DistMin", 0.0)
    field.setNumber(thr, "DistMax", distance)
    field.setNumber(thr, "Sigmoid", 0)  # linear ramp between DistMin and DistMax
    field.setAsBackgroundMesh(thr)
    # Sizes come from the field alone: interpolating the rims' sizes into the side faces
    # would shrink elements far from the edges in the middle of each face.
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)


def _triangles() -> tuple[np.ndarray, np.ndarray, dict[int, int]]:
    """Return the meshed triangles as (points (P, 3), tris (E, 3), gmsh tag -> point index)."""
    tags, xyz, _ = gmsh.model.mesh.getNodes()
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    _, elem_nodes = gmsh.model.mesh.getElementsByType(2)
    elem_nodes = np.asarray(elem_nodes, dtype=np.int64).reshape(-1, 3)
    # Keep only nodes used by triangles (drops geometric helper points such as arc centres).
    used = np.unique(elem_nodes)
    lookup = np.full(int(max(tags.max(), used.max())) + 1, -1, dtype=np.int64)
    lookup[np.asarray(tags, dtype=np.int64)] = np.arange(len(tags))
    points = xyz[lookup[used]]
    index = np.full(lookup.shape, -1, dtype=np.int64)
    index[used] = np.arange(len(used))
    tris = index[elem_nodes]
    return points, tris, {int(t): int(i) for t, i in zip(used, range(len(used)))}


def _orient(points: np.ndarray, tris: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """Flip triangles whose normal has a negative dot product with `outward` (E, 3)."""
    v = points[tris]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    flip = np.einsum("ij,ij->i", n, outward) < 0
    tris = tris.copy()
    tris[flip] = tris[flip][:, ::-1]
    return tris


# --------------------------------------------------------------------------- generators


def _lz(box: Sequence[float] | None) -> float:
    """Return the z period of the box; pillars need one."""
    if box is None or len(box) != 3:
        raise ValueError("a pillar needs a periodic box (Lx, Ly, Lz)")
    return float(box[2])


def _pillar_raw(body: Any, box: Sequence[float], size: float,
                corner_size: float | None = None,
                corner_dist: float | None = None) -> _RawMesh:
    """Mesh an open tube z in [0, Lz] with periodic rims; return the unmerged raw mesh.

    For a square section, `corner_size` (units of a) grades the mesh towards the four
    vertical edges over `corner_dist` (default CORNER_DISTANCE_FACTOR * size); circles
    ignore both.
    """
    lz = _lz(box)
    graded = body.section == "square" and corner_size is not None
    if graded:
        corner_dist = grading_distance(size, corner_size, corner_dist)
    cx, cy = (float(c) for c in body.center[:2])
    section = body.section
    with _gmsh_model("pillar"):
        geo = gmsh.model.geo
        if section == "square":
            h = 0.5 * float(body.side)
            corners = [(1, -1), (1, 1), (-1, 1), (-1, -1)]
            pts = [geo.addPoint(cx + sx * h, cy + sy * h, 0.0) for sx, sy in corners]
            bottom = [geo.addLine(pts[i], pts[(i + 1) % 4]) for i in range(4)]
        elif section == "circle":
            r = float(body.radius)
            c = geo.addPoint(cx, cy, 0.0)
            # Four quarter arcs: gmsh arcs must be < pi, and the side surfaces stay simple
            # four-sided patches (arc, line, arc, line) that map exactly onto the cylinder.
            angles = 0.5 * np.pi * np.arange(4)
            pts = [geo.addPoint(cx + r * np.cos(a), cy + r * np.sin(a), 0.0) for a in angles]
            bottom = [geo.addCircleArc(pts[i], c, pts[(i + 1) % 4]) for i in range(4)]
        else:
            raise ValueError(f"unknown pillar section {section!r}")
        # Extruding the connected bottom rim shares the vertical lines between side faces;
        # per input curve gmsh returns [top curve, surface, side line, side line].
        out = geo.extrude([(1, t) for t in bottom], 0.0, 0.0, lz)
        top = [out[4 * i][1] for i in range(len(bottom))]
        geo.synchronize()
        translate = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, lz, 0, 0, 0, 1]
        gmsh.model.mesh.setPeriodic(1, top, bottom, translate)
        if graded:
            # The traction is singular at the convex vertical edges (uniform meshes converge
            # the drag slowly); the rims are graded too and the top rim still copies
            # the bottom one node for node (setPeriodic above).
            edges = sorted({abs(out[4 * i + k][1]) for i in range(len(bottom)) for k in (2, 3)})
            _grade_towards(edges, size, corner_size, corner_dist, lz)
            _set_size(size, min_size=corner_size)
        else:
            _set_size(size)
        gmsh.model.mesh.generate(2)
        points, tris, index = _triangles()
        partner = np.full(len(points), -1, dtype=np.int64)
        for t in top:
            _, slaves, masters, _ = gmsh.model.mesh.getPeriodicNodes(1, t)
            for s, m in zip(slaves, masters):
                partner[index[int(s)]] = index[int(m)]
    # Outward = away from the axis in the xy plane (exact for a convex section).
    cen = points[tris].mean(axis=1)
    radial = cen - np.array([cx, cy, 0.0])
    radial[:, 2] = 0.0
    tris = _orient(points, tris, radial)
    raw = _RawMesh(points, tris, partner, lz)
    _check_rims(raw)
    return raw


def _sphere_raw(body: Any, size: float) -> _RawMesh:
    """Mesh a closed sphere; nodes are projected onto the exact sphere, normals outward."""
    c = np.asarray(body.center, dtype=float)[:3]
    r = float(body.radius)
    with _gmsh_model("sphere"):
        # Eight octant patches (built-in kernel) rather than an OCC sphere: the latter is
        # meshed in a (u, v) chart with singular poles and gives slivers there (min angle
        # ~17 deg at R/h = 16 versus ~36 deg here).
        geo = gmsh.model.geo
        centre = geo.addPoint(*c)
        tips = {(a, s): geo.addPoint(*(c + s * r * np.eye(3)[a])) for a in range(3) for s in (1, -1)}
        arcs: dict[tuple, int] = {}

        def arc(p: tuple, q: tuple) -> int:
            if (q, p) in arcs:
                return -arcs[(q, p)]
            arcs.setdefault((p, q), geo.addCircleArc(tips[p], centre, tips[q]))
            return arcs[(p, q)]

        for sx in (1, -1):
            for sy in (1, -1):
                for sz in (1, -1):
                    px, py, pz = (0, sx), (1, sy), (2, sz)
                    loop = geo.addCurveLoop([arc(px, py), arc(py, pz), arc(pz, px)])
                    geo.addSurfaceFilling([loop], sphereCenterTag=centre)
        geo.synchronize()
        _set_size(size)
        gmsh.model.mesh.generate(2)
        points, tris, _ = _triangles()
    d = points - c
    points = c + r * d / np.linalg.norm(d, axis=1)[:, None]
    tris = _orient(points, tris, points[tris].mean(axis=1) - c)
    return _RawMesh(points, tris, np.full(len(points), -1, dtype=np.int64), 0.0)


def _check_rims(raw: _RawMesh) -> None:
    """Raise if a periodic partner is not exactly one period below its top-rim copy."""
    s = np.flatnonzero(raw.partner >= 0)
    if len(s) == 0:
        raise RuntimeError("pillar mesh has no periodic rim nodes")
    d = raw.points[s] - raw.points[raw.partner[s]]
    scale = max(1.0, float(np.abs(raw.points).max()))
    if not np.allclose(d, [0.0, 0.0, raw.lz], rtol=0.0, atol=1e-9 * scale):
        raise RuntimeError("pillar rims do not match node for node")


def pillar_mesh(body: Any, box: Sequence[float], size: float, corner_size: float | None = None,
                corner_distance: float | None = None) -> SurfaceMesh:
    """Return an open z-periodic tube (rims merged) of target edge length `size`, normals outward.

    `corner_size` / `corner_distance` (units of a) grade a square section towards its
    vertical edges (see _pillar_raw).
    """
    return _from_raw(_pillar_raw(body, box, size, corner_size, corner_distance), body.name)


def sphere_mesh(body: Any, size: float) -> SurfaceMesh:
    """Return a closed sphere surface of target edge length `size`, normals outward."""
    return _from_raw(_sphere_raw(body, size), body.name)


# --------------------------------------------------------------------------- imported meshes


def _edges(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the directed edges (3E, 2), their undirected ids (3E,) and use counts (n_edges,)."""
    directed = tris[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, ids, counts = np.unique(np.sort(directed, axis=1), axis=0,
                               return_inverse=True, return_counts=True)
    return directed, ids.ravel(), counts


def _orient_consistently(tris: np.ndarray, key: str) -> np.ndarray:
    """Flip triangles so neighbours across every two-triangle edge agree; raise if impossible."""
    n = len(tris)
    directed, ids, counts = _edges(tris)
    owner = np.repeat(np.arange(n), 3)
    manifold = counts[ids] == 2
    order = np.argsort(ids[manifold], kind="stable")
    e = np.flatnonzero(manifold)[order].reshape(-1, 2)  # pairs of half-edges sharing an edge
    t1, t2 = owner[e[:, 0]], owner[e[:, 1]]
    # Same direction on the shared edge means the two triangles disagree: one must flip.
    disagree = np.all(directed[e[:, 0]] == directed[e[:, 1]], axis=1)
    rel = sp.coo_matrix((np.where(disagree, 2, 1), (t1, t2)), shape=(n, n)).tocsr()
    rel = rel.maximum(rel.T)
    flip = np.zeros(n, dtype=bool)
    seen = np.zeros(n, dtype=bool)
    for root in range(n):
        if seen[root]:
            continue
        order_, pred = breadth_first_order(rel, root, directed=False, return_predecessors=True)
        seen[order_] = True
        for t in order_[1:]:
            p = pred[t]
            flip[t] = flip[p] ^ (rel[t, p] == 2)
    out = tris.copy()
    out[flip] = out[flip][:, ::-1]
    d2, ids2, _ = _edges(out)
    m2 = np.flatnonzero(counts[ids2] == 2)
    m2 = m2[np.argsort(ids2[m2], kind="stable")].reshape(-1, 2)
    if np.any(np.all(d2[m2[:, 0]] == d2[m2[:, 1]], axis=1)):
        raise InputError(key, "surface mesh is not orientable")
    return out


def import_mesh(body: Any, key: str | None = None) -> SurfaceMesh:
    """Read a triangle surface with meshio; orient it outward if closed (signed volume)."""
    key = key or (f"{body.key}.file" if getattr(body, "key", "") else "file")
    path = Path(body.file)
    if not path.is_file():
        raise InputError(key, f"mesh file '{path}' not found")
    try:
        m = meshio.read(path)
    except Exception as exc:  # meshio raises many types (ReadError, ValueError, KeyError...)
        raise InputError(key, f"cannot read mesh file '{path}': {exc}") from None
    # Higher-order triangles keep their corner nodes only: walls are flat P1 triangles here.
    blocks = [np.asarray(c.data)[:, :3] for c in m.cells if c.type.startswith("triangle")]
    if not blocks or sum(len(b) for b in blocks) == 0:
        raise InputError(key, f"mesh file '{path}' contains no triangles")
    tris = np.concatenate(blocks).astype(np.int64)
    pts = np.asarray(m.points, dtype=float)
    if pts.shape[1] == 2:
        pts = np.hstack([pts, np.zeros((len(pts), 1))])
    pts = pts[:, :3]
    # Weld coincident points (STL-like files repeat a vertex in every triangle).
    scale = float(np.linalg.norm(np.ptp(pts[np.unique(tris)], axis=0))) or 1.0
    pairs = cKDTree(pts).query_pairs(1e-10 * scale, output_type="ndarray")
    if len(pairs):
        g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                          shape=(len(pts), len(pts)))
        _, label = connected_components(g, directed=False)
        first = np.full(label.max() + 1, -1, dtype=np.int64)
        first[label[::-1]] = np.arange(len(pts))[::-1]  # lowest index of each cluster
        tris = first[label[tris]]
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 2] != tris[:, 0])]
    if len(tris) == 0:
        raise InputError(key, f"mesh file '{path}' has only degenerate triangles")
    used, tris = np.unique(tris, return_inverse=True)
    tris = tris.reshape(-1, 3).astype(np.int64)
    nodes = pts[used]
    tris = _orient_consistently(tris, key)
    _, _, counts = _edges(tris)
    closed = bool(np.all(counts == 2))
    if closed:
        # Per connected piece: positive signed volume means normals point out of the solid.
        nt = len(tris)
        adj = sp.coo_matrix((np.ones(3 * nt), (tris.ravel(), np.repeat(np.arange(nt), 3))),
                            shape=(len(nodes), nt)).tocsr()
        _, comp = connected_components(adj @ adj.T, directed=False)
        tcomp = comp[tris[:, 0]]
        v = nodes[tris] - nodes.mean(axis=0)
        vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])) / 6.0
        vol_c = np.bincount(tcomp, weights=vol)
        flip = vol_c[tcomp] < 0
        tris[flip] = tris[flip][:, ::-1]
    else:
        log.warning("%s: surface '%s' is open; its orientation is kept as read", key, path)
    return SurfaceMesh(nodes=nodes, tris=tris, verts=nodes[tris].copy(),
                       body=np.zeros(len(tris), dtype=np.int64),
                       body_names=[body.name], body_closed=[closed])


# --------------------------------------------------------------------------- cache


def _graded(body: Any, corner_size: float | None) -> bool:
    """Return True when corner grading applies to the body (square pillars only)."""
    return corner_size is not None and body.kind == "pillar" and body.section == "square"


def cache_key(body: Any, box: Sequence[float] | None, size: float,
              corner_size: float | None = None, corner_distance: float | None = None) -> str:
    """Return the hex hash of everything that determines a generated body mesh."""
    spec: dict[str, Any] = {"kind": body.kind, "size": float(size),
                            "center": [float(c) for c in body.center],
                            "gmsh": gmsh.__version__, "geometry_version": GEOMETRY_VERSION,
                            "algorithm": MESH_ALGORITHM}
    if body.kind == "pillar":
        spec["section"] = body.section
        spec["box"] = [float(b) for b in box]
        if body.section == "square":
            spec["side"] = float(body.side)
            if _graded(body, corner_size):
                # Only graded meshes carry these entries, so uniform meshes keep their keys.
                spec["corner_size"] = float(corner_size)
                spec["corner_distance"] = grading_distance(size, corner_size, corner_distance)
        else:
            spec["radius"] = float(body.radius)
    else:
        spec["radius"] = float(body.radius)  # a sphere does not depend on the box
    blob = json.dumps(spec, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


def _write_raw(raw: _RawMesh, path: Path) -> None:
    """Write a raw mesh as .vtu (binary, exact float64) atomically; partner kept as point data."""
    path.parent.mkdir(parents=True, exist_ok=True)
    m = meshio.Mesh(raw.points, [("triangle", raw.tris)],
                    point_data={"periodic_partner": raw.partner},
                    field_data={"lz": np.array([raw.lz])})
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{threading.get_ident()}.vtu")
    meshio.write(tmp, m, file_format="vtu")
    os.replace(tmp, path)  # concurrent runs never see a half-written file


def _read_raw(path: Path, lz: float) -> _RawMesh | None:
    """Read a cached raw mesh; return None when the file is unusable (then it is regenerated)."""
    try:
        m = meshio.read(path, file_format="vtu")
        tris = np.concatenate([c.data for c in m.cells if c.type == "triangle"]).astype(np.int64)
        partner = np.asarray(m.point_data["periodic_partner"], dtype=np.int64).ravel()
        raw = _RawMesh(np.asarray(m.points, dtype=float), tris, partner, lz)
        if lz > 0:
            _check_rims(raw)
        return raw
    except Exception as exc:  # a corrupt or foreign file must not stop a run
        log.warning("ignoring unusable mesh cache file %s (%s)", path, exc)
        return None


def _generate(body: Any, box: Sequence[float] | None, size: float,
              corner_size: float | None = None, corner_distance: float | None = None) -> _RawMesh:
    """Mesh one pillar or sphere with gmsh."""
    if body.kind == "pillar":
        return _pillar_raw(body, box, size, corner_size, corner_distance)
    return _sphere_raw(body, size)


def build_mesh(bodies: Sequence[Any], box: Sequence[float] | None, size: float,
               cache_dir: Path | None = None, stats: dict | None = None,
               corner_size: float | None = None,
               corner_distance: float | None = None) -> SurfaceMesh:
    """Mesh every body in order and merge them; reuse cached gmsh meshes from `cache_dir`.

    `corner_size` / `corner_distance` (units of a) grade square pillars towards their
    vertical edges; circular pillars and spheres ignore them.

    `stats`, if given, is filled with cache_hits, generated, imported (counts) and mesh_s
    (wall seconds spent here).
    """
    t0 = time.perf_counter()
    hits = generated = imported = 0
    meshes = []
    for i, body in enumerate(bodies):
        where = getattr(body, "key", "") or f"bodies[{i}]"
        if body.kind == "mesh":
            meshes.append(import_mesh(body, key=f"{where}.file"))
            imported += 1
            continue
        if body.kind not in ("pillar", "sphere"):
            raise InputError(f"{where}.kind", f"unknown body kind {body.kind!r}")
        if body.kind == "pillar" and box is None:
            raise InputError(f"{where}.kind", "a pillar needs a periodic domain.box")
        lz = float(box[2]) if body.kind == "pillar" else 0.0
        raw = None
        path = None
        if cache_dir is not None:
            key = cache_key(body, box, size, corner_size, corner_distance)
            path = Path(cache_dir) / f"{body.kind}-{key}.vtu"
            if path.is_file():
                raw = _read_raw(path, lz)
        if raw is not None:
            hits += 1
        else:
            raw = _generate(body, box, size, corner_size, corner_distance)
            generated += 1
            if path is not None:
                _write_raw(raw, path)
        meshes.append(_from_raw(raw, body.name))
    out = SurfaceMesh.merge(meshes)
    dt = time.perf_counter() - t0
    log.info("meshed %d bodies: %d cached, %d generated, %d imported, %d nodes, %d triangles "
             "in %.2f s", len(bodies), hits, generated, imported, out.n_nodes, out.n_elements, dt)
    if stats is not None:
        stats.update(cache_hits=hits, generated=generated, imported=imported, mesh_s=dt)
    return out
