"""endofuse compute core: tracking, pose graph, dense depth, fusion. No I/O, no rerun, no CLI."""

import os

# numba's TBB layer needs a newer TBB than the wheels ship; OpenMP is used without the warning.
os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")
# Idle OpenMP threads spinning between numba kernels would steal a core from OpenCV.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
