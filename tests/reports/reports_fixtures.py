"""Helpers of the report tests: a temporary MLflow store with synthetic bench runs."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

STAGES = ("ingestion", "target_features", "matching", "refinement", "nms")
DATASETS = ("synth", "tless")
ENSEMBLES = ("tight", "bloated", "tight+bloated")
CONFIGS = ("fast", "full")
OBJECTS = {"synth": (1, 2, 3), "tless": (1, 5, 7, 9)}


@dataclass
class LoggedRuns:
    """What the fixture logged: ``metrics[run_id]`` and ``tags[run_id]`` of each child run."""

    uri: str
    experiment: str
    parent_id: str
    metrics: dict = field(default_factory=dict)
    tags: dict = field(default_factory=dict)
    # (dataset, ensemble, config) -> run_id
    by_key: dict = field(default_factory=dict)


def make_store(root: Path, experiment: str = "bopbench", seed: int = 0, drop=None) -> LoggedRuns:
    """Log one parent and 12 child runs with random metrics to ``sqlite:///root/mlflow.db``.

    ``drop``: ``{(dataset, ensemble, config): [metric names not to log]}``.
    """
    from mlflow.entities import Metric, Param, RunTag
    from mlflow.tracking import MlflowClient

    drop = drop or {}
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.create_experiment(experiment, artifact_location=(root / "artifacts").as_uri())
    rng = np.random.default_rng(seed)
    parent = client.create_run(exp_id, tags={"bopbench.role": "parent"}, run_name="bench")
    out = LoggedRuns(uri, experiment, parent.info.run_id)
    now = int(time.time() * 1000)
    n_run = 0
    for d in DATASETS:
        for e in ENSEMBLES:
            for c in CONFIGS:
                stages = {f"sec_per_image_{s}": float(rng.uniform(0.01, 0.5)) for s in STAGES}
                mean_time = float(sum(stages.values()) + rng.uniform(0.0, 0.1))
                m = {"AR": float(rng.uniform(0.2, 0.9)), "AR_VSD": float(rng.uniform(0.2, 0.9)),
                     "AR_MSSD": float(rng.uniform(0.2, 0.9)), "AR_MSPD": float(rng.uniform(0.2, 0.9)),
                     "mean_time": mean_time, "fps": 1.0 / mean_time,
                     "sec_per_object_query_caching": float(rng.uniform(1, 10)),
                     "n_images": 10.0, "failed_images": 0.0, **stages}
                for o in OBJECTS[d]:
                    m[f"recall_obj_{o}"] = float(rng.uniform(0, 1))
                for k in drop.get((d, e, c), []):
                    m.pop(k, None)
                tags = {"bopbench.role": "child", "mlflow.parentRunId": parent.info.run_id, "dataset": d,
                        "ensemble": e, "config": c, "task": "localization"}
                n_run += 1
                run = client.create_run(exp_id, tags=tags, run_name=f"{d}-{e}-{c}", start_time=now + n_run)
                rid = run.info.run_id
                client.log_batch(rid, metrics=[Metric(k, v, now, 0) for k, v in m.items()],
                                 params=[Param("config.matching.n_hypotheses", "100" if c == "fast" else "1000")])
                client.set_terminated(rid)
                out.metrics[rid] = m
                out.tags[rid] = tags
                out.by_key[(d, e, c)] = rid
    client.set_terminated(parent.info.run_id)
    return out


MISSING_AR = ("tless", "bloated", "full")
MISSING_STAGE = ("synth", "tight", "fast")
MISSING_RECALL = ("synth", "tight+bloated", "full")


