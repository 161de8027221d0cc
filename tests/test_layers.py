"""The layers the architecture wants, kept by a test (issue #20): types and units -> estimation core
-> service (core, I/O) -> applications. Every import counts, module-level and in-function (an
in-function import is still a dependency; it only defers the cost). What the daemon must never load
is checked too."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent / "brakesense"
TYPES = {
    "vehicle",
    "tire",
    "filekind",
    "sprung_body",
    "_core_build",
}  # parameters, units, errors, file kinds,
# body statics, and which core modules load compiled
ALLOWED = {
    # package (or module) -> the brakesense packages it may import besides itself
    "vehicle": TYPES,
    "tire": TYPES,
    "filekind": TYPES,
    "sprung_body": TYPES,
    "estimation": TYPES,  # the pure core: no I/O, no service, no simulator
    "service": TYPES
    | {"estimation"},  # service core and its I/O (bus, codec, recorder, outputs, Foxglove)
}
APPLICATIONS_IN_SERVICE = {
    "brakesense.service.demo": "the demo drives the simulator's car through the service"
}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: a relative import; the project imports absolutely"
            if node.module == "brakesense":  # from brakesense import sim
                out.update(f"brakesense.{a.name}" for a in node.names)
            elif node.module:
                out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {n.split(".")[1] for n in out if n.startswith("brakesense.")}


def _modules():
    for p in sorted(ROOT.rglob("*.py")):
        rel = p.relative_to(ROOT.parent).with_suffix("")
        yield ".".join(rel.parts), p


@pytest.mark.parametrize(
    "module, path",
    [
        m
        for m in _modules()
        if m[0].split(".")[1] in ALLOWED and m[0] not in APPLICATIONS_IN_SERVICE
    ],
)
def test_each_layer_imports_only_the_layers_below_it(module, path):
    own = module.split(".")[1]  # a package, or a top-level module
    bad = _imports(path) - ALLOWED[own] - {own}
    assert not bad, (
        f"{module} imports brakesense.{', brakesense.'.join(sorted(bad))}: a lower layer must not"
    )


def test_the_daemon_does_not_load_training_or_plotting():
    """What `serve` imports: no torch, onnx, matplotlib, Ray, pyarrow, the simulator, training, the
    evaluation, replay or the fleet."""
    code = (
        "import sys, brakesense.service.cli, brakesense.service.live, brakesense.service.core;"
        "bad = [m for m in ('torch', 'onnx', 'matplotlib', 'ray', 'pyarrow', 'brakesense.sim',"
        " 'brakesense.training', 'brakesense.evaluation', 'brakesense.replay', 'brakesense.fleet')"
        " if m in sys.modules]; print(bad)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]", r.stdout
