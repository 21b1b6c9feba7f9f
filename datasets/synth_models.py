"""Procedural object models of the synthetic dataset: meshes with vertex colours, in mm.

Every model is built from finely tessellated surface patches (a grid per box face, rings of a
surface of revolution, a swept tube), so that per-vertex colours can carry a high-frequency
texture. Models are centred on their bounding-box centre, with z as the "up" axis of their
natural resting pose. Symmetries are derived from the construction and listed in BOP's
convention (``x' = R @ x + t`` maps the model onto itself, t in mm; the identity is not listed).

The catalogue is fixed (it does not depend on the dataset seed): the same ``obj_id`` is always
the same object, with the same texture, in every preset.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.distance import cdist

from bopbench.core import exactmath as em
from bopbench.core.mesh import Mesh, icosphere
from bopbench.datasets.types import ObjectInfo

# Tessellation step (mm, about the vertex spacing) of the models/ meshes and the models_eval/ meshes.
MODEL_STEP_MM = 2.0
EVAL_STEP_MM = 4.0


# ---------------------------------------------------------------------------------------------
# Surface patches. A part is (vertices (V,3) float64, faces (F,3) int64) with outward winding.
# ---------------------------------------------------------------------------------------------

@dataclass
class _Part:
    vertices: np.ndarray  # (V, 3) float64 mm
    faces: np.ndarray  # (F, 3) int64, counter-clockwise seen from outside
    label: int = 0  # which surface of the object this is (used by the colouring functions)


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Two triangles per cell of an (nu, nv) vertex grid indexed ``i * nv + j``; normal = u x v."""
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
    a = (i * nv + j).ravel()
    b = ((i + 1) * nv + j).ravel()
    c = ((i + 1) * nv + j + 1).ravel()
    d = (i * nv + j + 1).ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _n_steps(length: float, step: float) -> int:
    return max(2, int(np.ceil(length / step)) + 1)


def _patch(origin, u, v, step: float, label: int = 0) -> _Part:
    """A planar grid ``origin + s u + r v`` (s, r in [0, 1]); outward normal along ``u x v``."""
    origin, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
    nu, nv = _n_steps(float(em.norm(u)), step), _n_steps(float(em.norm(v)), step)
    s, r = np.meshgrid(np.linspace(0.0, 1.0, nu), np.linspace(0.0, 1.0, nv), indexing="ij")
    verts = origin + s.reshape(-1, 1) * u + r.reshape(-1, 1) * v
    return _Part(verts, _grid_faces(nu, nv), label)


def _box(size, center=(0.0, 0.0, 0.0), step: float = MODEL_STEP_MM, label: int = 0) -> list[_Part]:
    """The six faces of an axis-aligned box of extents ``size`` (mm) as separate grid patches."""
    sx, sy, sz = (float(s) for s in size)
    c = np.asarray(center, dtype=np.float64)
    lo = c - np.array([sx, sy, sz]) / 2
    X, Y, Z = np.array([sx, 0, 0]), np.array([0, sy, 0]), np.array([0, 0, sz])
    return [
        _patch(lo + Z, X, Y, step, label),  # +z
        _patch(lo, Y, X, step, label),  # -z
        _patch(lo + X, Y, Z, step, label),  # +x
        _patch(lo, Z, Y, step, label),  # -x
        _patch(lo + Y, Z, X, step, label),  # +y
        _patch(lo, X, Z, step, label),  # -y
    ]


def _polyline(points, step: float) -> np.ndarray:
    """Resample a 2D polyline (r, z) so that consecutive samples are <= step apart (corners kept)."""
    pts = np.asarray(points, dtype=np.float64)
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = _n_steps(float(em.norm(b - a)), step)
        s = np.linspace(0.0, 1.0, n)[1:, None]
        out.append(a + s * (b - a))
    return np.concatenate(out)


