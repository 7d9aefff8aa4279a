"""Benchmarks of the inference engine (``parco.bench.run``: ``parco bench`` / ``make bench``)."""
