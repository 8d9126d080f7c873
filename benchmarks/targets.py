"""The speed targets the benchmark tables are read against, each defined once.

FPS_TARGETS: the minimum end-to-end FPS of each variant's best default INT8 engine on 2 cores (issues 6
and 12, on the AMX machine: ``write_results.py``; issue 11 holds the edge models to the same figures on
a CPU without AMX: ``edge_table.py``). PEER_TARGETS: the minimum end-to-end speed-up of the best bundle
over each PyTorch peer of the same run (the ``x_torch_*`` fields of a ``plop-bench`` case).
"""

FPS_TARGETS: dict[str, float] = {"no-seg": 60.0, "ego-only": 70.0, "full": 30.0}
PEER_TARGETS: dict[str, float] = {"x_torch_eager": 15.0, "x_torch_compile_bf16": 2.5, "x_torch_pt2e_int8": 1.5}
