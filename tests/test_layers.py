"""The layers: the import graph of the project's modules is a DAG whose arrows point down, the
pure cores import nothing of the project outside themselves, no project import hides inside a
function, the wire constants the cores cannot import are the DBC's, and the firmware process
never loads scipy or osqp.

    top       hil (runners, records, figures, CLI)
    tools     tools (gain tables, Kalman design, the OSQP yardstick and its host node)
    nodes     firmware.image/node/deploy, plant_emulator.setup/node/board (load what is flashed; shells)
    bus       hil.bus (DBC, codec, bus configuration and server, node shell), hil.pms5005
    common    hil.errors, hil.files, hil.helpformat
    cores     firmware core | plant model (each imports only itself)
"""
from __future__ import annotations

import ast
import hashlib
from pathlib import Path

import pytest

from firmware import node as firmware_node
from firmware.config import MODE_CURRENT, MODE_VOLTAGE
from firmware.supervisor import FAULT_SIGNALS
from hil.bus import wire
from hil.flash import scenario_image
from hil.runner import HilOptions, run_hil
from hil.scenario import make_scenario
from plant_emulator import driver
from plant_emulator import node as plant_node

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware", "plant_emulator", "hil", "tools")
LAYERS = ("cores", "common", "bus", "nodes", "tools", "top")
NODE_MODULES = {"firmware.image", "firmware.node", "firmware.deploy", "firmware.__main__",
                "plant_emulator.setup", "plant_emulator.node", "plant_emulator.board", "plant_emulator.__main__"}


