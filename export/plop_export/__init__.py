"""plop_export: prune, export to ONNX, quantise, verify and bundle a PLOP checkpoint."""
