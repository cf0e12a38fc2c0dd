"""Build hook for the optional compiled kernels; metadata lives in setup.cfg.

Three C extensions are built when a C compiler is there; without one (or if one fails to
build) the package still installs and the pure code runs instead (same values, slower):

- ``lasil_pyg/data/_pneuma_kernel.c``: the pNEUMA reader's decoder (else its numpy
  decoders; ``LASIL_PYG_PURE_READER=1`` forces those);
- ``lasil_pyg/sim/_corridor_kernel.c``: the simulator's route-corridor projection (else
  the torch ops of ``project_to_corridor``; ``LASIL_PYG_PURE_PROJECTION=1`` forces those);
- ``lasil_pyg/scene/_frame_kernel.c``: the frame features and context of ``build_scene``
  (else its torch ops; ``LASIL_PYG_PURE_SCENE=1`` forces those).

Do not build them with ``-ffast-math``: the reader's exact conversion relies on IEEE
float64 arithmetic, and the projection is bit-identical to its torch path only with one
rounding per operation, hence ``-ffp-contract=off`` (no fused multiply-adds); so are the
frame features.
"""

import sys

from setuptools import Extension, setup

# one rounding per operation (no FMA); the other two change no value (see the kernel's
# header comment); MSVC neither contracts nor takes these options
EXACT = ([] if sys.platform == "win32"
         else ["-ffp-contract=off", "-fno-trapping-math", "-fno-math-errno"])

setup(
    ext_modules=[
        Extension("lasil_pyg.data._pneuma_kernel", sources=["lasil_pyg/data/_pneuma_kernel.c"],
                  optional=True),
        Extension("lasil_pyg.sim._corridor_kernel", sources=["lasil_pyg/sim/_corridor_kernel.c"],
                  extra_compile_args=EXACT, optional=True),
        Extension("lasil_pyg.scene._frame_kernel", sources=["lasil_pyg/scene/_frame_kernel.c"],
                  extra_compile_args=EXACT, optional=True),
    ],
)
