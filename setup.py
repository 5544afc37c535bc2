"""Build the Cython kernels. Every ``*.pyx`` under the import packages (their subpackages
included) is compiled.

Portable flags only (``-O3``, no CPU-specific instruction sets), so the built extensions run
on any x86-64 or ARM CPU of their platform.

The built-in configs (the top-level ``configs/``: scenarios, drives, traces, sweeps) go into
the wheel as ``hil/configs/`` (``hil.scenarios.configs_dir`` finds them there, or in the
checkout beside the packages).
"""
import glob
import os

import numpy
from Cython.Build import cythonize
from setuptools import Extension, setup
from setuptools.command.build_py import build_py

CONFIGS = "configs"


class BuildPyWithConfigs(build_py):
    """build_py that also copies ``configs/`` into the built ``hil`` package."""

    def run(self):
        super().run()
        if self.editable_mode:
            return  # an editable install reads the checkout's configs/
        for src in sorted(glob.glob(os.path.join(CONFIGS, "**", "*"), recursive=True)):
            if os.path.isfile(src):
                dst = os.path.join(self.build_lib, "hil", src)
                self.mkpath(os.path.dirname(dst))
                self.copy_file(src, dst)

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
    cmdclass={"build_py": BuildPyWithConfigs},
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
