"""Where the repository's shipped files live: the systems' MJCF models and experiments/ (the
experiment configs, the shipped walking policies and trained model), beside the source tree in a
clone or inside the installed package (setup.py), and how a path is shown."""

import os
import pathlib

PACKAGE_DIR = pathlib.Path(__file__).resolve().parent.parent  # l2cds_jax/ (this file: l2cds_jax/io/paths.py)
REPO_DIR = PACKAGE_DIR.parent
# Run from a clone (an editable install), the package reads the MJCF models and experiments/
# beside its source tree; installed from a wheel, the copy its build put inside it (setup.py).
IN_CLONE = (REPO_DIR / "pyproject.toml").is_file() and (REPO_DIR / "envs_xml").is_dir()
SHIPPED_DIR = REPO_DIR if IN_CLONE else PACKAGE_DIR / "_shipped"
XML_DIR = pathlib.Path(os.environ.get("L2CDS_XML_DIR", SHIPPED_DIR / "envs_xml"))
EXPERIMENTS_DIR = SHIPPED_DIR / "experiments"


def display(path) -> str:
  """`path` relative to the repository when it lies inside it (so that files written here hold
  no path of the machine they were made on), else as given."""
  p = pathlib.Path(path)
  try:
    return str(p.resolve().relative_to(REPO_DIR))
  except ValueError:
    return str(path)
