"""The layout, as issue 12 states it: no module over 400 lines and every line within 120
characters (so the first rule is not met by packing), in the library, the studies, the
benchmarks and the tests alike; ``rollout`` a short function that wires the stages, ``config``
a leaf, and no string comparison in the code that runs under jit. Source checks only: no JAX
program is compiled here. Each fails on the code that a change could bring back (a module grown
past 400 lines, a stage inlined in rollout, a string tested in a stage)."""
import ast
import inspect
import pathlib

import exjax
from exjax import loop

LIB = pathlib.Path(exjax.__file__).parent
ROOT = LIB.parent
TRACED = ("plant", "estimator", "observer", "control", "monitor", "loop", "sets", "dynamics", "soil", "kinematics",
          "eta_period", "records", "rfunctions")  # modules whose functions run under jit


def _modules():
    return sorted(p for d in ("exjax", "studies", "benchmarks", "tests") for p in (ROOT / d).glob("*.py"))


def test_no_module_over_400_lines_nor_any_line_over_120_characters():
    mods = _modules()
    assert len({p.parent.name for p in mods}) == 4, "the layout check lost a folder"
    long = {str(p.relative_to(ROOT)): n for p in mods if (n := len(p.read_text().splitlines())) > 400}
    assert not long, f"modules over 400 lines: {long}"
    wide = [f"{p.relative_to(ROOT)}:{i}" for p in mods for i, line in enumerate(p.read_text().splitlines(), 1)
            if len(line) > 120]
    assert not wide, f"lines over 120 characters: {wide}"


def test_rollout_only_wires_the_stages():
    src = inspect.getsource(loop.rollout)
    assert len(src.splitlines()) <= 60
    # the period's stages are calls, each named once, not inlined code
    for stage in ("measure(", "ctrl.estimate(", "ctrl.command(", "inner_period(", "close_period(", "mon.record("):
        assert src.count(stage) == 1, stage


def test_config_is_a_leaf():
    for name in ("config.py", "config_fields.py"):
        tree = ast.parse((LIB / name).read_text())
        mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        assert not {m for m in mods if m.split(".")[0] == "exjax"}, (name, mods)


def test_no_string_comparison_in_traced_code():
    found = []
    for name in TRACED:
        for node in ast.walk(ast.parse((LIB / f"{name}.py").read_text())):
            if isinstance(node, ast.Compare) and any(isinstance(o, ast.Constant) and isinstance(o.value, str)
                                                     for o in [node.left, *node.comparators]):
                found.append(f"{name}.py:{node.lineno}: {ast.unparse(node)}")
    assert not found, found
