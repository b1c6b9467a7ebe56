"""``binpick calibrate``: the commissioning steps a field technician runs, one module per step."""
