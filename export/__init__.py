"""Export: a trained checkpoint becomes the ONNX bundle the service runs (``export.onnx_export``),
described by one manifest (``export.manifest``, torch-free, also read by the engine).

Importing this package does not import torch; ``export.onnx_export`` does.
"""
