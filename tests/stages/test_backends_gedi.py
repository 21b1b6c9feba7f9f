"""GeDi against the released reference (github.com/fabiopoiesi/gedi, gedi.py): the handedness of its
local reference frame, worked out by hand on an asymmetric patch, and the released checkpoint format."""
import numpy as np
import pytest
import torch

from bopbench.core.errors import BackendError
from bopbench.stages.backends import get_geometric
from bopbench.stages.backends.gedi import GeDiNet, lrf_patches
from bopbench.stages.config import BackendConfig

# A patch around p = 0 (offsets d_i = p_i - p, radius 10), not symmetric under y -> -y (so a mirrored
# frame gives other coordinates). Worked out by hand, following the
# released LRF (LRF._forward):
#   covariance (1/n) sum d d^T is diagonal (xx 57, yy 13.5, zz 5) / 7 -> least variance along e3;
#   sign: z . sum(p - p_i) >= 0 with sum(d) = (1, 0, 3)     -> z = -e3;
#   x: sum over i of (r - |d_i|)^2 (z . d_i)^2 * (d_i projected on the tangent plane): only the two
#      raised points count, both at |d| = sqrt(5): 60.28 * 1 * (2, 0) + 60.28 * 4 * (-1, 0) -> x = -e1;
#   y = x cross z = (-e1) x (-e3) = -e2 (a mirrored frame: the released one; z cross x would give +e2).
# The canonical coordinates R^T d / r are therefore (-d_x, -d_y, -d_z) / 10.
_PATCH = np.array(
    [[5, 0, 0], [-5, 0, 0], [0, 3, 0], [1, -1.5, 0], [-1, -1.5, 0], [2, 0, 1], [-1, 0, 2]], float
)
_RADIUS = 10.0


def _rows_sorted(a):
    return a[np.lexsort(a.T[::-1])]


def test_lrf_is_the_released_gedi_frame_on_a_hand_made_patch():
    cov = _PATCH.T @ _PATCH / len(_PATCH)
    assert np.allclose(cov, np.diag(np.diag(cov))) and cov[2, 2] < cov[1, 1] < cov[0, 0]
    out = lrf_patches(np.zeros((1, 3)), _PATCH[None], _RADIUS, len(_PATCH), np.random.default_rng(0))
    assert out.shape == (1, 3, len(_PATCH)) and out.dtype == np.float32
    expected = -_PATCH / _RADIUS  # x = -e1, y = -e2, z = -e3 (see above)
    np.testing.assert_allclose(_rows_sorted(out[0].T.astype(np.float64)), _rows_sorted(expected), atol=1e-6)
    # the point (0, 3, 0) lands at canonical y = -0.3 (the mirror of the right-handed z x x frame's +0.3)
    assert np.any(np.all(np.isclose(out[0].T, [0.0, -0.3, 0.0], atol=1e-6), axis=1))


def test_lrf_frame_moves_with_the_patch():
    """Rotating and translating the patch leaves its canonical coordinates unchanged (the frame
    is a function of the patch); with the hand-made patch above the values are known."""
    from bopbench.core.transforms import random_rotation

    R = random_rotation(np.random.default_rng(4))
    t = np.array([[3.0, -7.0, 11.0]])
    out = lrf_patches(t, (_PATCH @ R.T + t)[None], _RADIUS, len(_PATCH), np.random.default_rng(0))
    np.testing.assert_allclose(_rows_sorted(out[0].T.astype(np.float64)), _rows_sorted(-_PATCH / _RADIUS), atol=1e-5)


