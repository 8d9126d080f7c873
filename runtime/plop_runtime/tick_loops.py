"""The tick's compiled loops (``plop_runtime/_tick.c``, built as ``plop_runtime._tick``), where the package
was built with them.

``compiled`` is the extension module, or None where it was not built (no C compiler at install time:
``runtime/setup.py`` makes it optional); the sweep's capture cells, the BEV re-binning, the image
normalisation, the track windows, the output checks and ranking and the class map's argmax then run
their NumPy forms, which give the same bits. ``FORM`` says which ("compiled" or "numpy") for reports
(``plop-bench``'s ``tick_kernels`` field); tests set ``compiled = None`` to run the NumPy forms.
"""

from __future__ import annotations

try:
    from . import _tick as compiled
except ImportError:  # pragma: no cover - an install without a C compiler
    compiled = None

FORM = "compiled" if compiled is not None else "numpy"
