"""Pure, vectorised NumPy geometry of rotated boxes in the FORMATS.md convention (no OpenCV, no state)."""