# The released model's state dict (PointNet2Feature(dim=32) of gedi.py, with pointnet2_ops'
# build_shared_mlp: Conv2d(bias=False) + BatchNorm2d + ReLU per layer, use_xyz without the +3),
# as torch.load(chkpt)["pnet_model_state_dict"] holds it: (module, kind, shape). kind "w": a
# weight only; "wb": weight and bias; "bn": a BatchNorm of that many channels (weight, bias,
# running_mean, running_var, num_batches_tracked).
RELEASED_GEDI_LAYOUT = [
    ("qnet.conv1.0", "w", (256, 3, 1)), ("qnet.conv1.1", "bn", 256),
    ("qnet.conv2.0", "w", (512, 256, 1)), ("qnet.conv2.1", "bn", 512),
    ("qnet.conv3.0", "w", (1024, 512, 1)), ("qnet.conv3.1", "bn", 1024),
    ("qnet.fc1.0", "w", (512, 1024)), ("qnet.fc1.1", "bn", 512),
    ("qnet.fc2.0", "w", (256, 512)), ("qnet.fc2.1", "bn", 256),
    ("qnet.fc3", "wb", (4, 256)),
    ("samodule1.mlps.0.0", "w", (128, 3, 1, 1)), ("samodule1.mlps.0.1", "bn", 128),
    ("samodule1.mlps.0.3", "w", (128, 128, 1, 1)), ("samodule1.mlps.0.4", "bn", 128),
    ("samodule1.mlps.0.6", "w", (128, 128, 1, 1)), ("samodule1.mlps.0.7", "bn", 128),
    ("samodule2.mlps.0.0", "w", (256, 131, 1, 1)), ("samodule2.mlps.0.1", "bn", 256),
    ("samodule2.mlps.0.3", "w", (256, 256, 1, 1)), ("samodule2.mlps.0.4", "bn", 256),
    ("samodule2.mlps.0.6", "w", (256, 256, 1, 1)), ("samodule2.mlps.0.7", "bn", 256),
    ("samodule3.mlps.0.0", "w", (512, 259, 1, 1)), ("samodule3.mlps.0.1", "bn", 512),
    ("samodule3.mlps.0.3", "w", (512, 512, 1, 1)), ("samodule3.mlps.0.4", "bn", 512),
    ("samodule3.mlps.0.6", "w", (1024, 512, 1, 1)), ("samodule3.mlps.0.7", "bn", 1024),
    ("fc_layer.0", "w", (512, 1024)), ("fc_layer.1", "bn", 512),
    ("fc_layer.3", "w", (256, 512)), ("fc_layer.4", "bn", 256),
    ("fc_layer.7", "wb", (32, 256)),
]


def _released_state(seed=0) -> dict:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for name, kind, shape in RELEASED_GEDI_LAYOUT:
        if kind == "bn":
            state[f"{name}.weight"] = 1.0 + 0.1 * torch.randn(shape, generator=g)
            state[f"{name}.bias"] = 0.1 * torch.randn(shape, generator=g)
            state[f"{name}.running_mean"] = 0.1 * torch.randn(shape, generator=g)
            state[f"{name}.running_var"] = 1.0 + torch.rand(shape, generator=g)
            state[f"{name}.num_batches_tracked"] = torch.tensor(1000)
        else:
            state[f"{name}.weight"] = torch.randn(shape, generator=g) / np.sqrt(np.prod(shape[1:]))
            if kind == "wb":
                state[f"{name}.bias"] = 0.1 * torch.randn(shape[0], generator=g)
    return state


def test_released_layout_is_exactly_our_network():
    ours = {k: tuple(v.shape) for k, v in GeDiNet(dim=32).state_dict().items()}
    released = {k: tuple(v.shape) for k, v in _released_state().items()}
    assert ours == released


def test_a_released_format_checkpoint_loads_and_describes(tmp_path):
    state = _released_state()
    ck = tmp_path / "chkpt.tar"
    torch.save({"pnet_model_state_dict": state, "epoch": 10}, ck)  # as the release: a dict of several entries
    gedi = get_geometric("gedi", BackendConfig(geometric="gedi", gedi_checkpoint=str(ck)))
    for k, v in gedi.net.state_dict().items():
        assert torch.equal(v, state[k]), k
    gedi.samples_lrf, gedi.samples_out, gedi.batch = 300, 128, 4
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [30.0, 20.0, 8.0]
    d = gedi.describe(pts, None, pts[:5], 25.0)
    assert d.shape == (5, 32) and np.isfinite(d).all()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)


