"""Benchmarking and operations tools around the runtime; nothing here runs in the vehicle loop.

``plop-bench`` (:mod:`.bench`, :mod:`.bench_cli`), ``plop-soak`` (:mod:`.soak`), ``plop-predict``
(:mod:`.predict_cli`), ``plop-keys`` (:mod:`.keys_cli`), frame sources for replay (:mod:`.replay`),
the engine kernel report (:mod:`.engine_kernels`, what each runner's ``kernel_report`` returns) and
the machine facts every benchmark records (:mod:`.sysinfo`). The vehicle path is the package's top
level: ``Predictor``, the stream, frames, tracks, BEV, image, engines, outputs, health, bundle.
"""
