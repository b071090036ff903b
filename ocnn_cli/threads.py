"""The process's CPU thread pools: one count for all of them (`ocnn --threads`, a server's
workers), set before the libraries that read it load and again on those already loaded.

ONNX Runtime's pool takes the count from OMP_NUM_THREADS (models/runtime.py), never spinning.
"""

from __future__ import annotations

import os
import sys

# CPU threads for the networks (torch), for the whole process. benchmarks/query.py on the
# shared 2-core machine, 1 and 2 threads back to back twice: warm query 157 / 750 ms, then
# 39 / 253 ms (median); map build 9.3 / 3.2, then 37.4 / 8.3 panoramas/s. One is faster.
DEFAULT_THREADS = 1

# OpenMP (FAISS, torch), OpenBLAS (numpy) and OpenCV's own pool (decoding and resizing a
# query) read these when they load; ONNX Runtime's pool takes OMP_NUM_THREADS from
# models/runtime.py. On a busy 2-core machine their default 2 spinning threads made a
# 1,000-exemplar search cost 20 ms of CPU instead of 4.5 (benchmarks/serve.py). OpenCV's pool
# (one thread a core by default) is held to the same count, though
# benchmarks/opencv_threads.py saw no difference in CPU a query between 1 and 2 of its
# threads, in one process or two.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                    "OPENCV_FOR_THREADS_NUM")
# OpenMP threads that wait for work sleep instead of spinning (GNU OpenMP spins ~300,000
# times first): on busy cores a spinning thread takes the core the one with work needs.
# benchmarks/threads.py, 2 cores each with a busy loop, `--threads 2 query` over 20 images:
# 2.8x one thread's time spinning, 1.04x (0.97-1.06 a round) passive.
WAIT_POLICY = ("OMP_WAIT_POLICY", "PASSIVE")


def limit_threads(threads: int) -> None:
    """OpenMP/BLAS libraries and OpenCV, loaded later (torch, FAISS, numpy's OpenBLAS), in this
    process and its workers, to ``threads`` threads, OpenMP's waiting passively (unless the
    environment already sets ``OMP_WAIT_POLICY``); FAISS's OpenMP, OpenCV and torch where
    already loaded (a server's worker has loaded them when it reads its settings).

    torch reads ``OMP_NUM_THREADS`` when it loads, so a command that never needs torch
    (`map info`, `world list`) does not pay for importing it here; one already loaded is set.
    """
    for variable in THREAD_VARIABLES:
        os.environ[variable] = str(threads)
    os.environ.setdefault(*WAIT_POLICY)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)
    if "cv2" in sys.modules:
        sys.modules["cv2"].setNumThreads(threads)
    if "faiss" in sys.modules:
        sys.modules["faiss"].omp_set_num_threads(threads)
