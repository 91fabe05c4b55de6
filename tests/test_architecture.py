"""The package's shape (docs/architecture.md), read from its source with ``ast``.

No import circle, no function-local import of the package's own modules, no private name
imported across modules, no function over 80 lines (its docstring aside) or with more
than 10 parameters, flags only in the command line, and an import that leaves JAX's
configuration alone.
"""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "caustic_fit"
MODULES = sorted(PACKAGE.rglob("*.py"))
MAX_LINES, MAX_PARAMS = 80, 10


def _name(path):
    """caustic_fit/a/b.py -> caustic_fit.a.b (a package's __init__ is the package)."""
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(name):
    """The package module a dotted import name refers to, or None (a name inside one)."""
    path = PACKAGE.parent.joinpath(*name.split("."))
    if path.with_suffix(".py").is_file() or (path / "__init__.py").is_file():
        return name
    return None


def _imports(tree):
    """(module names, function-local imports, private names) of the package imported by
    a parsed module."""
    top, local, private = set(), [], []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                base = node.module or ""
                names = [base] + [f"{base}.{a.name}" for a in node.names]
                private += [f"{base}.{a.name}" for a in node.names
                            if base.startswith("caustic_fit") and a.name.startswith("_")
                            and not a.name.startswith("__")]
            ours = [n for n in names if n.split(".")[0] == "caustic_fit"]
            if node.col_offset > 0 and ours:
                local.append((node.lineno, ours[0]))
            top |= {m for m in map(_resolve, ours) if m}
    return top, local, private


GRAPH = {_name(p): _imports(ast.parse(p.read_text())) for p in MODULES}


def test_no_import_circle():
    """Depth-first search over the module graph: no module reaches itself. A package's
    ``__init__`` re-exporting its own submodules is not a circle (Python imports the
    package first), so edges from a package to its own children are left out."""
    edges = {m: {t for t in deps[0] if t != m and not t.startswith(m + ".")}
             for m, deps in GRAPH.items()}
    state, path = {}, []

    def visit(m):
        state[m] = "open"
        path.append(m)
        for t in sorted(edges.get(m, ())):
            # importing caustic_fit.a.b runs caustic_fit/a/__init__.py first: an edge to
            # a package's __init__ from one of its own modules is Python's, not ours
            if m.startswith(t + "."):
                continue
            if state.get(t) == "open":
                raise AssertionError(" -> ".join(path[path.index(t):] + [t]))
            if t not in state:
                visit(t)
        path.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_no_function_local_project_import_nor_private_name(module):
    _, local, private = GRAPH[module]
    assert not local, f"{module}: function-local import of {local}"
    assert not private, f"{module}: imports private names {private}"


def _functions():
    for path in MODULES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield path, node


def test_no_long_function_and_no_long_signature():
    """Bodies are counted without their docstring; ``self`` is no parameter."""
    bad = []
    for path, node in _functions():
        body = node.body
        if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            body = body[1:]
        lines = (body[-1].end_lineno - body[0].lineno + 1) if body else 0
        a = node.args
        params = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
        params = [p for p in params if p not in ("self", "cls")]
        if lines > MAX_LINES or len(params) > MAX_PARAMS:
            bad.append(f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name}: "
                       f"{lines} lines, {len(params)} parameters")
    assert not bad, "\n".join(bad)


def test_flags_and_exit_codes_live_in_the_command_line():
    """Outside caustic_fit/cli: no argparse, no sys.exit, and no error message that names a
    command-line flag (the command line adds those hints)."""
    bad = []
    for path in MODULES:
        if path.parent.name == "cli" or path.name == "__main__.py":
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                if "argparse" in names:
                    bad.append(f"{path.name}:{node.lineno} imports argparse")
            if (isinstance(node, ast.Attribute) and node.attr == "exit"
                    and isinstance(node.value, ast.Name) and node.value.id == "sys"):
                bad.append(f"{path.name}:{node.lineno} calls sys.exit")
            if isinstance(node, ast.Raise) and node.exc is not None:
                for sub in ast.walk(node.exc):
                    if (isinstance(sub, ast.Constant) and isinstance(sub.value, str)
                            and " --" in f" {sub.value}" and "--" in sub.value):
                        bad.append(f"{path.name}:{sub.lineno} names a flag: {sub.value!r}")
    assert not bad, "\n".join(bad)


def test_importing_the_package_leaves_jax_alone():
    code = ("import jax, caustic_fit, caustic_fit.cli.parser, caustic_fit.pipeline; "
            "print(jax.config.jax_enable_x64, jax.config.jax_compilation_cache_dir, "
            "jax.config.jax_num_cpu_devices)")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "CAUSTIC_FIT"))}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True).stdout.split()
    assert out == ["False", "None", "-1"]


def test_the_fits_refuse_float32():
    code = ("import numpy as np, caustic_fit as cf\n"
            "from caustic_fit.fit import fit_source\n"
            "try:\n    fit_source(np.zeros((20, 2)), cf.Circle(1.0))\n"
            "except RuntimeError as err:\n    print(err)\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True).stdout
    assert "needs float64: call caustic_fit.configure()" in out


@pytest.mark.parametrize("value", ["abc", "0", "9", "-1", "1.5"])
def test_a_bad_device_count_is_one_line_and_exit_code_2(value, tmp_path):
    env = dict(os.environ, CAUSTIC_FIT_CPU_DEVICES=value)
    proc = subprocess.run([sys.executable, "-m", "caustic_fit", "caustic", "--cavity",
                           "circle:radius=1", "--source", "point:x=0.5,y=0"],
                          capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "CAUSTIC_FIT_CPU_DEVICES" in proc.stderr
    assert "Traceback" not in proc.stderr