def _revolve(profile, n_seg: int, step: float, label: int = 0, hex_weight=None,
             hex_sides: int = 6) -> _Part:
    """Surface of revolution about z of a profile polyline ``[(r, z), ...]`` (mm).

    Traverse the profile so that the solid lies to its right seen with z up and r to the right
    (e.g. bottom -> top on the outer wall): the normals then point outwards. ``n_seg`` angular
    samples at ``2 pi k / n_seg``. ``hex_weight`` ((P,) in [0, 1] per resampled profile point,
    or a callable of the resampled (P, 2) profile) blends the radius towards a regular polygon
    with ``hex_sides`` sides whose corners are at radius r and angles 2 pi k / hex_sides.
    """
    prof = _polyline(profile, step)
    theta = 2.0 * np.pi * np.arange(n_seg) / n_seg
    r, z = prof[:, 0:1], prof[:, 1:2]
    if hex_weight is not None:
        w = hex_weight(prof) if callable(hex_weight) else np.asarray(hex_weight, dtype=np.float64)
        sector = 2.0 * np.pi / hex_sides
        local = np.mod(theta, sector) - sector / 2
        # corners (local = -sector/2) keep radius r, flat centres get r cos(sector / 2), and the
        # points between lie on the straight flat
        scale = em.cos(sector / 2) / em.cos(local)
        rr = r * (1.0 + w.reshape(-1, 1) * (scale[None, :] - 1.0))
    else:
        rr = np.repeat(r, n_seg, axis=1)
    sin_t, cos_t = em.sincos(theta)
    verts = np.stack([rr * cos_t[None, :], rr * sin_t[None, :],
                      np.repeat(z, n_seg, axis=1)], axis=-1).reshape(-1, 3)
    return _Part(verts, _ring_grid_faces(len(prof), n_seg), label)


def _ring_grid_faces(n_rings: int, n_seg: int) -> np.ndarray:
    """Triangles (F, 3) joining ``n_rings`` consecutive closed rings of ``n_seg`` vertices each
    (vertex ``i * n_seg + k`` = ring i, segment k): two triangles per quad, rings left open at the ends."""
    i, k = np.meshgrid(np.arange(n_rings - 1), np.arange(n_seg), indexing="ij")
    k1 = (k + 1) % n_seg
    a = (i * n_seg + k).ravel()
    b = (i * n_seg + k1).ravel()
    c = ((i + 1) * n_seg + k1).ravel()
    d = ((i + 1) * n_seg + k).ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _tube(path: np.ndarray, radius: float, n_seg: int, label: int = 0) -> _Part:
    """A tube of circular section (radius mm) swept along a 3D path (P, 3) lying in a plane."""
    path = np.asarray(path, dtype=np.float64)
    tang = np.gradient(path, axis=0)
    tang = em.normalize(tang)
    plane_n = np.cross(path[1] - path[0], path[-1] - path[0])
    plane_n = em.normalize(plane_n)
    nrm = np.cross(plane_n, tang)
    phi = 2.0 * np.pi * np.arange(n_seg) / n_seg
    sin_p, cos_p = em.sincos(phi)
    ring = (cos_p[None, :, None] * nrm[:, None, :] + sin_p[None, :, None] * plane_n[None, None, :])
    verts = (path[:, None, :] + radius * ring).reshape(-1, 3)
    return _Part(verts, _ring_grid_faces(len(path), n_seg), label)


def _n_angular(radius: float, step: float, multiple: int = 12) -> int:
    """Angular samples giving about ``step`` mm arcs at ``radius``, rounded up to ``multiple``."""
    n = int(np.ceil(2.0 * np.pi * radius / step))
    return max(multiple, int(np.ceil(n / multiple)) * multiple)


# ---------------------------------------------------------------------------------------------
# Colours
# ---------------------------------------------------------------------------------------------

