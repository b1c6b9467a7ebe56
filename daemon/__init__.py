"""binpick daemon: capture → markers/ROI → rotated-box detection → pose → pick selection → publishers."""

__version__ = "0.1.0"
