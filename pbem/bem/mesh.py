"""Triangulated wall surfaces: the data every later stage reads."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp


@dataclass
class SurfaceMesh:
    """Flat-triangle surface with P1 nodes; periodic duplicates of a node are merged.

    nodes  (N, 3)    collocation points (unique: a node on a periodic seam appears once)
    tris   (E, 3)    node indices of each triangle, counter-clockwise seen from the fluid
    verts  (E, 3, 3) vertex coordinates of each triangle, unwrapped: verts[e, k] equals
                     nodes[tris[e, k]] up to a lattice vector, and one triangle never
                     straddles a seam, so its geometry is always verts[e]
    body   (E,)      index into body_names of the body each triangle belongs to
    """

    nodes: np.ndarray
    tris: np.ndarray
    verts: np.ndarray
    body: np.ndarray
    body_names: list[str] = field(default_factory=list)
    body_closed: list[bool] = field(default_factory=list)  # closed (or closed up to the period)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_elements(self) -> int:
        return len(self.tris)

    @property
    def normals_area(self) -> np.ndarray:
        """Return (E, 3) area-weighted normals (|.| = 2*area), pointing into the fluid."""
        v = self.verts
        return np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])

    @property
    def areas(self) -> np.ndarray:
        """Return (E,) triangle areas."""
        return 0.5 * np.linalg.norm(self.normals_area, axis=1)

    @property
    def normals(self) -> np.ndarray:
        """Return (E, 3) unit normals pointing into the fluid."""
        n = self.normals_area
        return n / np.linalg.norm(n, axis=1)[:, None]

    @property
    def centroids(self) -> np.ndarray:
        """Return (E, 3) triangle centroids (unwrapped)."""
        return self.verts.mean(axis=1)

    @property
    def diameters(self) -> np.ndarray:
        """Return (E,) longest edge of each triangle."""
        v = self.verts
        e = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]], axis=1)
        return np.linalg.norm(e, axis=2).max(axis=1)

    @property
    def node_body(self) -> np.ndarray:
        """Return (N,) body index of each node."""
        nb = np.empty(self.n_nodes, dtype=np.int64)
        nb[self.tris.ravel()] = np.repeat(self.body, 3)
        return nb

    def nodal_normals(self) -> np.ndarray:
        """Return (N, 3) area-weighted average unit normals at the nodes."""
        n = np.zeros((self.n_nodes, 3))
        na = self.normals_area
        for k in range(3):
            np.add.at(n, self.tris[:, k], na)
        return n / np.linalg.norm(n, axis=1)[:, None]

    def mass_matrix(self) -> sp.csr_matrix:
        """Return the (N, N) consistent P1 mass matrix: M_ij = integral of phi_i phi_j dS."""
        a = self.areas
        local = (np.ones((3, 3)) + np.eye(3)) / 12.0  # times area
        rows = np.repeat(self.tris, 3, axis=1).ravel()
        cols = np.tile(self.tris, (1, 3)).ravel()
        vals = (a[:, None, None] * local[None]).reshape(len(a), 9).ravel()
        return sp.csr_matrix((vals, (rows, cols)), shape=(self.n_nodes, self.n_nodes))

    def integrate(self, f: np.ndarray) -> np.ndarray:
        """Return the integral over each body of a P1 nodal field f (N, k): shape (n_bodies, k)."""
        f = np.asarray(f, dtype=float).reshape(self.n_nodes, -1)
        fe = f[self.tris].mean(axis=1) * self.areas[:, None]  # exact for P1 on flat triangles
        out = np.zeros((len(self.body_names), f.shape[1]))
        np.add.at(out, self.body, fe)
        return out

    @staticmethod
    def merge(meshes: list["SurfaceMesh"]) -> "SurfaceMesh":
        """Concatenate meshes of separate bodies into one (node and body indices offset)."""
        nodes, tris, verts, body, names, closed = [], [], [], [], [], []
        noff = boff = 0
        for m in meshes:
            nodes.append(m.nodes)
            tris.append(m.tris + noff)
            verts.append(m.verts)
            body.append(m.body + boff)
            names += list(m.body_names)
            closed += list(m.body_closed)
            noff += m.n_nodes
            boff += len(m.body_names)
        if not meshes:
            return SurfaceMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64),
                               np.zeros((0, 3, 3)), np.zeros(0, np.int64), [], [])
        return SurfaceMesh(np.concatenate(nodes), np.concatenate(tris), np.concatenate(verts),
                           np.concatenate(body), names, closed)
