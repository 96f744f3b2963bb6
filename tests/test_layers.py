"""The house's floors, read from the source with ast (nothing is imported): the rule is stated
per folder (a subpackage of l2cds_jax, or one of its top-level modules), bottom up, and checked
on every import, function-local ones too (they tie modules as much as those at the top):

* a folder imports only folders on the floors below its own, never one above;
* folders on one floor are siblings: they never import each other;
* within a folder, its modules import each other in no cycle;
* no module uses another module's private names.

The folder rules are shown to fail on a copy of the package with such an import planted in it;
the cycle and private-name finders on made-up graphs and sources."""

import ast
import pathlib
import shutil

import pytest

PACKAGE = "l2cds_jax"
PACKAGE_DIR = pathlib.Path(__file__).resolve().parent.parent / PACKAGE

# The folders' floors from the ground up ("__init__": the package's own __init__.py, whose lazy
# API names its modules as strings). A folder may import the folders of the floors below its own,
# none on its floor (its siblings) or above. A new folder, or a new top-level module, needs a
# floor here, chosen on purpose: the test names any the map does not place.
FLOORS = (
    # The ground: the errors a user sees, and the package's face.
    ("__init__", "errors"),
    # Files: writing them safely, where the shipped ones live, rendering, TensorBoard curves.
    ("io",),
    # The process and its devices (mesh, hosts, backend, compile cache, memory); the dynamical
    # systems.
    ("runtime", "systems"),
    # The data protocol, collection, datasets.
    ("data",),
    # Experiment configs: the typed settings, the files and overrides that make them.
    ("config",),
    # L2CDS itself (model, losses, the step, training, the run directory and its checkpoints,
    # outlier scores, correspondence, export); the walking policies.
    ("core", "policies"),
    # What is measured on a trained run: MSNN and its floors, the analyses, the mirror score.
    ("evaluation",),
    # One experiment end to end: its stages, workdir, figures, text, publishing, variants.
    ("pipeline",),
    # The `l2cds` command.
    ("cli",),
)
MAX_FLOORS = 10
MAX_TOP_LEVEL_MODULES = 3  # beside the subpackages


def _module_names(package_dir=PACKAGE_DIR):
  """{dotted module name: path} of every module of the package at `package_dir`."""
  out = {}
  for path in sorted(package_dir.rglob("*.py")):
    parts = path.relative_to(package_dir.parent).with_suffix("").parts
    if parts[-1] == "__init__":
      parts = parts[:-1]
    out[".".join(parts)] = path
  return out


MODULES = _module_names()


def _resolve(name, modules=MODULES):
  """The module that `name` (a dotted path, perhaps to a name inside a module) lies in."""
  while name not in modules and "." in name:
    name = name.rsplit(".", 1)[0]
  return name if name in modules else None


def _package_of(module, modules=MODULES):
  return module if modules[module].name == "__init__.py" else module.rsplit(".", 1)[0]


def _source(module, modules=MODULES):
  return modules[module].read_text()


def _imports(module, source=None, modules=MODULES):
  """[(node, alias, target module, imported name or None)] for every name imported from the
  package in `module` (its file, or `source`), function-local ones too; relative imports are
  resolved."""
  out = []
  for node in ast.walk(ast.parse(source or _source(module, modules))):
    if isinstance(node, ast.Import):
      out += [(node, a, _resolve(a.name, modules), None) for a in node.names
              if a.name == PACKAGE or a.name.startswith(PACKAGE + ".")]
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        anchor = _package_of(module, modules).split(".")
        anchor = anchor[:len(anchor) - node.level + 1]
        base = ".".join(anchor + ([base] if base else []))
      if base != PACKAGE and not base.startswith(PACKAGE + "."):
        continue
      for a in node.names:
        full = f"{base}.{a.name}"
        out.append((node, a, full, None) if full in modules else (node, a, _resolve(base, modules), a.name))
  return out


def _edges(modules=MODULES):
  """{module: {modules it imports}}, itself left out."""
  return {m: {t for _, _, t, _ in _imports(m, modules=modules) if t is not None and t != m} for m in modules}


def _folder(module):
  """The folder `module` stands in: the subpackage it lies in, or itself (a top-level module)."""
  parts = module.split(".")
  return "__init__" if len(parts) == 1 else parts[1]


def _floor_of():
  return {name: i for i, names in enumerate(FLOORS) for name in names}


