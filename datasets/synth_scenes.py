"""Scenes of the synthetic dataset: object layout on a table, camera poses, rendering, sensor noise.

World frame: the table is the plane z = 0 (mm), z up. Objects rest on it in one of their
stable poses (``SynthObject.rest_rotations``) with a random yaw, packed close together so that
they occlude each other from oblique views. Cameras look down at the clutter from 20-60 deg of
elevation and 500-900 mm away, in the OpenCV camera frame (x right, y down, z forward);
``x_cam = R_w2c @ x_world + t_w2c``.

The depth map is the rendered z-depth with a PrimeSense-like error model: axial noise growing
with the square of the distance, missing depth in the projector's shadow next to depth edges,
on dark surfaces and in small random speckles, and nothing beyond the sensor's range.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from scipy.spatial import ConvexHull

from bopbench.core import exactmath as em
from bopbench.core.mesh import Mesh
from bopbench.datasets.synth_models import SynthObject, _grid_faces, _value_noise
from bopbench.datasets.types import GTInfo, GTInstance

# Image size and PrimeSense-like intrinsics (px).
WIDTH, HEIGHT = 640, 480
FX, FY, CX, CY = 572.4114, 573.5704, 325.2611, 242.0490
# Camera placement ranges.
ELEVATION_DEG = (20.0, 60.0)
DISTANCE_MM = (500.0, 900.0)
ROLL_DEG = 8.0
# Colour of what lies beyond the table (low views see past its far edge): a dim wall, no depth.
WALL_RGB = (78, 80, 86)
# Every object is seen whole: its projection stays this many px inside the image (BOP's
# px_count_all and bbox_obj then need no rendering beyond the image border). A view that
# breaks this is redrawn; after VIEW_REDRAWS redraws the last one backs off along its ray.
VIEW_MARGIN_PX = 4
VIEW_REDRAWS = 30
VIEW_BACKOFF = 1.08
# Margin (px) around an instance's projected vertex box when grouping silhouette passes.
SILHOUETTE_BOX_MARGIN_PX = 3
# Axial depth noise: sigma(z) = DEPTH_NOISE_COEF * z^2 (mm, z in mm): 0.73 mm at 700 mm.
DEPTH_NOISE_COEF = 1.5e-6
# Sensor working range (mm); depth outside is missing (0).
DEPTH_RANGE_MM = (350.0, 3500.0)
# A depth jump larger than this (mm) between neighbouring pixels is a depth edge.
EDGE_JUMP_MM = 12.0
# Width (px) of the projector shadow left of a near-to-far depth edge, and its dropout rate.
SHADOW_PX = 4
SHADOW_DROP = 0.85
# Luminance (0-255) below which the sensor often returns no depth, and that probability.
DARK_LUMA = 28.0
DARK_DROP = 0.7
# Fraction of pixels lost to random speckle holes.
SPECKLE_FRACTION = 0.002
# Layout: occupancy raster (mm per cell) and free gap kept between object footprints (mm).
LAYOUT_CELL_MM = 2.0
LAYOUT_GAP_MM = 4.0
LAYOUT_CANDIDATES, LAYOUT_ROUNDS = 48, 12
LIFT_MM = 0.2  # objects float this much above the table, so the two never z-fight
# Decimal places of the poses written (scene_gt.json's R and t, scene_camera.json's R_w2c and t_w2c):
# 1e-9 for rotations, 1e-6 mm for translations; the images are rendered from the same rounded poses
POSE_R_DECIMALS = 9
POSE_T_DECIMALS = 6
# Table mesh: fine cells near the centre, growing geometrically out to TABLE_HALF_MM.
TABLE_FINE_HALF_MM, TABLE_FINE_STEP_MM, TABLE_GROWTH, TABLE_HALF_MM = 400.0, 4.0, 1.1, 2600.0
N_TABLE_VARIANTS = 4


def intrinsics() -> np.ndarray:
    """(3, 3) float64 PrimeSense-like K of the synthetic camera (640 x 480)."""
    return np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SynthCamera:
    """The generator's camera: image size (px) and (3, 3) intrinsics K (px)."""

    width: int
    height: int
    K: np.ndarray


