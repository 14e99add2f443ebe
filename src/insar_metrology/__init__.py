"""insar_metrology: baseline metrology simulation and onboard baseline estimator for dual-antenna InSAR."""

import os as _os

# One BLAS thread unless the user chose otherwise (effective only if numpy is not imported yet).
# Every matrix here is small (16 x 16 per run; batches are stacks of small matrices), so BLAS
# threads never share work; they only spin between calls and take a core from the ROS executor
# and the DDS threads (measured: the graph's real-time factor varied 33-48x with them, 46-49x
# without; `simulate` and `bench budget` unchanged on 2 cores).
_os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

__version__ = '0.1.0'
