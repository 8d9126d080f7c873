"""The compiled tick loops: BEV cells and binning, normalisation, track windows, output checks and
ranking, class map; and plop-bench's clock probe (the rest: pyproject.toml).

``optional=True``: where no C compiler is available the package still installs and runs the NumPy
forms (bit-identical, about 0.9 ms a tick slower at the paper preset; ``plop_runtime.tick_loops.FORM``
says which runs and ``plop-bench`` reports it).
"""

from setuptools import Extension, setup

setup(ext_modules=[
    Extension(
        "plop_runtime._tick", ["plop_runtime/_tick.c"], optional=True,
        # No fused multiply-add, no fast-math: each product and sum rounds as NumPy's do (-O3's
        # vectorisation keeps IEEE results per element and never reorders a sum without fast-math).
        extra_compile_args=["-O3", "-ffp-contract=off", "-fno-fast-math", "-std=c11"]),
    # plop-bench's clock probe (tools/sysinfo.measured_clock_ghz); without it the roofline uses the
    # nominal clock and says so.
    Extension("plop_runtime.tools._clock", ["plop_runtime/tools/_clock.c"], optional=True, extra_compile_args=["-O2"]),
])
