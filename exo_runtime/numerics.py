"""Which linear-algebra kernel this process computes with, so that a replay can say whether it can be bit
for bit the recorded run.

numpy's matrix products go to OpenBLAS, which picks a kernel for the CPU when it is loaded (its
``DYNAMIC_ARCH`` build: ``Haswell``, ``SkylakeX``, ``Cooperlake``, ...). Kernels accumulate in different
orders, so the estimator run on the same samples with two kernels can differ in the last bit (measured: the
committed v1 recording, made where OpenBLAS chose ``Haswell``, replayed on an AVX-512 machine where it
chose ``SkylakeX``: 2 of the 7 torques of a sample differ by one unit in the last place). The environment
variable ``OPENBLAS_CORETYPE=<kernel>`` pins the kernel at process start, so a replay on another machine is
bit for bit again (tested).

The recorder writes :func:`numerics` into every recording (MCAP metadata ``numerics``: the recorder's
process; on one host, the services' kernels are the same unless ``OPENBLAS_CORETYPE`` differs between
them); ``exo replay`` compares it with its own (:func:`kernel_mismatch`) and warns. ``threadpoolctl`` reads
the loaded library (numpy's own ``numpy.show_runtime`` uses it for the same purpose).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping

log = logging.getLogger(__name__)

METADATA_NAME = "numerics"
"""The MCAP metadata record's name."""


def numerics() -> dict[str, str]:
    """``{"numpy", "blas", "blas_kernel", "openblas_coretype"}`` of this process, all text (MCAP metadata is
    str -> str); ``blas``/``blas_kernel`` empty where the library cannot be inspected."""
    import numpy as np

    out = {"numpy": np.__version__, "blas": "", "blas_kernel": "",
           "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", "")}
    try:
        from threadpoolctl import threadpool_info

        libs = [lib for lib in threadpool_info() if lib.get("user_api") == "blas"]
    except Exception as e:  # an unusual build must not stop a recorder or a replay
        log.debug("numerics: threadpoolctl could not inspect the BLAS library: %s", e)
        return out
    # the one numpy links (scipy and others may load their own copy)
    mine = [lib for lib in libs if "numpy" in str(lib.get("filepath", ""))] or libs
    if mine:
        lib = mine[0]
        out["blas"] = f"{lib.get('internal_api', '')} {lib.get('version', '')}".strip()
        out["blas_kernel"] = str(lib.get("architecture") or "")
    return out


def kernel_mismatch(recorded: Mapping[str, str], here: Mapping[str, str]) -> str | None:
    """A sentence saying why a replay may differ from the recorded run in the last bits, or None when the
    recorded and this process's kernels are the same (or either is unknown)."""
    rec_k, here_k = recorded.get("blas_kernel", ""), here.get("blas_kernel", "")
    if not rec_k or not here_k or rec_k == here_k:
        return None
    return (f"the recording was computed with the {recorded.get('blas', 'BLAS')} kernel {rec_k}, this process "
            f"uses {here_k}: replayed torques and references may differ from the recorded ones in the last "
            f"bits; for a bit-for-bit replay run with OPENBLAS_CORETYPE={rec_k}")
