"""The layers the architecture wants, kept by tests (issue #20): types, units and errors ->
estimation core -> service core -> I/O -> applications -> one module per command. Every import
counts, module-level and in-function (an in-function import is still a dependency; it only defers
the cost). The contract is pyproject's ``[tool.importlinter]``; what the daemon must never load is
checked too."""

import ast
import subprocess
import sys
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parent.parent


def test_the_layers_contract_holds():
    r = subprocess.run(
        [sys.executable, "-c", "import sys, importlinter.cli as c; sys.exit(c.lint_imports())"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "1 kept, 0 broken" in r.stdout


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_cycle_between_modules():
    g = grimp.build_graph("brakesense")
    edges = {m: set(g.find_modules_directly_imported_by(m)) for m in g.modules}
    assert _cycles(edges) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _python(code: str) -> str:
    """What ``code`` prints, run by this Python in a fresh process."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return r.stdout.strip()


def test_the_daemon_does_not_load_training_or_plotting():
    """What `serve` imports: no torch, onnx, matplotlib, Ray, pyarrow, the simulator, training, the
    evaluation, replay or the fleet."""
    printed = _python(
        "import sys, brakesense.commands.serve, brakesense.live.loop, brakesense.service.core;"
        "bad = [m for m in ('torch', 'onnx', 'matplotlib', 'ray', 'pyarrow', 'brakesense.sim',"
        " 'brakesense.training', 'brakesense.evaluation', 'brakesense.replay', 'brakesense.fleet')"
        " if m in sys.modules]; print(bad)"
    )
    assert printed == "[]", printed


def test_the_daemon_runs_without_python_cans_mdf_support():
    """`serve` never reads MF4: python-can's MF4 support (asammdf, which imports pandas and sympy:
    ~0.9 s and ~130 MB) stays out of its process, and a later explicit import still works."""
    printed = _python(
        "import sys; from brakesense.cli import main;"
        "rc = main(['serve', '--interface', 'virtual', '--channel', 'x', '--duration', '0.2']);"
        "print(rc, [m for m in ('asammdf', 'pandas', 'sympy') if m in sys.modules]);"
        "import importlib.util; print(importlib.util.find_spec('asammdf') is not None)"
    )
    first, second = printed.splitlines()[-2:]
    assert first == "0 []", printed
    if second == "True":  # the mdf extra installed: importable, python-can's MF4 stays off
        printed = _python(
            "from pathlib import Path; import tempfile;"
            "from brakesense.commands.serve import import_python_can_without_mdf as f;"
            "from brakesense.errors import ConfigError; from brakesense.io.logs import read_frames;"
            "assert f(); import asammdf, can.io.mf4; assert can.io.mf4.asammdf is None;"
            "p = Path(tempfile.mkdtemp()) / 'x.mf4'; p.write_bytes(b'MDF     ');"
            "\ntry:\n    list(read_frames(p))\nexcept ConfigError as e:\n    print(e)"
        )
        assert "without its MF4 support" in printed, printed


# What may be imported inside a function, and why: everything else is imported at module level,
# so a module's dependencies are on its first lines (issue #20).
DEFERRED_IMPORTS = {
    "torch": "training extra; the daemon never loads it",
    "onnx": "training extra; the daemon never loads it",
    "onnxruntime": "only when a friction model is loaded (~0.2 s to import)",
    "matplotlib": "plots only; ~0.5 s to import",
    "tqdm": "progress bars only on a terminal",
    "ray": "fleet extra",
    "pyarrow": "Parquet tables only (fleet, export)",
    "vehiclemodels": "plant extra (the CommonRoad plant)",
    "foxglove": "foxglove extra",
    "can": "python-can loads its plugins (asammdf -> pandas -> pyarrow with the mdf extra): only "
    "where a bus or one of its log formats is opened",
    "cantools": "imports python-can (cantools.tester): only where a DBC is parsed",
    "zstandard": "the recorder falls back to lz4 where zstandard is missing",
    "lz4": "lz4 is the recorder's fallback compression only",
    "google": "protobuf's descriptors only to build a recording's schema",
    "brakesense.training.train": "imports torch at module level (training extra)",
    "brakesense.fleet.tables": "imports pyarrow at module level (fleet extra)",
}
# (file, module): deferred in that file only
DEFERRED_IN = {
    # brakesense.estimation imports brakesense._core_build (which installs the compiled core's
    # finder first), so core_kind() cannot import the core at module level
    ("brakesense/_core_build.py", "brakesense.estimation"): "the core imports this module",
}


def _function_imports() -> list[tuple[str, int, str]]:
    out = []
    for path in sorted((ROOT / "brakesense").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    names = ["." * node.level + (node.module or "")]
                else:
                    continue
                rel = str(path.relative_to(ROOT))
                out += [(rel, node.lineno, n) for n in names]
    return sorted(set(out))


def _deferred_ok(module: str) -> bool:
    return any(module == k or module.startswith(k + ".") for k in DEFERRED_IMPORTS)


def test_in_function_imports_are_only_the_deferred_ones():
    bad = [
        f"{f}:{line} {m}"
        for f, line, m in _function_imports()
        if not _deferred_ok(m) and (f, m) not in DEFERRED_IN
    ]
    assert not bad, "import these at module level (or add a reason to DEFERRED_IMPORTS):\n" + (
        "\n".join(bad)
    )


def test_the_deferred_import_check_finds_an_in_function_import():
    assert _deferred_ok("matplotlib.pyplot") and not _deferred_ok("brakesense.sim")
    assert not _deferred_ok("canx")
    assert ("brakesense/_core_build.py", "brakesense.estimation") in {
        (f, m) for f, _, m in _function_imports()
    }


MAX_FUNCTION_LINES = 80


def _long_functions(paths) -> list[str]:
    out = []
    for path in paths:
        for fn in ast.walk(ast.parse(path.read_text())):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = fn.end_lineno - fn.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    name = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                    out.append(f"{name}:{fn.lineno} {fn.name} ({n} lines)")
    return out


def test_no_function_is_over_80_lines():
    """The house rule (issue #20): small functions, in the package, its tests, tools and
    benchmarks (the DBC codec's generated code is built at run time, not kept in a file)."""
    files = [ROOT / "setup.py"] + [
        p for d in ("brakesense", "tests", "tools", "benchmarks") for p in (ROOT / d).rglob("*.py")
    ]
    assert not _long_functions(sorted(files)), "\n".join(_long_functions(sorted(files)))


def test_the_length_check_finds_a_long_function(tmp_path):
    src = tmp_path / "long.py"
    src.write_text("def f():\n" + "    x = 1\n" * 80 + "\n\ndef g():\n" + "    x = 1\n" * 79)
    assert _long_functions([src]) == [f"{src}:1 f (81 lines)"]