def default_camera() -> SynthCamera:
    """The PrimeSense-like 640 x 480 camera of the embedded ``synth`` dataset."""
    return SynthCamera(WIDTH, HEIGHT, intrinsics())


def camera_of_size(width: int, height: int) -> SynthCamera:
    """The default camera scaled to ``width`` px (the same horizontal field of view), with the
    principal point moved by half the change of height: a sensor of another size (T-LESS
    720 x 540, ITODD 1280 x 960, HOPEv2 1920 x 1080) looking at the same scenes."""
    s = width / WIDTH
    K = np.array([[FX * s, 0.0, CX * s], [0.0, FY * s, CY * s + (height - HEIGHT * s) / 2], [0.0, 0.0, 1.0]])
    return SynthCamera(int(width), int(height), K)


@dataclass(frozen=True)
class Placement:
    """One object instance in the world: ``x_world = R_m2w @ x_model + t_m2w`` (mm)."""

    obj_id: int
    R_m2w: np.ndarray  # (3, 3)
    t_m2w: np.ndarray  # (3,) mm
    hull_world: np.ndarray  # (P, 3) mm, the model's convex-hull vertices in the world frame


@dataclass(frozen=True)
class View:
    """One camera of a scene: ``x_cam = R_w2c @ x_world + t_w2c`` and its lighting."""

    R_w2c: np.ndarray  # (3, 3)
    t_w2c: np.ndarray  # (3,) mm
    light_dir_cam: np.ndarray  # (3,) unit direction the light travels, camera frame
    light_intensity: float
    ambient: float
    gain_rgb: np.ndarray  # (3,) white balance / exposure multipliers


@dataclass(frozen=True)
class RenderedView:
    """Everything written for one image.

    rgb (H, W, 3) uint8; depth_mm (H, W) float64 with sensor noise and holes (0 = missing);
    masks: per instance (H, W) bool unoccluded silhouette; masks_visib: per instance visible
    part; gt: GTInstance per instance (model -> camera); gt_info: GTInfo per instance.
    """

    rgb: np.ndarray
    depth_mm: np.ndarray
    masks: list
    masks_visib: list
    gt: list
    gt_info: list


def _rot_z(a: float) -> np.ndarray:
    return em.rot_z(a)


