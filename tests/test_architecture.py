"""The layout: family knowledge in its family's folder, the import layers kept."""

import ast
import shutil
import subprocess
from pathlib import Path

import pytest

from avggt.adapters import FAMILIES

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "avggt"
FAMILY_PLACES = ("adapters", "testing")  # the family folders and the registry, and the stand-ins


def _string_constants(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node


def test_no_family_name_outside_the_family_folders_and_the_registry():
    """A family's name as a string (a default, ``family == "da3"``, a lookup table keyed by
    it) outside ``adapters/`` and ``testing/`` is family knowledge kept elsewhere."""
    names = set(FAMILIES)
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.relative_to(PACKAGE).parts[0] in FAMILY_PLACES:
            continue
        for node in _string_constants(ast.parse(path.read_text())):
            if node.value in names:
                found.append(f"{path.relative_to(PACKAGE)}:{node.lineno}: {node.value!r}")
    assert not found, "family names outside adapters/ and testing/:\n" + "\n".join(found)


def test_the_name_check_finds_a_family_branch(tmp_path):
    """The check above reads the code as written: a branch on a family's name is found."""
    tree = ast.parse('def f(family):\n    return 1 if family in ("pi3", "pi3x") else 2\n')
    assert {n.value for n in _string_constants(tree)} & set(FAMILIES) == {"pi3", "pi3x"}


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_each_family_lives_in_its_own_folder(name):
    """Its adapter, memory plan and input / output conversion are defined in its folder
    under ``adapters/`` (or in the shared ``parts``), and its preset file is named after it."""
    fam = FAMILIES[name]
    folder = fam.adapter.__module__.rsplit(".", 1)[0]
    assert folder.startswith("avggt.adapters.") and folder.count(".") == 2, folder
    for piece in (fam.memory, fam.inputs, fam.outputs):
        assert piece.__module__.startswith((folder, "avggt.adapters.parts")), (piece, folder)
    assert (PACKAGE.parents[1] / "configs" / f"{name}.json").is_file()


def test_the_import_layers_hold():
    """pyproject.toml's import-linter contracts: no module imports from a layer above it."""
    lint = shutil.which("lint-imports")
    assert lint is not None, "import-linter is in the test extra: pip install -e '.[test]'"
    done = subprocess.run([lint], cwd=PACKAGE.parents[1], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:]
    assert "broken" in done.stdout and "0 broken" in done.stdout
