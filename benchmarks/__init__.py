"""The reproducible benchmark suite (run from the repository root, ``python -m benchmarks.<script>``):
its scripts, the speed targets they are read against (:mod:`.targets`) and the tick's previous
implementations that the tests and ``profile_tick`` compare with (:mod:`.tick_reference`)."""