def rounded_pose(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose at the precision the dataset states (:data:`POSE_R_DECIMALS`, :data:`POSE_T_DECIMALS`)."""
    return em.quantize(R, POSE_R_DECIMALS), em.quantize(t, POSE_T_DECIMALS)


# ---------------------------------------------------------------------------------------------
# Layout
# ---------------------------------------------------------------------------------------------

def layout_scene(rng: np.random.Generator, obj_ids: list[int], meshes: dict[int, Mesh],
                 catalogue: dict[int, SynthObject]) -> list[Placement]:
    """Place instances of ``obj_ids`` (repeats = several instances) in resting poses on z = 0.

    Instances are placed largest first, each at the first of random candidate positions
    (Gaussian around the centre, widening with failures) where its footprint (the convex hull
    of its vertices projected on the table, grown by LAYOUT_GAP_MM) touches no other footprint.
    Returns placements in the order of ``obj_ids``.
    """
    half = 600.0
    n = int(2 * half / LAYOUT_CELL_MM)
    occ = np.zeros((n, n), np.uint8)
    order = sorted(range(len(obj_ids)), key=lambda i: -float(np.ptp(meshes[obj_ids[i]].vertices, axis=0).max()))
    placements: dict[int, Placement] = {}
    for i in order:
        obj = catalogue[obj_ids[i]]
        v = np.asarray(meshes[obj.obj_id].vertices, dtype=np.float64)
        w = np.asarray(obj.rest_weights, dtype=np.float64)
        R_rest = obj.rest_rotations[int(rng.choice(len(w), p=w / w.sum()))]
        R = em.matmul(_rot_z(rng.uniform(0, 2 * np.pi)), R_rest)
        vw = em.matmul(v, R.T)
        hull3 = vw[ConvexHull(vw).vertices]
        hull = cv2.convexHull(np.round(vw[:, :2] / LAYOUT_CELL_MM).astype(np.int32))
        g = int(np.ceil(LAYOUT_GAP_MM / LAYOUT_CELL_MM))
        grown_occ = cv2.dilate(occ, np.ones((2 * g + 1, 2 * g + 1), np.uint8))
        best = None
        spread = 60.0
        for attempt in range(LAYOUT_ROUNDS):
            # a round of candidates; keep the free one nearest the centre (tight clutter)
            cands = rng.normal(0.0, spread if placements else 5.0, size=(LAYOUT_CANDIDATES, 2))
            for c in cands[np.argsort(em.norm(cands))]:
                foot = np.zeros_like(occ)
                off = np.round((c + half) / LAYOUT_CELL_MM).astype(np.int32)
                cv2.fillConvexPoly(foot, hull + off, 1)
                if not np.any(foot & grown_occ):
                    best = (c, foot)
                    break
            if best is not None:
                break
            spread *= 1.3
        if best is None:
            raise RuntimeError("layout_scene: could not place all objects (too many for the table)")
        p, foot = best
        occ |= foot
        t = np.array([p[0], p[1], -vw[:, 2].min() + LIFT_MM])
        placements[i] = Placement(obj.obj_id, R, t, hull3 + t)
    return [placements[i] for i in range(len(obj_ids))]


def look_at(eye: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera (R_w2c (3,3), t_w2c (3,) mm) of an OpenCV camera at ``eye`` looking at
    ``target`` (world z up, image y pointing down the world's vertical), rolled by ``roll_rad``."""
    f = em.normalize(target - eye)
    right = em.normalize(np.cross(f, [0.0, 0.0, 1.0]))
    down = np.cross(f, right)
    R_c2w = np.stack([right, down, f], axis=1)
    R_w2c = em.matmul(_rot_z(roll_rad), R_c2w.T)  # roll about the optical axis
    return rounded_pose(R_w2c, -em.matmul(R_w2c, eye))


def project_world(pts_world: np.ndarray, R_w2c: np.ndarray, t_w2c: np.ndarray,
                  K: np.ndarray | None = None) -> np.ndarray:
    """(P, 2) pixel coordinates (OpenCV) of world points (P, 3) mm seen by a camera with
    intrinsics K (3, 3) px (default: the synthetic 640 x 480 camera's)."""
    if K is None:
        K = intrinsics()
    pc = em.matmul(pts_world, R_w2c.T) + t_w2c
    uv = pc[:, :2] / pc[:, 2:3]
    return uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def _sees_all(placements: list[Placement], R_w2c: np.ndarray, t_w2c: np.ndarray, cam: SynthCamera) -> bool:
    """True if every instance lies in front of the camera and projects VIEW_MARGIN_PX inside the image."""
    pts = np.concatenate([p.hull_world for p in placements])
    if np.any(em.matmul(pts, R_w2c[2]) + t_w2c[2] <= DEPTH_RANGE_MM[0]):
        return False
    uv = project_world(pts, R_w2c, t_w2c, cam.K)
    m = VIEW_MARGIN_PX
    return bool(np.all((uv >= m) & (uv <= np.array([cam.width - 1 - m, cam.height - 1 - m]))))


def sample_views(rng: np.random.Generator, n: int, placements: list[Placement],
                 cam: SynthCamera | None = None) -> list[View]:
    """``n`` cameras around the clutter: azimuths spread over the circle (jittered), elevation
    in ELEVATION_DEG, distance in DISTANCE_MM, aimed near the objects' centroid, with varied
    lighting (direction, intensity, ambient) and white balance. Every instance is in the
    image whole (a view that cuts one is redrawn, then backed off along its ray). ``cam``:
    the camera (default :func:`default_camera`)."""
    cam = cam or default_camera()
    centre = np.mean([p.t_m2w for p in placements], axis=0)
    centre[2] = 20.0
    az0 = rng.uniform(0, 2 * np.pi)
    views = []
    for k in range(n):
        for _ in range(VIEW_REDRAWS):
            az = az0 + 2 * np.pi * k / n + rng.uniform(-0.4, 0.4)
            el = np.radians(rng.uniform(*ELEVATION_DEG))
            d = rng.uniform(*DISTANCE_MM)
            (sin_el, sin_az), (cos_el, cos_az) = em.sincos([el, az])
            ray = np.array([cos_el * cos_az, cos_el * sin_az, sin_el])
            target = centre + np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), 0.0])
            roll = np.radians(rng.uniform(-ROLL_DEG, ROLL_DEG))
            R, t = look_at(centre + d * ray, target, roll)
            if _sees_all(placements, R, t, cam):
                break
        for _ in range(100):
            if _sees_all(placements, R, t, cam):
                break
            d *= VIEW_BACKOFF
            R, t = look_at(centre + d * ray, target, roll)
        else:
            raise RuntimeError("sample_views: no camera distance shows every object whole")
        light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.2, 0.9), 1.0])  # from above-ish
        views.append(View(R, t, em.normalize(light), float(rng.uniform(0.6, 1.4)),
                          float(rng.uniform(0.06, 0.15)), rng.uniform(0.9, 1.1, size=3)))
    return views


