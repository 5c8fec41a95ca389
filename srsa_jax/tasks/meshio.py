"""Loading triangle meshes from user files, with one-line errors that name the file."""

import dataclasses
import hashlib
import io
import os
from pathlib import Path

import numpy as np
import trimesh

from srsa_jax.errors import SrsaError


def read_mesh_bytes(path: str | os.PathLike) -> bytes:
    """The raw bytes of a mesh file; SrsaError naming the file when it is missing or unreadable."""
    path = Path(path)
    if not path.exists():
        raise SrsaError(f"mesh file {path} does not exist")
    if not path.is_file():
        raise SrsaError(f"mesh file {path} is not a regular file")
    try:
        return path.read_bytes()
    except OSError as err:
        raise SrsaError(f"cannot read mesh file {path}: {err.strerror or err}") from err


def mesh_from_obj_bytes(data: bytes, name: str | os.PathLike) -> trimesh.Trimesh:
    """Parse OBJ bytes into one triangle mesh; `name` is the file the errors mention."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise SrsaError(f"cannot read {name} as an OBJ mesh: not text ({err.reason})") from err
    try:
        loaded = trimesh.load(io.StringIO(text), file_type="obj", force="mesh", process=True)
    except Exception as err:  # trimesh raises many types on malformed input
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise SrsaError(f"cannot read {name} as an OBJ mesh: {reason}") from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise SrsaError(f"mesh file {name} is empty: it has no triangles")
    if not np.all(np.isfinite(loaded.vertices)):
        raise SrsaError(f"mesh file {name} has non-finite vertex coordinates")
    if loaded.area <= 0.0:
        raise SrsaError(f"mesh file {name} is empty: its triangles have zero area")
    return loaded


def load_obj(path: str | os.PathLike) -> trimesh.Trimesh:
    """A triangle mesh from an OBJ file, with SrsaError for missing, unreadable or empty files."""
    return mesh_from_obj_bytes(read_mesh_bytes(path), path)


def content_hash(*parts: bytes | str) -> str:
    """A short, stable hash of byte strings and texts (lengths included, so no ambiguity)."""
    digest = hashlib.sha256()
    for part in parts:
        blob = part.encode() if isinstance(part, str) else part
        digest.update(len(blob).to_bytes(8, "little"))
        digest.update(blob)
    return digest.hexdigest()[:20]


def open_edges(mesh: trimesh.Trimesh) -> np.ndarray:
    """(K, 2) directed edges (as their faces run) that belong to one triangle only: the rims of
    holes. Edges shared by three or more triangles (closed but not manifold) are not among them."""
    directed = mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    once = trimesh.grouping.group_rows(np.sort(directed, axis=1), require_count=1)
    return directed[once]


def _rims(mesh: trimesh.Trimesh):
    """(open edges (K, 2), rim label per edge (K,), number of rims): open edges grouped into
    connected rims."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = open_edges(mesh)
    if len(edges) == 0:
        return edges, np.zeros(0, np.int64), 0
    n = len(mesh.vertices)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    rims, rim_of_edge = np.unique(label[edges[:, 0]], return_inverse=True)
    return edges, rim_of_edge, len(rims)


@dataclasses.dataclass(frozen=True)
class Repair:
    """What close_holes did to a mesh, and what it left."""

    open_edges: int  # before
    merged_vertices: int  # duplicates at one position merged (they differed in uv or normal)
    filled_holes: int
    left_edges: int  # open edges still there: cracks whose rim is not a simple loop
    left_width: float  # m, the widest gap among the rims still open (see _gap_width)

    def describe(self) -> str:
        done = []
        if self.merged_vertices:
            done.append(f"merged {self.merged_vertices} duplicate vertices")
        if self.filled_holes:
            done.append(f"filled {self.filled_holes} holes with a fan of triangles to each centre")
        text = f"{self.open_edges} open triangle edges: " + (", ".join(done) or "nothing closed")
        if self.left_edges:
            text += f"; {self.left_edges} left in seams at most {self.left_width * 1e3:.4f} mm wide"
        return text


def close_holes(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, Repair | None]:
    """(mesh with holes closed, what was done; None when it had no open edge). First vertices
    at one position are merged (a crack between faces that differ only in uv or normal), then
    every rim that is a simple loop gets a new vertex at its centre and one triangle per rim
    edge, wound like its neighbours; other rims (T-junction cracks) are left and measured."""
    before = len(open_edges(mesh))
    if before == 0:
        return mesh, None
    merged = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=False)
    merged.merge_vertices(merge_tex=True, merge_norm=True)
    merged_count = len(mesh.vertices) - len(merged.vertices)
    edges, rim_of_edge, rims = _rims(merged)
    n = len(merged.vertices)
    out_degree = np.bincount(edges[:, 0], minlength=n)
    in_degree = np.bincount(edges[:, 1], minlength=n)
    centres, caps = [], []
    for k in range(rims):
        rim = edges[rim_of_edge == k]
        ends = np.unique(rim)
        if not (np.all(out_degree[ends] == 1) and np.all(in_degree[ends] == 1)):  # no loop
            continue
        centres.append(merged.vertices[rim[:, 0]].mean(axis=0))
        # rim edge a -> b runs as in its face; the cap runs b -> a -> centre, so each edge is
        # shared in opposite directions, as inside a consistently wound surface
        centre = np.full(len(rim), n + len(centres) - 1)
        caps.append(np.column_stack([rim[:, 1], rim[:, 0], centre]))
    closed = merged
    if caps:
        closed = trimesh.Trimesh(
            np.vstack([merged.vertices, np.array(centres)]),
            np.vstack([merged.faces, *caps]),
            process=False,
        )
    left, left_rim, left_rims = _rims(closed)
    width = max(
        (_gap_width(closed.vertices, left[left_rim == k]) for k in range(left_rims)), default=0.0
    )
    return closed, Repair(before, merged_count, len(caps), len(left), width)


def _gap_width(vertices: np.ndarray, rim: np.ndarray) -> float:
    """How wide a rim's gap is (m): over its vertices, the largest distance to the nearest rim
    edge not at that vertex. ~0 for a T-junction seam (its vertices lie on the opposite edge),
    about the hole's width for a real hole."""
    a, b = vertices[rim[:, 0]], vertices[rim[:, 1]]
    widest = 0.0
    for v in np.unique(rim):
        others = (rim[:, 0] != v) & (rim[:, 1] != v)
        if not others.any():
            continue
        p, q = a[others], b[others]
        seg = q - p
        t = np.clip(
            np.einsum("ij,ij->i", vertices[v] - p, seg)
            / np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-30),
            0.0,
            1.0,
        )
        nearest = np.linalg.norm(p + t[:, None] * seg - vertices[v], axis=1).min()
        widest = max(widest, float(nearest))
    return widest
