"""pickcell message and config models, key expressions and the bus boundary."""
