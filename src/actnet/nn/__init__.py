"""Neural networks: models, training, search, model bundles with ONNX."""
