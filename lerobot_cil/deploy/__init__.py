"""Deployment without PyTorch in the loop: the ONNX export of a CIL policy and its onnxruntime backend."""
