"""USD validation with pxr's own validators (``pxr.UsdValidation``, usd-core >= 25.05).

Every registered validator (core, UsdGeom, UsdShade, UsdUtils incl. the usdz package
rules, UsdSkel, UsdPhysics, UsdLux, UsdMedia) runs on the opened stage; the result sorts
findings into errors, warnings and infos. :func:`check_usd` raises on errors, which is what
the export stage calls after every write.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from o2g_warp.errors import InputError


@dataclass(frozen=True)
class Finding:
    """One validator finding.

    Attributes:
        severity: ``"error"``, ``"warning"`` or ``"info"``.
        validator: Validator name, e.g. ``usdGeomValidators:StageMetadataChecker``.
        name: Error name, e.g. ``MissingUpAxisMetadata``.
        message: Human-readable text.
        sites: Prim or layer paths the finding is about.
    """

    severity: str
    validator: str
    name: str
    message: str
    sites: tuple[str, ...] = ()

    def __str__(self) -> str:
        where = f" at {', '.join(self.sites)}" if self.sites else ""
        return f"[{self.severity}] {self.validator} {self.name}{where}: {self.message}"


@dataclass
class ValidationReport:
    """All findings on one stage.

    Attributes:
        path: The validated file (or ``"<in-memory>"``).
        validators: Names of the validators that ran.
        findings: Everything reported.
    """

    path: str
    validators: list[str] = field(default_factory=list)
    findings: list[Finding] = field(default_factory=list)

    @property
    def errors(self) -> list[Finding]:
        """Findings of severity error."""
        return [f for f in self.findings if f.severity == "error"]

    @property
    def warnings(self) -> list[Finding]:
        """Findings of severity warning."""
        return [f for f in self.findings if f.severity == "warning"]

    @property
    def ok(self) -> bool:
        """True when no validator reported an error."""
        return not self.errors

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for manifests)."""
        return {"path": self.path, "n_validators": len(self.validators),
                "errors": [str(f) for f in self.errors],
                "warnings": [str(f) for f in self.warnings]}


def _severity(err: Any) -> str:
    from pxr import UsdValidation

    t = err.GetType()
    if t == UsdValidation.ValidationErrorType.Error:
        return "error"
    if t == UsdValidation.ValidationErrorType.Warn:
        return "warning"
    return "info"


def _site(site: Any) -> str:
    if site.IsProperty():
        return str(site.GetProperty().GetPath())
    if site.IsPrim():
        return str(site.GetPrim().GetPath())
    spec = site.GetPropertySpec() or site.GetPrimSpec()
    if spec:
        return f"{site.GetLayer().identifier}:{spec.path}"
    layer = site.GetLayer()
    return layer.identifier if layer else ""


def validate_stage(stage: Any, path: str = "<in-memory>") -> ValidationReport:
    """Run every registered validator on an open stage.

    Args:
        stage: A ``Usd.Stage``.
        path: Name to put in the report.

    Returns:
        The report (errors, warnings, infos).
    """
    from pxr import UsdValidation

    reg = UsdValidation.ValidationRegistry()
    validators = reg.GetOrLoadAllValidators()
    ctx = UsdValidation.ValidationContext(validators)
    report = ValidationReport(path, sorted(v.GetMetadata().name for v in validators))
    for err in ctx.Validate(stage):
        if err.HasNoError():
            continue
        v = err.GetValidator()
        report.findings.append(Finding(
            _severity(err), v.GetMetadata().name if v else "?", str(err.GetName()),
            str(err.GetMessage()), tuple(s for s in map(_site, err.GetSites()) if s)))
    return report


def validate_usd(path: str | os.PathLike[str]) -> ValidationReport:
    """Open a USD file (payloads loaded) and validate it.

    Args:
        path: ``.usd``, ``.usda``, ``.usdc`` or ``.usdz``.

    Returns:
        The report.

    Raises:
        InputError: Missing file or not a stage.
    """
    from pxr import Tf, Usd

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "USD file not found")
    try:
        stage = Usd.Stage.Open(str(p), Usd.Stage.LoadAll)
    except Tf.ErrorException as e:
        raise InputError(p, f"not a readable USD stage ({str(e).strip()[:200]})") from e
    if stage is None:
        raise InputError(p, "not a readable USD stage")
    return validate_stage(stage, str(p))


def check_usd(path: str | os.PathLike[str]) -> ValidationReport:
    """Validate and raise when any validator reports an error.

    Args:
        path: The USD file.

    Returns:
        The report (warnings only) when there is no error.

    Raises:
        InputError: Naming the file and the first errors.
    """
    report = validate_usd(path)
    if not report.ok:
        shown = "; ".join(str(f) for f in report.errors[:5])
        more = f" (+{len(report.errors) - 5} more)" if len(report.errors) > 5 else ""
        raise InputError(path, f"USD validation failed with {len(report.errors)} "
                               f"error(s): {shown}{more}")
    return report