# ---------------------------------------------------------------------------------------------
# Table
# ---------------------------------------------------------------------------------------------

def _table_coords() -> np.ndarray:
    fine = np.arange(-TABLE_FINE_HALF_MM, TABLE_FINE_HALF_MM + 1e-9, TABLE_FINE_STEP_MM)
    out, x, s = [], TABLE_FINE_HALF_MM, TABLE_FINE_STEP_MM
    while x < TABLE_HALF_MM:
        s *= TABLE_GROWTH
        x += s
        out.append(x)
    out = np.asarray(out)
    return np.concatenate([-out[::-1], fine, out])


def table_mesh(variant: int) -> Mesh:
    """The textured table, a (2 * TABLE_HALF_MM)^2 mm grid on z = 0 (normal +z), finely
    tessellated near the origin; ``variant`` (0..N_TABLE_VARIANTS-1) picks one of a few
    wood / fabric / stone looks."""
    c = _table_coords()
    X, Y = np.meshgrid(c, c, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    F = _grid_faces(len(c), len(c))
    rng = np.random.default_rng(9000 + variant)
    base = rng.uniform(120, 220, size=3)
    tint = rng.uniform(0.6, 1.0, size=3)
    n1 = _value_noise(V * np.array([1.0, 0.15, 1.0]), 9.0, 9100 + variant)  # grain
    n2 = _value_noise(V, 40.0, 9200 + variant)
    n3 = _value_noise(V, 4.0, 9300 + variant)
    shade = 0.6 + 0.25 * n1 + 0.25 * n2 + 0.15 * n3
    checker = ((np.floor(V[:, 0] / 60) + np.floor(V[:, 1] / 60)) % 2) if variant % 2 else np.zeros(len(V))
    rgb = base[None, :] * tint[None, :] * (shade - 0.12 * checker)[:, None]
    normals = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (len(V), 1))
    return Mesh(V.astype(np.float32), F.astype(np.int32), np.clip(rgb, 0, 255).astype(np.uint8), normals)


# ---------------------------------------------------------------------------------------------
# Sensor models
# ---------------------------------------------------------------------------------------------

