"""Certificates: what a passed verification says, bound to the exact shield file it checked.

When ``shieldkit verify`` finds that (1), (2) and (3) hold on every state (and, with
``--method both``, that z3 agrees), it writes ``certificate.json`` next to the shield: the
shield file's SHA-256, the environment (id, layout text, env config), K, the threshold and the
dtype the shield was evaluated in, the properties and the methods that checked them, the
states checked, and the versions of shieldkit, torch, z3 and numpy. The hash binds it: a
certificate says nothing about any other file.

``shieldkit verify SHIELD --certificate CERT`` re-checks: it refuses (exit 1) a shield whose
hash differs from the certificate's, then runs the certificate's methods again and compares.
A certificate is evidence to re-check, not a signature: anyone can write one, so the check
reruns the verification rather than trusting the recorded verdict.
"""

from __future__ import annotations

import hashlib
import json
import platform
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

from shieldkit.errors import ShieldFileError
from shieldkit.fileio import atomic_write_text
from shieldkit.shield_io import SHIELD_FILENAME, Shield
from shieldkit.untrusted import read_json
from shieldkit.verify.results import VerificationResult

CERTIFICATE_FORMAT = "shieldkit.certificate/1"
"""Format version of certificate files."""

CERTIFICATE_FILENAME = "certificate.json"
"""The certificate's file name next to a run directory's ``shield.safetensors``."""

_PACKAGES = ("shieldkit", "torch", "z3-solver", "numpy")


def shield_file(path: str | Path) -> Path:
    """The file that holds the shield: ``path`` itself, or a run directory's shield file."""
    p = Path(path)
    return p / SHIELD_FILENAME if p.is_dir() else p


def default_certificate_path(path: str | Path) -> Path:
    """Where ``verify`` writes the certificate of the shield at ``path``: ``certificate.json``
    beside a run's ``shield.safetensors``, ``NAME.certificate.json`` beside any other file
    (so two shields in one folder do not share one)."""
    file = shield_file(path)
    if file.name == SHIELD_FILENAME:
        return file.parent / CERTIFICATE_FILENAME
    return file.parent / f"{file.stem}.certificate.json"


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def shield_dtype(shield: Shield) -> str:
    """The dtype the shield computes F_i in (``float32`` for the learned networks; a table
    shield decides from its table, ``table``)."""
    parameters = getattr(shield, "parameters", None)
    if callable(parameters):
        for p in parameters():
            return str(p.dtype).removeprefix("torch.")
    return "table"


def _methods(result: VerificationResult) -> list[str]:
    return {"both": ["exhaustive", "z3"]}.get(result.method, [result.method])


def build_certificate(
    result: VerificationResult, shield: Shield, path: str | Path
) -> dict[str, Any]:
    """The certificate of a certified ``result`` for the shield file at ``path``.

    Raises ValueError when the result is not certified: a certificate is only for a shield
    whose (1), (2) and (3) hold on every state.
    """
    if not result.certified:
        raise ValueError("only a certified verification result gets a certificate")
    file = shield_file(path)
    meta = shield.meta
    live = result.liveness
    return {
        "format": CERTIFICATE_FORMAT,
        "verdict": "certified",
        "shield": {
            "file": file.name,
            "sha256": sha256_file(file),
            "format": meta.format,
            "architecture": meta.architecture,
            "dtype": shield_dtype(shield),
        },
        "env": meta.env_id,
        "layout": meta.layout,
        "layout_text": meta.layout_text,
        "env_config": meta.env_config,
        "agents": meta.agents,
        "threshold": meta.threshold,
        "properties": {
            "constraint1": result.constraint1_holds,
            "constraint2": result.constraint2_holds,
            "liveness": result.liveness_holds,
        },
        "methods": _methods(result),
        "agreement": None if result.agreement is None else result.agreement.agree,
        "states_checked": result.states_checked,
        "joint_actions_checked": result.joint_actions_checked,
        "map_deadlocked_states": 0 if live is None else live.map_deadlocked_total,
        "conservativeness": result.to_json()["conservativeness"],
        "margin": result.margin,
        "versions": _versions(),
        "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def write_certificate(certificate: dict[str, Any], path: str | Path) -> Path:
    """Write a certificate atomically; returns the path."""
    return atomic_write_text(path, json.dumps(certificate, indent=2) + "\n")


def load_certificate(path: str | Path) -> dict[str, Any]:
    """Read a certificate file; ShieldFileError with one line when it is not one."""
    p = Path(path)
    if not p.is_file():
        raise ShieldFileError(f"certificate file not found: {p}")
    raw = read_json(p, "certificate")
    if not isinstance(raw, dict) or raw.get("format") != CERTIFICATE_FORMAT:
        raise ShieldFileError(f"{p}: not a certificate (format must be {CERTIFICATE_FORMAT!r})")
    shield = raw.get("shield")
    if not isinstance(shield, dict) or not isinstance(shield.get("sha256"), str):
        raise ShieldFileError(f"{p}: certificate lacks shield.sha256")
    methods = raw.get("methods")
    if not isinstance(methods, list) or not methods or not all(isinstance(m, str) for m in methods):
        raise ShieldFileError(f"{p}: certificate lacks its methods (a list of method names)")
    return raw


def certificate_method(certificate: dict[str, Any]) -> str:
    """The ``verify --method`` that reruns the certificate's checks."""
    methods = set(certificate["methods"])
    if methods == {"exhaustive", "z3"}:
        return "both"
    if len(methods) == 1 and next(iter(methods)) in ("exhaustive", "z3"):
        return next(iter(methods))
    raise ShieldFileError(f"certificate names unknown methods {sorted(methods)}")


def hash_mismatch(certificate: dict[str, Any], path: str | Path) -> str | None:
    """One line when the shield file at ``path`` is not the file the certificate is for."""
    file = shield_file(path)
    actual = sha256_file(file)
    expected = certificate["shield"]["sha256"]
    if actual != expected:
        return (
            f"certificate does not match {file}: the file's SHA-256 is {actual[:16]}..., the "
            f"certificate is for {expected[:16]}... (changed or another shield)"
        )
    return None


def recheck_problems(
    certificate: dict[str, Any], shield: Shield, result: VerificationResult
) -> list[str]:
    """What differs between a certificate and a fresh verification of its shield."""
    meta = shield.meta
    problems = []
    for name, recorded, now in (
        ("env", certificate.get("env"), meta.env_id),
        ("layout text", certificate.get("layout_text"), meta.layout_text),
        ("agents", certificate.get("agents"), meta.agents),
        ("threshold", certificate.get("threshold"), meta.threshold),
        ("states checked", certificate.get("states_checked"), result.states_checked),
    ):
        if recorded != now:
            problems.append(f"{name}: certificate says {recorded!r}, the shield gives {now!r}")
    if not result.certified:
        failed = [
            name
            for name, ok in (
                ("(1)", result.constraint1_holds),
                ("(2)", result.constraint2_holds),
                ("(3)", result.liveness_holds),
                ("exhaustive/z3 agreement", result.agreement is None or result.agreement.agree),
            )
            if not ok
        ]
        problems.append(f"the re-check no longer certifies the shield: {', '.join(failed)} failed")
    return problems
