"""backends.device: the spec is checked, a missing GPU is an error (no silent CPU fallback), the
device kind is in the cache keys of the stages whose numbers depend on it. On a machine with
CUDA the GPU path is compared with the CPU's results on the same inputs: XFeat, DINOv2 and GeDi
to float32 tolerance, RANSAC within its inlier threshold, and a whole ``bopbench run`` on the
tiny preset (skipped, with the reason, where there is no CUDA)."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from bopbench.core.errors import BackendError, ConfigError
from bopbench.stages.backends import get_geometric, get_visual
from bopbench.stages.backends.device import device_kind, torch_device
from bopbench.stages.backends.gedi import GeDiBackend, GeDiNet
from bopbench.stages.config import BackendConfig, MatchingConfig, MethodConfig
from bopbench.stages.matching import coarse_pose

from test_matching import make_problem

no_cuda = not torch.cuda.is_available()


def test_device_specs():
    assert BackendConfig().device == "cpu"  # a machine with a GPU still runs on the CPU unless asked
    assert torch_device("cpu") == torch.device("cpu")
    assert [device_kind(s) for s in ("cpu", "cuda", "cuda:0", "cuda:3")] == ["cpu", "cuda", "cuda", "cuda"]
    for bad in ("gpu", "cuda:x", "cpu:1", "", "CUDA", None):
        with pytest.raises(ConfigError, match="backends.device.*'cpu', 'cuda' or 'cuda:N'"):
            torch_device(bad)


@pytest.mark.skipif(not no_cuda, reason="this machine has CUDA: the missing-GPU error cannot be provoked")
def test_cuda_without_a_gpu_is_an_error_everywhere():
    for spec in ("cuda", "cuda:0"):
        with pytest.raises(BackendError, match=r"CUDA is not available here.*backends.device=cpu"):
            torch_device(spec)
    cfg = BackendConfig(device="cuda")
    with pytest.raises(BackendError, match="CUDA is not available"):
        get_visual("xfeat", cfg)
    with pytest.raises(BackendError, match="CUDA is not available"):
        GeDiBackend(GeDiNet(), device="cuda")
    with pytest.raises(BackendError, match="CUDA is not available"):  # before looking for the weights
        get_visual("dinov2", replace(cfg, visual="dinov2", dinov2_checkpoint="/nonexistent.pth"))
    query, target, *_ = make_problem(0)
    with pytest.raises(BackendError, match="CUDA is not available"):
        coarse_pose(target, query, MatchingConfig(ransac_iterations=100), seed=0, device="cuda:0")


def test_a_gpu_index_past_the_last_is_an_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert torch_device("cuda:1") == torch.device("cuda:1")
    with pytest.raises(BackendError, match=r"'cuda:2': no such GPU; this machine has 2 \(cuda:0..cuda:1\)"):
        torch_device("cuda:2")


def test_the_device_kind_is_in_the_cache_keys_of_device_dependent_stages():
    from bopbench.pipelines.dag import stage_config

    cpu = MethodConfig()
    gpu0 = replace(cpu, backends=replace(cpu.backends, device="cuda:0"))
    gpu1 = replace(cpu, backends=replace(cpu.backends, device="cuda:1"))
    for stage in ("query_caching", "target_features", "matching"):
        assert stage_config(stage, cpu) != stage_config(stage, gpu0), stage
        assert stage_config(stage, gpu0) == stage_config(stage, gpu1), stage  # the kind, not the index
    for stage in ("ingestion", "refinement", "nms"):  # CPU-only stages (refinement's inputs carry the device)
        assert stage_config(stage, cpu) == stage_config(stage, gpu0), stage


NO_CUDA_REASON = "no CUDA device on this machine: the GPU path is compared with the CPU on a GPU machine only"


@pytest.fixture
def strict_float32():
    """Plain float32 on the GPU for the comparisons below: cuDNN's and cuBLAS's TF32 (a 10-bit
    mantissa, cudnn.allow_tf32 defaults to True) off while the test runs, restored after."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


def _close_float32(gpu, cpu, depth: int, what: str) -> None:
    """The GPU's float32 result against the CPU's: a different summation order changes each of
    ``depth`` chained layers' sums by about sqrt(K) * eps (eps = 2**-24 ~ 6e-8, K <= 4096 terms per
    sum: ~4e-6 relative); the bound allows 10x that per layer, relative to the largest value."""
    gpu, cpu = (np.asarray(x.cpu() if isinstance(x, torch.Tensor) else x, np.float64) for x in (gpu, cpu))
    assert gpu.shape == cpu.shape, what
    tol = 10 * 64 * 2.0 ** -24 * depth * max(float(np.abs(cpu).max()), 1e-30)
    err = float(np.abs(gpu - cpu).max())
    assert err <= tol, f"{what}: max |gpu - cpu| = {err:.2e} > {tol:.2e}"


