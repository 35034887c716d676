"""The layers stay clean and the code passes the project's linter."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FORBIDDEN = {
    "policy": {"mujoco", "viser", "scenes", "app", "gymnasium"},
    "scenes": {"torch", "policy", "app", "viser"},
}


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_layer_never_imports_the_ones_it_must_not(package):
    offenders = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = imported_roots(path) & FORBIDDEN[package]
        if bad:
            offenders[str(path.relative_to(ROOT))] = sorted(bad)
    assert not offenders


@pytest.mark.skipif(
    shutil.which("ruff") is None and not (Path(sys.executable).parent / "ruff").exists(),
    reason="ruff is not installed (pip install -e '.[test]')",
)
@pytest.mark.parametrize("args", [["check", "."], ["format", "--check", "."]])
def test_ruff_passes(args):
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    proc = subprocess.run([ruff, *args], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-3000:]


def test_each_layer_has_its_own_dataset_error_and_the_cli_prints_both():
    # Two classes on purpose (scenes/errors.py): collection's and training's, each under its
    # own layer's base, since neither layer may import the other.
    from app.cli import _is_user_error
    from policy.errors import DatasetError as ReadError
    from policy.errors import PolicyError
    from scenes.errors import DatasetError as WriteError
    from scenes.errors import SceneError

    assert issubclass(ReadError, PolicyError) and issubclass(WriteError, SceneError)
    assert _is_user_error(ReadError("x")) and _is_user_error(WriteError("x"))
