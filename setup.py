"""Build hook for the optional compiled pNEUMA reader kernel; metadata lives in setup.cfg.

``lasil_pyg/data/_pneuma_kernel.c`` is built when a C compiler is there; without one (or if
it fails to build) the package still installs, and ``read_pneuma_csv`` uses its numpy
decoders instead (same values, slower). Do not build it with ``-ffast-math``: its exact
conversion relies on IEEE float64 arithmetic.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension("lasil_pyg.data._pneuma_kernel", sources=["lasil_pyg/data/_pneuma_kernel.c"],
                  optional=True),
    ],
)