def _shown(folder):
  """A folder as a message names it: `io/`, or `errors.py` for a top-level module."""
  return f"{folder}/" if (PACKAGE_DIR / folder).is_dir() else f"{folder}.py"


def _rule_breaks(edges):
  """(the imports that run up the floors, those between siblings), as lines naming the modules
  and their folders' floors; imports within a folder, and of folders the map does not place
  (another test names those), are left to the other checks."""
  floor = _floor_of()
  upward, siblings = [], []
  for m, targets in sorted(edges.items()):
    for t in sorted(targets):
      a, b = _folder(m), _folder(t)
      if a == b or a not in floor or b not in floor:
        continue
      if floor[b] > floor[a]:
        upward.append(f"{m} ({_shown(a)}, floor {floor[a]}) imports {t} ({_shown(b)}, floor {floor[b]})")
      elif floor[b] == floor[a]:
        siblings.append(f"{m} ({_shown(a)}) imports {t} ({_shown(b)}): siblings on floor {floor[a]}")
  return upward, siblings


def test_the_floor_map_places_every_folder_once_and_only_folders_there_are():
  placed = [name for names in FLOORS for name in names]
  twice = sorted({name for name in placed if placed.count(name) > 1})
  assert not twice, f"FLOORS places {', '.join(twice)} on more than one floor"
  floor = _floor_of()
  unplaced = sorted(m for m in MODULES if _folder(m) not in floor)
  assert not unplaced, (f"module(s) {', '.join(unplaced)} stand in no folder of the map: give the "
                        "folder a floor in FLOORS (tests/test_layers.py), above every folder it imports")
  gone = sorted(set(placed) - {_folder(m) for m in MODULES})
  assert not gone, f"FLOORS names {', '.join(gone)}, which the package does not have (renamed or removed?)"


def test_the_house_stays_low_and_its_top_level_small():
  assert len(FLOORS) <= MAX_FLOORS, f"{len(FLOORS)} floors; at most {MAX_FLOORS}"
  top = sorted(p.name for p in PACKAGE_DIR.glob("*.py"))
  assert len(top) <= MAX_TOP_LEVEL_MODULES, (f"top-level modules {', '.join(top)}: at most "
                                             f"{MAX_TOP_LEVEL_MODULES}; put a module in the folder of its job")


def test_no_folder_imports_one_on_a_higher_floor():
  upward, _ = _rule_breaks(_edges())
  assert not upward, "imports that run up the floors:\n  " + "\n  ".join(upward)


def test_no_folder_imports_a_sibling():
  _, siblings = _rule_breaks(_edges())
  assert not siblings, "imports between folders of one floor:\n  " + "\n  ".join(siblings)


