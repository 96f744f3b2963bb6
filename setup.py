"""The wheel's one build step beyond pyproject.toml: a copy of the files the package reads at run
time from beside its source tree (the systems' MJCF models, the experiment configs, the shipped
walking policies and trained model) inside the built package, as l2cds_jax/_shipped/, where
l2cds_jax/io/paths.py finds them when the package is not run from a clone. An editable install
(`make setup`) builds nothing: it reads the clone's own folders."""

import pathlib
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

SHIPPED = ("envs_xml", "experiments")
LEFT_OUT = shutil.ignore_patterns("results", "__pycache__", "*.pyc")  # experiments/results: outputs


class BuildWithShippedFiles(build_py):
  def run(self):
    super().run()
    for name in SHIPPED:
      shutil.copytree(name, pathlib.Path(self.build_lib) / "l2cds_jax" / "_shipped" / name,
                      ignore=LEFT_OUT, dirs_exist_ok=True)


setup(cmdclass={"build_py": BuildWithShippedFiles})
