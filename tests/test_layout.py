"""Data flows one way (docs/training.md, "Where the code lives"): the runners are reached only
through modem.entry, and nothing imports a layer above its own. Every import is counted,
including those inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "modem"

# each module's layer: a module may import its own layer and the layers below it
LAYERS = {
    "modem.errors": 0,
    "modem.suites": 0,
    "modem.config": 1,
    "modem.envs": 2,
    "modem.demos": 3,
    "modem.agent": 3,
    "modem.runlog": 4,
    "modem.budget": 4,
    "modem.runner": 5,
    "modem.progress": 4,
    "modem.trainer": 6,
    "modem.baselines": 6,
    "modem.entry": 7,
    "modem.report": 7,
    "modem.diagnose": 7,
    "modem.sweep": 8,
    "modem.cli": 9,
}
# the one exception: the config check reads a frozen encoder's weights file (encoder=frozen:
# <path>) so that a bad file fails before any work, sweeps included; nothing else of the agent
ALLOWED_UPWARD = {("modem.config.train", "modem.agent.pretrained")}


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """The modem modules ``path`` imports (absolute imports; the project uses no relative ones)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("modem")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("modem"):
            assert node.level == 0, f"{path}: relative import"
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


def layer(name: str) -> int | None:
    best = None
    for prefix, value in LAYERS.items():
        if (name == prefix or name.startswith(prefix + ".")) and (
            best is None or len(prefix) > len(best[0])
        ):
            best = (prefix, value)
    return None if best is None else best[1]


MODULES = sorted(SRC.rglob("*.py"))


def test_every_module_has_a_layer():
    missing = [module_name(p) for p in MODULES if layer(module_name(p)) is None]
    missing = [m for m in missing if m != "modem"]
    assert not missing, f"add these modules to LAYERS: {missing}"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: module_name(p))
def test_no_module_imports_a_layer_above_its_own(path):
    name = module_name(path)
    own = layer(name)
    if own is None:
        return
    upward = sorted(
        m
        for m in imports(path)
        if (layer(m) or 0) > own
        and not any(name == a and (m == b or m.startswith(b + ".")) for a, b in ALLOWED_UPWARD)
    )
    assert not upward, f"{name} (layer {own}) imports {upward}"


def test_only_the_entry_module_reaches_the_runners():
    reaching = set()
    for path in MODULES:
        name = module_name(path)
        if name.startswith(("modem.trainer", "modem.baselines")):
            continue
        if any(m.startswith(("modem.trainer", "modem.baselines")) for m in imports(path)):
            reaching.add(name)
    assert reaching == {"modem.entry"}
