"""The digital twin: the PyBullet planning state of one cell (filter, validation gate, state versions, tokens)."""
