"""The `tandem` command line: one module per group of subcommands."""
