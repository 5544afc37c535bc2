"""Build the Cython kernels. Every ``*.pyx`` under the import packages (their subpackages
included) is compiled.

Portable flags only (``-O3``, no CPU-specific instruction sets), so the built extensions run
on any x86-64 or ARM CPU of their platform.
"""
import glob
import os

import numpy
from Cython.Build import cythonize
from setuptools import Extension, setup

PACKAGES = ("hil", "drivers", "estimator_cy", "virtual_servo")
compile_args = ["-O3"]

extensions = []
for pkg in PACKAGES:
    for pyx in sorted(glob.glob(os.path.join(pkg, "**", "*.pyx"), recursive=True)):
        name = pyx[:-4].replace(os.sep, ".")
        extensions.append(
            Extension(
                name,
                [pyx],
                include_dirs=[numpy.get_include()],
                define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
                extra_compile_args=compile_args,
            )
        )

setup(
    ext_modules=cythonize(
        extensions,
        language_level=3,
        compiler_directives={
            "boundscheck": False,
            "wraparound": False,
            "cdivision": True,
            "initializedcheck": False,
        },
    )
)