def _hash01(ix: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) of integer lattice cells (N, 3) int64."""
    h = (ix[:, 0] * 73856093) ^ (ix[:, 1] * 19349663) ^ (ix[:, 2] * 83492791) ^ (seed * 2654435761)
    h = h.astype(np.uint64) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(15)
    h = (h * np.uint64(0x2C1B3C6D)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(12)
    h = (h * np.uint64(0x297A2D39)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(15)
    return (h.astype(np.float64) / 4294967296.0)


def _value_noise(pts: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Trilinearly interpolated lattice noise in [0, 1] of points (N, 3) mm, lattice ``cell`` mm."""
    q = pts / cell
    i0 = np.floor(q).astype(np.int64)
    f = q - i0
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(pts))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                out += w * _hash01(i0 + np.array([dx, dy, dz]), seed)
    return out


def rich_texture(pts: np.ndarray, seed: int) -> np.ndarray:
    """A high-frequency solid texture (N, 3) uint8 RGB of points (N, 3) mm.

    A mosaic of 4-9 mm cells in a palette of saturated colours, modulated by fine stripes and
    multi-octave noise, with dark "print" lines: distinctive at 1-2 px per mm.
    """
    rng = np.random.default_rng(seed)
    palette = rng.uniform(30, 245, size=(6, 3))
    palette[rng.permutation(6)[:2]] *= 0.35  # some dark tiles
    cell = rng.uniform(5.0, 8.0)
    cells = np.floor(pts / cell).astype(np.int64)
    idx = np.minimum((_hash01(cells, seed) * len(palette)).astype(int), len(palette) - 1)
    rgb = palette[idx]
    d = rng.normal(size=3)
    d = em.normalize(d)
    stripes = 0.5 + 0.5 * em.sin(em.matmul(pts, d) * (2 * np.pi / rng.uniform(3.0, 5.0)))
    noise = 0.55 * _value_noise(pts, 3.0, seed + 1) + 0.45 * _value_noise(pts, 11.0, seed + 2)
    rgb = rgb * (0.55 + 0.3 * stripes[:, None] + 0.35 * noise[:, None])
    d2 = rng.normal(size=3)
    d2 = em.normalize(d2)
    lines = np.abs(em.sin(em.matmul(pts, d2) * (2 * np.pi / 17.0))) < 0.12
    rgb[lines] *= 0.2
    return np.clip(rgb, 0, 255).astype(np.uint8)


def _uniform(color) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    c = np.asarray(color, dtype=np.uint8)

    def colorize(pts: np.ndarray, labels: np.ndarray) -> np.ndarray:
        return np.broadcast_to(c, (len(pts), 3)).copy()
    return colorize


# ---------------------------------------------------------------------------------------------
# Symmetries
# ---------------------------------------------------------------------------------------------

def _rot(axis, angle_rad: float) -> np.ndarray:
    return em.axis_angle(axis, angle_rad)