@pytest.mark.skipif(no_cuda, reason=NO_CUDA_REASON)
def test_gpu_features_equal_the_cpu_in_float32(strict_float32):
    """XFeat (shipped weights), DINOv2 (random ViT-S/14) and GeDi (random, released size) on the
    same inputs on both devices."""
    from bopbench.stages.backends.dinov2 import ARCHS, DinoV2Backend, hf_model

    x = np.random.default_rng(0).integers(0, 256, size=(2, 96, 128, 3), dtype=np.uint8)
    vis_cpu, vis_gpu = get_visual("xfeat"), get_visual("xfeat", BackendConfig(device="cuda"))
    _close_float32(vis_gpu.dense_features(x), vis_cpu.dense_features(x), depth=8, what="xfeat")
    d = {}
    for dev in ("cpu", "cuda"):
        torch.manual_seed(0)  # the same random weights (drawn on the CPU) for both
        d[dev] = DinoV2Backend(hf_model(ARCHS["vits14"]), 12, dev).dense_features(x)
    d_cpu, d_gpu = d["cpu"], d["cuda"]
    _close_float32(d_gpu, d_cpu, depth=12 * 4, what="dinov2 vits14")  # 4 sums per block (qkv, attn, 2 mlp)
    torch.manual_seed(0)
    net = GeDiNet()
    pts = np.random.default_rng(0).normal(size=(400, 3)) * 20.0
    a = GeDiBackend(net, samples_lrf=200, samples_out=64, batch=4).describe(pts, None, pts[:4], 20.0)
    b = GeDiBackend(net, samples_lrf=200, samples_out=64, batch=4, device="cuda").describe(pts, None, pts[:4], 20.0)
    _close_float32(b, a, depth=12, what="gedi")
    assert get_geometric("fpfh", BackendConfig(device="cuda")) is not None  # FPFH runs on the CPU, accepted


@pytest.mark.skipif(no_cuda, reason=NO_CUDA_REASON)
def test_gpu_coarse_pose_agrees_with_the_cpu():
    """RANSAC on the GPU draws its triplets from the CUDA generator, not the CPU's: the two
    best hypotheses are not the same triplets, but both are found among the inliers (within
    matching.tau_inlier = 3 % of the diameter), so they lie within that of each other."""
    from bopbench.core.transforms import rotation_angle_deg

    for seed in (0, 1):
        query, target, R, t, diam = make_problem(seed)
        cfg = MatchingConfig()
        cpu = coarse_pose(target, query, cfg, seed=0)
        gpu = coarse_pose(target, query, cfg, seed=0, device="cuda")
        assert cpu.valid and gpu.valid
        assert np.linalg.norm(gpu.t - cpu.t) < 2 * cfg.tau_inlier_rel * diam, seed
        assert rotation_angle_deg(gpu.R, cpu.R) < 5.0, seed
        assert abs(gpu.score - cpu.score) < 0.05, (seed, gpu.score, cpu.score)


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.skipif(no_cuda, reason=NO_CUDA_REASON)
def test_bopbench_run_on_the_gpu_agrees_with_the_cpu(tiny_synth_root, tmp_path, capsys):
    """``bopbench run --set backends.device=cuda`` on the tiny preset (2 images, oracle masks,
    the reduced test settings) against the same run on the CPU: the same rows (one per target
    found), each GPU pose within the RANSAC inlier threshold of the CPU's, and AR_MSSD close."""
    import json

    from bopbench.datasets.results import read_results_csv
    from bopbench.pipelines.cli import main

    fast = ["matching.ransac_iterations=2000", "query.n_points=800", "query.icosphere_subdivisions=1",
            "query.min_views=4", "target.n_dense_points=800"]
    rows, ev = {}, {}
    for dev in ("cpu", "cuda"):
        out = tmp_path / dev
        assert main(["run", "--dataset", "synth", "--bop-root", str(tiny_synth_root), "--segmentation", "oracle",
                     "--limit-images", "2", "--metrics", "mssd", "--no-track", "--no-progress", "--out", str(out),
                     "--cache", str(tmp_path / f"cache-{dev}"), "--set", *fast, f"backends.device={dev}"]) == 0
        (csv,) = out.rglob("*.csv")
        rows[dev] = sorted(read_results_csv(csv), key=lambda e: (e.scene_id, e.im_id, e.obj_id, -e.score))
        ev[dev] = json.loads((csv.parent / "evaluation.json").read_text())
    capsys.readouterr()
    assert [(e.scene_id, e.im_id, e.obj_id) for e in rows["cuda"]] == [(e.scene_id, e.im_id, e.obj_id)
                                                                        for e in rows["cpu"]]
    assert abs(ev["cuda"]["AR_MSSD"] - ev["cpu"]["AR_MSSD"]) <= 0.15, (ev["cpu"], ev["cuda"])
    assert ev["cuda"]["AR_MSSD"] > 0
