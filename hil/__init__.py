"""hil: a runout-cancellation bridge for disk-drive servos (see README.md and docs/)."""

import os as _os

# One BLAS thread: the compensator's matrices are small (65 x 65, 10000 x 65), and OpenBLAS's worker threads
# competed with the timed loop and the drive on this 2-core host (ARC in real time: admissions of 2-9 ms and a
# watchdog trip with them; 1-4 ms and the run to its end without). Set before numpy loads; an operator's own
# setting wins.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_name, "1")