def noisy_depth(depth_mm: np.ndarray, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Apply the PrimeSense-like error model to a rendered depth map.

    Args:
        depth_mm: (H, W) float rendered z-depth, mm, 0 = nothing rendered.
        rgb: (H, W, 3) uint8 rendered colour (dark surfaces lose depth).
        rng: the random generator of this image.
    Returns:
        (H, W) float64 depth, mm, 0 = missing.
    """
    z = np.asarray(depth_mm, dtype=np.float64)
    valid = (z >= DEPTH_RANGE_MM[0]) & (z <= DEPTH_RANGE_MM[1])
    out = z + rng.standard_normal(z.shape) * DEPTH_NOISE_COEF * z * z
    # projector shadow: pixels just right of a near->far edge (seen from the left) get no depth
    zf = np.where(z > 0, z, 1e9)
    shadow = np.zeros(z.shape, bool)
    for s in range(1, SHADOW_PX + 1):
        jump = zf[:, s:] - zf[:, :-s] > EDGE_JUMP_MM
        shadow[:, s:] |= jump
    edge = np.zeros(z.shape, bool)
    dz_x = np.abs(np.diff(zf, axis=1)) > EDGE_JUMP_MM
    dz_y = np.abs(np.diff(zf, axis=0)) > EDGE_JUMP_MM
    edge[:, 1:] |= dz_x
    edge[:, :-1] |= dz_x
    edge[1:, :] |= dz_y
    edge[:-1, :] |= dz_y
    u = rng.random(z.shape)
    luma = em.dot(rgb.astype(np.float64), np.array([0.299, 0.587, 0.114]))
    holes = (shadow & (u < SHADOW_DROP)) | (edge & (u < 0.5)) | ((luma < DARK_LUMA) & (u < DARK_DROP))
    speckle = rng.random(z.shape) < SPECKLE_FRACTION
    speckle = cv2.dilate(speckle.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    out[~valid | holes | speckle] = 0.0
    return out


def noisy_rgb(color: np.ndarray, view: View, rng: np.random.Generator) -> np.ndarray:
    """Camera effects on a rendered (H, W, 3) uint8 image: white balance / exposure gain,
    slight vignetting, a mild blur and Gaussian read noise (sigma 2 levels)."""
    h, w = color.shape[:2]
    img = cv2.GaussianBlur(color, (3, 3), 0.6).astype(np.float64)
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (w / 2) ** 2
    img = img * view.gain_rgb[None, None, :] * (1.0 - 0.12 * r2)[:, :, None]
    img += rng.normal(0.0, 2.0, size=img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def upload_mesh(renderer, key, mesh: Mesh) -> None:
    """Upload ``mesh`` to ``renderer`` under ``key`` (no-op if present); its per-vertex colours
    are rendered (``Renderer.add_mesh`` passes them as the primitive's linearised COLOR_0)."""
    renderer.add_mesh(key, mesh)


# ---------------------------------------------------------------------------------------------
# Rendering one view
# ---------------------------------------------------------------------------------------------

def gt_info_bbox(mask: np.ndarray) -> list[int]:
    """``[x, y, w, h]`` of a mask as the BOP toolkit's ``calc_gt_info`` writes it into
    scene_gt_info.json: ``w = x_max - x_min`` and ``h = y_max - y_min`` (its ``calc_2d_bbox``
    convention, one less than the pixel extent that COCO-style detection boxes use)."""
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def _silhouettes(renderer, objects: list, hulls: list, view: View, K: np.ndarray) -> tuple[list, np.ndarray]:
    """Unoccluded silhouettes (H, W) bool of every instance and the visible-instance label map
    (H, W) int16 (-1 = none), exactly as ``Renderer.render(objects, K, masks=True)`` gives them
    (one depth pass per instance, the nearest wins, ties to the lower index), but with fewer
    passes: instances whose projected boxes (vertex hull + a margin) are disjoint share a pass,
    since no fragment of one can fall inside the box of another.
    """
    W, H = renderer.width, renderer.height
    boxes = []
    for hull in hulls:
        uv = project_world(hull, view.R_w2c, view.t_w2c, K)
        lo = np.floor(uv.min(0)).astype(int) - SILHOUETTE_BOX_MARGIN_PX
        hi = np.ceil(uv.max(0)).astype(int) + SILHOUETTE_BOX_MARGIN_PX + 1
        boxes.append((max(lo[0], 0), max(lo[1], 0), min(hi[0], W), min(hi[1], H)))

    def disjoint(a, b):
        return a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]

    groups: list[list[int]] = []
    for i, b in enumerate(boxes):  # greedy colouring of the box-overlap graph
        for g in groups:
            if all(disjoint(b, boxes[j]) for j in g):
                g.append(i)
                break
        else:
            groups.append([i])
    depth_i: dict[int, np.ndarray] = {}
    for g in groups:
        d = renderer.render([objects[i] for i in g], K, color=False, depth=True).depth
        for i in g:
            x0, y0, x1, y1 = boxes[i]
            di = np.zeros((H, W), np.float32)
            di[y0:y1, x0:x1] = d[y0:y1, x0:x1]
            depth_i[i] = di
    masks = []
    label = np.full((H, W), -1, dtype=np.int16)
    best = np.full((H, W), np.inf, dtype=np.float32)
    for i in range(len(objects)):
        m = depth_i[i] > 0
        masks.append(m)
        closer = m & (depth_i[i] < best)
        best[closer] = depth_i[i][closer]
        label[closer] = i
    return masks, label


def render_view(renderer, placements: list[Placement], view: View, K: np.ndarray,
                object_key, table_key, rng: np.random.Generator) -> RenderedView:
    """Render one image of a scene and derive its ground truth.

    Args:
        renderer: a ``bopbench.core.renderer.Renderer`` of the image's size holding the meshes.
        placements: the scene's instances (world frame).
        view: the camera and lighting.
        K: (3, 3) intrinsics.
        object_key: ``obj_id -> renderer key``; table_key: the table's renderer key.
        rng: the random generator of this image (sensor noise).
    Returns:
        The RenderedView; GT poses ``R = R_w2c @ R_m2w``, ``t = R_w2c @ t_m2w + t_w2c`` (mm).
    """
    gts = []
    objects = []
    for i, p in enumerate(placements):
        R, t = rounded_pose(em.matmul(view.R_w2c, p.R_m2w), em.matmul(view.R_w2c, p.t_m2w) + view.t_w2c)
        gts.append(GTInstance(obj_id=p.obj_id, R=R, t=t, inst_idx=i))
        objects.append((object_key(p.obj_id), R, t))
    light = dict(light_intensity=view.light_intensity, ambient=view.ambient, light_dir_cam=view.light_dir_cam)
    # colour + depth with the table; silhouettes and the visible-label map of the objects alone
    # (the table lies below every object, so it never hides one from a camera above it)
    res = renderer.render(objects + [(table_key, view.R_w2c, view.t_w2c)], K, color=True, depth=True,
                          masks=False, bg_color=WALL_RGB, **light)
    masks, label = _silhouettes(renderer, objects, [p.hull_world for p in placements], view, K)
    masks_visib = [label == i for i in range(len(placements))]
    rgb = noisy_rgb(res.color, view, rng)
    depth = noisy_depth(res.depth, res.color, rng)
    infos = []
    for m, mv in zip(masks, masks_visib):
        # as the BOP toolkit's calc_gt_info: px_count_valid over the whole silhouette; both boxes
        # [-1, -1, -1, -1] when nothing is visible
        px_all = int(m.sum())
        px_visib = int(mv.sum())
        none = (-1, -1, -1, -1)
        infos.append(GTInfo(bbox_obj=tuple(gt_info_bbox(m)) if px_visib else none,
                            bbox_visib=tuple(gt_info_bbox(mv)) if px_visib else none,
                            px_count_all=px_all, px_count_valid=int((m & (depth > 0)).sum()),
                            px_count_visib=px_visib,
                            visib_fract=float(px_visib / px_all) if px_all else 0.0))
    return RenderedView(rgb, depth, masks, masks_visib, gts, infos)