def _planted(tmp_path, module, line):
  """The import edges of a copy of the package with `line` added at the end of `module`'s file
  (inside a function, as the lazy imports are)."""
  copy = tmp_path / PACKAGE
  shutil.copytree(PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__", "_shipped", "*.csv"))
  modules = _module_names(copy)
  with open(modules[module], "a") as f:
    f.write(f"\n\ndef _planted():\n  {line}\n")
  return _edges(modules)


@pytest.mark.parametrize("module, line, needle", [
    ("l2cds_jax.io.writing", "from l2cds_jax.core import rundir",
     "l2cds_jax.io.writing (io/, floor 1) imports l2cds_jax.core.rundir (core/, floor 5)"),
    ("l2cds_jax.errors", "import l2cds_jax.cli",
     "l2cds_jax.errors (errors.py, floor 0) imports l2cds_jax.cli (cli/, floor 8)"),
])
def test_a_planted_import_of_a_higher_folder_is_caught(tmp_path, module, line, needle):
  upward, siblings = _rule_breaks(_planted(tmp_path, module, line))
  assert upward == [needle] and siblings == []


@pytest.mark.parametrize("module, line, needle", [
    ("l2cds_jax.core.model", "from l2cds_jax.policies import obs",
     "l2cds_jax.core.model (core/) imports l2cds_jax.policies.obs (policies/): siblings on floor 5"),
    ("l2cds_jax.systems.base", "from l2cds_jax.runtime.sharding import put",
     "l2cds_jax.systems.base (systems/) imports l2cds_jax.runtime.sharding (runtime/): siblings on floor 2"),
])
def test_a_planted_import_of_a_sibling_is_caught(tmp_path, module, line, needle):
  upward, siblings = _rule_breaks(_planted(tmp_path, module, line))
  assert siblings == [needle] and upward == []


def test_a_planted_import_within_a_folder_or_down_is_allowed(tmp_path):
  edges = _planted(tmp_path, "l2cds_jax.pipeline.tables", "from l2cds_jax.pipeline import progress")
  edges["l2cds_jax.io.writing"].add("l2cds_jax.errors")
  assert _rule_breaks(edges) == ([], [])


def _find_cycle(edges):
  """One import cycle [a, b, ..., a] of `edges`, or None (depth-first, colouring each module)."""
  state, stack = {}, []

  def visit(m):
    state[m] = "open"
    stack.append(m)
    for t in sorted(edges.get(m, ())):
      if state.get(t) == "open":
        return stack[stack.index(t):] + [t]
      if t not in state:
        found = visit(t)
        if found:
          return found
    stack.pop()
    state[m] = "done"
    return None

  for m in sorted(edges):
    if m not in state:
      found = visit(m)
      if found:
        return found
  return None


def test_no_import_cycle():
  cycle = _find_cycle(_edges())
  assert cycle is None, "modules that import each other in a circle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_a_cycle():
  assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
  assert _find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def _is_private(name):
  return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _dotted(node):
  """`a.b.c` of a chain of attributes on a name, or None."""
  parts = []
  while isinstance(node, ast.Attribute):
    parts.append(node.attr)
    node = node.value
  if not isinstance(node, ast.Name):
    return None
  return ".".join([node.id] + parts[::-1])


def _module_aliases(module, source):
  """{local name: the package's module it is bound to} by `module`'s imports."""
  aliases = {}
  for node, alias, target, name in _imports(module, source):
    if isinstance(node, ast.Import):  # `import a.b` binds a, `import a.b as c` binds c to a.b
      aliases[alias.asname or PACKAGE] = alias.name if alias.asname else PACKAGE
    elif name is None:  # `from a import b`, b a module
      aliases[alias.asname or alias.name] = target
  return aliases


def _private_uses(module, source=None):
  """{"module: what": line} of `module`'s uses of another module's private names."""
  source = source or _source(module)
  found = {}
  for node, _, target, name in _imports(module, source):
    if name is not None and _is_private(name) and target != module:
      found.setdefault(f"{module}: from {target} import {name}", node.lineno)
  aliases = _module_aliases(module, source)
  for node in ast.walk(ast.parse(source)):
    if not (isinstance(node, ast.Attribute) and _is_private(node.attr)):
      continue
    owner = _dotted(node.value)
    if owner is None or owner.split(".")[0] not in aliases:
      continue
    head, _, rest = owner.partition(".")
    owner = aliases[head] + ("." + rest if rest else "")
    if owner in MODULES and owner != module:
      found.setdefault(f"{module}: {owner}.{node.attr}", node.lineno)
  return found


def test_no_module_uses_another_modules_private_names():
  found = sorted(f"{use} (line {line})" for m in MODULES for use, line in _private_uses(m).items())
  assert not found, ("uses of another module's private name (make it public, or keep the use in its "
                     "module):\n  " + "\n  ".join(found))


def test_the_private_name_finder_finds_each_kind_of_use():
  source = ("import l2cds_jax.systems\n"
            "import l2cds_jax.io.writing as writing_lib\n"
            "from l2cds_jax.config import loader as config_lib\n"
            "from l2cds_jax.core.rundir import _hidden, load_run\n"
            "def f():\n"
            "  from l2cds_jax.systems import base\n"
            "  return (config_lib._coerce, l2cds_jax.systems._REGISTRY, base._x, writing_lib._z,\n"
            "          base.__name__, load_run._y)\n")
  assert sorted(_private_uses("l2cds_jax.data.dataset", source)) == [
      "l2cds_jax.data.dataset: from l2cds_jax.core.rundir import _hidden",
      "l2cds_jax.data.dataset: l2cds_jax.config.loader._coerce",
      "l2cds_jax.data.dataset: l2cds_jax.io.writing._z",
      "l2cds_jax.data.dataset: l2cds_jax.systems._REGISTRY",
      "l2cds_jax.data.dataset: l2cds_jax.systems.base._x"]
  assert _private_uses("l2cds_jax.config.loader", "from l2cds_jax.config import loader\nloader._coerce\n") == {}
