"""The compiled per-tick kernels (everything else is in pyproject.toml).

``optional=True``: where no C compiler is at hand the package still installs
and runs on the plain-Python references (slower; ``lbcb-om bench`` shows it).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("control_worker._kernels", ["control_worker/_kernels.c"],
                             extra_compile_args=["-O2", "-fno-fast-math", "-ffp-contract=off"], optional=True)])
