"""DRBox-v2 detector machinery that runs in NumPy beside the ONNX network: priors, matching, box encoding."""
