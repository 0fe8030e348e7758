"""The simulation core: plants, the one control step, the in-process engine, the summary."""
