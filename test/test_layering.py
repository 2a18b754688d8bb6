"""Which layers a module pulls in: the nodes, the streaming planner and the evaluation package run without
the training code, and the model without the ALFRED data code."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

#: Module -> package prefixes that importing it must not load.
FORBIDDEN = {
    "hapfi_ros.nodes.planner": ("hapfi_ros.training",),
    "hapfi_ros.nodes.alfred_player": ("hapfi_ros.training",),
    "hapfi_ros.nodes.alfred_sim": ("hapfi_ros.training",),
    "hapfi_ros.streaming": ("hapfi_ros.training", "hapfi_ros.alfred"),
    "hapfi_ros.evaluation.metrics": ("hapfi_ros.training",),
    "hapfi_ros.evaluation.outcomes": ("hapfi_ros.training",),
    "hapfi_ros.evaluation.recording": ("hapfi_ros.training",),
    "hapfi_ros.model": ("hapfi_ros.training", "hapfi_ros.alfred", "hapfi_ros.evaluation"),
}


@pytest.mark.parametrize("module", sorted(FORBIDDEN))
def test_importing_a_module_does_not_load_the_layers_above_it(module: str) -> None:
    prefixes = FORBIDDEN[module]
    code = (f"import sys, importlib; importlib.import_module({module!r}); "
            f"print('\\n'.join(sorted(m for m in sys.modules if m.startswith({prefixes!r}))))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                            env={"OMP_NUM_THREADS": "1", **os.environ})
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"importing {module} loads {result.stdout.split()}"


def test_invalid_input_is_imported_from_errors_only() -> None:
    """One way to name it: every module imports ``InvalidInput`` from ``hapfi_ros.errors``."""
    root = Path(__file__).resolve().parents[1]
    wrong = []
    for folder in ("hapfi_ros", "test", "benchmarks"):
        for path in sorted((root / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if (isinstance(node, ast.ImportFrom) and node.module != "hapfi_ros.errors"
                        and any(alias.name == "InvalidInput" for alias in node.names)):
                    wrong.append(f"{path.relative_to(root)}:{node.lineno} from {node.module}")
    assert not wrong
