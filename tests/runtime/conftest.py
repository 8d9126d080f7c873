"""Shared by the runtime tests: this folder on sys.path, so test modules can import the bundle
factory in test_bundle.py (``import test_bundle as bundles``) under any pytest import mode."""

import sys
from pathlib import Path

HERE = str(Path(__file__).parent)
if HERE not in sys.path:
    sys.path.insert(0, HERE)
