"""Benchmarks of the inference engine (``bench.run``: ``parco bench`` / ``make bench``)."""
