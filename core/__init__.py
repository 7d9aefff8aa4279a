"""Torch-free geometry shared by the data engine, training, evaluation, benchmarks and the service:
the world <-> model frame, the band's tube SDF and surface sampling, meshing, topology and metrics."""
