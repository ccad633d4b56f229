"""Certificates: what a passed verification says, bound to the exact shield file it checked.

When ``shieldkit verify`` finds that (1), (2) and (3) hold on every state (and, with
``--method both``, that z3 agrees), it writes ``certificate.json`` next to the shield: the
shield file's SHA-256, the environment (id, layout text, env config), K, the threshold and the
dtype the shield was evaluated in, the properties and the methods that checked them, the
states checked, and the versions of shieldkit, torch, z3 and numpy. The hash binds it: a
certificate says nothing about any other file.

``shieldkit verify SHIELD --certificate CERT`` re-derives it: it refuses (exit 1) a shield
whose hash differs from the certificate's, then verifies the shield again under the
conditions the certificate states (``stated_shield``: its env config, layout, K and
threshold, with its methods), rebuilds the certificate from that result and the shield file
(``derive_certificate``) and compares every field but ``created`` and ``versions``
(``compare_certificate``). A certificate is evidence to re-derive, not a signature: anyone
can write one, so nothing it states is taken on trust.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import platform
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shieldkit.errors import ShieldFileError
from shieldkit.fileio import atomic_write_text
from shieldkit.run_dir import SHIELD_FILENAME
from shieldkit.shield_meta import Shield, ShieldMeta
from shieldkit.untrusted import read_json
from shieldkit.verify.results import VerificationResult

if TYPE_CHECKING:
    from shieldkit.verify.compositional import CompositionalResult

CERTIFICATE_FORMAT = "shieldkit.certificate/1"
"""Format version of certificate files."""

CERTIFICATE_FILENAME = "certificate.json"
"""The certificate's file name next to a run directory's ``shield.safetensors``."""

SCOPE_K = "K agents on this map"
"""Scope of a certificate from a check of every state of K agents (exhaustive, z3)."""

SCOPE_ANY_K = "any K on this map"
"""Scope of a certificate from the compositional check of a local-view shield."""

_PACKAGES = ("shieldkit", "torch", "z3-solver", "numpy")

CERTIFIED = "certified"
"""``verdict`` of a certified shield (a re-derivation that does not certify says
``NOT certified``)."""

METHOD_NAMES = ("exhaustive", "z3", "storm")
"""The methods a "K agents on this map" certificate may name."""

METHOD_SETS = {
    frozenset({"exhaustive", "z3"}): "both",
    frozenset({"exhaustive", "storm"}): "storm",
}
"""The ``verify --method`` that reruns a certificate naming two engines."""

LOCAL_METHOD_NAMES = ("compositional",)
"""The methods an "any K on this map" certificate may name."""

STATED_CONDITIONS = ("env_config", "layout", "layout_text", "agents", "threshold")
"""Certificate fields (named as ``ShieldMeta``'s) that state under what the shield was
verified: the re-check verifies under these, not under the shield file's own."""

NOT_COMPARED = ("created", "versions")
"""Certificate fields the re-check does not compare (versions only give a note)."""

FLOAT_TOLERANCE = 1e-6
"""Numbers of which either side is a float are equal within this, absolute or relative.
F_i is float32 (an ulp is 6e-8 at 1.0), and another BLAS or thread count may sum in
another order and move it by a few ulps; a bound within 1e-6 of the recorded one states
the same. Integers, strings and booleans are compared exactly."""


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


def shield_entry(shield: Shield, file: Path) -> dict[str, Any]:
    """A certificate's ``shield`` field: which file (name and SHA-256) and what it holds."""
    meta = shield.meta
    return {
        "file": file.name,
        "sha256": sha256_file(file),
        "format": meta.format,
        "architecture": meta.architecture,
        "dtype": shield_dtype(shield),
    }


def _methods(result: VerificationResult) -> list[str]:
    return {"both": ["exhaustive", "z3"], "storm": ["exhaustive", "storm"]}.get(
        result.method, [result.method]
    )


def build_certificate(
    result: VerificationResult | CompositionalResult, shield: Shield, path: str | Path
) -> dict[str, Any]:
    """The certificate of a certified ``result`` for the shield file at ``path``.

    ``scope``: ``"K agents on this map"`` for a check of every state (the fields below), or
    ``"any K on this map"`` for the compositional check of a local-view shield
    (``local_certificate``). Raises ValueError when the result is not certified: a
    certificate is only for a shield whose properties hold.
    """
    if not result.certified:
        raise ValueError("only a certified verification result gets a certificate")
    from shieldkit.verify.compositional import CompositionalResult

    if isinstance(result, CompositionalResult):
        return local_certificate(result, shield, path)
    return derive_certificate(result, shield, path)


def derive_certificate(
    result: VerificationResult, shield: Shield, path: str | Path
) -> dict[str, Any]:
    """The certificate fields that ``result`` and the shield file at ``path`` give, whatever
    the verdict (``build_certificate`` writes only certified ones; the re-check compares a
    certificate with this)."""
    file = shield_file(path)
    meta = shield.meta
    live = result.liveness
    certificate: dict[str, Any] = {
        "format": CERTIFICATE_FORMAT,
        "verdict": CERTIFIED if result.certified else "NOT certified",
        "scope": SCOPE_K,
        "shield": shield_entry(shield, file),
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
        "float_error_bound": None if result.numerics is None else result.numerics.float_error_bound,
        "numerics": None if result.numerics is None else result.numerics.to_json(),
        "versions": _versions(),
        "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    artifact = getattr(shield, "manifest", None)
    if isinstance(artifact, dict):
        # An exported artifact: the certificate binds its manifest and names the runtime
        # that was checked and the source shield it came from.
        certificate["artifact"] = {
            "runtime": getattr(shield, "runtime", None),
            "source_sha256": artifact["source"]["sha256"],
            "source_certificate": artifact["source"]["certificate"],
        }
    return certificate


def local_certificate(
    result: CompositionalResult, shield: Shield, path: str | Path
) -> dict[str, Any]:
    """The certificate fields of a compositional check, whatever its verdict (certified: (1)
    and (2) for every K on the map), with the view definition and the theorem's conditions
    (docs/design.md); the re-check compares a certificate with this."""
    from shieldkit.verify.compositional import CONDITIONS, LIVENESS_NOTE

    file = shield_file(path)
    meta = shield.meta
    return {
        "format": CERTIFICATE_FORMAT,
        "verdict": CERTIFIED if result.holds else "NOT certified",
        "scope": SCOPE_ANY_K,
        "shield": shield_entry(shield, file),
        "env": "gridworld",
        "layout": result.layout.name,
        "layout_text": result.layout.text,
        # The goal rule the shield file declares: a re-check under a certificate's other
        # rule then differs here first, as an exhaustive certificate's env_config does.
        "env_config": {
            "freeze_on_goal": bool(getattr(shield, "freeze_on_goal", result.freeze_on_goal))
        },
        "agents": "any",
        "threshold": meta.threshold,
        "view": result.spec.to_json(),
        "theorem": "if (1') and (2') hold on this map, then for every K and every state of K "
        "agents on it (any frozen flags, any ids) (1) and (2) hold",
        "conditions": list(CONDITIONS),
        "properties": {
            "constraint1": result.constraint1_holds,
            "constraint2": result.constraint2_holds,
            "liveness": None,
        },
        "liveness_note": LIVENESS_NOTE,
        "methods": ["compositional"],
        "views_evaluated": result.views_evaluated,
        "pairs_checked": result.pairs,
        "triples": result.triples,
        "assignments_joined": result.assignments,
        "versions": _versions(),
        "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def write_certificate(certificate: dict[str, Any], path: str | Path) -> Path:
    """Write a certificate atomically (parents created, as ``--json``'s are); returns the path."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(target, json.dumps(certificate, indent=2) + "\n")


def _malformed(source: str, name: str, value: Any, expected: str) -> ShieldFileError:
    shown = json.dumps(value)
    shown = shown if len(shown) <= 40 else shown[:37] + "..."
    return ShieldFileError(f"{source}: certificate field {name} must be {expected}, not {shown}")


def load_certificate(path: str | Path) -> dict[str, Any]:
    """Read a certificate file; ShieldFileError with one line (the file and the field) when
    it is not one, or when a field the re-check runs on has a wrong type. The other fields'
    types are checked against the re-derivation (``compare_certificate``)."""
    p = Path(path)
    if not p.is_file():
        raise ShieldFileError(f"certificate file not found: {p}")
    raw = read_json(p, "certificate")
    if not isinstance(raw, dict) or raw.get("format") != CERTIFICATE_FORMAT:
        raise ShieldFileError(f"{p}: not a certificate (format must be {CERTIFICATE_FORMAT!r})")
    shield = raw.get("shield")
    if not isinstance(shield, dict):
        raise _malformed(str(p), "shield", shield, "an object")
    if not isinstance(shield.get("sha256"), str):
        raise _malformed(str(p), "shield.sha256", shield.get("sha256"), "a string")
    methods = raw.get("methods")
    any_k = raw.get("scope") == SCOPE_ANY_K
    names = LOCAL_METHOD_NAMES if any_k else METHOD_NAMES
    if (
        not isinstance(methods, list)
        or not methods
        or not all(isinstance(m, str) and m in names for m in methods)
    ):
        raise _malformed(str(p), "methods", methods, f"a list of method names ({', '.join(names)})")
    for name, ok, expected in (
        ("env_config", lambda v: isinstance(v, dict), "an object"),
        ("layout", lambda v: v is None or isinstance(v, str), "a string or null"),
        ("layout_text", lambda v: v is None or isinstance(v, str), "a string or null"),
        (
            "agents",
            lambda v: v == "any" if any_k else isinstance(v, int) and not isinstance(v, bool),
            '"any"' if any_k else "an integer",
        ),
        (
            "threshold",
            lambda v: isinstance(v, int | float) and not isinstance(v, bool),
            "a number",
        ),
    ):
        if name in raw and not ok(raw[name]):
            raise _malformed(str(p), name, raw[name], expected)
    return raw


def certificate_method(certificate: dict[str, Any]) -> str:
    """The ``verify --method`` that reruns the certificate's checks."""
    methods = set(certificate["methods"])
    if frozenset(methods) in METHOD_SETS:
        return METHOD_SETS[frozenset(methods)]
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
            f"certificate does not match {file}: shield.sha256: the certificate says "
            f"{expected[:16]}..., the file's SHA-256 is {actual[:16]}... (changed or another "
            "shield)"
        )
    return None


@dataclass(frozen=True)
class StatedShield:
    """A shield under the conditions a certificate states: the shield's F_i and H_i, with
    the certificate's env config, layout, K and threshold in its metadata."""

    shield: Shield
    """The shield file's shield."""
    meta: ShieldMeta
    """Its metadata with ``STATED_CONDITIONS`` replaced by the certificate's."""

    def safety(self, obs: Any) -> Any:
        """F_i(s, a_i), as the shield computes it."""
        return self.shield.safety(obs)

    def allowed(self, obs: Any) -> Any:
        """H_i(s), as the shield decides it."""
        return self.shield.allowed(obs)

    def float_error_bound(self, obs: Any) -> Any:
        """The float error bound of the shield's F_i (``verify.numerics``)."""
        from shieldkit.verify.numerics import safety_error_bound

        return safety_error_bound(self.shield, obs)


def stated_shield(certificate: dict[str, Any], shield: Shield) -> StatedShield:
    """``shield`` under the conditions of a certificate read by ``load_certificate`` (a
    condition the certificate lacks keeps the shield file's)."""
    meta = shield.meta
    stated = {name: certificate.get(name, getattr(meta, name)) for name in STATED_CONDITIONS}
    stated["env_config"] = dict(stated["env_config"])
    stated["threshold"] = float(stated["threshold"])
    return StatedShield(shield, dataclasses.replace(meta, **stated))


class _Absent:
    """The side of a comparison that lacks the field."""

    def __repr__(self) -> str:
        return "<absent>"


ABSENT: Any = _Absent()
"""``Difference.stated`` or ``Difference.derived`` when that side lacks the field."""


def _show(value: Any) -> str:
    shown = json.dumps(value)
    return shown if len(shown) <= 60 else shown[:57] + "..."


@dataclass(frozen=True)
class Difference:
    """One field where a certificate and its re-derivation differ."""

    field: str
    """Dotted path of the field (``env_config.freeze_on_goal``, ``methods[1]``)."""
    stated: Any
    """The certificate's value (``ABSENT``: the certificate lacks the field)."""
    derived: Any
    """The re-derivation's value (``ABSENT``: the re-derivation has no such field)."""

    def line(self) -> str:
        """The difference in words, naming the field and both values."""
        if self.stated is ABSENT:
            return (
                f"{self.field}: the certificate lacks it, the re-derivation gives "
                f"{_show(self.derived)}"
            )
        if self.derived is ABSENT:
            return (
                f"{self.field}: the certificate has it ({_show(self.stated)}), the "
                "re-derivation lacks it"
            )
        return (
            f"{self.field}: the certificate says {_show(self.stated)}, the re-derivation "
            f"gives {_show(self.derived)}"
        )


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "an object"
    return "null" if value is None else type(value).__name__


def _same(stated: Any, derived: Any) -> bool:
    """Equal JSON leaves of one kind (numbers with a float within ``FLOAT_TOLERANCE``)."""
    if _kind(stated) == "a number" and (isinstance(stated, float) or isinstance(derived, float)):
        return math.isclose(stated, derived, rel_tol=FLOAT_TOLERANCE, abs_tol=FLOAT_TOLERANCE)
    return bool(stated == derived)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _differences(stated: Any, derived: Any, path: str, source: str) -> list[Difference]:
    if isinstance(stated, dict) and isinstance(derived, dict):
        out = []
        for key, value in derived.items():
            if key not in stated:
                out.append(Difference(_join(path, key), ABSENT, value))
            else:
                out += _differences(stated[key], value, _join(path, key), source)
        out += [
            Difference(_join(path, k), v, ABSENT) for k, v in stated.items() if k not in derived
        ]
        return out
    if isinstance(stated, list) and isinstance(derived, list) and len(stated) == len(derived):
        return [
            d
            for i, (a, b) in enumerate(zip(stated, derived))
            for d in _differences(a, b, f"{path}[{i}]", source)
        ]
    # null stands for "none" anywhere (no agreement, no bound): a value, not a type error.
    if stated is not None and derived is not None and _kind(stated) != _kind(derived):
        raise _malformed(source, path, stated, _kind(derived))
    return [] if _same(stated, derived) else [Difference(path, stated, derived)]


def _input_first(difference: Difference) -> int:
    """Sort key: what the verification ran on (the shield, env, conditions, methods) before
    what it found, so the first line names a cause rather than its consequence."""
    top = difference.field.split(".")[0].split("[")[0]
    return 0 if top in ("shield", "env", *STATED_CONDITIONS, "methods") else 1


def compare_certificate(
    certificate: dict[str, Any], derived: dict[str, Any], source: str = "certificate"
) -> tuple[list[Difference], list[Difference]]:
    """``(differences, version changes)`` between a certificate and its re-derivation, over
    every field of either (``NOT_COMPARED`` aside; ``versions`` are the second list). A
    field whose JSON type differs from the re-derivation's is malformed: ShieldFileError
    naming ``source`` and the field."""
    derived = json.loads(json.dumps(derived))
    stated = {k: v for k, v in certificate.items() if k not in NOT_COMPARED}
    mine = {k: v for k, v in derived.items() if k not in NOT_COMPARED}
    found = sorted(_differences(stated, mine, "", source), key=_input_first)
    versions = _differences(
        certificate.get("versions", {}), derived["versions"], "versions", source
    )
    return found, versions


def recheck_problems(
    certificate: dict[str, Any],
    shield: Shield,
    path: str | Path,
    result: VerificationResult,
    source: str = "certificate",
) -> tuple[list[str], str | None]:
    """What differs between a certificate and the re-derivation from ``result`` (a fresh
    verification under the certificate's conditions) and the shield file at ``path``: one
    line per difference, and one note on the versions (None: the same versions)."""
    found, versions = compare_certificate(
        certificate, derive_certificate(result, shield, path), source
    )
    note = None
    if versions:

        def side(value: Any) -> str:
            return "none" if value is ABSENT else _show(value)

        changes = "; ".join(
            f"{d.field.removeprefix('versions.')} {side(d.stated)} in the certificate, "
            f"{side(d.derived)} here"
            for d in versions
        )
        note = f"versions differ from the certificate's (not a failure): {changes}"
    return [d.line() for d in found], note
