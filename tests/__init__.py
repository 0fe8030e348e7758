import os

# One BLAS thread in the test processes and every process they start (set here, before
# conftest imports numpy): results are the same whatever the machine's core count and load
# (a Dask worker and the serial sweep summed in another order and differed at 1e-9 on a
# fresh clone); nothing outside the test session's own processes changes.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
