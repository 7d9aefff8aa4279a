"""Export: a trained checkpoint becomes the ONNX bundle the service runs (``parco.export.onnx_export``),
described by one manifest (``parco.core.manifest``, torch-free, also read by the engine).

Importing this package does not import torch; ``parco.export.onnx_export`` does.
"""
