"""The analysis package's one error type for expected failures (bad input)."""

__all__ = ["AnalysisError"]


class AnalysisError(ValueError):
    """Malformed or unusable input to an analysis (matrices, designs, logs).

    The message is one line that names what is wrong; the CLI prints it and exits 2.
    """
