"""The policy as one portable ONNX file (``onnx_export``) and a driver for it that needs no PyTorch
(``runtime``). This package file imports nothing, so that ``supertrack.export.runtime`` loads
without torch."""
