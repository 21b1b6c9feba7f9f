"""Geometric backend ``gedi``: GeDi (Poiesi & Boscaini, TPAMI 2022), compact and CPU-capable.

Per query point: the support points within the radius (``samples_lrf`` of them drawn) give a
local reference frame (z: least-variance direction of the patch, signed towards the side the
patch bends away from; x: the weighted sum of the neighbours' offsets projected on the
tangent plane, weights (r - |d|)^2 (z . d)^2; y = x cross z, as the released ``LRF._forward``
does: the frame [x, y, z] is a reflection, det -1, and a right-handed y = z cross x would mirror every
patch the trained network sees); ``samples_out`` points of the patch,
expressed in that frame and divided by the radius, are encoded by GeDi's network: a quaternion
T-net (``qnet``) then three PointNet++ set-abstraction layers and an MLP head to ``dim`` (32),
L2-normalised. Parameter names and shapes match the released checkpoints
(``torch.load(path)["pnet_model_state_dict"]``), so a GeDi checkpoint loads strictly; a wrong
or partial one is a BackendError naming the missing, unexpected and mis-shaped keys.

Device: the network, farthest-point sampling and ball queries run on ``device`` (``cpu``,
``cuda``, ``cuda:N``); neighbourhoods, LRFs and the random draws stay on the CPU (numpy), so
the patches fed to the network are the same on every device.

Farthest-point sampling starts at index 0 and never picks a point within 1e-3 squared norm of
the origin, and ball queries take the first ``nsample`` points in index order (padding with the
first), as the CUDA ops of pointnet2_ops do; here in torch.
Random draws use a generator seeded per call, so results are deterministic.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from bopbench.core.errors import BackendError

from ..config import BackendConfig
from .base import GeometricBackend
from .checkpoints import state_dict_mismatch

GEDI_SOURCE = "github.com/fabiopoiesi/gedi (download_data.py fetches the released chkpts, e.g. 3dmatch_chkpt.tar)"


def _mlp2d(spec: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(spec[:-1], spec[1:]):
        layers += [nn.Conv2d(a, b, 1, bias=False), nn.BatchNorm2d(b), nn.ReLU(True)]
    return nn.Sequential(*layers)


# pointnet2_ops' sampling kernel never picks a point whose squared norm is at most this
# (``if (mag <= 1e-3) continue;``): in a patch, the points at the centre.
FPS_SKIP_SQ_NORM = 1e-3


def _fps(xyz: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, 3) -> (B, k) indices by farthest-point sampling from index 0 (on ``xyz``'s device),
    never picking a point within ``FPS_SKIP_SQ_NORM`` squared norm of the origin after index 0."""
    B, N, _ = xyz.shape
    dev = xyz.device
    idx = torch.zeros(B, k, dtype=torch.long, device=dev)
    dist = torch.full((B, N), float("inf"), device=dev)
    skip = (xyz * xyz).sum(-1) <= FPS_SKIP_SQ_NORM
    cur = torch.zeros(B, dtype=torch.long, device=dev)
    ar = torch.arange(B, device=dev)
    for i in range(k):
        idx[:, i] = cur
        d = ((xyz - xyz[ar, cur][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        cur = dist.masked_fill(skip, -1.0).argmax(1)
    return idx


def _ball_query(xyz: torch.Tensor, centres: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """First ``nsample`` indices (in index order) of points within ``radius`` of each centre."""
    N = xyz.shape[1]
    d2 = torch.cdist(centres, xyz) ** 2  # (B, S, N)
    ar = torch.arange(N, device=xyz.device).view(1, 1, N)
    order = torch.where(d2 < radius**2, ar, torch.full_like(d2, N, dtype=torch.long))
    order = order.sort(-1).values[..., :nsample]
    first = order[..., :1]
    return torch.where(order == N, first, order)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, ...) -> (B, ..., C)."""
    B = x.shape[0]
    return x[torch.arange(B, device=x.device).view(B, *([1] * (idx.dim() - 1))), idx]


class _SA(nn.Module):
    """PointNet++ set abstraction (single scale); ``npoint=None`` groups all points."""

    def __init__(self, mlp: list[int], npoint: int | None = None, radius: float = 0.0, nsample: int = 0):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlps = nn.ModuleList([_mlp2d(mlp)])

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None):
        if self.npoint is None:
            grouped = xyz.transpose(1, 2).unsqueeze(2)  # (B, 3, 1, N)
            if feats is not None:
                grouped = torch.cat([grouped, feats.unsqueeze(2)], dim=1)
            new_xyz = None
        else:
            new_xyz = _gather(xyz, _fps(xyz, self.npoint))  # (B, S, 3)
            idx = _ball_query(xyz, new_xyz, self.radius, self.nsample)  # (B, S, K)
            grouped = (_gather(xyz, idx) - new_xyz.unsqueeze(2)).permute(0, 3, 1, 2)  # (B, 3, S, K)
            if feats is not None:
                grouped = torch.cat([grouped, _gather(feats.transpose(1, 2), idx).permute(0, 3, 1, 2)], dim=1)
        out = self.mlps[0](grouped).max(dim=-1).values  # (B, C, S)
        return new_xyz, out


class _QNet(nn.Module):
    """GeDi's T-net predicting a unit quaternion (w, x, y, z) that canonicalises the patch."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Sequential(nn.Conv1d(3, 256, 1, bias=False), nn.BatchNorm1d(256), nn.ReLU())
        self.conv2 = nn.Sequential(nn.Conv1d(256, 512, 1, bias=False), nn.BatchNorm1d(512), nn.ReLU())
        self.conv3 = nn.Sequential(nn.Conv1d(512, 1024, 1, bias=False), nn.BatchNorm1d(1024))
        self.fc1 = nn.Sequential(nn.Linear(1024, 512, bias=False), nn.BatchNorm1d(512), nn.ReLU())
        self.fc2 = nn.Sequential(nn.Linear(512, 256, bias=False), nn.BatchNorm1d(256), nn.ReLU())
        self.fc3 = nn.Linear(256, 4)
        nn.init.zeros_(self.fc3.bias)

    def forward(self, pc: torch.Tensor) -> torch.Tensor:
        x = self.conv3(self.conv2(self.conv1(pc))).max(dim=2).values
        q = self.fc3(self.fc2(self.fc1(x))) + torch.tensor([1.0, 0.0, 0.0, 0.0], device=x.device)
        return F.normalize(q, dim=1)


def _quat_to_R(q: torch.Tensor) -> torch.Tensor:
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).view(*q.shape[:-1], 3, 3)


class GeDiNet(nn.Module):
    """GeDi's ``PointNet2Feature``: (B, 3, n) canonical patches -> (B, dim) unit descriptors."""

    def __init__(self, dim: int = 32):
        super().__init__()
        self.dim = dim
        self.qnet = _QNet()
        self.samodule1 = _SA([3, 128, 128, 128], npoint=128, radius=0.2, nsample=32)
        self.samodule2 = _SA([128 + 3, 256, 256, 256], npoint=64, radius=0.4, nsample=16)
        self.samodule3 = _SA([256 + 3, 512, 512, 1024])
        self.fc_layer = nn.Sequential(
            nn.Linear(1024, 512, bias=False), nn.BatchNorm1d(512), nn.ReLU(True),
            nn.Linear(512, 256, bias=False), nn.BatchNorm1d(256), nn.ReLU(True),
            nn.Dropout(0.3), nn.Linear(256, dim),
        )

    def forward(self, pc: torch.Tensor) -> torch.Tensor:
        pc = _quat_to_R(self.qnet(pc)) @ pc
        xyz, f = self.samodule1(pc.transpose(1, 2).contiguous(), None)
        xyz, f = self.samodule2(xyz, f)
        _, f = self.samodule3(xyz, f)
        return F.normalize(self.fc_layer(f.squeeze(-1)), dim=1)


def lrf_patches(p: np.ndarray, nbrs: np.ndarray, radius: float, samples_out: int, rng: np.random.Generator) -> np.ndarray:
    """Canonical patches: (B, 3) centres, (B, n, 3) neighbours -> (B, 3, samples_out) in LRF / radius.

    The frame is the released GeDi's (``LRF._forward``): z the least-variance direction with
    z . sum(p - p_i) >= 0, x the weighted tangent direction, y = x cross z.
    """
    d = nbrs - p[:, None]  # p -> p_i, (B, n, 3)
    cov = np.einsum("bni,bnj->bij", d, d) / d.shape[1]
    _, vecs = np.linalg.eigh(cov)
    z = vecs[:, :, 0]  # least variance
    sign = np.where(np.einsum("bni,bi->b", -d, z) < 0, -1.0, 1.0)
    z = z * sign[:, None]
    proj = np.einsum("bni,bi->bn", d, z)
    tang = d - proj[..., None] * z[:, None]
    w = (radius - np.linalg.norm(d, axis=2)) ** 2 * proj**2
    x = (w[..., None] * tang).sum(1)
    x /= np.linalg.norm(x, axis=1, keepdims=True) + 1e-12
    y = np.cross(x, z)  # the released GeDi's handedness (not z x x): see the module docstring
    lrf = np.stack([x, y, z], axis=2)  # columns = axes
    pick = np.stack([rng.choice(d.shape[1], samples_out, replace=False) for _ in range(len(d))])
    sel = np.take_along_axis(d, pick[..., None], axis=1) / radius
    return np.einsum("bij,bni->bjn", lrf, sel).astype(np.float32)  # (B, 3, samples_out)


class GeDiBackend(GeometricBackend):
    """GeDi descriptors (``net.dim``-D, 32 for the released models). Frozen, eval, no grad."""

    name = "gedi"

    def __init__(
        self, net: GeDiNet, samples_lrf: int = 4000, samples_out: int = 512, batch: int = 256, seed: int = 0,
        device: str = "cpu",
    ):
        from .device import torch_device

        self.device = torch_device(device)
        self.net = net.to(self.device).eval()
        for prm in self.net.parameters():
            prm.requires_grad_(False)
        self.dim = net.dim
        self.samples_lrf, self.samples_out, self.batch, self.seed = samples_lrf, samples_out, batch, seed

    @classmethod
    def from_config(cls, cfg: BackendConfig) -> "GeDiBackend":
        return cls(load_gedi(cfg.gedi_checkpoint), device=cfg.device)

    @torch.no_grad()
    def describe(self, points, normals, query_points, radius_mm):
        """See ``GeometricBackend.describe`` (``normals`` unused); returns (M, dim) float32."""
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(query_points, dtype=np.float64).reshape(-1, 3)
        out = np.zeros((len(q), self.dim), np.float32)
        if len(q) == 0:
            return out
        if len(pts) < 3:
            raise BackendError(f"gedi.describe: the support cloud has {len(pts)} points; need >= 3")
        rng = np.random.default_rng(self.seed)
        tree = cKDTree(pts)
        groups = tree.query_ball_point(q, float(radius_mm))
        for s in range(0, len(q), self.batch):
            nb = []
            for i in range(s, min(s + self.batch, len(q))):
                g = np.asarray(sorted(groups[i]), dtype=np.int64)
                if len(g) < 3:  # too sparse: the nearest points instead
                    g = tree.query(q[i], k=min(len(pts), 3))[1]
                g = rng.choice(g, self.samples_lrf, replace=len(g) < self.samples_lrf)
                nb.append(pts[g])
            patch = lrf_patches(q[s : s + len(nb)], np.stack(nb), float(radius_mm), self.samples_out, rng)
            out[s : s + len(nb)] = self.net(torch.from_numpy(patch).to(self.device)).cpu().numpy()
        return out


def load_gedi(checkpoint: str, dim: int = 32) -> GeDiNet:
    """A frozen ``GeDiNet`` from a local GeDi checkpoint; BackendError naming the path if absent."""
    path = Path(checkpoint).expanduser() if checkpoint else None
    if path is None or not path.is_file():
        raise BackendError(
            f"backends.gedi_checkpoint: GeDi checkpoint not found (looked for {str(path) if path else '<unset>'!r}). "
            f"GeDi weights are not downloaded at run time: get them from {GEDI_SOURCE} and set "
            "backends.gedi_checkpoint to the .pth file (a dict with 'pnet_model_state_dict')."
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file: say which, not a pickle traceback
        raise BackendError(f"{path}: cannot be read as a torch checkpoint ({exc})") from exc
    if isinstance(state, dict) and isinstance(state.get("pnet_model_state_dict"), dict):
        state = state["pnet_model_state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise BackendError(
            f"{path}: not a GeDi checkpoint (expected a dict with 'pnet_model_state_dict', "
            f"as the released chkpt.tar, or that state dict itself; got {type(state).__name__})"
        )
    net = GeDiNet(dim=dim)
    problems = state_dict_mismatch(net.state_dict(), state)
    if problems:
        raise BackendError(f"{path}: not a GeDi (dim {dim}) checkpoint: {problems}")
    net.load_state_dict(state, strict=True)
    return net.eval()

