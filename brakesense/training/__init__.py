"""Offline training of the friction ANN (paper Sec. 5.2, 8.1): data set, PyTorch model, ONNX export.

This is the only package that imports torch (``pip install -e '.[train]'``); the estimator and the
service run the exported ONNX model with onnxruntime. Importing this package does not import torch:
only
:mod:`brakesense.training.model` and :mod:`brakesense.training.train` do.
"""
