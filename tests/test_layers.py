"""The house's floors, read from the source with ast (nothing is imported): l2cds_jax's modules
import only their own floor and those below, in no cycle, and use no other module's private
names. Function-local imports count: they tie modules as much as those at the top."""

import ast
import pathlib

PACKAGE = "l2cds_jax"
PACKAGE_DIR = pathlib.Path(__file__).resolve().parent.parent / PACKAGE

# Floors from the ground up. A name is a module of the package, or a subpackage standing on one
# floor with all its modules ("__init__": the package's own __init__.py). A new module needs a
# floor here, chosen on purpose: the test names any module the map does not place.
FLOORS = (
    # The ground: errors, and the package's own __init__ (its lazy API names modules as strings).
    ("__init__", "errors"),
    # Files: writing them, where the shipped ones live, rendering, TensorBoard curves.
    ("io",),
    # The process and its devices; the dynamical systems.
    ("runtime", "systems"),
    # The data protocol, collection, datasets.
    ("data",),
    # Experiment configs: the typed settings and the files and overrides that make them.
    ("config",),
    # L2CDS itself (model, losses, training, the run directory, what reads a run); walking policies.
    ("core", "policies"),
    # What is measured on a trained run.
    ("evaluation",),
    # One experiment end to end.
    ("pipeline",),
    # The `l2cds` command.
    ("cli",),
)

def _module_names():
  """{dotted module name: path} of every module of the package."""
  out = {}
  for path in sorted(PACKAGE_DIR.rglob("*.py")):
    parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
    if parts[-1] == "__init__":
      parts = parts[:-1]
    out[".".join(parts)] = path
  return out


MODULES = _module_names()


def _resolve(name):
  """The module that `name` (a dotted path, perhaps to a name inside a module) lies in."""
  while name not in MODULES and "." in name:
    name = name.rsplit(".", 1)[0]
  return name if name in MODULES else None


def _package_of(module):
  return module if MODULES[module].name == "__init__.py" else module.rsplit(".", 1)[0]


def _source(module):
  return MODULES[module].read_text()


def _imports(module, source=None):
  """[(node, alias, target module, imported name or None)] for every name imported from the
  package in `module` (its file, or `source`), function-local ones too; relative imports are
  resolved."""
  out = []
  for node in ast.walk(ast.parse(source or _source(module))):
    if isinstance(node, ast.Import):
      out += [(node, a, _resolve(a.name), None) for a in node.names
              if a.name == PACKAGE or a.name.startswith(PACKAGE + ".")]
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        anchor = _package_of(module).split(".")
        anchor = anchor[:len(anchor) - node.level + 1]
        base = ".".join(anchor + ([base] if base else []))
      if base != PACKAGE and not base.startswith(PACKAGE + "."):
        continue
      for a in node.names:
        full = f"{base}.{a.name}"
        out.append((node, a, full, None) if full in MODULES else (node, a, _resolve(base), a.name))
  return out


def _edges():
  """{module: {modules it imports}}, itself left out."""
  return {m: {t for _, _, t, _ in _imports(m) if t is not None and t != m} for m in MODULES}


def _place(module):
  """The map's name for `module`: itself, or the subpackage it lies in."""
  parts = module.split(".")
  return "__init__" if len(parts) == 1 else parts[1]


def _floor_of():
  return {name: i for i, names in enumerate(FLOORS) for name in names}


def test_the_floor_map_places_every_module_once_and_only_modules_there_are():
  placed = [name for names in FLOORS for name in names]
  twice = sorted({name for name in placed if placed.count(name) > 1})
  assert not twice, f"FLOORS places {', '.join(twice)} on more than one floor"
  floor = _floor_of()
  unplaced = sorted(m for m in MODULES if _place(m) not in floor)
  assert not unplaced, (f"module(s) {', '.join(unplaced)} stand on no floor: give each a floor in "
                        "FLOORS (tests/test_layers.py), no lower than any module it imports")
  gone = sorted(set(placed) - {_place(m) for m in MODULES})
  assert not gone, f"FLOORS names {', '.join(gone)}, which the package does not have (renamed or removed?)"


def test_no_module_imports_one_on_a_higher_floor():
  floor = _floor_of()
  upward = [f"{m} (floor {floor[_place(m)]}) imports {t} (floor {floor[_place(t)]})"
            for m, targets in sorted(_edges().items()) for t in sorted(targets)
            if _place(m) in floor and _place(t) in floor and floor[_place(t)] > floor[_place(m)]]
  assert not upward, "imports that run up the floors:\n  " + "\n  ".join(upward)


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
