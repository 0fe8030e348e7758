"""Processes, scenarios, the engines and the `tandem` command line."""
