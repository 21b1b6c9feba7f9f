"""MLflow tracking of one invocation, through ``MlflowClient`` only (no module-level globals).

Schema (docs/CONTRACTS.md, "MLflow schema"; ``bopbench.reports`` reads it): a parent run per
invocation (tag ``bopbench.role=parent``) and a child run per dataset × ensemble × config
(tags ``bopbench.role=child``, ``mlflow.parentRunId``, ``dataset``, ``ensemble``, ``config``,
``task``, ``code_version``, ``machine``...). Params: the full config (dotted keys) and the
ensemble. Metrics: AR/AP family, ``recall_obj_<id>``, ``sec_per_image_<stage>``,
``sec_per_object_query_caching``, ``mean_time``, ``fps``, cache hits/misses, failed images,
n_images. Artifacts: ``results/<csv>``, ``eval/evaluation.json``, ``config/config.json``.

Default store: ``sqlite:///<out>/mlflow.db`` with artifacts in ``<out>/mlartifacts``;
``MLFLOW_TRACKING_URI`` or ``--tracking-uri`` override it.
"""
from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

from bopbench.pipelines.config import config_flat

ROLE_TAG = "bopbench.role"


def default_tracking_uri(out_dir: Path) -> str:
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    return f"sqlite:///{Path(out_dir).resolve() / 'mlflow.db'}"


def code_version() -> str:
    """The git SHA of the checkout (read-only lookup), or ``unknown``."""
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def machine_tags() -> dict[str, str]:
    tags = {"machine.cpu": platform.processor() or platform.machine(), "machine.cpu_count": str(os.cpu_count()),
            "machine.platform": platform.platform(), "machine.gpu": "none"}
    try:
        import torch

        if torch.cuda.is_available():
            tags["machine.gpu"] = torch.cuda.get_device_name(0)
    except Exception:
        pass
    return tags


def get_experiment_id(client, name: str, artifact_dir: Path | None) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    loc = Path(artifact_dir).resolve().as_uri() if artifact_dir is not None else None
    return client.create_experiment(name, artifact_location=loc)


def _params(cfg, ensemble: str, extra: dict) -> list:
    from mlflow.entities import Param

    flat = config_flat(cfg)
    flat.update({"ensemble": ensemble, **extra})
    return [Param(k, str(v)[:6000]) for k, v in sorted(flat.items())]


def track_run(opts, run, config_label: str) -> str:
    """Log a finished :class:`~bopbench.pipelines.run.RunResult`; returns the parent run id."""
    import time

    from mlflow.entities import Metric, RunTag
    from mlflow.tracking import MlflowClient

    out_dir = Path(opts.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    uri = opts.tracking_uri or default_tracking_uri(out_dir)
    client = MlflowClient(tracking_uri=uri)
    artifact_dir = out_dir / "mlartifacts" if uri.startswith("sqlite:") and not os.environ.get("MLFLOW_TRACKING_URI") else None
    exp_id = get_experiment_id(client, opts.experiment, artifact_dir)
    common = {"code_version": code_version(), "task": opts.cfg.task, "scheduler":
              (f"distributed:{opts.scheduler}" if opts.scheduler else
               f"local-cluster:{opts.workers}" if opts.workers else "threaded"), **machine_tags()}
    parent = client.create_run(exp_id, run_name=opts.run_name or f"{opts.dataset}-{config_label}",
                               tags={ROLE_TAG: "parent", "dataset": opts.dataset, "config": config_label, **common})
    pid = parent.info.run_id
    run.parent_run_id = pid
    status = "FINISHED"
    try:
        for r in run.results:
            tags = {ROLE_TAG: "child", "mlflow.parentRunId": pid, "dataset": opts.dataset, "ensemble": r.label,
                    "config": config_label, **common}
            child = client.create_run(exp_id, run_name=f"{opts.dataset}-{r.label}-{config_label}", tags=tags)
            cid = child.info.run_id
            r.run_id = cid
            now = int(time.time() * 1000)
            metrics = [Metric(k, float(v), now, 0) for k, v in sorted(r.metrics.items())]
            extra = {"dataset": opts.dataset, "bop_root": str(Path(opts.bop_root).resolve()),
                     "dataset_root": str(Path(opts.bop_root).resolve()), "limit_images": opts.limit_images, "metrics_evaluated": ",".join(opts.metrics)}
            client.log_batch(cid, metrics=metrics, params=_params(opts.cfg, r.label, extra),
                             tags=[RunTag("n_failed_images", str(len(r.failed)))])
            client.log_artifact(cid, str(r.csv_path), artifact_path="results")
            if (r.out_dir / "evaluation.json").exists():
                client.log_artifact(cid, str(r.out_dir / "evaluation.json"), artifact_path="eval")
            client.log_artifact(cid, str(r.out_dir / "config.json"), artifact_path="config")
            if r.failed:
                client.log_artifact(cid, str(r.out_dir / "failures.json"), artifact_path="failures")
            client.set_terminated(cid, "FINISHED")
        total = sum(len(r.failed) for r in run.results)
        client.log_batch(pid, metrics=[Metric("failed_images", float(total), int(time.time() * 1000), 0),
                                       Metric("n_children", float(len(run.results)), int(time.time() * 1000), 0)]
                         + [Metric(f"wall_seconds_{k}", float(v), int(time.time() * 1000), 0)
                            for k, v in run.wall_seconds.items()])
    except BaseException:
        status = "FAILED"
        raise
    finally:
        client.set_terminated(pid, status)
    return pid
