"""binpick command-line tools: synth, dataset, import, config (and, as they arrive, calibrate, train, eval...)."""
