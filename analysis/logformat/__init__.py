"""The MCAP log format of a run: topic schema, writer and reader."""