def test_a_wrong_or_partial_checkpoint_names_the_keys(tmp_path):
    state = _released_state()
    partial = {k: v for k, v in state.items() if not k.startswith("fc_layer.7")}
    partial["head.extra"] = torch.zeros(3)
    ck = tmp_path / "partial.tar"
    torch.save({"pnet_model_state_dict": partial}, ck)
    with pytest.raises(BackendError) as e:
        get_geometric("gedi", BackendConfig(geometric="gedi", gedi_checkpoint=str(ck)))
    msg = str(e.value)
    assert str(ck) in msg and "fc_layer.7.weight" in msg and "fc_layer.7.bias" in msg and "head.extra" in msg
    wrong = dict(state)
    wrong["samodule2.mlps.0.0.weight"] = torch.zeros(256, 128, 1, 1)  # the +3 of use_xyz missing
    torch.save({"pnet_model_state_dict": wrong}, ck)
    with pytest.raises(BackendError, match=r"samodule2\.mlps\.0\.0\.weight.*\(256, 128, 1, 1\).*\(256, 131, 1, 1\)"):
        get_geometric("gedi", BackendConfig(geometric="gedi", gedi_checkpoint=str(ck)))
    torch.save([1, 2, 3], ck)
    with pytest.raises(BackendError, match="pnet_model_state_dict"):
        get_geometric("gedi", BackendConfig(geometric="gedi", gedi_checkpoint=str(ck)))


# -- the released network's forward, re-implemented naively ------------------------------------------
# From the released code at github.com/fabiopoiesi/gedi, commit c13ea4763398a2d80bfa298a0be749505afd2eeb:
# gedi.py (qnet, PointNet2Feature._forward: the quaternion turned into a rotation through its angle
# and axis, torchgeometry's quaternion_to_angle_axis then angle_axis_to_rotation_matrix) and
# backbones/pointnet2_ops_lib/pointnet2_ops/pointnet2_modules.py (PointnetSAModule: use_xyz, offsets
# to the centre before the features, Conv2d 1x1 + BatchNorm + ReLU, max over the group; GroupAll
# without centring), with the pointnet2_ops CUDA kernels it builds: furthest point sampling starts at
# index 0 and never picks a point whose squared norm is <= 1e-3; a ball query takes the first
# nsample points with d^2 < r^2 in index order and pads with the first. Here in float64, one point at
# a time, every weight read from the state dict by its released name.

def _bn(x, st, name):
    return ((x - st[f"{name}.running_mean"]) / np.sqrt(st[f"{name}.running_var"] + 1e-5) * st[f"{name}.weight"]
            + st[f"{name}.bias"])


def _shared_mlp(v, st, prefix, convs):
    """One point's features through Conv 1x1 (no bias) -> BN -> ReLU for each listed layer."""
    for conv, bn in convs:
        w = st[f"{prefix}.{conv}.weight"].reshape(st[f"{prefix}.{conv}.weight"].shape[0], -1)
        v = np.maximum(_bn(w @ v, st, f"{prefix}.{bn}"), 0.0)
    return v


def _naive_fps(xyz, k):
    temp, idx, old = np.full(len(xyz), 1e10), [0], 0
    for _ in range(1, k):
        best, besti = -1.0, 0
        for j, p in enumerate(xyz):
            if p @ p <= 1e-3:  # the kernel's `if (mag <= 1e-3) continue;`
                continue
            temp[j] = min(temp[j], float(((p - xyz[old]) ** 2).sum()))
            if temp[j] > best:
                best, besti = temp[j], j
        idx.append(besti)
        old = besti
    return idx


