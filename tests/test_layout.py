"""The package layout: every module imports in a fresh interpreter, the import graph has no cycle
and its layers import one way, no project import hides inside a function, no module reaches for
another package's private names or uses a submodule it did not import, and `import sim` /
`import jaxvox` leave JAX's 64-bit switch alone (the simulator refuses to build without it, the
entry points turn it on).

The graph is read from the source (`ast`), so the check also sees imports that a run of the code
would not reach."""
from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sim", "jaxvox")
# lowest first: a module may import from its own layer and the layers before it
LAYERS = ("sim", "jaxvox.envs", "jaxvox.rl", "jaxvox.codesign", "jaxvox.viz", "jaxvox")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = modules()


def package_of(mod: str) -> str:
    return mod if MODULES[mod].name == "__init__.py" else mod.rpartition(".")[0]


def layer(mod: str) -> int:
    """Index in LAYERS of the longest layer name that `mod` lies in."""
    return max((len(p), i) for i, p in enumerate(LAYERS) if mod == p or mod.startswith(p + "."))[1]


def base_of(mod: str, node: ast.ImportFrom) -> str:
    """The absolute module a `from ... import` statement of `mod` imports from."""
    if not node.level:
        return node.module or ""
    pkg = package_of(mod).split(".")
    pkg = pkg[:len(pkg) - (node.level - 1)]
    return ".".join(pkg + ([node.module] if node.module else []))


def project(name: str) -> str | None:
    """The project module `name` is or lies in (None: not ours)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imports(mod: str, node):
    """(project module, private name it takes or None, local name bound to a module or None)
    for each name that an import statement binds."""
    if isinstance(node, ast.Import):
        for a in node.names:
            dep = project(a.name)
            if dep is not None:
                yield dep, None, (a.asname, a.name) if a.asname else (a.name.split(".")[0],
                                                                       a.name.split(".")[0])
        return
    base = base_of(mod, node)
    for a in node.names:
        full = f"{base}.{a.name}"
        if full in MODULES:
            yield full, None, (a.asname or a.name, full)
        elif project(base) is not None:
            private = a.name if a.name.startswith("_") and not a.name.startswith("__") else None
            yield project(base), private, None


def graph():
    """{module: {imported project modules}} and the problems found on the way."""
    edges, problems = {}, []
    for mod, path in MODULES.items():
        where = lambda n: f"{path.relative_to(ROOT)}:{n.lineno}"  # noqa: E731
        tree = ast.parse(path.read_text(), str(path))
        top = {id(n) for s in tree.body if isinstance(s, (ast.If, ast.Try)) for n in ast.walk(s)}
        top |= {id(n) for n in tree.body}
        edges[mod], aliases = set(), {}
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for dep, private, bound in imports(mod, node):
                if id(node) not in top:
                    problems.append(f"{where(node)}: function-local import of {dep}")
                if private and package_of(dep) != package_of(mod):
                    problems.append(f"{where(node)}: imports private {dep}.{private}")
                if bound is not None and bound[1] in MODULES:
                    aliases[bound[0]] = bound[1]
                if dep != mod and not mod.startswith(dep + "."):     # not its own package
                    edges[mod].add(dep)
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.attr.startswith("_") and not node.attr.startswith("__"):
                dep = aliases.get(node.value.id)
                if dep is not None and package_of(dep) != package_of(mod):
                    problems.append(f"{where(node)}: uses private {dep}.{node.attr}")
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module":
                problems.append(f"{where(node)}: importlib.import_module")
    return edges, problems


def direct_imports(path: Path, mod: str) -> set[str]:
    """The project modules that the module at `path` imports by name (not what they import)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in MODULES}
        elif isinstance(node, ast.ImportFrom):
            base = base_of(mod, node)
            out |= {base} | {f"{base}.{a.name}" for a in node.names}
    return out & set(MODULES)


def unimported_submodules() -> list[str]:
    """Uses of `pkg.sub.name` where neither the module nor pkg/__init__ imports `pkg.sub`: such
    an attribute exists only if some other import happened to load it first."""
    problems, inits = [], {pkg: direct_imports(MODULES[pkg], pkg) for pkg in PACKAGES}
    for mod, path in MODULES.items():
        mine = direct_imports(path, mod)
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)):
                continue
            pkg, sub = node.value.id, f"{node.value.id}.{node.attr}"
            if pkg in PACKAGES and pkg in mine and sub in MODULES and sub not in mine \
                    and sub not in inits[pkg] and not mod.startswith(sub):
                problems.append(f"{path.relative_to(ROOT)}:{node.lineno}: uses {sub} "
                                f"without importing it")
    return problems


