"""Training the helipad detector (extra `[train]`): Darknet cfg -> PyTorch, data, loss, loop,
export to ONNX.

Only the modules that need it import torch; `splits` and `synth` work without it, so the
benchmark can use the same held-out data on a runtime install.
"""
