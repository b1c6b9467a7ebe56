"""Training and export of the DRBox-v2 detector (PyTorch, the ``train`` extra; the runtime never imports this)."""
