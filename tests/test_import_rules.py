"""The rooms of the tree and who may import whom (../shared/spec/architecture.md, "Layout").

Walks every module's imports (top-level and inside functions, relative ones resolved) with ``ast``
and fails naming the module, the line and the forbidden import. The rules are the ones the rooms'
``__init__`` docstrings state:

- ``protocol`` imports neither ``controller`` nor ``winch_emulator``;
- ``winch_emulator`` never imports ``controller``; ``controller`` imports ``winch_emulator`` only in
  ``controller.commands`` (the command-line compositions of the embedded rig and the studies' plant);
- ``controller.mechanics`` imports nothing else of ``controller``;
- ``controller.loop`` imports ``controller.mechanics`` (and itself) only;
- ``controller.service`` (the service above the loop) imports mechanics and loop, and its codec
  imports nothing of the controller (a client needs only it);
- ``controller.viewer`` (the Foxglove gateway) imports loop, mechanics and the service's codec;
- ``controller.offline``, ``controller.deploy`` import mechanics and loop; ``controller.report``
  imports loop (the record layouts) and mechanics; none of them imports ``commands``;
- at the top of ``controller/`` only ``__init__.py``, ``__main__.py`` and ``cli.py``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# room -> the controller rooms it may import (itself always allowed)
ALLOWED = {
    "controller.mechanics": set(),
    "controller.loop": {"controller.mechanics"},
    "controller.offline": {"controller.mechanics", "controller.loop"},
    "controller.deploy": {"controller.mechanics", "controller.loop"},
    "controller.report": {"controller.mechanics", "controller.loop"},
    "controller.service": {"controller.mechanics", "controller.loop"},
    # the viewer gateway: the channels and message builders (controller.loop.foxglove) and the catenary;
    # of the service its codec only (the wire format; tests/test_viewer.py holds it to that)
    "controller.viewer": {"controller.mechanics", "controller.loop", "controller.service"},
    # (the viewer: serve --foxglove and service install --foxglove check its listen address)
    "controller.commands": {"controller.mechanics", "controller.loop", "controller.offline", "controller.deploy",
                            "controller.report", "controller.service", "controller.viewer", "controller.cli"},
    "controller.cli": {"controller.commands"},
    "controller.__main__": {"controller.cli"},
    "controller": set(),
}
ROOMS = [r for r in ALLOWED if r != "controller"]


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in the file, relative ones resolved."""
    mod = module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if node.module is None or node.level:
                # "from . import x" names submodules too
                out += [(node.lineno, f"{target}.{a.name}") for a in node.names]
            out.append((node.lineno, target))
    return out


def room_of(name: str) -> str:
    """The room a module belongs to: the longest ALLOWED key that prefixes it."""
    best = ""
    for r in ALLOWED:
        if (name == r or name.startswith(r + ".")) and len(r) > len(best):
            best = r
    return best


def violations(files: list[Path]) -> list[str]:
    bad: list[str] = []
    for f in files:
        mod = module_name(f)
        top = mod.split(".")[0]
        for line, target in imports_of(f):
            ttop = target.split(".")[0]
            where = f"{f.relative_to(ROOT)}:{line} imports {target}"
            if top == "protocol" and ttop in ("controller", "winch_emulator"):
                bad.append(where + " (protocol imports neither side)")
            elif top == "winch_emulator" and ttop == "controller":
                bad.append(where + " (the emulator never imports the controller)")
            elif top == "controller":
                src = room_of(mod)
                if ttop == "winch_emulator" and src != "controller.commands":
                    bad.append(where + " (only controller.commands may compose the emulator)")
                elif ttop == "controller":
                    dst = room_of(target)
                    if dst and dst != src and dst != "controller" and dst not in ALLOWED[src]:
                        bad.append(where + f" ({src} may import only {sorted(ALLOWED[src]) or 'itself'})")
    return bad


def source_files() -> list[Path]:
    return sorted(p for top in ("controller", "winch_emulator", "protocol") for p in (ROOT / top).rglob("*.py"))


def test_rooms_exist_and_top_level_is_only_the_entry_point():
    top = sorted(p.name for p in (ROOT / "controller").glob("*.py"))
    assert top == ["__init__.py", "__main__.py", "cli.py"], top
    for room in ROOMS:
        if room.count(".") == 1 and room.split(".")[1] not in ("cli", "__main__"):
            init = ROOT / room.replace(".", "/") / "__init__.py"
            assert init.is_file(), init
            assert "May import" in (ast.get_docstring(ast.parse(init.read_text())) or "") or room in (
                "controller.commands", "controller.report"), f"{init} does not state its import rule"


def test_no_room_imports_one_it_may_not():
    bad = violations(source_files())
    assert not bad, "\n".join(bad)


def test_the_rule_catches_a_wrong_import(tmp_path):
    """A mechanics module importing the loop is caught (the check can fail)."""
    fake_root = tmp_path
    (fake_root / "controller" / "mechanics").mkdir(parents=True)
    bad_mod = fake_root / "controller" / "mechanics" / "wrong.py"
    bad_mod.write_text("from controller.loop.cycle import ControlCycle\nfrom ..loop import clock\n")
    global ROOT
    saved, ROOT = ROOT, fake_root
    try:
        bad = violations([bad_mod])
    finally:
        ROOT = saved
    assert len(bad) == 3, bad  # controller.loop.cycle, controller.loop, controller.loop.clock


@pytest.mark.parametrize("name,expected", [("controller.mechanics.ipk", "controller.mechanics"),
                                           ("controller.loop", "controller.loop"),
                                           ("controller.cli", "controller.cli")])
def test_room_of(name, expected):
    assert room_of(name) == expected


def test_the_service_codec_imports_nothing_of_the_controller():
    """A client (cablebot ctl, a viewer gateway) needs only the codec: it must stay free of the loop."""
    codec = ROOT / "controller" / "service" / "codec.py"
    assert [t for _line, t in imports_of(codec) if t.split(".")[0] in ("controller", "winch_emulator", "numpy")] == []


def test_the_loop_may_not_import_the_service(tmp_path):
    """The arrows point down: a loop module importing the service room is caught."""
    (tmp_path / "controller" / "loop").mkdir(parents=True)
    bad_mod = tmp_path / "controller" / "loop" / "wrong.py"
    bad_mod.write_text("from controller.service.jobs import ServiceLoop\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        bad = violations([bad_mod])
    finally:
        ROOT = saved
    assert bad and "controller.loop may import only" in bad[0]
