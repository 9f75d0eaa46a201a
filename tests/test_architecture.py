"""The house rules of docs/architecture.md, checked on the package's own source.

The import graph is read from the source (every ``import`` and ``from ... import``, at module level or
inside a function) and each edge is checked against the rooms' rules; a module that belongs to no room
fails the test, so a new module cannot slip past the rules. The size limits are checked the same way.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "src" / "fusekin"

# Room of each module, by the longest matching dotted prefix. Keep in step with docs/architecture.md.
ROOMS = {
    "fusekin": "api",
    "fusekin.errors": "foundation",
    "fusekin.models": "foundation",
    "fusekin.recording": "foundation",
    "fusekin.skeleton": "foundation",
    "fusekin.geometry": "foundation",
    "fusekin.stats": "foundation",
    "fusekin.progress": "foundation",
    "fusekin.preprocess": "preprocess",
    "fusekin.io": "io",
    "fusekin.frames": "frames",
    "fusekin.angles": "angles",
    "fusekin.fusion": "fusion",
    "fusekin.align": "align",
    "fusekin.score": "score",
    "fusekin.report": "report",
    "fusekin.simulate": "simulate",
    "fusekin.pipeline": "pipeline",
    "fusekin.kinematics": "kinematics",
    "fusekin.pipeline_sd": "pipeline",
    "fusekin.angle_sd": "angles",
    "fusekin.realtime": "realtime",
    "fusekin.live": "realtime",
    "fusekin.studies": "studies",
    "fusekin.validate": "application",
    "fusekin.summary": "application",
    "fusekin.batch": "foundation",
    "fusekin.compare": "application",
    "fusekin.cli": "cli",
    "fusekin.__main__": "cli",
}

_BELOW_PIPELINE = {"foundation", "preprocess", "io", "frames", "angles", "kinematics", "fusion", "align", "score"}

# Which rooms each room may import (itself always allowed).
MAY_IMPORT = {
    "foundation": {"foundation"},
    "preprocess": {"foundation"},
    "io": {"foundation"},
    "frames": {"foundation"},
    "angles": {"foundation"},
    # joints -> segment frames -> calibrated frames -> angles: one pure path for every caller
    "kinematics": {"foundation", "preprocess", "frames", "angles"},
    # the filter knows nothing of files, segment frames, angles or scores
    "fusion": {"foundation", "preprocess"},
    "align": {"foundation", "preprocess", "frames"},
    "score": {"foundation"},
    "report": {"foundation", "io", "score"},
    "simulate": {"foundation", "io", "frames", "preprocess"},
    "pipeline": _BELOW_PIPELINE,
    "realtime": _BELOW_PIPELINE | {"pipeline"},
    "studies": _BELOW_PIPELINE | {"report"},
    "application": _BELOW_PIPELINE | {"pipeline", "report", "simulate", "application"},
    # the CLI parses, calls the library's entry points and prints: no mathematics
    "cli": {"foundation", "io", "pipeline", "realtime", "studies", "report", "simulate", "application",
            "api"},
    "api": set(ROOMS.values()) - {"cli"},
}

# Foundation modules import only other foundation modules that sit below them.
FOUNDATION_ORDER = ["fusekin.errors", "fusekin.models", "fusekin.recording", "fusekin.skeleton",
                    "fusekin.geometry", "fusekin.stats", "fusekin.progress", "fusekin.batch"]


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def room_of(name: str) -> str | None:
    best = None
    for prefix, room in ROOMS.items():
        # "fusekin" itself is the package's top (the notebook API), not a prefix of every module
        if name == prefix or (prefix != "fusekin" and name.startswith(prefix + ".")):
            if best is None or len(prefix) > len(best[0]):
                best = (prefix, room)
    return best[1] if best else None


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The fusekin modules a module imports (``from fusekin import x`` names submodule x when it is one)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    # imports for type annotations only (under ``if TYPE_CHECKING:``) are no dependency at run time
    typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                   and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING"
                   for n in ast.walk(node)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "fusekin"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "fusekin":
                continue
            subs = {f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in known}
            out |= subs if subs and len(subs) == len(node.names) else subs | {mod}
    return out - {name}


def test_every_module_has_a_room():
    homeless = [m for m in modules() if room_of(m) is None]
    assert not homeless, f"modules in no room of docs/architecture.md: {homeless}"


def test_imports_follow_the_rules():
    mods = modules()
    known = set(mods)
    broken = []
    for name, path in mods.items():
        room = room_of(name)
        for target in sorted(imported(name, path, known)):
            troom = room_of(target)
            if troom is None or troom == room:
                continue
            if troom not in MAY_IMPORT[room]:
                broken.append(f"{name} ({room}) imports {target} ({troom})")
    assert not broken, "imports against docs/architecture.md:\n" + "\n".join(broken)


def test_foundation_is_layered():
    mods = modules()
    known = set(mods)
    rank = {m: i for i, m in enumerate(FOUNDATION_ORDER)}
    broken = [f"{m} imports {t}" for m in FOUNDATION_ORDER for t in imported(m, mods[m], known)
              if room_of(t) == "foundation" and rank.get(t, len(rank)) >= rank[m]]
    assert not broken, broken


def test_no_import_cycles():
    mods = modules()
    known = set(mods)
    graph = {m: {t for t in imported(m, p, known) if t in known} for m, p in mods.items()}
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(m, stack):
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1 and not cycle:
                cycle.extend(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t, stack + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycle, " -> ".join(cycle)


@pytest.mark.parametrize("limit_module, limit_function", [(500, 80)])
def test_sizes(limit_module, limit_function):
    long_modules, long_functions = [], []
    for name, path in modules().items():
        src = path.read_text(encoding="utf-8")
        if src.count("\n") > limit_module and room_of(name) != "simulate":
            long_modules.append(f"{name}: {src.count(chr(10))} lines")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit_function:
                    long_functions.append(f"{name}.{node.name}: {n} lines")
    assert not long_modules and not long_functions, long_modules + long_functions


def test_rules_see_a_violation(tmp_path):
    """The checker itself: a fusion module importing frames is reported."""
    fake = tmp_path / "fusekin" / "fusion"
    fake.mkdir(parents=True)
    (fake / "bad.py").write_text("from fusekin.frames.kinect import kinect_segment_frames\n")
    targets = imported("fusekin.fusion.bad", fake / "bad.py", {"fusekin.frames.kinect"})
    assert targets == {"fusekin.frames.kinect"}
    assert room_of("fusekin.frames.kinect") not in MAY_IMPORT[room_of("fusekin.fusion.bad")]
