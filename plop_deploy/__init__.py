"""plop_deploy: the model side of plop-deploy (network, losses, checkpoints, data, training, metrics)."""

from plop_runtime.config import PRESETS, PLOPConfig
from plop_runtime.errors import PlopError

from .model import PLOP

__all__ = ["PLOP", "PLOPConfig", "PRESETS", "PlopError"]
__version__ = "0.1.0"
