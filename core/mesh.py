"""Triangle meshes of object models (mm), and PLY read/write as BOP ships them."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataError


@dataclass(frozen=True, eq=False)
class Mesh:
    """An object model in its own frame, millimetres.

    Attributes:
        vertices: (V, 3) float32 mm.
        faces: (F, 3) int32 vertex indices (may be empty for point-only models).
        vertex_colors: (V, 3) uint8 RGB or None.
        normals: (V, 3) float32 unit vertex normals or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Mesh.vertices must be (V, 3); got {v.shape}")
        f = np.asarray(self.faces)
        if f.size and (f.ndim != 2 or f.shape[1] != 3):
            raise ValueError(f"Mesh.faces must be (F, 3); got {f.shape}")

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertices))

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` view (no processing, so vertex order is kept)."""
        import trimesh

        return trimesh.Trimesh(
            vertices=np.asarray(self.vertices, dtype=np.float64),
            faces=np.asarray(self.faces, dtype=np.int64).reshape(-1, 3),
            vertex_colors=None if self.vertex_colors is None else np.asarray(self.vertex_colors),
            vertex_normals=None if self.normals is None else np.asarray(self.normals, dtype=np.float64),
            process=False,
        )


def load_ply(path: str | Path) -> Mesh:
    """Read a PLY model (binary or ASCII; vertex colours, normals; textures become vertex colours).

    Raises DataError naming the file when it is missing or unreadable.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: model file not found (expected a PLY mesh in mm)")
    try:
        tm = trimesh.load(str(path), process=False, force="mesh")
    except Exception as exc:  # trimesh raises many kinds
        raise DataError(f"{path}: cannot read PLY model ({type(exc).__name__}: {exc})") from exc
    if tm.vertices is None or len(tm.vertices) == 0:
        raise DataError(f"{path}: PLY model has no vertices")
    colors = None
    visual = tm.visual
    try:
        if visual is not None and visual.kind == "texture":
            visual = visual.to_color()
        if visual is not None and visual.kind == "vertex":
            colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    except Exception:  # a model whose texture cannot be read still renders grey
        colors = None
    normals = None
    raw = tm.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    names = getattr(getattr(raw, "dtype", None), "names", None) or ()
    if all(n in names for n in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(raw[n]).reshape(-1) for n in ("nx", "ny", "nz")], axis=1).astype(np.float32)
    faces = np.asarray(tm.faces, dtype=np.int32).reshape(-1, 3)
    return Mesh(np.asarray(tm.vertices, dtype=np.float32), faces, colors, normals)


def vertex_normals(mesh: Mesh) -> np.ndarray:
    """(V, 3) float32 unit vertex normals (area-weighted face normals), computed if absent."""
    if mesh.normals is not None:
        return np.asarray(mesh.normals, dtype=np.float32)
    return np.asarray(mesh.to_trimesh().vertex_normals, dtype=np.float32)


def save_ply(path: str | Path, mesh: Mesh) -> None:
    """Write a binary little-endian PLY like BOP's models: x y z [nx ny nz] [red green blue] + faces.

    The bytes depend only on the mesh, so the same mesh always writes the same file.
    """
    path = Path(path)
    v = np.asarray(mesh.vertices, dtype="<f4")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = [v[:, 0], v[:, 1], v[:, 2]]
    header = ["ply", "format binary_little_endian 1.0", "comment bopbench", f"element vertex {len(v)}",
              "property float x", "property float y", "property float z"]
    if mesh.normals is not None:
        n = np.asarray(mesh.normals, dtype="<f4")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols += [n[:, 0], n[:, 1], n[:, 2]]
        header += ["property float nx", "property float ny", "property float nz"]
    if mesh.vertex_colors is not None:
        c = np.asarray(mesh.vertex_colors, dtype=np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        cols += [c[:, 0], c[:, 1], c[:, 2]]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    f = np.asarray(mesh.faces, dtype="<i4").reshape(-1, 3)
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.empty(len(v), dtype=fields)
    for (name, _), col in zip(fields, cols):
        vert[name] = col
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    """The 12 unit vertices (0, ±1, ±phi) and cyclic permutations, and its 20 faces wound
    counter-clockwise seen from outside."""
    from scipy.spatial import ConvexHull

    from . import exactmath as em

    phi = (1.0 + np.sqrt(5.0)) / 2.0
    base = [(-1.0, phi), (1.0, phi), (-1.0, -phi), (1.0, -phi)]
    v = np.array([(0.0, a, b) for a, b in base] + [(a, b, 0.0) for a, b in base] + [(b, 0.0, a) for a, b in base])
    faces = ConvexHull(v).simplices.astype(np.int64)
    # wind every face outwards: its normal points away from the centre
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    inward = em.dot(n, v[faces].sum(1)) < 0
    faces[inward] = faces[inward][:, ::-1]
    faces = faces[np.lexsort(faces.T[::-1])]
    return em.normalize(v), faces


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit sphere: the icosahedron with every triangle split in four ``subdivisions`` times,
    the new vertices pushed onto the sphere.

    Returns:
        ((V, 3) float64 unit vertices, V = 10 * 4**subdivisions + 2; (F, 3) int64 faces wound
        counter-clockwise seen from outside). Computed with :mod:`.exactmath`: the same bits on
        every CPU.
    """
    from . import exactmath as em

    v, f = _icosahedron()
    for _ in range(int(subdivisions)):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = em.normalize((v[uniq[:, 0]] + v[uniq[:, 1]]) / 2.0)
        m = inv.reshape(3, -1) + len(v)  # midpoints of edges ab, bc, ca of every face
        ab, bc, ca = m
        a, b, c = f.T
        f = np.concatenate([np.stack(t, axis=1) for t in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))])
        v = np.concatenate([v, mid])
    return v, f
