"""The house: formation_core stands alone and pure; the shells (vehicle, agent, clock, ground
station) stand on it and on `wire` and import nothing of each other; the engine stands on the
shells, and only the commands in `launcher/` on top import it. Walks every import statement of
the tree (function-level ones included), and holds the size rules: no import circle, no module
over 700 lines, no function over 100 (compiled kernels aside), one writer of a run directory,
the zenoh key space spelled in `wire/` only."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = {"formation_core", "wire", "vehicle_sim", "onboard", "clock", "gcs", "engine",
           "launcher", "formation_sitl_cli"}
SHELLS = ("vehicle_sim", "onboard", "clock", "gcs")
# what the pure core must never touch: sockets, transports, codecs, clocks, processes
IMPURE = {"socket", "select", "selectors", "zenoh", "pymavlink", "time", "subprocess",
          "threading", "asyncio", "multiprocessing", "signal"}
SOURCE_DIRS = ("formation_core", "wire", "vehicle_sim", "onboard", "clock", "gcs", "engine",
               "launcher", "benchmarks", "docker", "scenarios")
MAX_MODULE_LINES = 700
MAX_FUNCTION_LINES = 100
RUN_FILES = {"report.json", "trajectories.npz", "scenario.toml", "provenance.json", "run.mcap"}
RUN_DIR_WRITER = "wire/rundir.py"


def sources() -> Iterator[Path]:
    yield ROOT / "formation_sitl_cli.py"
    for d in SOURCE_DIRS:
        yield from sorted((ROOT / d).rglob("*.py"))


def tree_of(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


def imports_of(package: str) -> dict[str, set[str]]:
    """{file: top-level modules it imports}."""
    out: dict[str, set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        names: set[str] = set()
        for node in ast.walk(tree_of(path)):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        out[rel(path)] = names
    return out


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def module_graph() -> dict[str, set[str]]:
    """{project module: project modules it imports}, `from pkg import name` resolved to the
    submodule `pkg.name` where that is a module."""
    paths = [p for p in sources() if p.parts[len(ROOT.parts)] in PROJECT
             or p.name == "formation_sitl_cli.py"]
    mods = {module_name(p): p for p in paths}
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(tree_of(path)):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name in mods)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in mods:
                subs = {f"{node.module}.{a.name}" for a in node.names} & mods.keys()
                deps.update(subs or {node.module})
        graph[name] = deps - {name}
    return graph


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of the graph, or None."""
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        stack.append(node)
        for dep in sorted(graph.get(node, ())):
            if colour.get(dep) == 1:
                return [*stack[stack.index(dep):], dep]
            if dep not in colour and (found := visit(dep)):
                return found
        stack.pop()
        colour[node] = 2
        return None

    for node in sorted(graph):
        if node not in colour and (found := visit(node)):
            return found
    return None


def test_formation_core_imports_no_shell_and_no_io() -> None:
    for path, names in imports_of("formation_core").items():
        assert not (names & (PROJECT - {"formation_core"})), (path, names & PROJECT)
        assert not (names & IMPURE), (path, names & IMPURE)


def test_wire_stands_on_the_core_only() -> None:
    for path, names in imports_of("wire").items():
        assert names & PROJECT <= {"wire", "formation_core"}, (path, names & PROJECT)


@pytest.mark.parametrize("shell", SHELLS)
def test_a_shell_imports_no_other_shell_nor_the_engine(shell: str) -> None:
    allowed = {shell, "wire", "formation_core"}
    for path, names in imports_of(shell).items():
        assert names & PROJECT <= allowed, (path, (names & PROJECT) - allowed)


def test_the_engine_stands_below_the_commands() -> None:
    for path, names in imports_of("engine").items():
        assert "launcher" not in names and "formation_sitl_cli" not in names, path


def test_the_walk_sees_the_imports_it_judges() -> None:
    # the commands start every shell: if the walk saw nothing there, it would see nothing
    seen = set().union(*imports_of("launcher").values(), *imports_of("engine").values())
    assert {"onboard", "vehicle_sim", "clock", "gcs", "wire", "formation_core",
            "engine"} <= seen


def test_no_import_circle() -> None:
    graph = module_graph()
    assert len(graph) > 50 and sum(map(len, graph.values())) > 100  # the walk saw the house
    assert cycle(graph) is None, " -> ".join(cycle(graph) or [])


def test_cycle_finds_a_circle() -> None:
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert cycle({"a": {"b"}, "b": set()}) is None


def test_no_module_over_the_limit() -> None:
    long = {rel(p): n for p in sources()
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES}
    assert not long, long


def _compiled(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    return any("njit" in ast.unparse(d) or "numba.jit" in ast.unparse(d)
               for d in fn.decorator_list)


def test_no_function_over_the_limit() -> None:
    long = {}
    for path in sources():
        for node in ast.walk(tree_of(path)):
            if (isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
                    and not _compiled(node)
                    and (n := node.end_lineno - node.lineno + 1) > MAX_FUNCTION_LINES):
                long[f"{rel(path)}:{node.name}"] = n
    assert not long, long


def _definitions(name: str) -> list[str]:
    return [rel(p) for p in sources() for node in ast.walk(tree_of(p))
            if isinstance(node, ast.FunctionDef) and node.name == name]


def test_one_timeline_and_one_agreement() -> None:
    for name in ("formation_timeline", "views_agree", "agreement_report"):
        assert _definitions(name) == ["formation_core/metrics.py"], name


def _writes_run_file(source: str, name: str) -> list[str]:
    """The lines of `source` that write a run directory's file by its name."""
    hits = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
        if called not in {"write_text", "write_bytes", "open", "copyfile", "copy", "savez",
                        "savez_compressed", "save_record", "dump"}:
            continue
        consts = {c.value for c in ast.walk(node) if isinstance(c, ast.Constant)}
        if consts & RUN_FILES:
            hits.append(f"{name}:{node.lineno}")
    return hits


def test_one_writer_of_a_run_directory() -> None:
    writers = [hit for p in sources() if rel(p) != RUN_DIR_WRITER
               for hit in _writes_run_file(p.read_text(encoding="utf-8"), rel(p))]
    assert not writers, writers
    # the check sees a write where one is made
    for line in ('(out / "report.json").write_text(text)', 'save_record(r, d / "trajectories.npz")',
                 'shutil.copyfile(src, out / "scenario.toml")'):
        assert _writes_run_file(line + "\n", "x") == ["x:1"], line


def _key_literals(source: str, name: str) -> list[str]:
    """Where `source` spells a key of the `formation/...` space (a string or an f-string)."""
    hits = []
    for node in ast.walk(ast.parse(source)):
        text = None
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            text = node.value
        elif isinstance(node, ast.JoinedStr) and node.values and isinstance(
                node.values[0], ast.Constant):
            text = str(node.values[0].value)
        if text is not None and text.startswith("formation/"):
            hits.append(f"{name}:{node.lineno}")
    return hits


def test_the_zenoh_key_space_is_spelled_in_wire_only() -> None:
    outside = [h for p in sources() if not rel(p).startswith("wire/")
               for h in _key_literals(p.read_text(encoding="utf-8"), rel(p))]
    assert not outside, outside
    # the check sees a key where one is spelled
    assert _key_literals('k = f"formation/{fid}/uav/{i}/plan"\n', "x")
    assert _key_literals('"""formation/<fid>/uav/<id>/plan, a docstring"""\n', "x")


def test_the_plan_codec_is_a_wire_contract() -> None:
    for name in ("encode_plan", "decode_plan"):
        where = _definitions(name)
        assert where and all(w.startswith("wire/") for w in where), (name, where)
