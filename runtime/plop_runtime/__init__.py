"""plop_runtime: the lean, torch-free runtime that vehicle software embeds."""

from .config import PLOPConfig
from .errors import PlopError

__version__ = "0.1.0"

__all__ = ["PLOPConfig", "PlopError", "__version__"]
