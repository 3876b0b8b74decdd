"""The controller's MLflow model as code (MLflow's models-from-code): this file, not a pickled
object, is what a run's ``controller_model`` stores.

``mlflow.pyfunc.log_model(python_model=<this file's path>, artifacts={"torchscript": ...})``
copies it into the model, and ``mlflow.pyfunc.load_model`` runs it: it needs MLflow, numpy
and torch, not pimpcs, so a logged controller loads wherever those are installed. Do not import
it from pimpcs (``set_model`` below is for MLflow's loader).
"""

import mlflow
import numpy as np


class ControllerModel(mlflow.pyfunc.PythonModel):
    """``u_c = h(s)`` from the run's ``controller.pt`` (TorchScript, float32)."""

    def load_context(self, context):
        # torch is imported where used: a command's config check and --help run without it
        # (docs/development.md, Imports)
        import torch

        self._torch = torch
        self._model = torch.jit.load(context.artifacts["torchscript"]).eval()

    def predict(self, context, model_input: np.ndarray, params=None):
        # np.ndarray: a hint MLflow infers no schema from, so it neither wraps predict nor warns
        # ("add type hints"); the signature is given explicitly when the model is logged
        s = np.asarray(model_input, dtype=np.float32)
        with self._torch.inference_mode():
            return self._model(self._torch.from_numpy(np.atleast_2d(s))).numpy()


mlflow.models.set_model(ControllerModel())
