"""The package's dependency direction: each folder imports only the folders below it, never above.

Read from the source (every `import` statement, those inside functions included), so that a lazy
import cannot hide an upward dependency. The order is the path of an image from disk to a pose:
shared helpers, geometry, data, the generated world, features, the extractor, odometry, place
recognition, localization, training, evaluation, and the end-to-end pipeline on top.
"""

import ast
import pathlib

import selfsup_jax

ROOT = pathlib.Path(selfsup_jax.__file__).parent
LAYERS = (
    {"atomic"}, {"cli", "locking", "plain", "progress"}, {"plotting"},
    {"geometry"},
    {"data"},
    {"world"},
    {"features"},
    {"extractor"},
    {"odometry"},
    {"place_recognition"},
    {"localization"},
    {"training"},
    {"evaluation"},
    {"pipeline"},
)
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}


def _unit(parts: list[str]) -> str:
    """The top-level folder or module of `selfsup_jax.<parts...>`."""
    return parts[0]


def _imports(path: pathlib.Path, root: pathlib.Path = ROOT) -> list[tuple[int, str]]:
    """(line, top-level unit) of every selfsup_jax import in a file of the package at `root`."""
    module = list(path.relative_to(root.parent).with_suffix("").parts)
    package = module if path.name == "__init__.py" else module[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name.split(".") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            target = base + (node.module.split(".") if node.module else [])
            if target == ["selfsup_jax"]:  # `from selfsup_jax import atomic, plotting`
                names = [["selfsup_jax", alias.name] for alias in node.names]
            else:
                names = [target]
        else:
            continue
        found += [(node.lineno, _unit(n[1:])) for n in names if n[0] == "selfsup_jax" and len(n) > 1]
    return found


def test_every_unit_has_a_layer():
    units = {p.stem for p in ROOT.glob("*.py") if p.name != "__init__.py"}
    units |= {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    assert units == set(RANK), f"units without a layer: {sorted(units - set(RANK))}; " \
                               f"layers without a unit: {sorted(set(RANK) - units)}"


def _upward(root: pathlib.Path = ROOT) -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        own = _unit(list(path.relative_to(root).with_suffix("").parts))
        for line, unit in _imports(path, root):
            if unit != own and RANK[unit] >= RANK[own]:
                out.append(f"{path.relative_to(root.parent)}:{line} ({own}) imports {unit}")
    return out


def test_no_package_imports_a_higher_one():
    upward = _upward()
    assert not upward, "imports against the layer order:\n" + "\n".join(upward)


def test_the_check_sees_an_upward_import_inside_a_function(tmp_path):
    fake = tmp_path / "selfsup_jax"
    (fake / "geometry").mkdir(parents=True)
    (fake / "geometry" / "__init__.py").write_text("from . import bad\n")
    (fake / "geometry" / "bad.py").write_text(
        "from selfsup_jax import atomic\n\n\ndef f():\n    from ..training import checkpoints\n")
    assert _imports(fake / "geometry" / "bad.py", fake) == [(1, "atomic"), (5, "training")]
    assert _upward(fake) == ["selfsup_jax/geometry/bad.py:5 (geometry) imports training"]
