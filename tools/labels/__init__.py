"""Rotated-box label formats: the DRBox-v2 .rbox image set, and importers from roLabelImg XML and DOTA text."""
