"""Settings every test process shares (read before any test module imports JAX).

XLA's CPU backend compiles fusions with its legacy LLVM IR emitters here
(``--xla_cpu_use_fusion_emitters=false``) instead of the newer MLIR emitters: the suite's
time is compilation, and this compiles about a third less (measured on 2 cores at load ~5, CPU
seconds to compile the chunk runner: watercolor_drop 2D 14.0 → 9.5, pollock_pour 3D 14.1 → 9.2;
building the scenes 15 → 11) with the same results (the sum of the final positions after 40
steps of either scene equal to all 9 printed digits). An ``XLA_FLAGS`` that already names the
option wins; ``JAXPAINT_TEST_FUSION_EMITTERS=1`` keeps XLA's default. Subprocesses started by
the tests inherit the environment, so they compile the same way.
"""

from __future__ import annotations

import os

if os.environ.get("JAXPAINT_TEST_FUSION_EMITTERS", "0") != "1" and \
        "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()
