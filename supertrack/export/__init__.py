"""The policy as one portable ONNX file (``graph``: the module that becomes it; ``onnx_export``:
writing and checking it; ``sidecar``: the files beside it) and a driver for it that needs no
PyTorch (``runtime``). This package file imports nothing, so that ``supertrack.export.runtime`` loads
without torch."""
