"""plop_runtime: the lean, torch-free runtime that vehicle software embeds.

    from plop_runtime import Predictor
    predictor = Predictor.from_bundle("bundle/", engine="onnxruntime", threads=2)
    prediction = predictor.step(frame)          # 10 Hz, streaming
    prediction.target_point(1.0)                # (2,) m in the ego frame

Nothing here imports torch or the toolchain; optional engines load only when asked for.
"""

from .bundle import Bundle, IOSpec, load_bundle
from .config import PLOPConfig
from .engines import ENGINES, Runner, available_engines, create_runner
from .errors import PlopError
from .frames import Detections, Frame
from .health import HealthReport
from .outputs import AgentPrediction, Prediction
from .predictor import Predictor

__version__ = "0.1.0"

__all__ = ["AgentPrediction", "Bundle", "Detections", "ENGINES", "Frame", "HealthReport", "IOSpec", "PLOPConfig",
           "PlopError", "Prediction", "Predictor", "Runner", "__version__", "available_engines", "create_runner",
           "load_bundle"]
