"""``fsbench predict``: streaming forecasters over detector results (see docs/forecasters.md)."""

from fsbench.predict.models import BUILTINS, load_checkpoint, load_model, parse_config
from fsbench.predict.protocol import STEP_S, Boxes, Forecaster, Frame, Output
from fsbench.predict.runner import PredictResult, run_predict

__all__ = ["BUILTINS", "STEP_S", "Boxes", "Forecaster", "Frame", "Output", "PredictResult",
           "load_checkpoint", "load_model", "parse_config", "run_predict"]