def _naive_ball(xyz, centre, radius, nsample):
    hits = [j for j, p in enumerate(xyz) if ((p - centre) ** 2).sum() < radius**2][:nsample]
    return hits + [hits[0]] * (nsample - len(hits))


def _naive_sa(xyz, feats, st, prefix, npoint=None, radius=None, nsample=None):
    convs = [(0, 1), (3, 4), (6, 7)]
    if npoint is None:
        cols = [np.concatenate([xyz[j], feats[j]]) for j in range(len(xyz))]
        return None, np.max([_shared_mlp(c, st, f"{prefix}.mlps.0", convs) for c in cols], axis=0)
    centres = [xyz[i] for i in _naive_fps(xyz, npoint)]
    out = []
    for c in centres:
        group = []
        for j in _naive_ball(xyz, c, radius, nsample):
            v = xyz[j] - c if feats is None else np.concatenate([xyz[j] - c, feats[j]])
            group.append(_shared_mlp(v, st, f"{prefix}.mlps.0", convs))
        out.append(np.max(group, axis=0))
    return np.array(centres), np.array(out)


def _angle_axis_rotation(q):
    w, v = q[0], q[1:]
    s = np.linalg.norm(v)
    theta = 2 * np.arctan2(s, w)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K  # Rodrigues


def _naive_gedi(patch, st):
    """One (3, n) patch -> the released PointNet2Feature's (dim,) descriptor."""
    h = []
    for p in patch.T:  # qnet: conv1, conv2 with ReLU, conv3 with BN only, max over the points
        v = _shared_mlp(p, st, "qnet", [("conv1.0", "conv1.1"), ("conv2.0", "conv2.1")])
        h.append(_bn(st["qnet.conv3.0.weight"][:, :, 0] @ v, st, "qnet.conv3.1"))
    f = np.max(h, axis=0)
    for fc in ("fc1", "fc2"):
        f = np.maximum(_bn(st[f"qnet.{fc}.0.weight"] @ f, st, f"qnet.{fc}.1"), 0.0)
    q = st["qnet.fc3.weight"] @ f + st["qnet.fc3.bias"] + np.array([1.0, 0, 0, 0])
    pc = (_angle_axis_rotation(q / np.linalg.norm(q)) @ patch).T  # (n, 3)
    xyz, feats = _naive_sa(pc, None, st, "samodule1", 128, 0.2, 32)
    xyz, feats = _naive_sa(xyz, feats, st, "samodule2", 64, 0.4, 16)
    _, g = _naive_sa(xyz, feats, st, "samodule3")
    for lin, bn in ((0, 1), (3, 4)):
        g = np.maximum(_bn(st[f"fc_layer.{lin}.weight"] @ g, st, f"fc_layer.{bn}"), 0.0)
    g = st["fc_layer.7.weight"] @ g + st["fc_layer.7.bias"]  # (Dropout: identity in eval)
    return g / np.linalg.norm(g)


def test_network_forward_equals_a_naive_reimplementation_of_the_release():
    """A fixed random input (two patches of 160 points, one point of each within the kernel's
    1e-3 squared norm of the centre) through GeDiNet with random released-layout weights, against
    the naive float64 version above: equal to float32 accuracy."""
    state = _released_state(seed=3)
    net = GeDiNet(dim=32).eval()
    net.load_state_dict(state)
    rng = np.random.default_rng(7)
    patches = rng.uniform(-1, 1, size=(2, 3, 160))
    patches /= np.maximum(1.0, np.linalg.norm(patches, axis=1, keepdims=True))  # inside the unit ball
    patches[:, :, 5] = [0.01, -0.02, 0.015]  # near the centre: never a sampled centre in the release
    with torch.no_grad():
        got = net(torch.from_numpy(patches.astype(np.float32))).numpy()
    st = {k: v.double().numpy() for k, v in state.items()}
    want = np.array([_naive_gedi(p, st) for p in patches])
    assert got.shape == want.shape == (2, 32)
    np.testing.assert_allclose(got, want, atol=2e-5)
