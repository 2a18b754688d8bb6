"""Which layers a module pulls in, at load time and at run time.

The layers, bottom up: ``errors``, ``vocab``, ``subgoal``, ``ros_io`` ...; ``alfred`` (ALFRED's data and the
simulated world); ``model``; ``streaming`` and ``planning_session``; ``evaluation``; ``training``;
``closed_loop`` (a planner driving the simulated world); ``commands``. The nodes stand beside ``commands``
and run without the training code; the model runs without the ALFRED data code.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hapfi_ros.paths import find_shipped_path

from .ros_helpers import DOMAINS, ros_env

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "hapfi_ros"

#: Module -> package prefixes that importing it must not load.
FORBIDDEN = {
    "hapfi_ros.nodes.planner": ("hapfi_ros.training",),
    "hapfi_ros.nodes.alfred_player": ("hapfi_ros.training",),
    "hapfi_ros.nodes.alfred_sim": ("hapfi_ros.training", "hapfi_ros.commands"),
    "hapfi_ros.streaming": ("hapfi_ros.training", "hapfi_ros.alfred"),
    "hapfi_ros.evaluation.metrics": ("hapfi_ros.training",),
    "hapfi_ros.evaluation.outcomes": ("hapfi_ros.training",),
    "hapfi_ros.evaluation.recording": ("hapfi_ros.training",),
    "hapfi_ros.model.checkpoint": ("hapfi_ros.training", "hapfi_ros.alfred", "hapfi_ros.evaluation"),
    "hapfi_ros.alfred.executor": ("hapfi_ros.model", "hapfi_ros.streaming", "hapfi_ros.training", "torch"),
}

#: Folder of the package -> modules that no import statement in its files may name, wherever it stands
#: (at the top or inside a function).
NEVER_IMPORTED = {
    "alfred": ("hapfi_ros.model", "hapfi_ros.streaming", "hapfi_ros.training", "hapfi_ros.closed_loop",
               "hapfi_ros.commands"),
    "nodes": ("hapfi_ros.training", "hapfi_ros.commands"),
}


def imported_modules(source: str, package: str) -> list[tuple[int, str]]:
    """(line, module) of every import statement in ``source``, a module of ``package`` (relative imports
    resolved; ``from package import name`` gives ``package.name``)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            parts = package.split(".")
            base = ".".join(parts[:len(parts) - node.level + 1]) if node.level else ""
            module = ".".join(filter(None, [base, node.module]))
            found += [(node.lineno, f"{module}.{alias.name}") for alias in node.names]
    return found


def loaded_by(code: str, prefixes: tuple[str, ...], env: dict[str, str] | None = None) -> list[str]:
    """The modules under ``prefixes`` that a fresh interpreter has loaded after running ``code``."""
    check = f"\nimport sys\nprint('\\n'.join(sorted(m for m in sys.modules if m.startswith({prefixes!r}))))"
    result = subprocess.run([sys.executable, "-c", code + check], capture_output=True, text=True, timeout=180,
                            cwd=ROOT, env={"OMP_NUM_THREADS": "1", **(env or os.environ)})
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout.split("\n__loaded__\n")[-1].split()


@pytest.mark.parametrize("module", sorted(FORBIDDEN))
def test_importing_a_module_does_not_load_the_layers_above_it(module: str) -> None:
    loaded = loaded_by(f"import importlib; importlib.import_module({module!r}); print('\\n__loaded__')",
                       FORBIDDEN[module])
    assert not loaded, f"importing {module} loads {loaded}"


@pytest.mark.parametrize("folder", sorted(NEVER_IMPORTED))
def test_no_import_statement_reaches_a_layer_above(folder: str) -> None:
    """Static, over every import statement (function-local ones too): what runs later is covered as well."""
    prefixes = NEVER_IMPORTED[folder]
    wrong = [f"{path.relative_to(ROOT)}:{line} imports {module}"
             for path in sorted((PACKAGE / folder).rglob("*.py"))
             for line, module in imported_modules(path.read_text(), f"hapfi_ros.{folder}")
             if any(module == prefix or module.startswith(prefix + ".") for prefix in prefixes)]
    assert not wrong


def test_the_static_check_sees_function_local_and_relative_imports() -> None:
    source = "import numpy\ndef f():\n    from hapfi_ros.model import checkpoint\n    from ..streaming import x\n"
    assert imported_modules(source, "hapfi_ros.alfred") == [
        (1, "numpy"), (3, "hapfi_ros.model.checkpoint"), (4, "hapfi_ros.streaming.x")]


def test_alfred_sim_runs_its_episodes_without_the_training_code() -> None:
    """Run time: ``alfred_sim``'s own start-up (argument parsing, the episodes of a shipped bag, their
    simulated worlds), then each episode executed to its end as the node executes the planner's
    sub-goals; only ROS is left out (``drive`` replaced)."""
    bag = sorted(path for path in find_shipped_path("bags").iterdir() if path.is_dir())[0]
    code = f"""
from hapfi_ros.nodes import alfred_sim
from hapfi_ros.subgoal import SubGoal

def run_without_ros(name, args, make_node, runs, timeout_s):
    for run in runs:
        while not run.done:
            run.observation()
            plan = run.episode.subgoals
            run.execute(plan[run.steps] if run.steps < len(plan) else SubGoal("Stop"))
        print(run.outcome()["success"])
    return 0

alfred_sim.drive = run_without_ros
assert alfred_sim.main(["alfred_sim", "--episode", {str(bag)!r}, "--failure-rate", "1"]) == 0
print("\\n__loaded__")
"""
    assert loaded_by(code, ("hapfi_ros.training", "hapfi_ros.commands", "hapfi_ros.closed_loop")) == []


def test_the_configured_planner_node_runs_without_the_training_code(tmp_path: Path) -> None:
    """Run time: the planner node started (autostart: configured with the shipped checkpoint, active)."""
    code = """
import rclpy
from hapfi_ros.nodes.planner import PlannerNode

rclpy.init()
node = PlannerNode()
assert node.session is not None, "not configured"
node.destroy_node()
rclpy.try_shutdown()
print("\\n__loaded__")
"""
    assert loaded_by(code, ("hapfi_ros.training", "hapfi_ros.commands", "hapfi_ros.closed_loop"),
                     ros_env(tmp_path, next(DOMAINS))) == []


def test_invalid_input_is_imported_from_errors_only() -> None:
    """One way to name it: every module imports ``InvalidInput`` from ``hapfi_ros.errors``."""
    wrong = []
    for folder in ("hapfi_ros", "test", "benchmarks"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if (isinstance(node, ast.ImportFrom) and node.module != "hapfi_ros.errors"
                        and any(alias.name == "InvalidInput" for alias in node.names)):
                    wrong.append(f"{path.relative_to(ROOT)}:{node.lineno} from {node.module}")
    assert not wrong
