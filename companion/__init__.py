"""The companion computer for PX4: the adaptive MSMC controller over MAVLink (see README.md)."""

import os

# One BLAS thread unless the user sets it: the programs multiply 3x3 matrices, and OpenBLAS's thread pool
# cost every process about 0.1 s of CPU at start-up (numpy's import) and competes with the control loop
# for the cores.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
