"""The package's import structure: layers that import only downwards, and no import cycles.

Every `arli` import counts, those inside functions too. The layers, lowest first (docs/design.md
section 1): the core (configs, the schedule, checkpoints, the replay buffer), the components (envs,
policies with their protocol and RTC, agents), the latent MDP and presets, the two drivers, the
loop's pure programs, what runs experiments on them, the runtime (a wall clock on the host engine),
and the CLI.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "arli"

LAYERS: list[tuple[str, ...]] = [
    ("config", "progress", "metrics", "nn", "checkpoint", "methods", "schedule", "procs", "data"),
    ("envs", "policies", "agents"),
    ("mdp", "presets"),
    ("drivers",),
    ("loop",),
    ("train", "experiments", "analysis", "video", "pretrain"),
    ("runtime",),
    ("cli",),
]


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in SRC.rglob("*.py")}


def imports(path: Path, known: set[str]) -> set[str]:
    """The arli modules a file imports (`from arli.x import y` names module arli.x.y if it is one)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("arli.")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "arli":
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.add(sub if sub in known else node.module)
    return {m for m in out if m in known and m != "arli"}


def layer(module: str) -> int:
    top = module.split(".")[1] if "." in module else module
    for i, names in enumerate(LAYERS):
        if top in names:
            return i
    raise AssertionError(f"{module} is in no layer of tests/test_structure.py; add its package to LAYERS")


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    # a package's __init__ holds no code here: edges into a package name are edges into nothing
    return {m: {d for d in imports(p, known) if not (SRC / d.split(".", 1)[1].replace(".", "/") / "__init__.py").exists()}
            for m, p in mods.items() if not p.name == "__init__.py"}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan), or a self-import."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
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
            if len(comp) > 1 or v in g.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    assert cycles(graph()) == []


def test_imports_only_go_down_the_layers():
    g = graph()
    upward = sorted((m, d) for m, deps in g.items() for d in deps if layer(d) > layer(m))
    assert upward == [], "imports from a lower layer to a higher one: " + ", ".join(f"{m} -> {d}" for m, d in upward)


def test_the_checks_see_a_cycle_and_an_upward_import():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert layer("arli.runtime.online") > layer("arli.drivers.host") > layer("arli.mdp") > layer("arli.schedule")
    with pytest.raises(AssertionError, match="no layer"):
        layer("arli.somewhere_new")


def test_the_graph_holds_lazy_imports():
    g = graph()
    # `arli.cli` imports `arli.train` inside a function only
    assert "arli.train" in g["arli.cli"]


TORCH_MODULES = {"arli.policies.lerobot", "arli.policies.smolvlm_local"}
"""The only modules that import torch, transformers or lerobot (the VLA backend, in its own process)."""


def test_torch_stays_in_the_vla_backend():
    heavy = ("torch", "transformers", "tokenizers", "lerobot")
    found = set()
    for m, p in modules().items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n.split(".")[0] in heavy for n in names):
                found.add(m)
    assert found == TORCH_MODULES
    # and importing arli's JAX core, its runtime and its CLI loads none of them
    import subprocess
    import sys

    code = ("import sys, arli.cli, arli.train, arli.runtime.online, arli.runtime.server, arli.runtime.cli; "
            f"print(sorted(m for m in {heavy!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
