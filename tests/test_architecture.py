"""The import rules of docs/architecture.md, checked on the source: imports run one way.

Every import counts (top level, inside functions, under TYPE_CHECKING): a function-level
import is still a dependency, only a later one."""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "formflight"

#: the layers (docs/architecture.md): a package's modules may import only from the layers
#: its rules allow; the foundation (layouts, records, logs, the compile cache, errors, the
#: console) sits below everything, the CLI above everything
FOUNDATION = {
    "layout",
    "command",
    "events",
    "log",
    "errors",
    "ui",
    "_jit",
    "_numba_passes",
    "aot",
    "aot_build",
    "textfmt",
    "cache",
    "precompile",
    "realtime",
    "clock",
}


def _in(package: str) -> set[str]:
    return {m for m in GRAPH if m == package or m.startswith(package + ".")}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """The formflight modules ``path`` imports (names relative to the package)."""
    name = _module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("formflight"):
                continue
            for alias in node.names:  # `from . import cache` imports a module
                sub = f"{mod}.{alias.name}"
                out.add(sub if (SRC.parent / Path(*sub.split("."))).with_suffix(".py").exists() else mod)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("formflight")}
    return {m.removeprefix("formflight.").removeprefix("formflight") or "__init__" for m in out} - {
        name.removeprefix("formflight.")
    }


GRAPH = {
    _module_name(p).removeprefix("formflight.").removeprefix("formflight") or "__init__": _imports(p)
    for p in sorted(SRC.rglob("*.py"))
}


def _reachable(start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for dep in GRAPH.get(todo.pop(), ()):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


VEHICLE, GROUND_LAW, WORLDS, STUDIES, INTERFACES = (
    _in(p) for p in ("vehicle", "ground", "worlds", "studies", "interfaces")
)


def test_the_graph_sees_the_package():
    assert {
        "worlds.sim",
        "worlds.loop",
        "worlds.station",
        "ground.mission",
        "interfaces.link.mavlink",
    } <= set(GRAPH)
    assert "worlds.packing" in GRAPH["worlds.station"] and "worlds.loop" in GRAPH["worlds.sim"]
    assert "worlds.station.tick" in GRAPH  # the station is a package of its own parts
    assert {"vehicle.airframe", "vehicle.dynamics", "vehicle.autopilot"} <= VEHICLE
    top = {m for m in GRAPH if "." not in m} - {
        "__init__",
        "vehicle",
        "ground",
        "worlds",
        "studies",
        "interfaces",
    }
    assert top == FOUNDATION | {"scenario", "cli"}, "a module outside the packages that is not foundation"


def test_no_import_circle():
    for mod in GRAPH:
        assert mod not in _reachable(mod), f"{mod} imports itself through {sorted(_reachable(mod))}"


@pytest.mark.parametrize("mod", sorted(VEHICLE))
def test_the_vehicle_side_does_not_import_the_ground_side(mod):
    assert not _reachable(mod) & (GROUND_LAW | WORLDS | STUDIES | {"scenario"}), sorted(_reachable(mod))


@pytest.mark.parametrize("mod", sorted(GROUND_LAW))
def test_the_ground_law_imports_no_world_and_no_study(mod):
    assert not _reachable(mod) & (WORLDS | STUDIES | {"scenario"}), sorted(_reachable(mod))


def test_the_station_does_not_load_the_simulator():
    # what every world packs and builds from, and the station's own end of flight
    shared = {"worlds", "worlds.packing", "worlds.state", "worlds.landing", *_in("worlds.station")}
    assert not _reachable("worlds.station") & ((WORLDS - shared) | STUDIES), sorted(
        _reachable("worlds.station")
    )


@pytest.mark.parametrize("mod", sorted(INTERFACES))
def test_interfaces_import_no_world_no_law_and_no_study(mod):
    assert not _reachable(mod) & (WORLDS | GROUND_LAW | STUDIES | {"scenario"}), sorted(_reachable(mod))


@pytest.mark.parametrize("mod", sorted(STUDIES))
def test_studies_run_no_lab(mod):
    assert not _reachable(mod) & {"worlds.station", *_in("worlds.sitl")}, sorted(_reachable(mod))


@pytest.mark.parametrize("mod", sorted(FOUNDATION))
def test_the_foundation_imports_only_the_foundation(mod):
    assert _reachable(mod) <= FOUNDATION | {"__init__"}, sorted(_reachable(mod))


def test_the_scenario_reaches_no_world_and_no_study():
    assert not _reachable("scenario") & (WORLDS | STUDIES), sorted(_reachable("scenario"))


def test_nothing_imports_the_cli():
    assert not [m for m, deps in GRAPH.items() if "cli" in deps]


def test_the_compile_machinery_imports_nothing_it_compiles():
    """The helper process's module and the ahead-of-time module's loader name what they
    compile or load (strings), so that importing them imports no kernel (and no numba)."""
    assert _reachable("precompile") <= {"cache", "aot", "__init__"}
    assert _reachable("aot") <= {"cache", "__init__"}
