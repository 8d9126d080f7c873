"""plop_export: prune, export to ONNX, quantise, verify and bundle a PLOP checkpoint.

One module per stage: :mod:`.prune`, :mod:`.onnx_export`, :mod:`.quantize`, :mod:`.verify`,
:mod:`.bundle`, :mod:`.tensorrt`; :mod:`.pipeline` chains them (:func:`export_bundle`) and
:mod:`.cli` is ``plop-export``.
"""

from .pipeline import export_bundle
from .prune import PrunedModel, load_pruned, prune, registered_variants, save_pruned
from .quantize import RECIPES, QuantConfig

__all__ = ["export_bundle", "prune", "PrunedModel", "save_pruned", "load_pruned", "registered_variants",
           "RECIPES", "QuantConfig"]
