"""The layout by layer: imports run one way, from the command line down to the model."""

import ast

import pytest

from .helpers import ROOT

#: Each layer may import only from the layers after it in this order (and from itself).
ORDER = ("cli", "calibration", "study", "engine", "model", "base")
BASE = {"errors", "types", "config", "atomic", "schema", "provenance", "defaults", "__init__"}


def _layer(module: str) -> str:
    top = module.split(".")[0]
    return "base" if top in BASE else top


def _imports(path):
    """(module of this file within ndsweep, imported ndsweep modules)."""
    rel = path.relative_to(ROOT / "ndsweep").with_suffix("")
    here = ".".join(rel.parts)
    package = here.rsplit(".", 1)[0] if len(rel.parts) > 1 else ""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package.split(".") if package else []
            base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
            found.append(".".join([*base, *(node.module.split(".") if node.module else [])]))
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ndsweep."):
            found.append(node.module.removeprefix("ndsweep."))
    return here, found


@pytest.mark.parametrize(
    "path", sorted((ROOT / "ndsweep").rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT))
)
def test_imports_run_one_way(path):
    here, imported = _imports(path)
    if here == "__init__":
        return  # the public API re-exports every layer
    mine = ORDER.index(_layer(here))
    for module in imported:
        if not module:
            continue
        theirs = ORDER.index(_layer(module))
        assert theirs >= mine, f"{here} (layer {ORDER[mine]}) imports {module} ({ORDER[theirs]})"
