"""The runtime's compiled tick loops (``plop_runtime/_kernels.c``), where the package was built with them.

``kernels`` is the extension module, or None where it was not built (no C compiler at install time:
``runtime/setup.py`` makes it optional); the sweep's capture cells, the BEV re-binning, the image
normalisation, the track windows, the output checks and ranking and the class map's argmax then run
their NumPy forms, which give the same bits. ``TICK_KERNELS`` says which ("compiled" or "numpy") for
reports; tests set ``kernels = None`` to run the NumPy forms.
"""

from __future__ import annotations

try:
    from . import _kernels as kernels
except ImportError:  # pragma: no cover - an install without a C compiler
    kernels = None

TICK_KERNELS = "compiled" if kernels is not None else "numpy"