def _T(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.round(R, 12) + 0.0  # exact 0/±1 where they should be (and no -0.0)
    return T


def box_symmetries() -> tuple:
    """The 3 non-identity rotations mapping a box with distinct extents onto itself."""
    return tuple(_T(_rot(a, np.pi)) for a in ((1, 0, 0), (0, 1, 0), (0, 0, 1)))


def prism_symmetries(n: int) -> tuple:
    """The 2n - 1 non-identity rotations of a regular n-gon prism, symmetric about z = 0."""
    syms = [_T(_rot((0, 0, 1), 2 * np.pi * k / n)) for k in range(1, n)]
    syms += [_T(_rot((float(em.cos(np.pi * k / n)), float(em.sin(np.pi * k / n)), 0), np.pi)) for k in range(n)]
    return tuple(syms)


Z_AXIS_CONTINUOUS = ({"axis": np.array([0.0, 0.0, 1.0]), "offset": np.array([0.0, 0.0, 0.0])},)


# ---------------------------------------------------------------------------------------------
# The catalogue
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SynthObject:
    """One procedural object of the catalogue.

    Attributes:
        obj_id: BOP object id.
        name: short name.
        kind: "textured" (rich vertex-colour texture) or "uniform" (texture-less).
        build: ``step_mm -> list[_Part]``, the surface at a given tessellation step.
        colorize: ``(pts (V,3) mm, labels (V,)) -> (V, 3) uint8``.
        symmetries_discrete: (4, 4) transforms, t in mm (identity not listed).
        symmetries_continuous: ``{"axis", "offset"}`` dicts.
        rest_rotations: (3, 3) model -> world rotations of the stable resting poses on a plane
            (world z up); a random yaw about world z is applied on top.
        rest_weights: relative probabilities of ``rest_rotations``.
    """

    obj_id: int
    name: str
    kind: str
    build: Callable[[float], list]
    colorize: Callable[[np.ndarray, np.ndarray], np.ndarray]
    symmetries_discrete: tuple = ()
    symmetries_continuous: tuple = ()
    rest_rotations: tuple = (np.eye(3),)
    rest_weights: tuple = (1.0,)
    description: str = ""
    extra: dict = field(default_factory=dict)


_I = np.eye(3)
_RX90 = _rot((1, 0, 0), np.pi / 2)
_RY90 = _rot((0, 1, 0), np.pi / 2)
_RX180 = _rot((1, 0, 0), np.pi)


def _l_block(step: float) -> list:
    # a 110 x 70 x 30 base with a 35 x 70 x 50 upright at one end (an L in the x-z plane)
    parts = _box((110, 70, 30), (0, 0, -25), step)
    parts += _box((35, 70, 50), (-37.5, 0, 15), step)
    return parts


def _plain_box(step: float) -> list:
    return _box((120, 76, 44), step=step)


def _can_parts(radius: float, height: float, step: float) -> list:
    n = _n_angular(radius, step)
    h = height / 2
    return [
        _revolve([(0.0, -h), (radius, -h)], n, step, label=1),  # bottom cap
        _revolve([(radius, -h), (radius, h)], n, step, label=0),  # side
        _revolve([(radius, h), (0.0, h)], n, step, label=1),  # top cap
    ]


def _striped_can(step: float) -> list:
    return _can_parts(33.0, 110.0, step)


def _striped_can_colors(pts: np.ndarray, labels: np.ndarray) -> np.ndarray:
    # stripes depend on |z| on the side and on r on the caps: invariant under rotation about z
    # and under the flip z -> -z, like the geometry
    palette = np.array([[200, 30, 40], [240, 230, 220], [30, 60, 160], [240, 200, 40]], dtype=np.float64)
    band = np.floor(np.abs(pts[:, 2]) / 9.0).astype(int) % len(palette)
    rgb = palette[band]
    r = em.norm(pts[:, :2])
    cap = labels == 1
    rgb[cap] = np.where((np.floor(r[cap] / 7.0).astype(int) % 2 == 0)[:, None],
                        [[180, 180, 185]], [[90, 90, 95]])
    return rgb.astype(np.uint8)


def _label_can(step: float) -> list:
    return _can_parts(38.0, 100.0, step)


def _label_can_colors(pts: np.ndarray, labels: np.ndarray) -> np.ndarray:
    # a printed label over 300 degrees of the side; plain metal elsewhere (appearance breaks
    # the geometric symmetry, so no symmetry is listed, as for YCB-V's cans)
    rgb = np.full((len(pts), 3), 170, dtype=np.uint8)
    ang = np.degrees(em.atan2(pts[:, 1], pts[:, 0])) % 360
    lab = (labels == 0) & (ang < 300) & (np.abs(pts[:, 2]) < 40)
    rgb[lab] = rich_texture(pts[lab], seed=404)
    return rgb


def _hex_nut(step: float) -> list:
    r_out, r_in, h = 30.0, 13.0, 11.0  # corner radius 30 mm, hole radius 13, thickness 22 mm
    n = _n_angular(r_out, step, multiple=12)

    def w_annulus(prof):  # 1 at the outer (hexagonal) edge, 0 at the hole
        return (prof[:, 0] - r_in) / (r_out - r_in)
    return [
        _revolve([(r_out, -h), (r_out, h)], n, step, hex_weight=np.ones(_n_steps(2 * h, step))),
        _revolve([(r_out, h), (r_in, h)], n, step, hex_weight=w_annulus),
        _revolve([(r_in, h), (r_in, -h)], n, step),
        _revolve([(r_in, -h), (r_out, -h)], n, step, hex_weight=w_annulus),
    ]


def _cone_cup(step: float) -> list:
    # a solid frustum with a rim lip: continuous symmetry about z, no flip
    prof = [(0.0, -35.0), (28.0, -35.0), (44.0, 28.0), (48.0, 28.0), (48.0, 35.0), (0.0, 35.0)]
    n = _n_angular(48.0, step)
    return [_revolve(prof[i:i + 2], n, step) for i in range(len(prof) - 1)]


def _comb(step: float) -> list:
    # a 150 x 18 x 8 bar with 9 thin teeth (3 mm) of irregular lengths and a tab: asymmetric,
    # fine geometry
    fine = 0.75 * step
    parts = _box((150, 18, 8), (0, 0, 0), fine)
    lengths = [52, 38, 60, 45, 30, 56, 41, 49, 34]
    xs = np.linspace(-66, 54, len(lengths))
    for x, L in zip(xs, lengths):
        parts += _box((3.0, L, 8), (x, 9 + L / 2 - 0.5, 0), fine)
    parts += _box((20, 14, 8), (65, -16, 0), fine)  # tab on the other side, at one end
    return parts


def _mug(step: float) -> list:
    parts = _can_parts(40.0, 96.0, step)
    s = np.linspace(-np.pi / 2 * 0.85, np.pi / 2 * 0.85, max(16, int(np.pi * 30 / step)))
    sin_s, cos_s = em.sincos(s)
    path = np.stack([38.0 + 28.0 * cos_s, np.zeros_like(s), 30.0 * sin_s], axis=1)
    parts.append(_tube(path, 6.0, _n_angular(6.0, step, 8), label=2))
    return parts


def _blob(step: float) -> list:
    sub = 5 if step <= 2.5 else 4
    v, faces = icosphere(sub)
    # low-order radial bumps (fixed), then an anisotropic scale: a potato 90 x 70 x 60 mm-ish
    rng = np.random.default_rng(77)
    dirs = rng.normal(size=(5, 3))
    dirs = em.normalize(dirs)
    amp = rng.uniform(0.08, 0.18, size=5)
    bump = np.maximum(em.matmul(v, dirs.T), 0)
    r = 1.0 + (amp[None, :] * (bump * bump * bump)).sum(1)
    v = v * r[:, None] * np.array([45.0, 36.0, 30.0])
    return [_Part(v, faces)]


def _textured(seed: int):
    def colorize(pts: np.ndarray, labels: np.ndarray) -> np.ndarray:
        return rich_texture(pts, seed)
    return colorize


CATALOGUE: tuple[SynthObject, ...] = (
    SynthObject(1, "l_block", "textured", _l_block, _textured(101),
                rest_rotations=(_I, _RX90), rest_weights=(0.7, 0.3),
                description="L-shaped block 110x70x80 mm, rich texture, asymmetric"),
    SynthObject(2, "plain_box", "uniform", _plain_box, _uniform((70, 110, 170)),
                symmetries_discrete=box_symmetries(),
                rest_rotations=(_I, _RX90, _RY90), rest_weights=(0.6, 0.25, 0.15),
                description="box 120x76x44 mm, uniform blue, 3 discrete symmetries"),
    SynthObject(3, "striped_can", "textured", _striped_can, _striped_can_colors,
                symmetries_discrete=(_T(_RX180),), symmetries_continuous=Z_AXIS_CONTINUOUS,
                rest_rotations=(_I, _RX90), rest_weights=(0.75, 0.25),
                description="cylinder r=33 h=110 mm with |z|-stripes: continuous z symmetry + flip"),
    SynthObject(4, "hex_nut", "uniform", _hex_nut, _uniform((150, 150, 140)),
                symmetries_discrete=prism_symmetries(6),
                rest_rotations=(_I,), rest_weights=(1.0,),
                description="hexagonal nut 60 mm across corners, 22 mm thick, 11 discrete symmetries"),
    SynthObject(5, "cone_cup", "uniform", _cone_cup, _uniform((200, 120, 60)),
                symmetries_continuous=Z_AXIS_CONTINUOUS,
                rest_rotations=(_I,), rest_weights=(1.0,),
                description="frustum cup with a rim, r 28-48 mm, h 70 mm, continuous z symmetry only"),
    SynthObject(6, "mug", "textured", _mug, _textured(606),
                rest_rotations=(_I,), rest_weights=(1.0,),
                description="cylinder r=40 h=96 with a handle, rich texture, asymmetric"),
    SynthObject(7, "comb", "uniform", _comb, _uniform((60, 60, 60)),
                rest_rotations=(_I,), rest_weights=(1.0,),
                description="bar with 9 thin teeth of irregular length, dark, asymmetric fine geometry"),
    SynthObject(8, "blob", "textured", _blob, _textured(808),
                rest_rotations=(_I,), rest_weights=(1.0,),
                description="smooth potato-like blob ~95x75x63 mm, rich texture, asymmetric"),
    SynthObject(9, "label_can", "textured", _label_can, _label_can_colors,
                rest_rotations=(_I, _RX90), rest_weights=(0.7, 0.3),
                description="cylinder r=38 h=100 with a printed label over 300 degrees: asymmetric appearance"),
)
CATALOGUE_BY_ID = {o.obj_id: o for o in CATALOGUE}


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of one part (zero-area faces ignored)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = em.norm(n, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def build_mesh(obj: SynthObject, step: float = MODEL_STEP_MM) -> Mesh:
    """Tessellate ``obj`` at ``step`` mm: a Mesh (vertices float32 mm centred on the bbox centre,
    faces int32, vertex_colors uint8, normals float32), with degenerate faces removed."""
    parts = obj.build(step)
    verts, faces, normals, labels = [], [], [], []
    off = 0
    for p in parts:
        f = p.faces
        v = p.vertices
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        area2 = em.norm(np.cross(b - a, c - a))
        f = f[area2 > 1e-9]
        verts.append(v)
        faces.append(f + off)
        normals.append(_vertex_normals(v, f))
        labels.append(np.full(len(v), p.label))
        off += len(v)
    V = np.concatenate(verts)
    center = (V.min(0) + V.max(0)) / 2
    V = V - center
    F = np.concatenate(faces)
    colors = obj.colorize(V, np.concatenate(labels))
    return Mesh(V.astype(np.float32), F.astype(np.int32), np.ascontiguousarray(colors, dtype=np.uint8),
                np.concatenate(normals).astype(np.float32))


def max_vertex_distance(vertices: np.ndarray) -> float:
    """Exact max distance (mm) between two vertices (V, 3): brute force over the convex hull."""
    v = np.asarray(vertices, dtype=np.float64)
    try:
        hv = v[ConvexHull(v).vertices]
    except Exception:  # flat / degenerate point sets
        hv = v
    best = 0.0
    for i in range(0, len(hv), 2048):
        best = max(best, float(cdist(hv[i:i + 2048], hv, "sqeuclidean").max()))
    return float(np.sqrt(best))


def object_info(obj: SynthObject, mesh: Mesh) -> ObjectInfo:
    """The ``models_info.json`` record of ``obj`` computed from ``mesh`` (mm)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    return ObjectInfo(obj_id=obj.obj_id, diameter=max_vertex_distance(v), min_xyz=lo, size_xyz=hi - lo,
                      symmetries_discrete=tuple(np.asarray(s, dtype=np.float64) for s in obj.symmetries_discrete),
                      symmetries_continuous=tuple(obj.symmetries_continuous))