def layer_of(module: str) -> str:
    package = module.split(".")[0]
    if module in NODE_MODULES:
        return "nodes"
    if package in ("firmware", "plant_emulator"):
        return "cores"
    if package == "tools":
        return "tools"
    if module in ("hil.errors", "hil.files", "hil.helpformat"):
        return "common"
    if module.split(".")[:2] in (["hil", "bus"], ["hil", "pms5005"]):
        return "bus"
    return "top"


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_imports(tree: ast.Module, module: str, is_package: bool, root: Path):
    """(imported project module, line, at module level?) of every import in a module."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    module_level = set(map(id, tree.body))

    def top_level(node):
        return id(node) in module_level

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            # `from pkg import mod` imports the module pkg.mod when it exists.
            names = []
            for a in node.names:
                sub = root / Path(*f"{prefix}.{a.name}".split("."))
                names.append(f"{prefix}.{a.name}" if sub.with_suffix(".py").exists() or sub.is_dir() else prefix)
        else:
            continue
        for name in names:
            if name.split(".")[0] in PACKAGES:
                found.append((name, node.lineno, top_level(node)))
    return found


def import_graph(root: Path = ROOT):
    graph, inline = {}, []
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            module = module_name(path, root)
            tree = ast.parse(path.read_text(), str(path))
            edges = set()
            for target, line, at_top in project_imports(tree, module, path.name == "__init__.py", root):
                if not at_top:
                    inline.append(f"{module}:{line} imports {target} inside a function")
                if target != module:
                    edges.add((target, line))
            graph[module] = edges
    return graph, inline


def violations(graph) -> list[str]:
    """Every arrow that runs up a layer or crosses between the two cores or the two nodes."""
    out = []
    for src, edges in graph.items():
        for dst, line in edges:
            ls, ld = LAYERS.index(layer_of(src)), LAYERS.index(layer_of(dst))
            same_package = src.split(".")[0] == dst.split(".")[0]
            if ld > ls:
                out.append(f"{src}:{line} ({layer_of(src)}) imports {dst} ({layer_of(dst)}): upward")
            elif layer_of(src) == "cores" and not same_package:
                out.append(f"{src}:{line} (a pure core) imports {dst}, outside itself")
            elif layer_of(src) == layer_of(dst) == "nodes" and not same_package:
                out.append(f"{src}:{line} imports the other node {dst}")
    return out


def cycles(graph) -> list[list[str]]:
    """Import cycles between modules (each found once, from its first module)."""
    modules = {m: {d for d, _ in e if d in graph} for m, e in graph.items()}
    found, state = [], {}

    def visit(m, path):
        state[m] = 1
        for d in sorted(modules[m]):
            if state.get(d) == 1:
                found.append(path[path.index(d):] + [d])
            elif d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in sorted(modules):
        if m not in state:
            visit(m, [m])
    return found


def test_import_graph_has_no_upward_arrow_and_no_cycle():
    graph, inline = import_graph()
    assert len(graph) > 40                      # it read the project, not an empty folder
    assert {layer_of(m) for m in graph} == set(LAYERS)
    assert violations(graph) == []
    assert cycles(graph) == []
    assert inline == []


def test_the_check_sees_an_upward_import_a_cycle_and_an_inline_import(tmp_path):
    """The checks above can fail: a copy of the tree with one upward import, one cycle and one
    import inside a function is caught on all three."""
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            dest = tmp_path / path.relative_to(ROOT)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_text(path.read_text())
    core = tmp_path / "firmware" / "pid.py"
    core.write_text(core.read_text() + "\nfrom hil.scenario import Scenario\n")
    fp = tmp_path / "firmware" / "fixedpoint.py"
    fp.write_text(fp.read_text() + "\nfrom . import pid\n")
    record = tmp_path / "hil" / "record.py"
    record.write_text(record.read_text() + "\n\ndef late():\n    from hil import scenario\n    return scenario\n")
    graph, inline = import_graph(tmp_path)
    bad = violations(graph)
    assert any(v.startswith("firmware.pid:") and "upward" in v for v in bad), bad
    assert any("firmware.fixedpoint" in c and "firmware.pid" in c for c in cycles(graph))
    assert any(i.startswith("hil.record:") for i in inline), inline


def test_the_cores_format_names_are_the_images():
    """The Kalman constants' format: the pure core keeps its own copy of the image's name."""
    from firmware import image, kalman
    assert kalman.FORMAT == image.KALMAN_FORMAT


def test_mode_constants_are_the_dbc_value_table():
    """The cores cannot import the DBC: their copies of the command modes are tied to it here."""
    assert wire.choices("MotorCmdLeft", "Mode") == wire.choices("MotorCmdRight", "Mode")
    assert wire.MODES == {"VOLTAGE": MODE_VOLTAGE, "CURRENT": MODE_CURRENT}
    assert (driver.VOLTAGE_MODE, driver.CURRENT_MODE) == (wire.MODES["VOLTAGE"], wire.MODES["CURRENT"])
    # The shells' states and error bits are read from the DBC, not retyped.
    assert (wire.FW_IDLE, wire.FW_RUNNING, wire.FW_FAULT, wire.FW_DONE) == (0, 1, 2, 3)
    assert wire.error_signals("FirmwareStatus") == ("ErrStaleFeedback", "ErrDeadlineMiss", "ErrBadFeedback",
                                                    *(name for _, name in FAULT_SIGNALS))
    ages = {"OLDER": firmware_node.AGE_OLDER, "COASTED": firmware_node.COASTED}
    assert wire.choices("CurrentFeedback", "AppliedAgeLeft") == ages == {
        "OLDER": plant_node.AGE_OLDER, "COASTED": plant_node.COASTED}
    assert wire.choices("CurrentFeedback", "AppliedAgeRight") == ages
    assert wire.error_signals("PlantStatus") == ("ErrWatchdog", "ErrBadCommand", "ErrOverrun", "ErrLateCommand")


@pytest.mark.hil
@pytest.mark.timeout(120)
def test_firmware_process_loads_neither_scipy_nor_osqp(bus_server, tmp_path):
    """A lockstep HIL run of dmc-voltage (gain table, terrain map, Kalman constants): the
    firmware process reports the packages it loaded, and scipy and osqp are not among them;
    mpc-qp's host node does load them (so the report is real)."""
    res = run_hil(make_scenario("dmc-voltage", duration=0.5), HilOptions(bus=bus_server.config),
                  workdir=tmp_path / "dmc")
    loaded = set(res.hil["firmware"]["packages"])
    assert {"firmware", "hil", "can", "cantools"} <= loaded
    assert not loaded & {"scipy", "osqp", "tools", "plant_emulator", "matplotlib", "filterpy"}, loaded
    image = scenario_image(make_scenario("dmc-voltage"))
    assert res.hil["image_sha256"] == {
        part: hashlib.sha256(image[f"{part}.json"]).hexdigest()
        for part in ("config", "gains", "terrain_map", "kalman")}
    host = run_hil(make_scenario("mpc-qp", duration=0.2), HilOptions(bus=bus_server.config),
                   workdir=tmp_path / "mpc")
    assert {"scipy", "osqp"} <= set(host.hil["firmware"]["packages"])