def cycles(edges) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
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

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_import_graph_has_layers_and_no_cycle():
    edges, problems = graph()
    assert not problems, "\n".join(problems)
    assert not cycles(edges), cycles(edges)
    assert not unimported_submodules(), "\n".join(unimported_submodules())
    upward = [f"{m} (layer {LAYERS[layer(m)]}) imports {d} (layer {LAYERS[layer(d)]})"
              for m, ds in edges.items() for d in ds if layer(d) > layer(m)]
    assert not upward, "\n".join(upward)
    # the graph is real: the layers do use each other
    assert "jaxvox.envs.env" in edges["jaxvox.rl.ppo"]
    assert "jaxvox.rl.ppo" in edges["jaxvox.codesign.trainer"]
    assert "jaxvox.codesign.trainer" in edges["jaxvox.viz.replay"]


def test_the_checks_catch_what_they_look_for():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    assert layer("jaxvox.rl.ppo") > layer("jaxvox.envs.env") > layer("sim.build")
    assert layer("jaxvox.evolve") == LAYERS.index("jaxvox")


FRESH = textwrap.dedent("""
    import importlib, sys
    names = sys.argv[1:]
    for name in names:
        importlib.import_module(name)
    import jax, numpy as np, sim
    assert not jax.config.jax_enable_x64, "importing the project switched 64-bit mode on"
    body = np.full((3, 3), 3)
    try:
        sim.build("Walker-v0", body, (1, 1))
        raise SystemExit("sim.build ran in 32-bit mode")
    except sim.X64Error as e:
        assert 'jax.config.update("jax_enable_x64", True)' in str(e), e
    import gymnasium
    env = gymnasium.make("jaxvox/Walker-v0", body=body)          # an entry point: turns it on
    assert jax.config.jax_enable_x64
    assert env.unwrapped.params.model.pos0.dtype == np.float64
    print("OK", len(names))
""")


def test_every_module_imports_in_a_fresh_interpreter():
    names = [m for m in MODULES if not m.endswith("__main__")]
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    env.pop("JAX_ENABLE_X64", None)
    proc = subprocess.run([sys.executable, "-c", FRESH, *names], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"OK {len(names)}" in proc.stdout


HELP = textwrap.dedent("""
    import contextlib, io, runpy, sys
    for name in sys.argv[1:]:
        sys.argv = [name, "--help"]
        out = io.StringIO()
        try:
            with contextlib.redirect_stdout(out):
                runpy.run_module(name, run_name="__main__", alter_sys=True)
        except SystemExit as e:
            assert e.code == 0, (name, e.code)
        assert out.getvalue().startswith("usage: python -m " + name), (name, out.getvalue())
    print("OK")
""")


def test_entry_points_answer_help():
    """`python -m ...` of the command-line modules that no end-to-end test starts, as `-m`
    runs them (`runpy`), in one interpreter."""
    proc = subprocess.run([sys.executable, "-c", HELP, "jaxvox.analysis", "jaxvox.render",
                           "jaxvox.plot"], capture_output=True, text=True, cwd=ROOT,
                          timeout=300,
                          env=dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "OK" in proc.stdout


def test_every_module_has_its_tests_named_in_the_tests_readme():
    """tests/README.md maps each module to the test files that exercise it (the suite is
    organised by property): a new module gets a row, a renamed one keeps it."""
    text = (ROOT / "tests" / "README.md").read_text()
    named = set(re.findall(r"`((?:sim|jaxvox)(?:\.\w+)+)`", text))
    unknown = sorted(n for n in named if n not in MODULES)
    assert not unknown, f"tests/README.md names modules that do not exist: {unknown}"
    missing = [m for m, path in MODULES.items() if path.name != "__init__.py"
               and not any(m == n or m.startswith(n + ".") for n in named)]
    assert not missing, f"modules without a row in tests/README.md: {missing}"
    files = {f.removeprefix("tests/") for f in re.findall(r"`((?:\w+/)*test_\w+\.py)`", text)}
    absent = sorted(f for f in files if not (ROOT / "tests" / f).exists())
    assert not absent, f"tests/README.md names test files that do not exist: {absent}"
