"""The controller as an MLflow model (pyfunc), the run's output, and D as the run's input: what
the MLflow UI shows under a run's "Logged models" and "Datasets used", and on the model's page.

``mlflow.pyfunc.load_model(<model uri>).predict(states)`` returns the exported TorchScript
controller's corrections for a batch of states: ``(B, nx)`` float32 in, ``(B, nu)`` out, the
signature and an input example logged with it. The model is logged as code
(``controller_pyfunc.py``, MLflow's models-from-code), so loading it needs no pimpcs.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
from mlflow.models import infer_signature

from pimpcs.tracking.races import retry_insert_race

# the model as code (MLflow's models-from-code), loaded by MLflow, not imported here
CONTROLLER_MODEL_CODE = Path(__file__).with_name("controller_pyfunc.py")


def log_controller_model(
    ctrl_dir: Path,
    example: np.ndarray,
    u_example: np.ndarray,
    name: str = "controller_model",
    step: int = 0,
    registered_model_name: str | None = None,
) -> str:
    """Log the controller folder's TorchScript and system.json as the run's pyfunc model
    ``name`` at ``step``: the run's **output** (MLflow's ``log_model`` records it with
    ``log_outputs``, at that step, and links the run's metrics at that step to it); with
    ``registered_model_name`` a new version of that registered model. Returns the model's id.

    The model's datasets (its page's "Datasets used") are those of the metrics linked to it:
    the caller logs the training metrics with D and the evaluation metrics with the episodes
    (:func:`pimpcs.tracking.run_record.by_split`); ``log_input(D, model=...)`` would record
    the run's own model as one of its inputs."""
    x = np.ascontiguousarray(example, dtype=np.float32)
    pyfunc_log = logging.getLogger("mlflow.pyfunc")
    level = pyfunc_log.level
    pyfunc_log.setLevel(logging.WARNING)  # its per-model INFO line on checking the input example
    try:
        info = _log(x, u_example, ctrl_dir, name, step, registered_model_name)
    finally:
        pyfunc_log.setLevel(level)
    return info.model_id


def _log(
    x: np.ndarray,
    u: np.ndarray,
    ctrl_dir: Path,
    name: str,
    step: int,
    registered: str | None,
) -> Any:
    # torch is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    import torch

    return mlflow.pyfunc.log_model(
        name=name,
        python_model=str(CONTROLLER_MODEL_CODE),
        artifacts={
            "torchscript": str(ctrl_dir / "controller.pt"),
            "system": str(ctrl_dir / "system.json"),
        },
        signature=infer_signature(x, np.asarray(u, dtype=np.float32)),
        input_example=x,
        # named, not inferred: inference imports and inspects the whole environment per run
        pip_requirements=[f"torch=={torch.__version__.split('+')[0]}", "numpy", "mlflow"],
        step=step,
        registered_model_name=registered,
    )


def log_dataset(states: np.ndarray, u_c: np.ndarray, key: str, system: str, source: Path) -> Any:
    """D as the run's training input (MLflow computes its digest from the arrays); ``source``
    is the cache entry it was built from. Returns the dataset (for the model's input)."""
    with warnings.catch_warnings():
        # MLflow registers its local-file dataset source twice (for the schemes "" and "file")
        # and warns that a local path matches both: the same class either way
        warnings.filterwarnings("ignore", "The specified dataset source can be interpreted")
        ds = mlflow.data.from_numpy(
            features=np.asarray(states), targets=np.asarray(u_c), name=f"D-{system}-{key}",
            source=str(source),
        )  # fmt: skip
    tags = {"cache_key": key, "system": system}
    retry_insert_race(mlflow.log_input, ds, context="training", tags=tags)
    return ds


def episodes_dataset(starts: np.ndarray, split: str, settings: Any) -> Any:
    """The start states of a split's episodes (all scenarios) as an MLflow dataset: what the
    evaluation metrics of that split were computed on, named by the split and its draw."""
    draw = getattr(settings, split, None)
    label = f"{split}-n{getattr(draw, 'n', len(starts))}-seed{getattr(draw, 'seed', 0)}"
    label += "-per-seed" if getattr(draw, "per_seed", False) else ""  # each run its own
    return mlflow.data.from_numpy(features=np.asarray(starts), name=f"episodes-{label}")
