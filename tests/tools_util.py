"""Independent checkers the export tests run on our files, installed by ``.ci/run``.

* pxr's ARKit compliance checker: ``UsdUtils.ComplianceChecker`` is gone from the
  ``usd-core`` the project uses, so ``.ci/run`` keeps an older ``usd-core`` that still has it
  in its own virtual environment, ``tools/usd-arkit``.
* The Khronos glTF validator (npm ``gltf-validator``) under ``tools/web/node_modules``.

Each helper returns ``None`` when its tool is absent, so tests can skip with the reason.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
ARKIT_PYTHON = TOOLS / "usd-arkit" / "bin" / "python"
WEB = TOOLS / "web"
GLTF_VALIDATOR = WEB / "node_modules" / "gltf-validator"

_ARKIT_SCRIPT = """
import json, sys
from pxr import UsdUtils
c = UsdUtils.ComplianceChecker(arkit=True)
c.CheckCompliance(sys.argv[1])
print(json.dumps({"errors": c.GetErrors(), "warnings": c.GetWarnings(),
                  "failed": c.GetFailedChecks()}))
"""

def arkit_missing() -> str | None:
    """Why the ARKit checker cannot run, or ``None``."""
    if not ARKIT_PYTHON.is_file():
        return f"pxr's ARKit compliance checker is not installed ({ARKIT_PYTHON}; see .ci/run)"
    return None


def arkit_check(path: Path) -> dict[str, list[str]]:
    """Run ``UsdUtils.ComplianceChecker(arkit=True)`` on a file: errors, warnings, failed."""
    out = subprocess.run([str(ARKIT_PYTHON), "-c", _ARKIT_SCRIPT, str(path)],
                         capture_output=True, text=True, timeout=300, check=True)
    result: dict[str, list[str]] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def gltf_validator_missing() -> str | None:
    """Why the Khronos glTF validator cannot run, or ``None``."""
    if shutil.which("node") is None:
        return "node is not installed (the glTF validator runs on Node.js)"
    if not GLTF_VALIDATOR.is_dir():
        return f"npm gltf-validator is not installed ({GLTF_VALIDATOR}; see .ci/run)"
    return None


def gltf_validate(path: Path) -> dict[str, Any]:
    """The Khronos validator's report of a ``.glb`` (its JSON, ``issues`` holds the counts)."""
    out = subprocess.run(["node", str(WEB / "validate_gltf.js"), str(path)], cwd=WEB,
                         capture_output=True, text=True, timeout=300, check=True)
    report: dict[str, Any] = json.loads(out.stdout)
    return report
