"""The XLA:CPU flags the test suite compiles with (see tests/conftest.py for why).

A module of its own, free of side effects, so that a subprocess that must run with XLA's
defaults (tests/test_default_compiler.py) can name the flags to drop without importing the
conftest, which would set them.
"""

import platform

SUITE_XLA_FLAGS = (
    "--xla_backend_optimization_level=0",
    "--xla_cpu_use_fusion_emitters=false",
    *(("--xla_cpu_max_isa=AVX",) if platform.machine().lower() in ("x86_64", "amd64") else ()),
)
